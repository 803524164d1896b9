"""Time offsets between the sensors (slam2d/gnss.py latency, slam2d/timing.py IMU offset, the
``--time-offset`` option) and the real-time path gliding over a loop closure (slam2d/pipeline.py)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pyproj import Transformer
from typer.testing import CliRunner

from stemmap.cli import app, parse_time_offsets
from stemmap.errors import StemmapError
from stemmap.geometry.rigid import apply, se2
from stemmap.io.log2d import Fix
from stemmap.sim import simulate
from stemmap.slam2d.gnss import align_path
from stemmap.slam2d.pipeline import GLIDE_M_S, TreeSlam
from stemmap.slam2d.timing import ImuClock, imu_time_offset

runner = CliRunner()
EPSG = "EPSG:32635"


def loop_and_fixes(latency_s: float, seed: int = 0, duration: float = 300.0):
    """A ~250 m loop driven twice (speed 0.6–2.4 m/s, changing every ~10 s), its local path
    (unknown heading and origin) and 5 Hz fixes of it with an OU bias (0.8 m, τ 90 s), white
    noise (0.3 m), stamped ``latency_s`` after their epoch."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 0.04)
    v = 1.5 + 0.9 * np.sin(2 * np.pi * t / 23 + 1.0) * np.sin(2 * np.pi * t / 61)
    s = np.cumsum(v) * 0.04
    u = 2 * np.pi * s / 250.0
    xy = np.column_stack([45 * np.cos(u) + 3 * np.sin(4 * u), 35 * np.sin(u) + 2 * np.cos(3 * u)])
    e0, n0 = Transformer.from_crs("EPSG:4326", EPSG, always_xy=True).transform(24.29, 61.85)
    grid = apply(se2(0.7, e0, n0), xy)
    tf = np.arange(0.1, duration - 0.3, 0.2)
    ant = np.column_stack([np.interp(tf, t, grid[:, k]) for k in (0, 1)])
    a = np.exp(-0.2 / 90.0)
    bias = np.zeros((len(tf), 2))
    bias[0] = rng.normal(0, 0.8 / np.sqrt(2), 2)
    kick = rng.normal(0, 0.8 / np.sqrt(2) * np.sqrt(1 - a * a), (len(tf), 2))
    for k in range(1, len(tf)):
        bias[k] = a * bias[k - 1] + kick[k]
    meas = ant + bias + rng.normal(0, 0.3, (len(tf), 2))
    lon, lat = Transformer.from_crs("EPSG:4326", EPSG, always_xy=True).transform(
        meas[:, 0], meas[:, 1], direction="INVERSE")
    fixes = [Fix(float(tf[k] + latency_s), float(lat[k]), float(lon[k]), 150.0, 2, np.diag([0.25, 0.25, 1.0]))
             for k in range(len(tf))]
    local = apply(np.linalg.inv(se2(0.7, e0, n0)), grid)
    local = apply(se2(-1.1, 3.0, -2.0), local)          # the SLAM's own frame
    return t, local, fixes


@pytest.mark.parametrize("latency", [0.0, 0.07, 0.2])
def test_gnss_latency_recovered_in_the_alignment(latency):
    t, xy, fixes = loop_and_fixes(latency, seed=1)
    a, why = align_path(t, xy, fixes, latency_s=None)
    assert a is not None, why
    assert a.latency_note == "estimated"
    assert 0.005 < a.latency_sd_s < 0.05               # the DGPS bias limits it: ~5 cm at 2 m/s
    assert abs(a.latency_estimate_s - latency) < 0.05 and abs(a.latency_estimate_s - latency) < 3 * a.latency_sd_s
    assert a.latency_s == a.latency_estimate_s
    # the fit at the face value of the stamps is worse than at the estimated latency
    a0, _ = align_path(t, xy, fixes, latency_s=0.0)
    assert a0.latency_note == "given" and a0.latency_estimate_s is None
    if latency >= 0.2:
        assert a.rms_m < a0.rms_m


