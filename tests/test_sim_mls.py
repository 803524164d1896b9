"""The handheld VLP-16 + IMU simulator (mls-loop): bags, map, truth, determinism."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from stemmap.errors import StemmapError
from stemmap.io import read_cloud
from stemmap.sim import simulate
from stemmap.sim.mls import CLOCK_START, MLSOptions, loop_path, make_walk
from stemmap.sim.rosbag_out import POINT_DTYPE
from stemmap.sim.terrain import make_terrain

SHORT = dict(duration_s=3.0, azimuth_step_deg=0.8, surround_m=27.0)


@pytest.fixture(scope="module")
def walk_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mls")
    summary = simulate("mls-loop", out, seed=3, plot=2, **SHORT)
    return out, summary


def _read(bag):
    """Clouds (stamp, structured points, msg) and IMU (stamp, gyro, acc, msg) of a bag."""
    clouds, imu = [], []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        for c, _, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            if c.msgtype == "tf2_msgs/msg/TFMessage":
                continue
            t = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
            if c.msgtype == "sensor_msgs/msg/PointCloud2":
                clouds.append((t, np.frombuffer(bytes(m.data), POINT_DTYPE), m))
            else:
                imu.append((t, np.array([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]),
                            np.array([m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]), m))
    return types, clouds, imu


@pytest.fixture(scope="module")
def bags(walk_run):
    out, _ = walk_run
    return {name: _read(out / name) for name in ("log_ros2", "log.bag")}


def _tum(path):
    a = np.loadtxt(path, comments="#")
    return a[:, 0], a[:, 1:4], Rotation.from_quat(a[:, 4:8])


def test_files_and_summary(walk_run):
    out, s = walk_run
    for name in ("log_ros2", "log.bag", "map.laz", "truth_trajectory.tum", "map_trajectory.tum", "truth_trees.csv",
                 "truth_saplings.csv", "truth_ground.npz", "truth_stations.csv", "truth.json", "map_truth.npz"):
        assert (out / name).exists(), name
    assert not list(out.glob(".log.tmp*"))  # the bags' staging folder is gone
    j = json.loads((out / "truth.json").read_text())
    assert j["n_sweeps"] == 30 and j["n_imu"] == 600 and j["messages"] == {"cloud": 30, "imu": 600}
    assert 40 <= j["n_trees_in_plot"] <= 80
    assert 100 <= j["loop_length_m"] <= 150 and not j["closed_loop"]


def test_bags_read_back_same_messages(bags):
    (t2, c2, i2), (t1, c1, i1) = bags["log_ros2"], bags["log.bag"]
    assert t2 == t1 == {"/velodyne_points": "sensor_msgs/msg/PointCloud2", "/imu/data": "sensor_msgs/msg/Imu",
                        "/tf_static": "tf2_msgs/msg/TFMessage"}
    assert len(c2) == len(c1) == 30 and len(i2) == len(i1) == 600
    for a, b in zip(c2, c1):
        assert a[0] == pytest.approx(b[0], abs=1e-9) and np.array_equal(a[1], b[1])
    for a, b in zip(i2, i1):
        assert a[0] == pytest.approx(b[0], abs=1e-9) and np.allclose(a[2], b[2])
    assert c1[0][2].header.seq == 0 and c1[1][2].header.seq == 1  # ROS 1 header


def test_pointcloud2_layout_and_rates(bags):
    _, clouds, imu = bags["log_ros2"]
    m = clouds[0][2]
    assert m.header.frame_id == "velodyne" and m.height == 1 and m.is_dense and not m.is_bigendian
    assert m.point_step == 32 and m.row_step == 32 * m.width
    assert [(f.name, f.offset, f.datatype, f.count) for f in m.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 16, 7, 1), ("ring", 20, 4, 1), ("time", 24, 7, 1)]
    stamps = np.array([c[0] for c in clouds])
    assert stamps[0] == pytest.approx(CLOCK_START, abs=1e-6)
    assert np.allclose(np.diff(stamps), 0.1, atol=1e-4)
    for _, pts, _ in clouds:
        assert pts["time"].min() == 0.0 and pts["time"].max() < 0.1
        assert set(np.unique(pts["ring"])) == set(range(16))
        r = np.linalg.norm(np.column_stack([pts["x"], pts["y"], pts["z"]]), axis=1)
        assert r.min() >= 0.5 - 0.01 and r.max() <= 100.0
        # ring 0 is the lowest beam (−15°), ring 15 the highest (+15°), the sensor sways ≤ ~5°
        el = np.degrees(np.arcsin(pts["z"] / r))
        assert np.median(el[pts["ring"] == 0]) == pytest.approx(-15, abs=1.0)
        assert np.median(el[pts["ring"] == 15]) == pytest.approx(15, abs=1.0)
    ti = np.array([i[0] for i in imu])
    assert ti[0] == pytest.approx(CLOCK_START, abs=1e-6) and np.allclose(np.diff(ti), 0.005, atol=1e-6)
    assert imu[0][3].header.frame_id == "imu" and imu[0][3].orientation_covariance[0] == -1


def test_imu_gravity_and_rotation_agree_with_truth(walk_run, bags):
    out, _ = walk_run
    _, _, imu = bags["log_ros2"]
    ti = np.array([i[0] for i in imu])
    # the IMU is mounted rotated (truth.json): its samples into the lidar's frame with the bag's /tf_static
    from stemmap.io.tf import read_frames
    R = read_frames(out / "log_ros2").lookup("velodyne", "imu")[:3, :3]
    r, p, y = json.loads((out / "truth.json").read_text())["frames"]["imu_rpy_deg_in_lidar"]
    np.testing.assert_allclose(R, Rotation.from_euler("ZYX", [y, p, r], degrees=True).as_matrix(), atol=1e-9)
    assert np.abs(R - np.eye(3)).max() > 0.5
    gyro = np.array([i[1] for i in imu]) @ R.T
    acc = np.array([i[2] for i in imu]) @ R.T
    # standing still for the first second: the specific force is gravity, +9.81 up the sensor's z
    still = ti < CLOCK_START + 0.8
    assert np.linalg.norm(acc[still].mean(axis=0)) == pytest.approx(9.81, abs=0.15)
    assert acc[still, 2].mean() > 9.7
    assert np.abs(gyro[still]).mean() < 0.02
    # walking: gravity on average, and the gyro integrates to the true rotation between sweeps
    assert np.linalg.norm(acc, axis=1).mean() == pytest.approx(9.81, abs=0.5)
    t, _, rot = _tum(out / "truth_trajectory.tum")
    errs = []
    for k in range(len(t) - 1):
        m = (ti >= t[k] - 1e-9) & (ti < t[k + 1] - 1e-9)
        q = Rotation.identity()
        for w in gyro[m]:
            q = q * Rotation.from_rotvec(w * 0.005)
        rel = rot[k].inv() * rot[k + 1]
        errs.append((rel.inv() * q).magnitude())
    assert np.median(errs) < 0.003  # rad per 0.1 s (bias 0.005 rad/s + noise)
    moving = [(rot[k].inv() * rot[k + 1]).magnitude() for k in range(15, len(t) - 1)]
    assert np.median(moving) > 0.004  # the sway really turns the sensor


def test_sweep_points_fall_on_the_map_with_the_true_poses(walk_run, bags):
    out, _ = walk_run
    _, clouds, _ = bags["log_ros2"]
    t, p, rot = _tum(out / "truth_trajectory.tum")
    _, p_map, rot_map = _tum(out / "map_trajectory.tum")  # the same poses plus the map's drift
    slerp = Slerp(t, rot)
    cloud = read_cloud(out / "map.laz")
    assert cloud.attrs["gps_time"].min() >= CLOCK_START and cloud.attrs["gps_time"].max() < CLOCK_START + 3.0
    tree = cKDTree(cloud.absolute)
    for k in (20, 27):
        stamp, pts, _ = clouds[k]
        tp = stamp + pts["time"].astype(float)
        # near points: the 10 Hz truth interpolated linearly errs by a few mrad during the sway
        ok = (tp <= t[-1]) & (np.linalg.norm(np.column_stack([pts["x"], pts["y"], pts["z"]]), axis=1) < 4.0)
        tp = tp[ok]
        xyz = np.column_stack([pts["x"], pts["y"], pts["z"]])[ok].astype(float)
        pos = np.column_stack([np.interp(tp, t, p[:, i]) for i in range(3)])
        # the sweep's drift (constant over a sweep, about the sensor)
        drift, e = rot_map[k] * rot[k].inv(), p_map[k] - p[k]
        w = drift.apply(slerp(tp).apply(xyz)) + pos + e  # de-skewed with the pose of each point's time
        d, _ = tree.query(w)
        assert np.median(d) < 0.012
        # without the per-point poses (one pose per sweep) the end of the sweep is visibly skewed
        late = tp > stamp + 0.07
        w0 = rot_map[k].apply(xyz[late]) + p_map[k]
        assert np.median(tree.query(w0)[0]) > 2 * np.median(d[late]) + 0.01


def test_map_stems_where_the_truth_says(walk_run):
    out, _ = walk_run
    xyz = read_cloud(out / "map.laz").absolute
    checked = 0
    with open(out / "truth_trees.csv", newline="") as f:
        for t in csv.DictReader(f):
            x, y, zg, r = float(t["x"]), float(t["y"]), float(t["z_ground"]), float(t["dbh_cm"]) / 200
            m = (np.abs(xyz[:, 0] - x) < r + 0.15) & (np.abs(xyz[:, 1] - y) < r + 0.15) & (np.abs(xyz[:, 2] - zg - 1.3) < 0.1)
            d = np.hypot(xyz[m, 0] - x, xyz[m, 1] - y)
            d = d[d < r + 0.1]
            if len(d) >= 30:
                assert np.median(d) == pytest.approx(r, abs=0.02), t["tree_id"]
                checked += 1
    assert checked >= 3


def test_truth_frame_starts_at_the_first_pose(walk_run):
    out, _ = walk_run
    t, p, rot = _tum(out / "truth_trajectory.tum")
    assert t[0] == pytest.approx(CLOCK_START, abs=1e-6)
    assert np.allclose(p[0], 0.0, atol=1e-6)
    ypr = rot[0].as_euler("ZYX", degrees=True)
    assert abs(ypr[0]) < 1e-6 and np.all(np.abs(ypr[1:]) < 6)
    speed = np.linalg.norm(np.diff(p[15:, :2], axis=0), axis=1) / 0.1
    assert 0.5 < np.median(speed) < 1.8  # walking after a second standing still


def test_walk_closes_the_loop_and_has_the_gait():
    opt = MLSOptions()
    rng = np.random.default_rng(5)
    ter = make_terrain(rng, (-30, 30, -30, 30), 7.0, litter=False)
    stems = np.column_stack([rng.uniform(-25, 25, (80, 2)), np.full(80, 0.15)])
    path = loop_path(rng, stems, 17.0, 0.6)
    assert np.hypot(*(path[:, None, :] - stems[None, :, :2]).transpose(2, 0, 1)).min() > 0.15 + 0.5
    walk = make_walk(rng, ter, path, opt)
    assert 80 < walk.t_end < 130 and 100 < walk.length_m < 150
    p0, R0 = walk.pose(0.0)
    p1, R1 = walk.pose(walk.t_end)
    assert np.linalg.norm(p1 - p0) < 0.15
    assert Rotation.from_matrix(R0[0].T @ R1[0]).magnitude() < np.radians(8)
    tt = np.arange(10, walk.t_end - 10, 0.01)
    ypr = walk.spline(tt)[:, 3:6]
    assert 2.5 < np.degrees(np.abs(ypr[:, 2]).max()) < 6 and np.degrees(np.abs(ypr[:, 1]).max()) < 6
    om, f = walk.imu(tt)
    # angular velocity agrees with the rotations (finite differences of the poses)
    _, R = walk.pose(tt)
    fd = Rotation.from_matrix(np.einsum("iba,ibc->iac", R[:-1], R[1:])).as_rotvec() / 0.01
    assert np.median(np.linalg.norm(fd - (om[:-1] + om[1:]) / 2, axis=1)) < 0.01
    assert np.mean(np.linalg.norm(f, axis=1)) == pytest.approx(9.81, abs=0.3)


def test_deterministic_from_the_seed(walk_run, bags, tmp_path):
    s = simulate("mls-loop", tmp_path / "a", seed=3, plot=2, duration_s=1.0, azimuth_step_deg=0.8, surround_m=27.0, workers=1)
    assert s["n_sweeps"] == 10
    _, clouds, imu = _read(tmp_path / "a" / "log_ros2")
    _, ref, ref_imu = bags["log_ros2"]
    for a, b in zip(clouds, ref[:10]):  # the same seed: the same first second, whatever the log length
        assert np.array_equal(a[1], b[1])
    assert np.allclose([i[2] for i in imu], [i[2] for i in ref_imu[:200]])
    simulate("mls-loop", tmp_path / "b", seed=4, plot=2, duration_s=0.3, azimuth_step_deg=0.8, surround_m=27.0)
    _, other, _ = _read(tmp_path / "b" / "log_ros2")
    assert len(other[0][1]) != len(ref[0][1]) or not np.array_equal(other[0][1], ref[0][1])


def test_bad_options():
    with pytest.raises(StemmapError, match="unknown simulate option"):
        simulate("mls-loop", "/nonexistent", seed=0, n_stations=3)
    with pytest.raises(StemmapError):
        MLSOptions(duration_s=0.0)
