"""The handheld simulator with an Ouster OS lidar: the driver's organized cloud, its decoding, odometry on it."""
from __future__ import annotations

import json

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from stemmap.errors import StemmapError
from stemmap.io import read_cloud
from stemmap.io.rosbag import open_log
from stemmap.sim import simulate
from stemmap.sim.lidar import SENSORS, make_sensor
from stemmap.sim.mls import CLOCK_START, MLSOptions
from stemmap.sim.rosbag_out import OUSTER_DTYPE
from stemmap.sim.velodyne import VLP16

COLS = 256  # coarse: a quarter of the real sensor's 1024 columns
#: ATE of ``stemmap odometry`` on the 6 s os1-128 walk below (measured 0.096 m; the VLP-16 at 0.8° on
#: the same walk: 0.127 m)
ATE_OS1_M = 0.12
SHORT = dict(duration_s=0.4, azimuth_step_deg=360.0 / COLS, surround_m=27.0, sensor="os0-64")


@pytest.fixture(scope="module")
def os0_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("os0")
    return out, simulate("mls-loop", out, seed=3, plot=2, **SHORT)


def _clouds(bag):
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        conns = [c for c in r.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        assert [c.topic for c in conns] == ["/ouster/points"]
        return [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)]


def test_sensor_table_and_pattern():
    os1 = make_sensor("os1-128")
    assert (os1.n_beams, os1.n_firings, os1.max_range_m, os1.noise_m, os1.divergence_mrad) == (128, 1024, 120.0, 0.01, 2.3)
    dirs, tau, t_col = os1.pattern()
    assert dirs.shape == (1024, 128, 3) and np.allclose(np.linalg.norm(dirs, axis=2), 1)
    el = np.degrees(np.arcsin(dirs[0, :, 2]))
    assert el[0] == pytest.approx(22.5) and el[-1] == pytest.approx(-22.5) and np.all(np.diff(el) < 0)  # ring 0 on top
    assert np.all(tau == t_col[:, None]) and t_col[-1] == pytest.approx(0.1 * 1023 / 1024)  # a column fires at once
    assert make_sensor("os1-128", azimuth_step_deg=360 / 2048).n_firings == 2048
    os0 = make_sensor("os0-64")
    assert (os0.n_beams, os0.fov_deg, os0.max_range_m, os0.divergence_mrad) == (64, 90.0, 50.0, 3.1)
    v = make_sensor("vlp16")
    assert isinstance(v, VLP16) and v == VLP16()  # the VLP-16's datasheet is its model's defaults
    assert set(SENSORS) == {"vlp16", "os0-64", "os1-128"}


def test_options_resolve_the_sensor_and_refuse_mistakes():
    o = MLSOptions()
    assert (o.sensor, o.azimuth_step_deg, o.noise_m, o.max_range_m, o.divergence_mrad) == ("vlp16", 0.2, 0.015, 100.0, 3.0)
    o = MLSOptions(sensor="os1-128", noise_m=0.02)
    assert (o.azimuth_step_deg, o.noise_m, o.max_range_m) == (360 / 1024, 0.02, 120.0)  # given values win
    with pytest.raises(StemmapError, match="unknown sensor"):
        MLSOptions(sensor="hdl-32")
    with pytest.raises(StemmapError, match="pcap"):
        simulate("mls-loop", "/nonexistent", seed=0, sensor="os0-64", pcap=True)
    from stemmap.sim.pcap_out import PcapWriter
    with pytest.raises(StemmapError, match="pcap"):
        PcapWriter("/nonexistent/log.pcap", make_sensor("os0-64"), CLOCK_START)


