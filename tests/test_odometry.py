"""Odometry of a raw handheld log (issue 4, item 2), on small synthetic logs written here with rosbags:
a VLP-16-like sensor walking through vertical cylinders over a sloped ground plane, with sway and
bobbing, points at their own time (not de-skewed), a 200 Hz IMU with bias and noise."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stemmap.errors import StemmapError

PERIOD = 0.1          # s per sweep (10 Hz)
T0 = 1_700_000_000.0  # the log's clock
ELEV = np.radians(np.linspace(-15, 15, 16))
SLOPE = (0.03, -0.02)  # ground z = a x + b y + bumps
BUMPS = ((0.08, 0.9, 0.4, 0.0), (0.06, -0.3, 1.3, 1.0), (0.05, 1.7, -0.8, 2.0))  # amplitude m, kx, ky, phase
G = 9.81


def ground(xy):
    """Ground height and gradient: a mild slope with bumps (uneven ground)."""
    z = SLOPE[0] * xy[..., 0] + SLOPE[1] * xy[..., 1]
    gx, gy = np.full_like(z, SLOPE[0]), np.full_like(z, SLOPE[1])
    for a, kx, ky, ph in BUMPS:
        arg = kx * xy[..., 0] + ky * xy[..., 1] + ph
        z = z + a * np.sin(arg)
        gx, gy = gx + a * kx * np.cos(arg), gy + a * ky * np.cos(arg)
    return z, gx, gy


class Walk:
    """A loop walk: a circle of ``radius`` at ``speed``, 1.6 m above the ground, sway and bobbing."""

    def __init__(self, radius=9.0, speed=1.2, seed=0):
        rng = np.random.default_rng(seed)
        self.radius, self.speed = radius, speed
        self.phase = rng.uniform(0, 2 * np.pi, 3)

    def position(self, t):
        a = self.speed * t / self.radius
        x, y = self.radius * np.sin(a), self.radius * (1 - np.cos(a))
        z = ground(np.column_stack([x, y]))[0] + 1.6 + 0.03 * np.sin(2 * np.pi * 2.0 * t + self.phase[0])
        return np.column_stack([x, y, z])

    def rotation(self, t) -> Rotation:
        yaw = self.speed * t / self.radius + 0.05 * np.sin(2 * np.pi * 0.5 * t)
        roll = np.radians(4) * np.sin(2 * np.pi * 1.0 * t + self.phase[1])
        pitch = np.radians(3) * np.sin(2 * np.pi * 1.0 * t + self.phase[2])
        return Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))


def forest(seed=0, n=150, half=25.0, walk: Walk | None = None):
    """Stem centres and radii, none within 1.5 m of the walk."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-half, half, (4 * n, 2)) + [0, 9.0]
    r = rng.uniform(0.08, 0.3, 4 * n)
    if walk is not None:
        path = walk.position(np.linspace(0, 2 * np.pi * walk.radius / walk.speed, 400))[:, :2]
        d = np.min(np.linalg.norm(c[:, None] - path[None], axis=2), axis=1)
        c, r = c[d > 1.5], r[d > 1.5]
    return c[:n], r[:n]


def cast(origin, dirs, centres, radii, max_range=100.0):
    """Range of each ray to the ground or the nearest cylinder (inf: no hit)."""
    n = np.array([-SLOPE[0], -SLOPE[1], 1.0])
    nd = dirs @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(nd < -1e-3, -(origin @ n) / nd, np.inf)
        for _ in range(6):  # Newton on the bumps from the plane's solution
            fin = np.isfinite(lam)
            p = origin + np.where(fin, lam, 0)[:, None] * dirs
            g, gx, gy = ground(p[:, :2])
            f = p[:, 2] - g
            df = dirs[:, 2] - gx * dirs[:, 0] - gy * dirs[:, 1]
            lam = np.where(fin & (df < -1e-3), lam - f / df, np.inf)
        lam[lam < 0] = np.inf
    oxy = origin[:, None, :2] - centres[None]
    dxy = dirs[:, None, :2]
    A = (dxy ** 2).sum(-1)
    B = 2 * (dxy * oxy).sum(-1)
    C = (oxy ** 2).sum(-1) - radii[None] ** 2
    disc = B * B - 4 * A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        hit = (B < 0) & (disc > 0)
        lc = np.where(hit, (-B - np.sqrt(np.where(hit, disc, 0))) / (2 * A), np.inf)
    z = origin[:, 2:3] + lc * dirs[:, None, 2]
    lc[z > 15.0] = np.inf
    lcyl = lc.min(axis=1)
    r = np.minimum(lam, lcyl)
    r[r > max_range] = np.inf
    return r, lcyl < lam


