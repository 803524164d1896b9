"""The sensor mounts from a log's /tf_static and /tf (io.tf): the frame tree of both bag kinds,
composed lookups, the slam2d lever arm and IMU rotation from the simulated forest machine's
frames, and the handheld odometry with an IMU mounted rotated."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stemmap.errors import StemmapError
from stemmap.io.tf import Frames, pose, read_frames, register_tf, rpy_deg, tf_message, write_tf_static

STATIC = [("base_link", "laser", pose((1.5, 0.0, 1.3), (0.0, 2.0, 0.0))),
          ("base_link", "gnss", pose((0.3, 0.3, 2.8))),
          ("laser", "imu", pose((0.05, -0.02, 0.1), (180.0, 0.0, 90.0)))]


def _write_bag(path: Path, ros2: bool) -> None:
    """/tf_static with the mounts; /tf with a moving odom → base_link (3 samples) and a camera
    mount published on /tf (samples that differ: the time-median one counts)."""
    from stemmap.io.rosbag import open_writer
    writer, ts, ser = open_writer(path, ros2)
    try:
        write_tf_static(writer, ts, ser, STATIC, 10.0, not ros2)
        register_tf(ts)
        conn = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        for k in range(3):
            t = 10.1 + 0.1 * k
            edges = [("odom", "base_link", pose((float(k), 0.0, 0.0), (0.0, 0.0, 10.0 * k))),
                     ("/base_link", "/camera", pose((0.5 + 0.01 * k, 0.0, 2.0), (0.0, 0.0, float(k))))]
            writer.write(conn, int(t * 1e9), ser(tf_message(ts, edges, t, not ros2), "tf2_msgs/msg/TFMessage"))
    finally:
        writer.close()


@pytest.mark.parametrize("kind", ["ros1", "ros2"])
def test_frames_from_both_bag_kinds_compose_along_the_tree(tmp_path, kind):
    path = tmp_path / ("log.bag" if kind == "ros1" else "log_ros2")
    _write_bag(path, kind == "ros2")
    fr = read_frames(path)
    assert fr.source == "tf_static+tf" and fr.has("gnss") and fr.has("odom") and not fr.has("velodyne")
    T = {c: M for _, c, M in STATIC}
    # the antenna in the laser's frame: up to base_link, down to the laser
    want = np.linalg.inv(T["laser"]) @ T["gnss"]
    np.testing.assert_allclose(fr.lookup("laser", "gnss"), want, atol=1e-9)
    np.testing.assert_allclose(fr.lookup("gnss", "laser"), np.linalg.inv(want), atol=1e-9)
    np.testing.assert_allclose(fr.lookup("gnss", "imu"), np.linalg.inv(T["gnss"]) @ T["laser"] @ T["imu"], atol=1e-9)
    np.testing.assert_allclose(fr.lookup("imu", "imu"), np.eye(4))
    assert fr.origin_of("laser", "gnss") == "/tf_static"
    # /tf: the time-median sample per edge (a leading "/" dropped, ROS 1 style)
    np.testing.assert_allclose(fr.lookup("base_link", "camera"), pose((0.51, 0.0, 2.0), (0.0, 0.0, 1.0)), atol=1e-9)
    np.testing.assert_allclose(fr.lookup("odom", "laser"), pose((1.0, 0, 0), (0, 0, 10.0)) @ T["laser"], atol=1e-9)
    assert fr.origin_of("camera", "laser") == "/tf"
    # a point 2 m ahead of the IMU, by hand: R p + t through the chain
    p_imu = np.array([2.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(fr.lookup("base_link", "imu") @ p_imu, T["laser"] @ (T["imu"] @ p_imu), atol=1e-9)


def test_unknown_and_unconnected_frames_are_one_line_errors():
    fr = Frames()
    fr.add("base_link", "laser", pose((1.0, 0, 0)), "/tf_static")
    fr.add("map", "utm", pose((5.0, 0, 0)), "/tf_static")
    with pytest.raises(StemmapError, match="not connected") as e:
        fr.lookup("laser", "utm")
    assert "\n" not in str(e.value)
    with pytest.raises(StemmapError, match="no frame 'gnss'"):
        fr.lookup("laser", "gnss")
    assert fr.mount("laser", "utm") == (None, "none") and fr.mount(None, "laser") == (None, "none")
    assert Frames().source == "none"


def test_csv_folder_carries_the_mounts_in_frames_csv(tmp_path):
    from stemmap.io.log2d import LogWriter2D, Scan, open_log2d
    with LogWriter2D(tmp_path, formats=("csv", "ros1")) as w:
        w.tf_static(STATIC, 10.0)
        w.imu(10.0, [0, 0, 0], [0, 0, 9.8])
        w.scan(Scan(10.01, -1.0, 0.01, np.ones(50, np.float32)))
    csv_log, bag_log = open_log2d(tmp_path / "csv"), open_log2d(tmp_path / "log.bag")
    assert bag_log.frame_ids == {"scan": "laser", "imu": "imu"}  # (no fix written: no fix topic in the bag)
    assert csv_log.frame_ids == {"scan": "laser", "fix": "gnss", "imu": "imu"}
    np.testing.assert_allclose(csv_log.frames.lookup("gnss", "imu"), bag_log.frames.lookup("gnss", "imu"), atol=1e-9)
    assert csv_log.frames.origin_of("laser", "imu") == "frames.csv"


def test_slam2d_turns_the_imu_samples_into_the_laser_frame():
    from stemmap.slam2d.pipeline import TreeSlam
    R = pose(rpy=(180.0, 0.0, 90.0))[:3, :3]          # laser ← imu
    a, b = TreeSlam(), TreeSlam()
    b.imu_rotation = R
    tilt = Rotation.from_euler("ZYX", [0.0, np.radians(4.0), np.radians(-3.0)]).as_matrix()  # laser → world
    for k in range(300):
        g_laser, acc_laser = tilt.T @ [0.0, 0.0, 0.05], tilt.T @ [0.0, 0.0, 9.81]  # turning about the vertical
        a.imu(0.01 * k, g_laser, acc_laser)
        b.imu(0.01 * k, R.T @ g_laser, R.T @ acc_laser)  # the same motion measured by the rotated IMU
    assert (b.tilt.roll, b.tilt.pitch) == pytest.approx((a.tilt.roll, a.tilt.pitch), abs=1e-9)
    assert np.degrees(a.tilt.roll) == pytest.approx(-3.0, abs=0.05) and np.degrees(a.tilt.pitch) == pytest.approx(4.0, abs=0.05)
    assert b._gyro[-1][1] == pytest.approx(0.05 * np.cos(np.radians(4.0)) * np.cos(np.radians(3.0)), abs=1e-9)


def test_live_sensors_have_no_frames():
    from stemmap.config import Slam2DConfig
    from stemmap.slam2d.pipeline import mounts
    m = mounts(object(), Slam2DConfig())
    assert m["lever_arm_source"] == m["imu_rotation_source"] == "none" and not m["lever_arm_m"].any()
    m = mounts(object(), Slam2DConfig(gnss_lever_arm_m=(-1.0, 0.5)))
    assert m["lever_arm_source"] == "config" and list(m["lever_arm_m"]) == [-1.0, 0.5]


@pytest.fixture(scope="module")
def machine(tmp_path_factory):
    """A 30 s drive of the forest machine with its antenna 1.2 m behind and 0.3 m left of the
    laser and an upside-down, turned IMU (the defaults); a good DGPS so the lever arm shows."""
    from stemmap.sim.atv import run_atv
    d = tmp_path_factory.mktemp("frames") / "sim"
    run_atv("atv-2d", d, seed=5, duration_s=30.0, formats=("ros2",), gnss_bias_m=0.15, gnss_white_m=0.1,
            gnss_jumps_per_min=0.0, gnss_outages_per_min=0.0)
    return d


def test_simulated_machine_writes_its_mounts(machine):
    from stemmap.io.log2d import open_log2d
    truth = json.loads((machine / "truth.json").read_text())["frames"]
    assert truth["gnss_antenna_in_laser_m"] == [-1.2, 0.3, 1.5] and truth["imu_rpy_deg_in_laser"] == [180.0, 0.0, 90.0]
    log = open_log2d(machine / "log_ros2")
    assert log.frame_ids == {"scan": "laser", "fix": "gnss", "imu": "imu"} and log.frames.source == "tf_static"
    np.testing.assert_allclose(log.frames.lookup("laser", "gnss")[:3, 3], [-1.2, 0.3, 1.5], atol=1e-9)
    assert rpy_deg(log.frames.lookup("laser", "imu")) == pytest.approx([180.0, 0.0, 90.0], abs=1e-9)
    # the IMU's own frame: at rest-ish, gravity is along the IMU's −z (mounted upside down)
    imu = log.imu()
    assert imu.acc[:100, 2].mean() < -9.5


def test_slam2d_lever_arm_from_tf_static_beats_none(machine, tmp_path):
    from stemmap.config import Config
    from stemmap.io.log2d import open_log2d
    from stemmap.slam2d.metrics import evaluate_run
    from stemmap.slam2d.pipeline import run
    s_tf = run(open_log2d(machine / "log_ros2"), tmp_path / "tf", Config(), quiet=True)
    f = s_tf["frames"]
    assert f["lever_arm_source"] == "/tf_static" and f["lever_arm_m"] == pytest.approx([-1.2, 0.3, 1.5], abs=1e-9)
    assert f["imu_rotation_source"] == "/tf_static" and f["imu_rpy_deg"] == pytest.approx([180.0, 0.0, 90.0], abs=1e-3)
    s_0 = run(open_log2d(machine / "log_ros2"), tmp_path / "zero", Config(slam2d={"gnss_lever_arm_m": (0.0, 0.0)}),
              quiet=True)
    assert s_0["frames"]["lever_arm_source"] == "config" and s_0["frames"]["lever_arm_m"] == [0.0, 0.0]
    ev_tf, ev_0 = evaluate_run(tmp_path / "tf", machine), evaluate_run(tmp_path / "zero", machine)
    # measured: 0.30 m with the lever arm of /tf_static, 1.51 m with none (the antenna is 1.24 m
    # off horizontally, 1.5 m up)
    assert ev_tf["trajectory"]["absolute_rmse_m"] < 0.45
    assert ev_0["trajectory"]["absolute_rmse_m"] > 1.0
    assert ev_tf["trajectory"]["relative_rmse_m"] < 0.05  # levelled with the rotated IMU


def _rotated_copy(src: Path, dst: Path, rpy: tuple[float, float, float]) -> np.ndarray:
    """The ROS 2 bag ``src`` again with its IMU mounted rotated by ``rpy`` (the samples in the
    IMU's frame) and /tf_static saying so; returns R lidar ← imu."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from stemmap.io.rosbag import open_writer
    M = pose((0.0, 0.0, 0.0), rpy)
    R = M[:3, :3]
    writer, ts, ser = open_writer(dst, True)
    try:
        with AnyReader([src], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
            conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts) for c in r.connections}
            write_tf_static(writer, ts, ser, [("velodyne", "imu", M)], 0.0, False)
            V = ts.types["geometry_msgs/msg/Vector3"]
            for c, t, raw in r.messages():
                if c.msgtype == "sensor_msgs/msg/Imu":
                    m = r.deserialize(raw, c.msgtype)
                    w = R.T @ [m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]
                    a = R.T @ [m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                    m.angular_velocity, m.linear_acceleration = V(x=w[0], y=w[1], z=w[2]), V(x=a[0], y=a[1], z=a[2])
                    raw = ser(m, c.msgtype)
                writer.write(conns[c.id], t, raw)
    finally:
        writer.close()
    return R


def test_odometry_with_a_rotated_imu_is_as_accurate(tmp_path):
    from test_odometry import write_log

    from stemmap.odometry import run_odometry
    from stemmap.odometry.poses import ate_rmse, read_tum
    log = write_log(tmp_path / "log", seconds=4.0, ros1=False)
    _rotated_copy(log / "log_ros2", tmp_path / "rotated", (180.0, 0.0, -90.0))
    tt, tp = read_tum(log / "truth_trajectory.tum")
    yaw = Rotation.from_matrix(tp[0][:3, :3]).as_euler("ZYX")[0]
    Mt = np.eye(4)
    Mt[:3, :3] = Rotation.from_euler("Z", yaw).as_matrix().T
    Mt[:3, 3] = -Mt[:3, :3] @ tp[0][:3, 3]
    truth = Mt[None] @ tp
    out = {}
    for name, path in (("plain", log / "log_ros2"), ("rotated", tmp_path / "rotated")):
        res = run_odometry(path, tmp_path / f"odo_{name}", quiet=True)
        t, poses = read_tum(tmp_path / f"odo_{name}" / "trajectory.tum")
        tilt = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", poses[:, :3, 2], truth[:, :3, 2]), -1, 1)))
        out[name] = (res, ate_rmse(t, poses, tt, truth, align="first"), np.median(tilt))
    (plain, ate0, tilt0), (rot, ate1, tilt1) = out["plain"], out["rotated"]
    assert plain.imu_rotation_source == "none" and plain.imu_rpy_deg == (0.0, 0.0, 0.0)
    assert rot.imu_rotation_source == "/tf_static" and rot.imu_rpy_deg == pytest.approx((180.0, 0.0, -90.0), abs=1e-3)
    assert rot.imu_used and rot.levelled
    # the same accuracy as the aligned IMU (test_odometry's tolerance: 0.10 m, 0.5°)
    assert ate1 < 0.10 and tilt1 < 0.5
    assert ate1 == pytest.approx(ate0, abs=0.005) and tilt1 == pytest.approx(tilt0, abs=0.05)


def test_an_antenna_above_the_laser_tilts_with_the_machine():
    """A lever arm with a height: the antenna's horizontal offset follows roll and pitch (the
    left side raised by 10° moves an antenna 2 m up 0.35 m to the right; a nose-down pitch
    moves it ahead), and without the tilt only the horizontal arm counts."""
    from stemmap.slam2d.gnss import antenna_path
    t = np.linspace(0, 10, 11)
    xy = np.column_stack([t, np.zeros_like(t)])
    th = np.zeros_like(t)
    roll, pitch = np.radians(10.0), np.radians(-5.0)
    tilt = np.tile([roll, pitch], (len(t), 1))
    p, on = antenna_path(t, xy, th, (0.5, 0.0, 2.0), t, 1.0, tilt=tilt)
    assert on.all()
    # R = Ry(pitch) Rx(roll) applied to the arm, as tilt.level does
    Rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    Ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    want = (Ry @ Rx @ np.array([0.5, 0.0, 2.0]))[:2]
    np.testing.assert_allclose(p - xy, np.tile(want, (len(t), 1)), atol=1e-12)
    assert want[1] == pytest.approx(-2 * np.sin(roll))
    flat, _ = antenna_path(t, xy, th, (0.5, 0.0, 2.0), t, 1.0)
    np.testing.assert_allclose(flat - xy, np.tile([0.5, 0.0], (len(t), 1)), atol=1e-12)