def test_gnss_latency_given_is_used_as_is():
    t, xy, fixes = loop_and_fixes(0.07, seed=2)
    a, _ = align_path(t, xy, fixes, latency_s=0.07)
    assert a.latency_s == 0.07 and a.latency_summary() == {"used_s": 0.07, "estimate_s": None, "sd_s": None,
                                                           "source": "given"}


def test_gnss_latency_of_a_steady_straight_drive_falls_back_to_zero():
    """150 m straight at a constant speed: a latency is the same as a shift along the track,
    which the transform absorbs; 0 is used and the reason said."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 100.0, 0.04)
    xy = np.column_stack([1.5 * t, 0.0 * t])
    fwd = Transformer.from_crs("EPSG:4326", EPSG, always_xy=True)
    e0, n0 = fwd.transform(24.29, 61.85)
    tf = np.arange(0.1, 99.5, 0.2)
    en = np.column_stack([e0 + 1.5 * tf, n0 + 0 * tf]) + rng.normal(0, 0.3, (len(tf), 2))
    lon, lat = fwd.transform(en[:, 0], en[:, 1], direction="INVERSE")
    fixes = [Fix(float(tf[k] + 0.07), float(lat[k]), float(lon[k]), 150.0, 2, np.diag([0.09, 0.09, 0.4]))
             for k in range(len(tf))]
    a, why = align_path(t, xy, fixes, latency_s=None)
    assert a is not None, why
    assert a.latency_s == 0.0 and a.latency_note.startswith("0 used"), a.latency_summary()


def _yaw_drive(offset_s: float, duration: float = 60.0, turning: bool = True, seed: int = 0):
    """A yaw history (turns of a few seconds and vibration), 100 Hz gyro stamped ``offset_s``
    late, and the odometry's yaw steps between 25 Hz scans (with 0.5 mrad noise)."""
    rng = np.random.default_rng(seed)
    tt = np.arange(0.0, duration, 0.001)
    rate = np.zeros_like(tt)
    if turning:
        for c in rng.uniform(2, duration - 2, int(duration / 6)):
            rate += rng.choice([-1, 1]) * 0.3 * np.exp(-0.5 * ((tt - c) / 1.2) ** 2)
        rate += 0.02 * np.sin(2 * np.pi * 2.3 * tt)                   # chassis vibration
    yaw = np.cumsum(rate) * 0.001
    tg = np.arange(0.5, duration - 0.5, 0.01)
    gyro = np.interp(tg, tt, rate) + 0.004 + rng.normal(0, 0.002, len(tg))
    ts = np.arange(0.5, duration - 0.5, 0.04)
    dth = np.diff(np.interp(ts, tt, yaw)) + rng.normal(0, 5e-4, len(ts) - 1)
    return tg + offset_s, gyro, ts[:-1], ts[1:], dth


@pytest.mark.parametrize("offset", [-0.02, 0.0, 0.15])
def test_imu_offset_from_the_yaw_rates(offset):
    est = imu_time_offset(*_yaw_drive(offset))
    assert est.offset_s is not None, est.note
    assert est.offset_s == pytest.approx(offset, abs=0.004)
    assert 0 < est.sd_s < 0.005


def test_imu_offset_not_estimated_without_turning():
    est = imu_time_offset(*_yaw_drive(0.05, turning=False))
    assert est.offset_s is None and "turning" in est.note


def test_imu_clock_estimates_online_after_30_s():
    tg, g, t0, t1, dth = _yaw_drive(0.08, duration=50.0)
    clock = ImuClock()
    done_at = None
    for a, b, d in zip(t0, t1, dth):
        clock.gyro(zip(tg[tg <= b + 0.08], g[tg <= b + 0.08]))
        clock.step(a, b, d)
        if clock.done and done_at is None:
            done_at = b
    assert clock.done and 30.0 <= done_at - t0[0] <= 31.0
    assert clock.estimate.offset_s == pytest.approx(0.08, abs=0.005)


