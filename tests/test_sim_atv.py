"""The atv-2d scenario (issue 5, item 1): laser geometry, DGPS errors, the drive, the files."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stemmap.errors import StemmapError
from stemmap.sim import simulate
from stemmap.sim.atv import (ATVOptions, build_atv_stand, distance_to_polyline, make_drive, make_ground,
                             road_loop, run_atv)
from stemmap.sim.gnss import DGPSModel, make_fixes, simulate_dgps, wgs84_to_utm
from stemmap.sim.laser2d import GROUND, TRUNK, LaserSensor, Obstacles, cast_scan

IDEAL = dict(noise_m=0.0, dropout=0.0)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class Flat:
    """Level ground at z = 0."""
    def z_at(self, xy):
        return np.zeros(np.shape(xy)[:-1])


# ------------------------------------------------------------------ the laser

def test_thin_beam_range_matches_circle_geometry():
    """A thin beam's range to a trunk is the ray–circle distance."""
    s = LaserSensor(sub_rays=1, min_sub_hits=1, **IDEAL)
    cx, cy, r = 10.0, 0.6, 0.15
    trunk = Obstacles.make(1, x=cx, y=cy, h_ref=1.3, r_ref=r, top=20.0)
    ret = cast_scan(trunk, None, [0, 0, 1.3], np.eye(3), s, np.random.default_rng(0))
    a = s.angles()
    hit = np.isfinite(ret.ranges)
    assert hit.sum() >= 3 and np.all(ret.kind[hit] == TRUNK)
    d = np.column_stack([np.cos(a[hit]), np.sin(a[hit])])
    b = d @ [cx, cy]
    expect = b - np.sqrt(b ** 2 - (cx ** 2 + cy ** 2 - r ** 2))
    np.testing.assert_allclose(ret.ranges[hit], expect, atol=5.1e-4)  # whole mm


def test_trunks_look_wider_by_the_footprint():
    """With a 10 mrad footprint of 7 sub-rays and 2 needed for an echo, a trunk is seen over its
    angular width + 4/7 of the beam width (2/7 on each side)."""
    w = 10e-3
    s = LaserSensor(resolution_deg=0.01, fov_deg=20, beam_width_mrad=10, sub_rays=7, min_sub_hits=2, **IDEAL)
    thin = LaserSensor(resolution_deg=0.01, fov_deg=20, beam_width_mrad=0, sub_rays=1, min_sub_hits=1, **IDEAL)
    for dist, r in [(5.0, 0.10), (10.0, 0.15), (20.0, 0.2)]:
        trunk = Obstacles.make(1, x=dist, y=0.0, h_ref=1.3, r_ref=r, top=20.0)
        span = {}
        for name, sen in (("wide", s), ("thin", thin)):
            ret = cast_scan(trunk, None, [0, 0, 1.3], np.eye(3), sen, np.random.default_rng(0))
            a = sen.angles()[np.isfinite(ret.ranges)]
            span[name] = a.max() - a.min() + sen.angle_increment
        geom = 2 * np.arcsin(r / dist)
        step = np.radians(0.01)
        assert abs(span["thin"] - geom) <= 2 * step
        assert abs(span["wide"] - (geom + 4 / 7 * w)) <= 2 * step
        # in metres at the trunk: wider by ~the footprint's 4/7
        assert (span["wide"] - span["thin"]) * dist == pytest.approx(4 / 7 * w * dist, abs=2 * step * dist)


def test_mixed_pixels_between_trunk_and_close_background():
    """Where a trunk's edge is 0.5 m in front of another one, edge echoes fall between the two
    (beam by beam: between the ranges each trunk alone gives)."""
    s = LaserSensor(**IDEAL)
    cols = dict(x=[8.0, 8.8], y=[0.0, 0.25], r_ref=[0.12, 0.3], obj=[1, 2])
    both = Obstacles.make(2, h_ref=1.3, top=20.0, **cols)
    alone = [Obstacles.make(1, h_ref=1.3, top=20.0, **{k: v[i:i + 1] for k, v in cols.items()}) for i in range(2)]
    scan = lambda o: cast_scan(o, None, [0, 0, 1.3], np.eye(3), s, np.random.default_rng(0))  # noqa: E731
    ret, r1, r2 = scan(both), scan(alone[0]).ranges, scan(alone[1]).ranges
    r = ret.ranges
    between = np.isfinite(r1) & np.isfinite(r2) & (r > r1 + 0.02) & (r < r2 - 0.02)
    assert between.sum() >= 1
    assert np.all(ret.mixed[between])
    assert not ret.mixed[np.isfinite(r1) & np.isinf(r2)].any()


