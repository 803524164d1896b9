"""Inventory of a map (issue 4, items 3–4): the reference method's slice circles and
credibility, the beam-footprint correction, the plot polygon, the RANSAC-plane ground and the
per-slice statistics of ``evaluate`` — all on small synthetic data."""
import json

import numpy as np
import pytest

from stemmap.config import Config, TerrainConfig
from stemmap.errors import InputError
from stemmap.evaluate import TreeSet, evaluate, read_trees
from stemmap.inventory import Tree, parse_slice_column, slice_columns, write_trees_csv
from stemmap.plot import read_polygon
from stemmap.stems.axis import StemAxis
from stemmap.stems.footprint import Trajectory, read_tum
from stemmap.stems.reference import reference_dbh
from stemmap.terrain import PlaneGround, fit_ground

SLICES = [(1.0, 1.1), (1.1, 1.2), (1.2, 1.4)]


def cylinder(r=0.15, n=6000, noise=0.002, seed=0, z=(0.8, 1.6)):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    rr = r + rng.normal(0, noise, n)
    return np.column_stack([rr * np.cos(a), rr * np.sin(a), rng.uniform(*z, n)])


def fit(xyz, r=0.15, **kw):
    axis = StemAxis(0.0, 0.0, 0.0, 0.0, 0.0, 3.0)
    return reference_dbh(xyz, np.arange(len(xyz)), axis, r, slices_m=SLICES, threshold_m=0.01,
                         r_limits=(0.035, 0.75), rng=np.random.default_rng(1), **kw)


def test_clean_cylinder_credibility_near_one_and_right_dbh():
    ref = fit(cylinder())
    assert [(f.lo, f.hi) for f in ref.fits] == SLICES
    for f in ref.fits:
        assert f.credibility > 0.97
        assert abs(f.dbh_cm - 30.0) < 0.3
    assert ref.best is not None and ref.range_m is None


def test_shrub_around_the_stem_lowers_credibility():
    rng = np.random.default_rng(3)
    n = 3000  # shrub twigs in the 0.3 m around the bark
    a, d = rng.uniform(0, 2 * np.pi, n), 0.15 + rng.uniform(0.03, 0.3, n)
    shrub = np.column_stack([d * np.cos(a), d * np.sin(a), rng.uniform(0.8, 1.6, n)])
    clean, mixed = fit(cylinder()), fit(np.vstack([cylinder(), shrub]))
    for c, m in zip(clean.fits, mixed.fits):
        assert m.credibility < c.credibility - 0.2
        assert abs(m.dbh_cm - 30.0) < 1.0  # RANSAC still finds the bark


def footprint_scan(sensors, model, r=0.15, divergence=3e-3, step=3.5e-3, noise=0.002, seed=0):
    """Points of a vertical stem (centre 0, 0) seen from ``sensors`` (K, 3) by beams every
    ``step`` rad with a footprint of full width ``divergence`` (footprint.py's models):
    "nearest": the beam at φ from the centre line gets the range at φ ∓ θ/2; "fringe": a beam
    whose centre hits the bark gets its range, one whose centre misses by less than θ/2 the
    range of the stem's edge. Returns xyz and the sensor index of every point."""
    rng = np.random.default_rng(seed)
    pts, who = [], []
    for k, s in enumerate(sensors):
        D = np.hypot(s[0], s[1])
        base = np.arctan2(-s[1], -s[0])  # direction sensor → centre
        phi_t = np.arcsin(r / D)
        phi = np.arange(-phi_t - divergence, phi_t + divergence, step) + rng.uniform(0, step)
        if model == "nearest":
            psi = np.sign(phi) * np.maximum(np.abs(phi) - divergence / 2, 0.0)
        else:
            psi = np.sign(phi) * np.minimum(np.abs(phi), phi_t)
        hit = np.abs(psi) <= phi_t
        if model == "fringe":
            hit = np.abs(phi) <= phi_t + divergence / 2
        phi, psi = phi[hit], psi[hit]
        rho = D * np.cos(psi) - np.sqrt(np.maximum(r * r - (D * np.sin(psi)) ** 2, 0.0))
        rho = rho + rng.normal(0, noise, len(rho))
        for z in np.arange(1.0, 1.4, 0.02):  # rings of a multi-beam sensor at the stem
            pts.append(np.column_stack([s[0] + rho * np.cos(base + phi), s[1] + rho * np.sin(base + phi),
                                        np.full(len(rho), z)]))
            who.append(np.full(len(rho), k))
    return np.vstack(pts), np.concatenate(who)


