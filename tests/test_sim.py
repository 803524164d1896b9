"""The TLS simulator: determinism, frames, truth consistency, sensor effects."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from stemmap.errors import StemmapError
from stemmap.io import read_cloud
from stemmap.sim import load_truth, shared_trees, simulate
from stemmap.sim.raycast import GROUND, STEM, build_scene, cast
from stemmap.sim.stand import BREAST_HEIGHT, fit_height_curve, make_stem, naslund, read_tally
from stemmap.sim.terrain import make_terrain
from stemmap.sim.tls import TLSSensor, scan_pattern

PLOT = 2


@pytest.fixture(scope="module")
def slope_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("slope")
    summary = simulate("tls-slope", out, seed=3, plot=PLOT, n_stations=3, angular_step_deg=0.5)
    return out, summary, load_truth(out)


def _station(out, truth, k):
    cloud = read_cloud(out / f"station_{k + 1:02d}.laz")
    pt = np.load(out / f"station_{k + 1:02d}_truth.npz")
    M = truth.matrices[k]
    return cloud, pt, cloud.absolute @ M[:3, :3].T + M[:3, 3]


def test_files_readable_and_complete(slope_run):
    out, summary, truth = slope_run
    assert summary["stations"] == ["station_01.laz", "station_02.laz", "station_03.laz"]
    for k, n in enumerate(summary["points_per_station"]):
        cloud = read_cloud(out / f"station_{k + 1:02d}.laz")
        assert len(cloud) == n > 50_000
        assert cloud.attrs["intensity"].dtype == np.uint16
        assert np.ptp(cloud.attrs["intensity"]) > 1000
        assert "gps_time" in cloud.attrs
        # own frame: origin at the scanner, nothing closer than the minimum range
        assert np.linalg.norm(cloud.absolute, axis=1).min() >= 0.3 - 0.05
    for name in ("truth_trees.csv", "truth_saplings.csv", "truth_stations.csv", "truth_ground.npz",
                 "truth_visibility.csv", "truth.json"):
        assert (out / name).exists()
    assert len(truth.saplings) > 0
    assert all(s["dbh_cm"] < 7.0 and 1.5 <= s["height_m"] <= 4.0 for s in truth.saplings)


def test_headings_random_and_matrices_rigid(slope_run):
    out, _, truth = slope_run
    yaws = [s["yaw_deg"] for s in truth.stations]
    assert yaws[0] == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(truth.matrices[0], np.eye(4))
    assert len({round(y) for y in yaws}) == len(yaws)  # distinct headings
    for s, M in zip(truth.stations, truth.matrices):
        R = M[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.allclose(R[2], [0, 0, 1], atol=1e-9)  # levelled
        assert np.degrees(np.arctan2(M[1, 0], M[0, 0])) == pytest.approx(s["yaw_deg"], abs=1e-6)
        assert M[:3, 3] == pytest.approx([s["x"], s["y"], s["z"]])
    # stations 5 m apart (horizontally) up a 30° slope: height gain ≈ 5 tan 30° each (± undulation)
    p = np.array([M[:3, 3] for M in truth.matrices])
    dh = np.hypot(*np.diff(p[:, :2], axis=0).T)
    assert dh == pytest.approx([5.0, 5.0], abs=1.5)
    assert np.diff(p[:, 2]) == pytest.approx(dh * np.tan(np.radians(30)), abs=0.7)


def test_ground_points_match_truth_ground(slope_run):
    out, _, truth = slope_run
    for k in range(len(truth.matrices)):
        _, pt, p = _station(out, truth, k)
        st = truth.matrices[k][:3, 3]
        near = (pt["kind"] == GROUND) & ~pt["mixed"] & (np.hypot(p[:, 0] - st[0], p[:, 1] - st[1]) < 6)
        assert near.sum() > 2000
        res = p[near, 2] - truth.ground_z(p[near, :2], smooth=False)
        assert abs(np.median(res)) < 0.005
        assert res.std() < 0.015           # range noise 1 cm, partly vertical
        res_s = p[near, 2] - truth.ground_z(p[near, :2], smooth=True)
        assert 0.01 < res_s.std() < 0.05    # the micro-relief and litter (~2 cm) are really there
        # the scanner stands 1.2 m above the ground
        assert st[2] - truth.ground_z(st[None, :2], smooth=False)[0] == pytest.approx(1.2, abs=1e-3)


def test_stem_points_at_breast_height_lie_on_the_true_stem(slope_run):
    out, _, truth = slope_run
    trees = {int(t["tree_id"]): t for t in truth.trees}
    checked = 0
    for k in range(len(truth.matrices)):
        _, pt, p = _station(out, truth, k)
        stem = (pt["kind"] == STEM) & ~pt["mixed"]
        hag = p[:, 2] - truth.ground_z(p[:, :2])
        for tid in np.unique(pt["obj"][stem]):
            t = trees[int(tid)]
            m = stem & (pt["obj"] == tid) & (np.abs(hag - BREAST_HEIGHT) < 0.05)
            if m.sum() < 25:
                continue
            r = np.hypot(p[m, 0] - t["x"], p[m, 1] - t["y"])
            # elliptic (q >= 0.9) bark-furrowed envelope of the tally DBH, 1 cm noise
            assert np.median(r) == pytest.approx(t["dbh_cm"] / 200, abs=0.006)
            checked += 1
    assert checked >= 3


def test_dbh_truth_equals_tally(slope_run):
    out, _, truth = slope_run
    tally = {r["tree"]: r for r in read_tally()[PLOT]}
    plot_trees = [t for t in truth.trees if t["in_plot"] == 1]
    assert len(plot_trees) == len(tally)
    for t in plot_trees:
        f = tally[int(t["field_tree"])]
        assert t["dbh_cm"] == pytest.approx(f["dbh_cm"], abs=1e-6)
        if f["height_m"] is not None:
            assert t["height_m"] == pytest.approx(f["height_m"], abs=1e-6)
        assert 0.3 <= 1 - t["crown_base_m"] / t["height_m"] <= 0.6
        assert 0 <= t["lean_deg"] <= 5
        assert t["volume_m3"] > 0
    # tally positions are the stem centres at breast height (world frame)
    for t in plot_trees:
        f = tally[int(t["field_tree"])]
        assert (t["x_world"], t["y_world"]) == pytest.approx((f["x"], f["y"]), abs=1e-5)


def test_stem_model_diameter_at_breast_height_above_local_ground():
    rng = np.random.default_rng(1)
    ter = make_terrain(rng, (-10, 10, -10, 10), 30.0)
    for i in range(10):
        st = make_stem(rng, ter, i, "tree", rng.uniform(-3, 3), rng.uniform(-3, 3), 30.0, 18.0)
        c = st.point(st.s_bh)
        assert c[:2] == pytest.approx([st.x, st.y], abs=1e-9)
        assert c[2] - ter.z_smooth_at(c[:2]) == pytest.approx(BREAST_HEIGHT, abs=1e-3)
        assert np.interp(st.s_bh, st.s, st.r) == pytest.approx(0.15, abs=1e-9)
        assert np.all(np.diff(st.r[st.s > st.s_bh]) <= 1e-12)  # tapers upward
        top = st.point(st.length)
        assert top[2] - st.z_ground == pytest.approx(18.0, abs=1e-6)
        # frustum volume close to a paraboloid-to-cone solid of that height
        assert 0.3 * np.pi * 0.15 ** 2 * 18 < st.volume_m3() < 0.6 * np.pi * 0.15 ** 2 * 18


def test_height_curve_recovers_naslund():
    d = np.linspace(10, 50, 30)
    a, b, sd = fit_height_curve(d, naslund(d, 1.5, 0.25))
    assert (a, b) == pytest.approx((1.5, 0.25), rel=1e-6)
    assert sd < 1e-9


def test_range_noise_level(slope_run):
    out, _, truth = slope_run
    cloud, pt, _ = _station(out, truth, 1)
    res = np.linalg.norm(cloud.absolute, axis=1) - pt["range_true"]
    assert abs(res.mean()) < 5e-4
    assert res.std() == pytest.approx(0.01, rel=0.05)


def test_mixed_pixels_present_between_stem_and_background(slope_run):
    out, _, truth = slope_run
    trees = {int(t["tree_id"]): t for t in truth.trees}
    n_mixed, off = 0, []
    for k in range(len(truth.matrices)):
        _, pt, p = _station(out, truth, k)
        frac = pt["mixed"].mean()
        assert 0.002 < frac < 0.1
        m = pt["mixed"] & (pt["kind"] == STEM)
        hag = p[:, 2] - truth.ground_z(p[:, :2])
        for i in np.nonzero(m & (hag > 0.5) & (hag < 3.0))[0]:
            t = trees[int(pt["obj"][i])]
            off.append(np.hypot(p[i, 0] - t["x"], p[i, 1] - t["y"]) - t["dbh_cm"] / 200)
        n_mixed += int(m.sum())
    off = np.array(off)
    assert n_mixed > 50
    # a mixed pixel lies between the stem and what is behind it: off the stem surface
    assert np.mean(off > 0.03) > 0.3


def test_no_mixed_pixels_without_footprint(tmp_path):
    s = simulate("tls-flat", tmp_path, seed=1, plot=1, n_stations=1, angular_step_deg=1.0, sub_rays=1,
                 surround=False)
    pt = np.load(tmp_path / "station_01_truth.npz")
    assert not pt["mixed"].any()
    assert s["slope_deg"] == 2.0


def test_deterministic_from_seed(tmp_path):
    kw = dict(plot=None, n_stations=2, angular_step_deg=1.0, surround=False)
    a = simulate("tls-flat", tmp_path / "a", seed=7, **kw)
    b = simulate("tls-flat", tmp_path / "b", seed=7, **kw)
    simulate("tls-flat", tmp_path / "c", seed=8, **kw)
    assert a["plot"] == b["plot"]
    for k in (1, 2):
        ca = read_cloud(tmp_path / "a" / f"station_{k:02d}.laz")
        cb = read_cloud(tmp_path / "b" / f"station_{k:02d}.laz")
        assert np.array_equal(ca.absolute, cb.absolute)
        assert np.array_equal(ca.attrs["intensity"], cb.attrs["intensity"])
        cc = read_cloud(tmp_path / "c" / f"station_{k:02d}.laz")
        assert len(cc) != len(ca) or not np.array_equal(cc.absolute, ca.absolute)  # another seed, another scan
    for name in ("truth_trees.csv", "truth_stations.csv", "truth_saplings.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    assert (tmp_path / "a" / "truth_stations.csv").read_text() != (tmp_path / "c" / "truth_stations.csv").read_text()


def test_shared_trees_recipe(tmp_path):
    """The documented pair of stations sharing about five trees."""
    simulate("tls-flat", tmp_path, seed=0, plot=1, station_xy=[(-4, 0), (4, 0)], max_range_m=10,
             angular_step_deg=0.5, write_point_truth=False)
    shared = shared_trees(tmp_path, "station_01", "station_02")
    assert len(shared) == 5
    with open(tmp_path / "truth_visibility.csv") as f:
        rows = list(csv.DictReader(f))
    assert all(float(r["distance_m"]) <= 10 + 1 for r in rows if int(r["n_stem_points"]) > 0)


def test_scan_pattern_covers_the_dome():
    sensor = TLSSensor(angular_step_deg=1.0)
    d, line, col, t = scan_pattern(sensor)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    el = np.degrees(np.arcsin(d[:, 2]))
    assert el.max() > 89 and el.min() < -40
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    horiz = np.abs(el) < 5
    assert np.histogram(az[horiz], bins=36, range=(-180, 180))[0].min() > 0  # every azimuth
    assert np.all(np.diff(t.reshape(line.max() + 1, -1)[:, 0]) > 0)


def test_occlusion_nearest_hit_wins():
    """A ray through a stem stops at its front surface; the ground behind it is hidden."""
    rng = np.random.default_rng(0)
    ter = make_terrain(rng, (-10, 10, -10, 10), 0.0, undulation_m=0.0, micro_m=0.0, litter=False)
    st = make_stem(rng, ter, 1, "tree", 3.0, 0.0, 40.0, 15.0, max_lean_deg=0.0, bark_m=0.0)
    from stemmap.sim.stand import Stand
    scene = build_scene(Stand([st], [], [], np.zeros((0, 7)), None, 20.0), ter)
    o = np.array([0.0, 0.0, 1.3])
    dirs = np.array([[1.0, 0, 0], [0.0, 1, 0], [-np.cos(-0.3), 0, np.sin(-0.3)]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    h = cast(scene, o, dirs, 30.0, rng)
    q = st.axis_ratio
    r_min, r_max = 0.2 * np.sqrt(q), 0.2 / np.sqrt(q)
    assert h.kind[0] == STEM and 3.0 - r_max - 1e-6 <= h.t[0] <= 3.0 - r_min + 1e-6
    assert not np.isfinite(h.t[1])                                   # sky
    assert h.kind[2] == GROUND and h.t[2] == pytest.approx(1.3 / np.sin(0.3), rel=1e-4)


def test_bad_options_raise(tmp_path):
    with pytest.raises(StemmapError, match="unknown scenario"):
        simulate("mls-forest", tmp_path)
    with pytest.raises(StemmapError, match="unknown simulate option"):
        simulate("tls-flat", tmp_path, n_station=3)
    with pytest.raises(StemmapError, match="plot 99"):
        simulate("tls-flat", tmp_path, plot=99, angular_step_deg=1.0)