def test_tilted_plane_cuts_trunks_lower_and_hits_the_ground():
    """Pitched down 3°, the central beam meets flat ground at 1.3 / sin 3°, and a trunk at 15 m is
    cut 15·tan 3° lower, where the taper makes it thicker."""
    s = LaserSensor(sub_rays=1, min_sub_hits=1, **IDEAL)
    p = np.radians(3.0)
    R = Rotation.from_euler("ZYX", [0.0, p, 0.0]).as_matrix()  # positive pitch = nose down
    ret = cast_scan(Obstacles.make(0), Flat(), [0, 0, 1.3], R, s, np.random.default_rng(0))
    mid = s.n_beams // 2
    assert ret.kind[mid] == GROUND
    assert ret.ranges[mid] == pytest.approx(1.3 / np.sin(p), abs=0.01)
    # the side beams (±90°) stay level and see nothing
    assert np.isinf(ret.ranges[0]) and np.isinf(ret.ranges[-1])
    taper = 0.005  # radius per m of height (1 cm of diameter per m)
    trunk = Obstacles.make(1, x=15.0, y=0.0, h_ref=1.3, r_ref=0.15, top=20.0, taper=taper)
    ret = cast_scan(trunk, Flat(), [0, 0, 1.3], R, s, np.random.default_rng(0))
    h = 1.3 - (15.0 - 0.15) * np.tan(p)
    r_h = 0.15 + taper * (1.3 - h)
    assert ret.kind[mid] == TRUNK
    assert ret.ranges[mid] == pytest.approx((15.0 - r_h) / np.cos(p), abs=1e-3)


def test_noise_and_dropouts():
    s = LaserSensor(dropout=0.02, noise_m=0.01, sub_rays=1, min_sub_hits=1)
    wall = Obstacles.make(1, x=12.0, y=0.0, h_ref=1.3, r_ref=10.0, top=5.0)  # a big disc ahead
    rng = np.random.default_rng(1)
    rs = np.array([cast_scan(wall, None, [0, 0, 1.3], np.eye(3), s, rng).ranges[180] for _ in range(2000)])
    ok = np.isfinite(rs)
    assert 0.01 < 1 - ok.mean() < 0.03
    assert np.std(rs[ok]) == pytest.approx(0.01, rel=0.1)
    assert np.mean(rs[ok]) == pytest.approx(2.0, abs=1e-3)


# ------------------------------------------------------------------ the DGPS

def test_dgps_error_statistics():
    rng = np.random.default_rng(3)
    t = np.arange(0, 3600, 0.2)
    m = DGPSModel()
    tr = simulate_dgps(rng, t, np.full(len(t), 0.5), m)
    good = ~tr.outage
    rmse = np.sqrt(np.mean(np.sum(tr.error_en[good] ** 2, axis=1)))
    assert 1.0 <= rmse <= 3.0
    assert 0.5 <= tr.bias_en.std(axis=0).mean() <= 1.2        # a bias of ~1 m …
    lag = int(30 / 0.2)
    b = tr.bias_en[:, 0]
    assert np.corrcoef(b[:-lag], b[lag:])[0, 1] > 0.5          # … that varies slowly (τ 60–120 s)
    assert 0.05 < tr.jump.mean() < 0.3                          # multipath jumps of a few metres
    jump_err = np.linalg.norm(tr.error_en - tr.bias_en, axis=1)[tr.jump & good]
    assert np.median(jump_err) > 2.0
    assert 0.03 < tr.outage.mean() < 0.3 and (~tr.emitted).any()  # outages, some silent
    # the reported σ is plausible and does not know about the jumps
    assert np.all((tr.sigma_m >= 0.5) & (tr.sigma_m <= 1.5))
    assert tr.sigma_m[tr.jump].mean() == pytest.approx(tr.sigma_m[~tr.jump].mean())


def test_fixes_are_wgs84_of_the_erroneous_utm_position():
    rng = np.random.default_rng(0)
    t = np.arange(0, 60, 0.2)
    tr = simulate_dgps(rng, t, np.zeros(len(t)), DGPSModel(outages_per_min=0))
    utm = np.column_stack([357600.0 + t, 6860200.0 + 0 * t])
    fixes = make_fixes(tr, utm, np.full(len(t), 150.0), 32635, rng)
    assert len(fixes) == len(t) and all(f.status == 2 for f in fixes)
    e, n = wgs84_to_utm(32635, np.array([f.lat for f in fixes]), np.array([f.lon for f in fixes]))
    np.testing.assert_allclose(np.column_stack([e, n]) - utm, tr.error_en, atol=1e-4)
    assert 61 < fixes[0].lat < 62 and 24 < fixes[0].lon < 25


# ------------------------------------------------------------------ the world and the drive