def sweep_points(walk, centres, radii, k, n_az, rng):
    """Sweep k: (x, y, z, intensity, ring, time) in the sensor frame at each point's own time."""
    j = np.arange(n_az)
    t_col = j * PERIOD / n_az
    t = k * PERIOD + t_col
    az = 2 * np.pi * j / n_az
    d_s = np.stack([np.cos(ELEV)[None] * np.cos(az)[:, None], np.cos(ELEV)[None] * np.sin(az)[:, None],
                    np.broadcast_to(np.sin(ELEV)[None], (n_az, 16))], axis=-1)  # (n_az, 16, 3)
    R = walk.rotation(t).as_matrix()
    d_w = np.einsum("aij,abj->abi", R, d_s).reshape(-1, 3)
    o = np.repeat(walk.position(t), 16, axis=0)
    r, on_stem = cast(o, d_w, centres, radii)
    ok = np.isfinite(r) & (r > 0.3)
    r = r[ok] + rng.normal(0, 0.015, ok.sum())
    xyz = d_s.reshape(-1, 3)[ok] * r[:, None]
    inten = np.where(on_stem, 60.0, 20.0)[ok] + rng.uniform(0, 5, ok.sum())
    ring = np.tile(np.arange(16), n_az)[ok]
    return xyz, inten, ring, np.repeat(t_col, 16)[ok]


def imu_samples(walk, seconds, rng, rate=200.0):
    t = np.arange(-0.5, seconds + 0.5, 1 / rate)
    h = 1e-3
    dR = walk.rotation(t - h / 2).inv() * walk.rotation(t + h / 2)
    gyro = dR.as_rotvec() / h
    acc_w = (walk.position(t + h) - 2 * walk.position(t) + walk.position(t - h)) / h ** 2 + [0, 0, G]
    acc = walk.rotation(t).inv().apply(acc_w)
    gyro += rng.choice([-1, 1], 3) * 0.005 + rng.normal(0, 0.002, gyro.shape)
    acc += rng.normal(0, 0.02, 3) + rng.normal(0, 0.05, acc.shape)
    return t, gyro, acc