def test_time_offset_option_parsing():
    assert parse_time_offsets(["gnss=0.07", "IMU=-0.015s"]) == {"gnss": 0.07, "imu": -0.015}
    assert parse_time_offsets(["gnss=auto"]) == {"gnss": None}
    assert parse_time_offsets([]) == {}
    for bad, msg in (("gps=0.1", "SENSOR one of gnss, imu"), ("gnss", "SENSOR=SECONDS"),
                     ("gnss=fast", "not a number"), ("imu=0.5", "beyond ±0.2 s"), ("gnss=nan", "beyond")):
        with pytest.raises(StemmapError, match=msg):
            parse_time_offsets([bad])


@pytest.mark.parametrize("bad", ["gps=0.1", "gnss=0.3", "imu=x"])
def test_time_offset_bad_values_are_one_line_errors(tmp_path, bad):
    r = runner.invoke(app, ["slam2d", str(tmp_path / "none.bag"), "-o", str(tmp_path / "o"), "--time-offset", bad])
    assert r.exit_code == 1
    text = r.output.strip()
    assert "Traceback" not in text and len(text.splitlines()) == 1 and "--time-offset" in text


def test_real_time_pose_glides_over_a_loop_closure():
    """A correction of 0.45 m and 1° at a loop closure: the SLAM pose takes it at once, the
    real-time pose steps at most GLIDE_M_S·dt per scan and has taken it all within ~1 s."""
    slam = TreeSlam()
    slam.pose = np.array([10.0, 5.0, 0.3])
    before = slam.pose_online.copy()
    slam._glide += slam.pose - np.array([10.3, 5.35, 0.3 + np.radians(1.0)])  # as close_loop does
    slam.pose = np.array([10.3, 5.35, 0.3 + np.radians(1.0)])
    np.testing.assert_allclose(slam.pose_online, before, atol=1e-12)         # no jump at the closure
    steps, prev = [], slam.pose_online.copy()
    for _ in range(40):
        slam._glide_on(0.04)
        now = slam.pose_online
        steps.append(np.hypot(*(now - prev)[:2]))
        prev = now.copy()
    assert max(steps) <= GLIDE_M_S * 0.04 + 1e-12 and max(steps) <= 0.2
    np.testing.assert_allclose(slam.pose_online, slam.pose, atol=1e-12)      # all taken after 1.6 s
    assert sum(s > 1e-9 for s in steps) == 24                                 # 0.461 m / 2 cm a step


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """A 45 s drive whose IMU is stamped 0.1 s late (the scans 0.02 s, the fixes 0.07 s)."""
    d = tmp_path_factory.mktemp("timing") / "sim"
    simulate("atv-2d", d, seed=3, duration_s=45.0, imu_time_offset_s=0.1, formats=("ros1",))
    return d


def test_end_to_end_offsets_in_the_summary(drive, tmp_path):
    truth = json.loads((drive / "truth.json").read_text())["timing"]
    assert truth == pytest.approx({**truth, "gnss_latency_s": 0.07, "scan_stamp_offset_s": 0.02,
                                   "imu_time_offset_s": 0.1, "imu_offset_to_laser_s": 0.08})
    out = tmp_path / "out"
    r = runner.invoke(app, ["slam2d", str(drive / "log.bag"), "-o", str(out), "-q", "--time-offset", "gnss=0.05"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["gnss"]["latency"] == {"used_s": 0.05, "estimate_s": None, "sd_s": None, "source": "given"}
    imu = s["imu"]["time_offset"]
    assert imu["source"] == "estimated" and imu["used_s"] == imu["estimate_s"]
    assert imu["estimate_s"] == pytest.approx(truth["imu_offset_to_laser_s"], abs=0.015)