@pytest.fixture(scope="module")
def world():
    opt = ATVOptions()
    rng = np.random.default_rng(7)
    r_g, r_r, r_s, r_d = rng.spawn(4)
    ground = make_ground(r_g, opt.stand_m / 2 + opt.surround_m + 45, opt)
    road = road_loop(r_r, opt)
    stand = build_atv_stand(r_s, ground, road, opt)
    drive = make_drive(r_d, road, ground, opt)
    return opt, ground, road, stand, drive


def test_drive_is_the_loop_twice(world):
    opt, ground, road, stand, drive = world
    assert 200 <= drive.loop_length_m <= 300
    assert 400 <= drive.s[-1] <= 600 and drive.s[-1] == pytest.approx(2 * drive.loop_length_m, abs=0.1)
    assert 200 <= drive.t[-1] <= 480                          # ~5 minutes
    assert len(drive.lap_times) == 2 and drive.lap_times[0] < drive.lap_times[1]
    i1 = np.searchsorted(drive.t, drive.lap_times[0])
    assert np.linalg.norm(drive.xyz[i1, :2] - drive.xyz[0, :2]) < 1.0   # back at the start after a lap
    assert np.linalg.norm(drive.xyz[-1, :2] - drive.xyz[0, :2]) < 1.0
    v = drive.speed
    assert v.max() <= opt.max_speed_m_s + 0.05 and np.percentile(v[v > 0.1], 90) > 1.5
    moving = v > 0.05
    assert np.any(~moving[200:-200])                          # stops on the way
    roll, pitch = np.degrees(drive.ypr[:, 2]), np.degrees(drive.ypr[:, 1])
    assert 0.5 < roll.std() < 6 and 0.5 < pitch.std() < 6 and np.abs(pitch).max() < 15
    # the laser rides ~1.3 m above the ground
    hgt = drive.xyz[:, 2] - ground.z_at(drive.xyz[:, :2])
    assert np.median(hgt) == pytest.approx(opt.laser_height_m, abs=0.1)


def test_stand_from_the_tally_with_a_cleared_strip_road(world):
    opt, ground, road, stand, drive = world
    tr = stand.trees
    half = opt.stand_m / 2
    inside = (np.abs(tr["x"]) <= half) & (np.abs(tr["y"]) <= half)
    assert 200 <= inside.sum() <= 450                          # ~300 stems/ha in 1 ha
    assert set(np.unique(tr["plot"])) <= set(range(1, 9)) and len(np.unique(tr["plot"])) >= 4
    d_road = distance_to_polyline(np.column_stack([tr["x"], tr["y"]]), np.vstack([road, road[:1]]))
    assert d_road.min() > opt.road_clear_m
    assert 10 <= tr["dbh_cm"].min() and tr["dbh_cm"].max() < 70
    kinds = set(stand.distractors["kind"])
    assert kinds == {"sapling", "shrub", "stump", "boulder"}
    size = np.array(stand.distractors["size_m"])
    k = np.array(stand.distractors["kind"])
    assert np.all((size[k == "sapling"] >= 0.02) & (size[k == "sapling"] <= 0.06))
    assert np.all((size[k == "stump"] >= 0.2) & (size[k == "stump"] <= 0.5))
    assert np.all(np.array(stand.distractors["height_m"])[k == "boulder"] <= 1.5)


# ------------------------------------------------------------------ the log and the truth

@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("atv")
    summary = simulate("atv-2d", out, seed=0, duration_s=8.0)
    return out, summary


def test_short_log_files_and_truth(short_log):
    out, summary = short_log
    for name in ("log.bag", "log_ros2", "csv/laser.csv", "csv/gnss.csv", "csv/imu.csv", "truth_trees.csv",
                 "truth_distractors.csv", "truth_trajectory.csv", "truth_gnss.csv", "truth.json", "truth_beams.npz"):
        assert (out / name).exists(), name
    truth = json.loads((out / "truth.json").read_text())
    assert truth["epsg"] == 32635 and truth["n_scans"] == 8 * 25 + 1 and truth["n_beams"] == 361
    assert summary["messages"]["scan"] == 201 and summary["messages"]["imu"] == 801
    traj = _rows(out / "truth_trajectory.csv")
    assert len(traj) == 201
    assert set(traj[0]) >= {"t", "x", "y", "yaw_deg", "roll_deg", "pitch_deg", "x_utm", "y_utm", "speed_m_s"}
    assert float(traj[0]["x_utm"]) - float(traj[0]["x"]) == pytest.approx(truth["E0"])
    trees = _rows(out / "truth_trees.csv")
    assert set(trees[0]) >= {"tree_id", "x", "y", "x_utm", "y_utm", "dbh_cm", "d_scan_cm", "height_m",
                             "min_distance_to_path_m"}
    dis = _rows(out / "truth_distractors.csv")
    assert {r["kind"] for r in dis} == {"sapling", "shrub", "stump", "boulder"}
    gn = _rows(out / "truth_gnss.csv")
    assert len(gn) == 41 and set(gn[0]) >= {"t", "x_utm", "y_utm", "error_e_m", "error_n_m", "jump", "outage"}