@pytest.mark.parametrize("model", ["fringe", "nearest"])
@pytest.mark.parametrize("walk", ["one side", "all round"])
def test_footprint_correction_within_3mm(walk, model):
    if walk == "one side":  # a straight walk past the stem, 12–16 m from it
        x = np.linspace(-6, 6, 40)
        sensors = np.column_stack([x, np.full_like(x, -12.0), np.full_like(x, 1.6)])
    else:  # a loop around it at 10–18 m
        a = np.linspace(0, 2 * np.pi, 60, endpoint=False)
        d = 14 + 4 * np.sin(3 * a)
        sensors = np.column_stack([d * np.cos(a), d * np.sin(a), np.full_like(a, 1.6)])
    xyz, who = footprint_scan(sensors, model)
    t = np.arange(len(sensors)) * 0.1
    traj = Trajectory(t, sensors)
    plain = fit(xyz)
    corrected = fit(xyz, gps_time=t[who] + 0.01, trajectory=traj, divergence_mrad=3.0, divergence_model=model)
    for p, c in zip(plain.fits, corrected.fits):
        assert p.dbh_cm - 30.0 > (0.5 if model == "nearest" else 0.1)  # the footprint widens the stem…
        assert abs(c.dbh_cm - 30.0) < 0.3  # …and the correction takes it off (3 mm)
        assert c.correction_cm == pytest.approx(p.dbh_cm - c.dbh_cm, abs=1e-6)
    assert 10 < corrected.range_m < 20


def test_read_tum(tmp_path):
    p = tmp_path / "t.tum"
    p.write_text("# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n")
    tr = read_tum(p)
    assert np.allclose(tr.position_at(np.array([1.5]))[0], [1, 0, 0])
    assert np.isnan(tr.position_at(np.array([5.0]))).all()
    assert np.allclose(tr.shifted([1, 0, 0]).xyz[0], [-1, 0, 0])
    p.write_text("1.0 0 0 0\n")
    with pytest.raises(InputError, match="8 numbers"):
        read_tum(p)


def test_polygon_crop_csv_and_geojson(tmp_path):
    xy = np.random.default_rng(0).uniform(-10, 10, (20000, 2))
    sq = tmp_path / "plot.csv"
    sq.write_text("x,y\n-5,-5\n5,-5\n5,5\n-5,5\n")
    poly = read_polygon(sq)
    assert poly.area_m2 == pytest.approx(100.0)
    inside = poly.contains(xy)
    assert np.array_equal(inside, (np.abs(xy) < 5).all(axis=1))
    # an offset cloud: points relative to the origin (100, 200)
    assert np.array_equal(poly.contains(xy - [100, 200], offset=[100, 200, 0]), inside)
    gj = tmp_path / "plot.geojson"
    ring = [[-5, -5], [5, -5], [5, 5], [-5, 5], [-5, -5]]
    hole = [[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]
    gj.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [ring, hole]}}]}))
    poly = read_polygon(gj)
    assert poly.area_m2 == pytest.approx(96.0)
    assert np.array_equal(poly.contains(xy), inside & ~(np.abs(xy) < 1).all(axis=1))


@pytest.mark.parametrize("name, text, needle", [
    ("a.csv", "x,y\n0,0\n1,0\n", "at least 3"),
    ("b.csv", "x,y\n0,0\n1,zero\n1,1\n", "not numbers"),
    ("c.csv", "", "empty"),
    ("d.csv", "0,0\n1,1\n2,2\n", "no area"),
    ("e.geojson", '{"type": "Point", "coordinates": [0, 0]}', "Polygon or MultiPolygon"),
    ("f.geojson", '{"type": "Polygon", ', "not valid JSON"),
])
def test_polygon_bad_files_one_line_errors(tmp_path, name, text, needle):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(InputError, match=needle) as e:
        read_polygon(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(InputError, match="not found"):
        read_polygon(tmp_path / "missing.csv")


def test_ransac_plane_ground():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-15, 15, (100_000, 2))
    plane = lambda q: 0.1 * q[:, 0] - 0.05 * q[:, 1] + 3.0  # noqa: E731
    z = plane(xy) + rng.normal(0, 0.01, len(xy))
    veg = rng.random(len(xy)) < 0.4
    z[veg] += rng.uniform(0.1, 10.0, veg.sum())
    xyz = np.column_stack([xy, z])
    g = fit_ground(xyz, TerrainConfig(method="ransac-plane"))
    assert isinstance(g, PlaneGround)
    q = rng.uniform(-20, 20, (1000, 2))  # beyond the data too: a plane
    assert np.abs(g.z_at(q) - plane(q)).max() < 0.01
    assert g.slope_deg() == pytest.approx(np.degrees(np.arctan(np.hypot(0.1, 0.05))), abs=0.1)
    h = g.height_above(xyz)
    assert np.abs(h[~veg]).max() < 0.06
    assert np.isfinite(g.grid).all() and g.ground_mask(xyz).sum() >= (~veg).sum() * 0.99