def _time(ts, t):
    T = ts.types["builtin_interfaces/msg/Time"]
    sec = int(np.floor(t))
    return T(sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _header(ts, t, frame, ros1):
    H = ts.types["std_msgs/msg/Header"]
    return H(seq=0, stamp=_time(ts, t), frame_id=frame) if ros1 else H(stamp=_time(ts, t), frame_id=frame)


def cloud_msg(ts, ros1, stamp, xyz, inten, ring, t_rel, with_time=True):
    PF = ts.types["sensor_msgs/msg/PointField"]
    rec = np.zeros(len(xyz), dtype={"names": ["x", "y", "z", "intensity", "ring", "time"],
                                    "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                                    "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["intensity"], rec["ring"], rec["time"] = inten, ring, t_rel
    fields = [PF(name="x", offset=0, datatype=7, count=1), PF(name="y", offset=4, datatype=7, count=1),
              PF(name="z", offset=8, datatype=7, count=1), PF(name="intensity", offset=16, datatype=7, count=1),
              PF(name="ring", offset=20, datatype=4, count=1)]
    if with_time:
        fields.append(PF(name="time", offset=24, datatype=7, count=1))
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, stamp, "velodyne", ros1), height=1, width=len(xyz), fields=fields,
        is_bigendian=False, point_step=32, row_step=32 * len(xyz),
        data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)


def imu_msg(ts, ros1, t, w, a):
    V, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    cov = np.zeros(9)
    ocov = cov.copy()
    ocov[0] = -1
    return ts.types["sensor_msgs/msg/Imu"](
        header=_header(ts, t, "imu", ros1), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=ocov,
        angular_velocity=V(x=w[0], y=w[1], z=w[2]), angular_velocity_covariance=cov,
        linear_acceleration=V(x=a[0], y=a[1], z=a[2]), linear_acceleration_covariance=cov)


def write_log(out: Path, seconds=6.0, seed=0, n_az=900, with_time=True, with_imu=True, with_clouds=True,
              imu_clock_offset=0.0, ros1=True, ros2=True):
    """Write OUT/log_ros2 and OUT/log.bag (the same messages) and OUT/truth_trajectory.tum."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    from stemmap.odometry.poses import write_tum

    rng = np.random.default_rng(seed)
    walk = Walk(seed=seed)
    centres, radii = forest(seed, walk=walk)
    n = int(round(seconds / PERIOD))
    sweeps = [sweep_points(walk, centres, radii, k, n_az, rng) for k in range(n)] if with_clouds else []
    imu = imu_samples(walk, seconds, rng) if with_imu else None
    stamps = T0 + PERIOD * np.arange(n)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, :3, :3] = walk.rotation(stamps - T0).as_matrix()
    poses[:, :3, 3] = walk.position(stamps - T0)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "truth_trajectory.tum", stamps, poses)
    for is_ros1, wanted in ((True, ros1), (False, ros2)):
        if not wanted:
            continue
        ts = get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.ROS2_HUMBLE)
        ser = ts.serialize_ros1 if is_ros1 else ts.serialize_cdr
        path = out / ("log.bag" if is_ros1 else "log_ros2")
        msgs = []
        for k, (xyz, inten, ring, t_rel) in enumerate(sweeps):
            m = cloud_msg(ts, is_ros1, stamps[k], xyz, inten, ring, t_rel, with_time)
            msgs.append((stamps[k] + PERIOD, 0, m))
        if imu is not None:
            for ti, w, a in zip(*imu):
                msgs.append((T0 + ti, 1, imu_msg(ts, is_ros1, T0 + ti + imu_clock_offset, w, a)))
        msgs.sort(key=lambda m: m[0])
        with (Writer1(path) if is_ros1 else Writer2(path, version=9)) as wr:
            types = ["sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Imu"]
            conns = [wr.add_connection(topic, typ, typestore=ts) if present else None
                     for topic, typ, present in zip(("/velodyne_points", "/imu/data"), types, (sweeps, imu is not None))]
            for t_log, c, m in msgs:
                wr.write(conns[c], int(round(t_log * 1e9)), ser(m, types[c]))
    return out


@pytest.fixture(scope="module")
def walk_log(tmp_path_factory) -> Path:
    return write_log(tmp_path_factory.mktemp("mls") / "log", seconds=6.0)


def test_ros1_and_ros2_give_the_same_sweeps(walk_log):
    from stemmap.io.rosbag import open_log

    a, b = open_log(walk_log / "log.bag"), open_log(walk_log / "log_ros2")
    assert (a.kind, b.kind) == ("ros1", "ros2")
    assert a.n_sweeps == b.n_sweeps == 60
    assert a.cloud_topic == b.cloud_topic == "/velodyne_points" and a.imu_topic == "/imu/data"
    for k, (s1, s2) in enumerate(zip(a.sweeps(), b.sweeps())):
        assert s1.stamp == s2.stamp
        np.testing.assert_array_equal(s1.xyz, s2.xyz)
        np.testing.assert_array_equal(s1.time, s2.time)
        np.testing.assert_array_equal(s1.ring, s2.ring)
        assert 0 <= s1.time.min() and s1.time.max() < PERIOD
        if k == 3:
            break
    i1, i2 = a.imu(), b.imu()
    np.testing.assert_array_equal(i1.t, i2.t)
    np.testing.assert_array_equal(i1.gyro, i2.gyro)


def test_odometry_ate_and_outputs(walk_log, tmp_path):
    import laspy

    from stemmap.odometry import run_odometry
    from stemmap.odometry.poses import ate_rmse, read_tum

    res = run_odometry(walk_log / "log_ros2", tmp_path / "odo", quiet=True)
    assert {p.name for p in res.written} == {"trajectory.tum", "map.laz"}
    assert res.imu_used and res.deskewed and res.levelled
    t, poses = read_tum(tmp_path / "odo" / "trajectory.tum")
    assert len(t) == 60
    np.testing.assert_allclose(poses[0][:3, 3], 0, atol=1e-6)
    tt, tp = read_tum(walk_log / "truth_trajectory.tum")
    # the truth in the levelled MAP frame: origin at the first pose, x along its heading
    yaw = Rotation.from_matrix(tp[0][:3, :3]).as_euler("ZYX")[0]
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("Z", yaw).as_matrix().T
    M[:3, 3] = -M[:3, :3] @ tp[0][:3, 3]
    truth = M[None] @ tp
    assert ate_rmse(t, poses, tt, truth, align="first") < 0.10
    # levelled: the sensor's up axis against the truth's within a fraction of a degree
    tilt = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", poses[:, :3, 2], truth[:, :3, 2]), -1, 1)))
    assert np.median(tilt) < 0.5
    las = laspy.read(tmp_path / "odo" / "map.laz")
    assert len(las.points) == res.n_map_points > 100_000
    assert set(np.unique(las.gps_time)) <= set(np.round(t, 6)) | set(t)


def test_bag_without_point_clouds(tmp_path):
    from stemmap.odometry import run_odometry

    log = write_log(tmp_path / "imu_only", seconds=1.0, with_clouds=False, ros1=False)
    with pytest.raises(StemmapError, match=r"log_ros2: no sensor_msgs/msg/PointCloud2 topic \(topics: /imu/data"):
        run_odometry(log / "log_ros2", tmp_path / "out", quiet=True)
    assert not (tmp_path / "out").exists()


def test_sweeps_without_time_warn_once(tmp_path):
    from stemmap.odometry import odometry
    from stemmap.io.atomic import OutputDir
    from stemmap.io.rosbag import open_log
    from stemmap.odometry.settings import OdometryConfig

    log = write_log(tmp_path / "notime", seconds=2.0, n_az=450, with_time=False, ros2=False,
                    imu_clock_offset=1000.0)
    warnings = []

    class Recorder:
        timings: dict = {}

        def log(self, msg):
            warnings.append(msg)

        def step(self, name, total=1):
            import contextlib
            return contextlib.nullcontext(lambda n=1: None)

    outdir = OutputDir(tmp_path / "out")
    res = odometry(open_log(log / "log.bag"), outdir, OdometryConfig(), Recorder())
    outdir.commit()
    assert len(res.times) == 20 and not res.deskewed and not res.imu_used
    assert sum("per-point time" in w for w in warnings) == 1
    assert sum("another clock" in w for w in warnings) == 1
    assert len(warnings) == 2


def _msg(rec, fields, stamp):
    from types import SimpleNamespace as NS

    sec = int(stamp)
    return NS(header=NS(stamp=NS(sec=sec, nanosec=int(round((stamp - sec) * 1e9)))), height=1, width=len(rec),
              fields=[NS(name=n, offset=o, datatype=d, count=1) for n, o, d in fields], is_bigendian=False,
              point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * len(rec),
              data=np.frombuffer(rec.tobytes(), np.uint8))


@pytest.mark.parametrize("layout", ["hesai", "ouster"])
def test_decoder_reads_other_layouts(layout):
    """Clouds laid out unlike the velodyne driver's: float64 coordinates and an absolute time in s
    (Hesai-like), or a uint32 time in ns after the stamp and x, y, z after it (Ouster-like)."""
    from stemmap.io.rosbag import CloudDecoder

    n, stamp = 5, T0 + 0.25
    rel = np.linspace(0, 0.09, n)
    if layout == "hesai":
        rec = np.zeros(n, dtype={"names": ["x", "y", "z", "timestamp"], "formats": ["<f8"] * 4,
                                 "offsets": [0, 8, 16, 24], "itemsize": 40})
        rec["timestamp"] = stamp + rel
        fields = [("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("timestamp", 24, 8)]
    else:
        rec = np.zeros(n, dtype={"names": ["t", "x", "y", "z"], "formats": ["<u4", "<f4", "<f4", "<f4"],
                                 "offsets": [0, 4, 8, 12], "itemsize": 24})
        rec["t"] = np.round(rel * 1e9).astype(np.uint32)
        fields = [("t", 0, 6), ("x", 4, 7), ("y", 8, 7), ("z", 12, 7)]
    rec["x"], rec["y"], rec["z"] = np.arange(n) + 1.0, 2.0, 3.0
    sw = CloudDecoder(Path("x.bag")).decode(_msg(rec, fields, stamp))
    np.testing.assert_allclose(sw.xyz[:, 0], np.arange(n) + 1.0)
    np.testing.assert_allclose(sw.time, rel, atol=1e-6)
    assert sw.ring is None and sw.intensity is None


def test_decoder_needs_xyz():
    from stemmap.io.rosbag import CloudDecoder

    rec = np.zeros(3, dtype={"names": ["x", "y"], "formats": ["<f4", "<f4"], "offsets": [0, 4], "itemsize": 8})
    with pytest.raises(StemmapError, match=r"x\.bag: point clouds have no z field"):
        CloudDecoder(Path("x.bag")).decode(_msg(rec, [("x", 0, 7), ("y", 4, 7)], T0))


def test_failed_inventory_after_odometry_keeps_its_files(walk_log, tmp_path):
    """`odometry --inventory` whose inventory finds nothing: one-line error naming what was kept,
    and trajectory.tum and map.laz stay (nothing already written is lost)."""
    from typer.testing import CliRunner

    from stemmap.cli import app

    cfg = tmp_path / "no_trees.toml"
    cfg.write_text("[stems]\nmin_dbh_cm = 140.0\n")  # no stem of the synthetic forest is that thick
    out = tmp_path / "odo"
    res = CliRunner().invoke(app, ["odometry", str(walk_log / "log_ros2"), "-o", str(out), "--inventory",
                                   "--config", str(cfg), "-q"])
    assert res.exit_code == 1
    assert "the inventory of the map failed" in res.output and "are kept in" in res.output
    assert "Traceback" not in res.output
    assert (out / "trajectory.tum").stat().st_size > 0 and (out / "map.laz").stat().st_size > 0
    assert not (out / "trees.csv").exists()