def test_organized_cloud_as_the_driver_writes_it(os0_run):
    out, s = os0_run
    msgs = _clouds(out / "log_ros2")
    assert len(msgs) == 4 == s["n_sweeps"] and s["beams_per_sweep"] == 64 * COLS
    m = msgs[0]
    assert m.header.frame_id == "os_sensor" and (m.height, m.width) == (64, COLS) and not m.is_dense
    assert m.point_step == 48 and m.row_step == 48 * COLS
    assert [(f.name, f.offset, f.datatype) for f in m.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6), ("reflectivity", 24, 4),
        ("ring", 26, 4), ("ambient", 28, 4), ("range", 32, 6)]
    stamps = np.array([q.header.stamp.sec + 1e-9 * q.header.stamp.nanosec for q in msgs])
    assert stamps[0] == pytest.approx(CLOCK_START, abs=1e-6) and np.allclose(np.diff(stamps), 0.1, atol=1e-3)
    el_nominal = np.linspace(45, -45, 64)
    for q in msgs:
        px = np.frombuffer(bytes(q.data), OUSTER_DTYPE).reshape(64, COLS)
        assert np.all(px["ring"] == np.arange(64)[:, None])
        t = px["t"].astype(np.int64)
        assert np.all(t == t[:1]) and t.min() == 0 and t.max() < 100_000_000  # ns, a column's pixels together
        assert np.allclose(np.diff(t[0]), 1e8 / COLS, atol=1)
        xyz = np.stack([px["x"], px["y"], px["z"]], -1).astype(float)
        r = np.linalg.norm(xyz, axis=2)
        hit = px["range"] > 0
        assert np.array_equal(hit, r > 0) and 0.5 < hit.mean() < 0.95
        assert np.abs(px["range"][hit] - 1000 * r[hit]).max() < 2.0  # mm
        assert r[hit].min() >= 0.5 - 0.01 and r[hit].max() <= 50.0 + 0.01
        # each ring at its elevation in the sensor frame (the points are at their own time)
        el = np.degrees(np.arcsin(np.where(hit, xyz[..., 2], 0) / np.where(hit, r, 1)))
        for ring in (0, 20, 40, 63):
            assert np.median(el[ring][hit[ring]]) == pytest.approx(el_nominal[ring], abs=0.1)
        assert px["reflectivity"][hit].max() <= 255 and np.median(px["reflectivity"][hit]) > 5
        assert np.all(px["intensity"][~hit] == 0) and np.median(px["intensity"][hit]) > 10
        assert np.median(px["ambient"][:20][~hit[:20]]) > 5 * np.median(px["ambient"][hit])  # the sky is brighter


def test_stemmap_reads_the_sweeps_in_seconds(os0_run):
    out, _ = os0_run
    msgs = _clouds(out / "log_ros2")
    for bag in ("log_ros2", "log.bag"):
        log = open_log(out / bag)
        assert log.cloud_topic == "/ouster/points" and log.n_sweeps == 4 and log.imu_topic == "/imu/data"
        assert log.frame_ids == {"cloud": "os_sensor", "imu": "imu"}
        for sw, m in zip(log.sweeps(), msgs):
            px = np.frombuffer(bytes(m.data), OUSTER_DTYPE)
            assert len(sw) == np.count_nonzero(px["range"])  # the empty pixels dropped
            assert sw.time.dtype == np.float64 and 0.0 <= sw.time.min() and sw.time.max() < 0.1
            assert sw.time.max() > 0.09 and np.allclose(np.unique(np.round(sw.time * COLS / 0.1, 6)) % 1, 0)
            assert sw.ring.max() == 63 and sw.ring.min() == 0


def test_truth_and_map(os0_run):
    out, s = os0_run
    for name in ("map.laz", "map_truth.npz", "truth_trajectory.tum", "map_trajectory.tum", "truth_trees.csv",
                 "truth_ground.npz", "truth.json"):
        assert (out / name).exists(), name
    j = json.loads((out / "truth.json").read_text())
    assert j["sensor"]["model"] == "os0-64" and j["sensor"]["n_beams"] == 64
    assert j["topics"]["points"] == "/ouster/points" and j["frames"]["tf_static"]["imu"]["parent"] == "os_sensor"
    cloud = read_cloud(out / "map.laz")
    assert CLOCK_START <= cloud.attrs["gps_time"].min() and cloud.attrs["gps_time"].max() < CLOCK_START + 0.4
    assert len(np.load(out / "map_truth.npz")["kind"]) == len(cloud.xyz)
    # the wide FOV sees the crowns: points far higher above the sensor than a VLP-16's ±15° would
    assert np.percentile(cloud.absolute[:, 2], 99.5) > 8.0


@pytest.mark.slow
def test_odometry_on_an_ouster_walk(tmp_path):
    from scipy.spatial.transform import Rotation

    from stemmap.odometry import run_odometry
    from stemmap.odometry.poses import ate_rmse, read_tum

    out = tmp_path / "os1"
    simulate("mls-loop", out, seed=3, plot=2, duration_s=6.0, azimuth_step_deg=360 / 256, surround_m=27.0,
             sensor="os1-128", write_point_truth=False)
    res = run_odometry(out / "log_ros2", tmp_path / "odo", quiet=True)
    assert res.imu_used and res.deskewed
    t, poses = read_tum(tmp_path / "odo" / "trajectory.tum")
    assert len(t) == 60
    tt, tp = read_tum(out / "truth_trajectory.tum")
    yaw = Rotation.from_matrix(tp[0][:3, :3]).as_euler("ZYX")[0]
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("Z", yaw).as_matrix().T
    M[:3, 3] = -M[:3, :3] @ tp[0][:3, 3]
    assert ate_rmse(t, poses, tt, M[None] @ tp, align="first") < ATE_OS1_M