def test_log_readable_in_all_formats(short_log):
    from stemmap.io.log2d import open_log2d
    out, _ = short_log
    logs = [open_log2d(out / p) for p in ("csv", "log.bag", "log_ros2")]
    first = [next(iter(lg.scans())) for lg in logs]
    for lg, sc in zip(logs, first):
        assert lg.n_scans == 201 and len(sc.ranges) == 361
        assert sc.angle_min == pytest.approx(-np.pi / 2) and sc.angle_increment == pytest.approx(np.radians(0.5))
        np.testing.assert_allclose(sc.ranges, first[0].ranges, atol=1e-4)
        assert len(lg.fixes()) > 0 and len(lg.imu()) == 801


def test_scan_echoes_lie_on_the_true_trunks(short_log):
    """Geometry end to end: trunk echoes placed with the true laser pose lie on the trunk surface."""
    from stemmap.io.log2d import open_log2d
    out, _ = short_log
    traj = _rows(out / "truth_trajectory.csv")
    trees = {int(r["tree_id"]): r for r in _rows(out / "truth_trees.csv")}
    beams = np.load(out / "truth_beams.npz")
    gaps = []
    for k, sc in enumerate(open_log2d(out / "csv").scans()):
        if k % 5:
            continue
        p = traj[k]
        R = Rotation.from_euler("ZYX", np.radians([float(p["yaw_deg"]), float(p["pitch_deg"]),
                                                   float(p["roll_deg"])])).as_matrix()
        a = sc.angles()
        hit = (beams["kind"][k] == TRUNK) & np.isfinite(sc.ranges) & (sc.ranges < 15)
        pts = (np.column_stack([np.cos(a), np.sin(a), 0 * a])[hit] * sc.ranges[hit, None]) @ R.T
        pts[:, :2] += [float(p["x"]), float(p["y"])]
        for q, tid in zip(pts, beams["obj"][k][hit]):
            t = trees[int(tid)]
            gaps.append(np.hypot(q[0] - float(t["x"]), q[1] - float(t["y"])) - float(t["d_scan_cm"]) / 200)
    gaps = np.abs(np.asarray(gaps))
    assert len(gaps) > 1000
    print("trunk echo gaps median / p90, m:", np.median(gaps), np.percentile(gaps, 90))
    assert np.median(gaps) < 0.02 and np.percentile(gaps, 90) < 0.06  # lean, ovality, edges, noise


def test_deterministic_from_the_seed(tmp_path):
    a = run_atv("atv-2d", tmp_path / "a", seed=4, duration_s=1.0, formats=("csv",))
    b = run_atv("atv-2d", tmp_path / "b", seed=4, duration_s=1.0, formats=("csv",))
    c = run_atv("atv-2d", tmp_path / "c", seed=5, duration_s=1.0, formats=("csv",))
    for name in ("csv/laser.csv", "csv/gnss.csv", "truth_trees.csv", "truth_trajectory.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / "truth_trees.csv").read_bytes() != (tmp_path / "c" / "truth_trees.csv").read_bytes()
    assert a["n_trees"] == b["n_trees"]
    assert c["loop_length_m"] != a["loop_length_m"]


def test_bad_options(tmp_path):
    with pytest.raises(StemmapError, match="unknown simulate option"):
        run_atv("atv-2d", tmp_path, n_stations=3)
    with pytest.raises(StemmapError, match="duration_s"):
        run_atv("atv-2d", tmp_path, duration_s=-1)
    with pytest.raises(StemmapError, match="plot"):
        run_atv("atv-2d", tmp_path, plot=3)
    with pytest.raises(StemmapError, match="does not fit"):
        run_atv("atv-2d", tmp_path, loop_length_m=170, stand_m=60)
    with pytest.raises(StemmapError, match="formats"):
        ATVOptions(formats=("pcap",))


def test_cli_simulate_atv(tmp_path):
    from typer.testing import CliRunner

    from stemmap.cli import app
    res = CliRunner().invoke(app, ["simulate", "atv-2d", "-o", str(tmp_path / "o"), "--duration", "1", "--quiet"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "o" / "truth.json").read_text())["n_scans"] == 26


@pytest.mark.slow
def test_whole_drive(tmp_path):
    s = run_atv("atv-2d", tmp_path, seed=1, formats=("csv",))
    assert s["closed_loop"] and 400 <= s["drive_length_m"] <= 600
    assert 1.0 <= s["gnss"]["raw_rmse_m"] <= 3.0
    assert s["gnss"]["n_jump_epochs"] > 0
    assert s["n_scans"] == pytest.approx(s["log_s"] * 25, abs=2)
    assert s["n_trees_within_15m"] >= 150