def _trees():
    ts = []
    # (default DBH, per-slice DBHs, per-slice C)
    data = [(30.0, (30.5, 31.0, 29.0), (0.9, 0.8, 0.95)),
            (20.0, (21.0, None, 19.5), (0.7, None, 0.85)),
            (40.0, (38.0, 40.4, 41.0), (0.6, 0.9, 0.5)),
            (25.0, (25.2, 24.0, 26.0), (0.95, 0.7, 0.6))]
    for k, (d, dd, cc) in enumerate(data, start=1):
        t = Tree(k, 10.0 * k, 0.0, 0.0, d)
        t.slices = {s: (a, c) for s, a, c in zip(SLICES, dd, cc)}
        best = max((c, s, a) for s, a, c in zip(SLICES, dd, cc) if c is not None)
        t.credibility, t.slice_from_m, t.slice_to_m, t.slice_dbh_cm = best[0], best[1][0], best[1][1], best[2]
        ts.append(t)
    return ts


def test_trees_csv_round_trip_of_the_slice_columns(tmp_path):
    assert slice_columns(1.0, 1.1) == ("dbh_100_110_cm", "credibility_100_110")
    assert parse_slice_column("dbh_120_140_cm") == ("dbh", 1.2, 1.4)
    assert parse_slice_column("dbh_cm") is None and parse_slice_column("slice_dbh_cm") is None
    p = tmp_path / "trees.csv"
    write_trees_csv(p, _trees())
    head = p.read_text().splitlines()[0].split(",")
    assert head[-6:] == ["dbh_100_110_cm", "credibility_100_110", "dbh_110_120_cm", "credibility_110_120",
                         "dbh_120_140_cm", "credibility_120_140"]
    assert ",," in p.read_text().splitlines()[2]  # tree 2's missing slice: empty
    back = read_trees(p)
    assert back[1].slices[(1.1, 1.2)] == (None, None)
    assert back[2].slices[(1.0, 1.1)] == (38.0, 0.6) and back[2].credibility == 0.9


def test_trees_gpkg_copes_with_the_new_columns(tmp_path):
    pyogrio = pytest.importorskip("pyogrio")
    from stemmap.io.gis import write_trees_gis
    write_trees_gis(tmp_path / "t.gpkg", tmp_path / "t.geojson", _trees(), None, None)
    info = pyogrio.read_info(tmp_path / "t.gpkg")
    assert {"credibility", "slice_dbh_cm", "slice_from_m"} <= set(info["fields"])


def test_evaluate_per_slice_statistics_by_hand():
    trees = _trees()
    truth = np.array([30.0, 20.0, 40.0, 25.0])
    ref = TreeSet([str(i) for i in range(1, 5)], np.array([[10.0 * k, 0.0] for k in range(1, 5)]), truth,
                  *(np.full(4, np.nan),) * 3)
    ev = evaluate(trees, ref, min_dbh_cm=5.0)
    assert ev.n_matched == 4
    by = {(q.lo, q.hi): q for q in ev.slices}
    assert list(by)[-1] == (None, None)  # the chosen slice last
    for k, s in enumerate(SLICES + [None]):
        if s is None:
            m = np.array([t.slice_dbh_cm for t in trees])
            c = np.array([t.credibility for t in trees])
        else:
            m = np.array([np.nan if t.slices[s][0] is None else t.slices[s][0] for t in trees])
            c = np.array([np.nan if t.slices[s][1] is None else t.slices[s][1] for t in trees])
        ok = np.isfinite(m)
        e = m[ok] - truth[ok]
        a, rel = np.abs(e), 100 * np.abs(e) / truth[ok]
        q = by[s or (None, None)]
        assert q.n == ok.sum()
        assert q.abs_mean == pytest.approx(a.mean()) and q.abs_var == pytest.approx(a.var(ddof=1))
        assert q.rel_mean_pct == pytest.approx(rel.mean()) and q.rel_var_pct2 == pytest.approx(rel.var(ddof=1))
        assert q.rmse == pytest.approx(np.sqrt(np.mean(e ** 2))) and q.bias == pytest.approx(e.mean())
        assert q.r_credibility == pytest.approx(np.corrcoef(c[ok], a)[0, 1])
    d = ev.to_dict()["reference_slices"]
    assert [x["slice"] for x in d] == ["1.0-1.1", "1.1-1.2", "1.2-1.4", "chosen"]
    assert d[1]["n"] == 3 and d[0]["abs_error_mean_cm"] == pytest.approx(by[(1.0, 1.1)].abs_mean)
    row = next(r for r in ev.rows if r["tree_id"] == "3")
    assert row["slice_dbh_cm"] == 40.4 and row["slice_error_cm"] == pytest.approx(0.4) and row["credibility"] == 0.9


def test_config_reference_settings():
    cfg = Config.model_validate({"measure": {"reference_slices_m": [[1.0, 1.3]], "divergence_mrad": 3},
                                 "terrain": {"method": "ransac-plane"}})
    assert cfg.measure.reference_slices_m == [[1.0, 1.3]] and cfg.terrain.method == "ransac-plane"
    for bad in ([[1.4, 1.2]], [[1.0]], [[-0.1, 1.0]]):
        with pytest.raises(ValueError):
            Config.model_validate({"measure": {"reference_slices_m": bad}})
