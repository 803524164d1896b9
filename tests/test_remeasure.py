"""Remeasurement (stemmap remeasure): two campaigns of a synthetic stand in different frames,
10 years apart, with mortality, ingrowth and a partial overlap — the frames are linked from
the trees, every survivor found again and nothing else; the stand's change; flags; a taped
tally against a scan; the georeference as the start; one-line errors for bad input."""
import csv
import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.errors import InputError, StemmapError
from stemmap.geometry.rigid import apply, se2
from stemmap.remeasure import read_campaign, run_remeasure
from stemmap.remeasure.run import remeasure

runner = CliRunner()
YEARS = 10
TRUE_T = se2(math.radians(-121.3), 14.2, -6.8)  # new frame → old frame


def stand(rng, n=160, half=22.0):
    """Positions ≥ 1.4 m apart, DBH 10–50 cm (the old campaign, old frame)."""
    pts = []
    while len(pts) < n:
        p = rng.uniform(-half, half, 2)
        if all(np.hypot(*(p - q)) >= 1.4 for q in pts):
            pts.append(p)
    xy = np.array(pts)
    return xy, rng.uniform(10, 50, n)


def campaigns(seed=0, pos_sigma_new=0.02, pos_sigma_old=0.02, dbh_sigma=0.5, crop=True):
    """(old rows, new rows, truth) — rows as dicts for trees CSVs; the new campaign 20 % dead,
    10 % ingrowth, in its own frame, and cropped to a shifted window (partial overlap)."""
    rng = np.random.default_rng(seed)
    xy, dbh = stand(rng)
    n = len(xy)
    w = (dbh.max() / dbh) ** 1.5
    dead = rng.choice(n, int(0.2 * n), replace=False, p=w / w.sum())
    alive = np.setdiff1d(np.arange(n), dead)
    growth = YEARS * 0.3 * (dbh / dbh.mean()) ** 0.8 * rng.lognormal(0, 0.3, n)
    ing = []
    while len(ing) < int(0.1 * n):
        p = rng.uniform(-22, 22, 2)
        if np.min(np.hypot(*(xy - p).T)) >= 1.0 and all(np.hypot(*(p - q)) >= 1.0 for q in ing):
            ing.append(p)
    ing = np.array(ing)
    height = 1.3 + dbh ** 2 / (1.8 + 0.23 * dbh) ** 2
    old = [{"tree_id": f"A{i}", "x": xy[i, 0] + rng.normal(0, pos_sigma_old), "y": xy[i, 1] + rng.normal(0, pos_sigma_old),
            "dbh_cm": dbh[i] + rng.normal(0, dbh_sigma), "height_m": height[i], "volume_m3": 4e-4 * dbh[i] ** 2.4}
           for i in range(n)]
    Tinv = np.linalg.inv(TRUE_T)
    new, truth = [], {"dead": {f"A{i}" for i in dead}, "pairs": {}, "ingrowth": set(), "growth": {}}
    for k, i in enumerate(rng.permutation(alive)):
        d2 = dbh[i] + growth[i]
        p = apply(Tinv, xy[i:i + 1])[0] + rng.normal(0, pos_sigma_new, 2)
        new.append({"tree_id": f"B{k}", "x": p[0], "y": p[1], "dbh_cm": d2 + rng.normal(0, dbh_sigma),
                    "height_m": 1.3 + d2 ** 2 / (1.8 + 0.23 * d2) ** 2, "volume_m3": 4e-4 * d2 ** 2.4, "_old": i})
        truth["pairs"][f"A{i}"] = f"B{k}"
        truth["growth"][f"A{i}"] = growth[i]
    for k, p in enumerate(ing):
        q = apply(Tinv, p[None])[0]
        d2 = rng.uniform(8, 11)
        new.append({"tree_id": f"I{k}", "x": q[0], "y": q[1], "dbh_cm": d2, "height_m": 8.0,
                    "volume_m3": 4e-4 * d2 ** 2.4, "_old_xy": p})
        truth["ingrowth"].add(f"I{k}")
    if crop:  # the new campaign saw a window shifted by 6 m in the old frame's x
        keep = []
        for r in new:
            p = apply(TRUE_T, np.array([[r["x"], r["y"]]]))[0]
            if p[0] > -16:
                keep.append(r)
        new = keep
    return old, new, truth


def write_rows(path, rows, cols=("tree_id", "x", "y", "dbh_cm", "height_m", "volume_m3")):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([r[c] if isinstance(r[c], str) else f"{r[c]:.4f}" for c in cols])
    return path


def pair_set(rows):
    return {(r["old_id"], r["new_id"]) for r in rows if r["status"] == "survivor"}


def test_remeasure_finds_every_survivor_in_another_frame(tmp_path):
    old, new, truth = campaigns(seed=1)
    res = run_remeasure(write_rows(tmp_path / "old.csv", old), write_rows(tmp_path / "new.csv", new), tmp_path / "out",
                        old_date="2014-06-01", new_date="2024-06-01", quiet=True)
    assert res.years == pytest.approx(10.0, abs=0.01)
    T = np.asarray(res.summary["transform"]["matrix_new_to_old"])
    corners = np.array([[-25.0, -25], [25, 25], [25, -25]])
    assert np.abs(apply(T, corners) - apply(TRUE_T, corners)).max() < 0.03  # m at the plot's corners
    seen = {r["tree_id"] for r in new}
    want = {(a, b) for a, b in truth["pairs"].items() if b in seen}
    got = pair_set(res.rows)
    assert got <= want, got - want  # no survivor matched to the wrong tree
    assert len(got) >= 0.98 * len(want)
    # dead: old trees inside the new campaign's area that did not survive
    status = {r["old_id"]: r["status"] for r in res.rows if r["old_id"]}
    dead_in = [a for a in truth["dead"] if status[a] != "outside"]
    assert len(dead_in) >= 15
    assert sum(status[a] == "dead" for a in dead_in) >= 0.95 * len(dead_in)
    assert not any(status[a] == "dead" for a in truth["pairs"] if truth["pairs"][a] in seen)
    new_status = {r["new_id"]: r["status"] for r in res.rows if r["new_id"]}
    ing_in = [b for b in truth["ingrowth"] if b in seen and new_status[b] != "outside"]
    assert len(ing_in) >= 8
    assert sum(new_status[b] == "ingrowth" for b in ing_in) >= 0.95 * len(ing_in)
    # the per-tree ΔDBH against the truth's growth (σ 0.5 cm per measurement → RMSE ≈ 0.7)
    err = [r["dbh_change_cm"] - truth["growth"][r["old_id"]] for r in res.rows if r["status"] == "survivor"]
    assert np.sqrt(np.mean(np.square(err))) < 0.9
    # outputs
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["remeasure.json", "remeasure_trees.csv", "report.html"]
    html = (tmp_path / "out" / "report.html").read_text()
    assert 'id="fig-matched"' in html and "Components of change" in html
    assert "{" not in html.split('id="trees"')[1].split("</section>")[0]  # no unformatted template text
    assert html.count('<tr class="survivor">') == len(got) and html.count('<tr class="dead">') == sum(
        r["status"] == "dead" for r in res.rows)


def test_stand_change_components_add_up(tmp_path):
    old, new, truth = campaigns(seed=2, crop=False)
    res = run_remeasure(write_rows(tmp_path / "old.csv", old), write_rows(tmp_path / "new.csv", new), tmp_path / "out",
                        old_date="2014-06-01", new_date="2024-06-01", quiet=True)
    st = res.summary["stand"]
    v = st["volume_m3_per_ha_per_year"]
    # net change = survivor growth + ingrowth − mortality (each per ha and year), and the
    # campaign figures' difference per year is the net change
    assert v["net_change"] == pytest.approx(v["survivor_growth"] + v["ingrowth"] - v["mortality"], rel=1e-9)
    assert st["change_per_year"]["volume_m3_per_ha"] == pytest.approx(v["net_change"], rel=1e-6)
    assert st["pai_volume_m3_per_ha_per_year"] == pytest.approx(v["survivor_growth"] + v["ingrowth"], rel=1e-9)
    n1 = st["old"]["n_trees"]
    assert st["mortality_rate_percent_per_year"] == pytest.approx(100 * (1 - (1 - st["n_dead"] / n1) ** 0.1), rel=1e-3)
    assert st["n_dead"] == pytest.approx(0.2 * 160, abs=3)
    assert st["n_ingrowth"] == pytest.approx(16, abs=2)
    # the truth's mean increment (0.3 cm/yr at the mean DBH)
    true_mean = np.mean(list(truth["growth"].values())) / YEARS
    assert st["survivors"]["mean_dbh_increment_cm_per_year"] == pytest.approx(true_mean, abs=0.03)


def test_implausible_changes_are_flagged(tmp_path):
    old, new, _ = campaigns(seed=3, crop=False)
    by_old = {r.get("_old"): r for r in new}
    shrink, broken = by_old[next(k for k in by_old if k is not None and old[k]["dbh_cm"] > 25)], None
    shrink["dbh_cm"] = old[shrink["_old"]]["dbh_cm"] - 4.0
    broken = next(r for r in new if r.get("_old") is not None and r is not shrink)
    broken["height_m"] = old[broken["_old"]]["height_m"] - 5.0
    res = run_remeasure(write_rows(tmp_path / "old.csv", old), write_rows(tmp_path / "new.csv", new), tmp_path / "out",
                        old_date="2014-06-01", new_date="2024-06-01", quiet=True)
    flags = {r["new_id"]: r["flags"] for r in res.rows if r["status"] == "survivor"}
    assert flags[shrink["tree_id"]] == "dbh_shrank"
    assert flags[broken["tree_id"]] == "height_loss"
    assert sum(bool(f) for f in flags.values()) == 2


@pytest.mark.parametrize("sigma", [0.15, 0.3])
def test_taped_tally_against_a_scan(tmp_path, sigma):
    """The old campaign a field tally: positions off by σ per axis, no heights or volumes."""
    old, new, truth = campaigns(seed=4, pos_sigma_old=sigma, crop=False)
    tally = [{"tree": r["tree_id"], "x_m": r["x"], "y_m": r["y"], "dbh_cm": r["dbh_cm"]} for r in old]
    write_rows(tmp_path / "tally.csv", tally, ("tree", "x_m", "y_m", "dbh_cm"))
    res = run_remeasure(tmp_path / "tally.csv", write_rows(tmp_path / "new.csv", new), tmp_path / "out",
                        old_date="2014-06-01", new_date="2024-06-01", quiet=True)
    got = pair_set(res.rows)
    want = set(truth["pairs"].items())
    wrong = got - want
    assert len(got & want) >= 0.97 * len(want)
    assert len(wrong) <= (0 if sigma < 0.2 else 2)
    assert res.summary["stand"]["volume_m3_per_ha_per_year"] is None
    assert any("no volume figures" in w for w in res.summary["warnings"])


def test_georeferenced_campaigns_start_from_the_crs(tmp_path):
    from stemmap.georef import Georeference, write_georeference
    from stemmap.inventory import Tree, write_trees_csv

    old, new, _ = campaigns(seed=5, crop=False)
    G_old = se2(0.3, 500_000.0, 6_600_000.0)
    G_new = G_old @ TRUE_T  # the same CRS, the new frame's own link
    for name, rows, G in (("old", old, G_old), ("new", new, G_new)):
        d = tmp_path / name
        d.mkdir()
        trees = [Tree(k + 1, r["x"], r["y"], 0.0, r["dbh_cm"], r["height_m"], None, r["volume_m3"], 100, 0.5, 0.8)
                 for k, r in enumerate(rows)]
        write_trees_csv(d / "trees.csv", trees)
        (d / "summary.json").write_text(json.dumps({"crs": None, "survey_date": "2014-06-01" if name == "old" else "2024-06-01"}))
        write_georeference(d, Georeference("EPSG:32633", G, "centre-bearing", 1, None))
    a, b = read_campaign(tmp_path / "old", "old"), read_campaign(tmp_path / "new", "new")
    assert a.date_source.startswith("summary.json") and a.georef is not None
    years, rows, summary = remeasure(a, b)
    assert summary["transform"]["method"] == "georeference + trees"
    assert summary["counts"]["survivors"] == len([r for r in new if r.get("_old") is not None])


def test_errors_are_one_line(tmp_path):
    old, new, _ = campaigns(seed=6)
    o = write_rows(tmp_path / "old.csv", old)
    n = write_rows(tmp_path / "new.csv", new)
    # two plots that share no trees
    other, _, _ = campaigns(seed=7)
    x = write_rows(tmp_path / "other.csv", other)
    with pytest.raises(StemmapError, match="share no recognisable group of trees"):
        run_remeasure(o, x, tmp_path / "o1", old_date="2014-06-01", new_date="2024-06-01", quiet=True)
    assert not (tmp_path / "o1").exists()
    # a table without positions
    write_rows(tmp_path / "nopos.csv", old, ("tree_id", "dbh_cm"))
    with pytest.raises(InputError, match="needs each tree's position"):
        read_campaign(tmp_path / "nopos.csv", "old", "2014-06-01")
    # dates missing, the wrong order, a bad date
    with pytest.raises(StemmapError, match="give --old-date"):
        read_campaign(o, "old")
    with pytest.raises(StemmapError, match="not later than the old one"):
        run_remeasure(o, n, tmp_path / "o2", old_date="2024-06-01", new_date="2014-06-01", quiet=True)
    with pytest.raises(StemmapError, match="expected a date"):
        read_campaign(o, "old", "1.6.2014")
    # the CLI: exit 1 and one line on stderr
    for args, msg in ((["remeasure", str(o), str(n), "-o", str(tmp_path / "c1"), "--new-date", "2024-06-01"], "give --old-date"),
                      (["remeasure", str(o), str(tmp_path / "nope"), "-o", str(tmp_path / "c2"), "--old-date", "2014"], "not found"),
                      (["remeasure", str(o), str(n), "-o", str(tmp_path / "c3"), "--old-date", "2014", "--new-date", "2024",
                        "--plot-centre", "1,2"], "needs --plot-radius")):
        r = runner.invoke(app, args)
        assert r.exit_code == 1, r.output
        err = r.stderr if hasattr(r, "stderr") else r.output
        assert msg in err and "Traceback" not in err
        assert len([ln for ln in err.splitlines() if ln.startswith("error:")]) == 1


def test_cli_remeasure_with_plot_circle(tmp_path):
    old, new, _ = campaigns(seed=8)
    o, n = write_rows(tmp_path / "old.csv", old), write_rows(tmp_path / "new.csv", new)
    r = runner.invoke(app, ["remeasure", str(o), str(n), "-o", str(tmp_path / "out"), "--old-date", "2014-06-01",
                            "--new-date", "2024-06-01", "--plot-radius", "12", "--plot-centre", "2,1", "-q"])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "out" / "remeasure.json").read_text())
    assert s["area"]["area_m2"] == pytest.approx(math.pi * 144, rel=0.02)  # the circle lies inside both areas
    with open(tmp_path / "out" / "remeasure_trees.csv") as f:
        rows = list(csv.DictReader(f))
    inside = [r for r in rows if r["in_area"] == "1" and r["status"] in ("survivor", "dead")]
    assert all(math.hypot(float(r["x_m"]) - 2, float(r["y_m"]) - 1) <= 12.0 for r in inside)
    assert s["stand"]["old"]["n_trees"] == len(inside)


def _stem_points(rng, c, r, arc, n=300, lean=(0.02, -0.01), noise=0.003):
    """Points of a leaning stem section 1.0–1.6 m above the ground (z absolute, ground 0) seen
    over an arc (degrees from, to), with range noise."""
    z = rng.uniform(1.0, 1.6, n)
    a = np.radians(rng.uniform(*arc, n))
    rr = r - 0.004 * (z - 1.3) + rng.normal(0, noise, n)
    return np.column_stack([c[0] + lean[0] * (z - 1.3) + rr * np.cos(a), c[1] + lean[1] * (z - 1.3) + rr * np.sin(a), z])


def _inventory_with_cloud(d, trees_xyz, dbh, pts_by_tree):
    from stemmap.cloud import Cloud
    from stemmap.inventory import Tree, write_trees_csv
    from stemmap.io import write_cloud

    d.mkdir()
    write_trees_csv(d / "trees.csv", [Tree(k + 1, x, y, 0.0, dk, 15.0, 8.0, 0.5, 100, 0.5, 0.8)
                                      for k, ((x, y), dk) in enumerate(zip(trees_xyz, dbh))])
    xyz = np.vstack(pts_by_tree)
    tid = np.concatenate([np.full(len(p), k + 1, np.uint32) for k, p in enumerate(pts_by_tree)])
    write_cloud(d / "cloud.laz", Cloud(xyz, np.zeros(3), {"classification": np.full(len(xyz), 64, np.uint8),
                                                          "tree_id": tid}))


def test_paired_sections_take_the_common_centre(tmp_path):
    """Two partial arcs from different sides, the new campaign in another frame: the joint fit
    of both clouds recovers the radius growth to a millimetre, where single partial-arc fits of
    the same points scatter by centimetres; a tree with too few points keeps the DBH difference."""
    from stemmap.geometry.circle import fit_robust
    from stemmap.remeasure.sections import paired_dbh_change

    rng = np.random.default_rng(3)
    centres = np.array([[0.0, 0.0], [4.0, 1.0], [-3.0, 5.0], [6.0, -4.0]])
    r1 = np.array([0.15, 0.12, 0.20, 0.10])
    growth = np.array([0.006, 0.010, 0.004, 0.008])  # radius, m
    old_pts = [_stem_points(rng, c, r, (-40, 80)) for c, r in zip(centres, r1)]
    Tinv = np.linalg.inv(TRUE_T)
    new_pts = []
    for k, (c, r) in enumerate(zip(centres, r1 + growth)):
        p = _stem_points(rng, c, r, (60, 190), n=300 if k < 3 else 10)
        p[:, :2] = apply(Tinv, p[:, :2])
        new_pts.append(p)
    # the inventories' DBHs: off by ±1.5 cm as partial-arc fits are
    d_old = 200 * r1 + np.array([1.2, -1.0, 0.8, -0.5])
    d_new = 200 * (r1 + growth) + np.array([-1.1, 1.3, -0.9, 0.4])
    _inventory_with_cloud(tmp_path / "old", centres, d_old, old_pts)
    _inventory_with_cloud(tmp_path / "new", apply(Tinv, centres), d_new, new_pts)
    ids = ["1", "2", "3", "4"]
    got = paired_dbh_change(tmp_path / "old", tmp_path / "new", ids, ids, TRUE_T, d_old, d_new, centres)
    assert np.all(np.abs(got[:3] - 200 * growth[:3]) < 0.1)  # cm
    assert np.isnan(got[3])  # 10 points: the DBH difference stays
    single = [200 * (fit_robust(apply(TRUE_T, n[:, :2]))[0].r - fit_robust(o[:, :2])[0].r) for o, n in zip(old_pts[:3], new_pts[:3])]
    assert np.max(np.abs(np.array(single) - 200 * growth[:3])) > 0.2  # separate fits: lean and arcs cost more


@pytest.mark.slow
def test_simulated_pair_end_to_end(tmp_path):
    """simulate --grow → inventory of each campaign (dates from the LAS headers) → remeasure:
    every survivor in the plot found again, none wrongly, dead and ingrowth classified, the
    ΔDBH of the survivors near the truth (at this coarse 0.5° step a few edge trees are seen
    over < 90° by a dozen points: their DBH difference dominates the RMSE)."""
    import sys
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parents[1] / "benchmarks"))
    from remeasure import plot_centre, score

    sim, inv1, inv2, rm = (tmp_path / n for n in ("sim", "inv1", "inv2", "rm"))
    r = runner.invoke(app, ["simulate", "tls-slope", "-o", str(sim), "--seed", "2", "--grow", "8", "--step", "0.5", "-q"])
    assert r.exit_code == 0, r.output
    for k, inv in ((1, inv1), (2, inv2)):
        r = runner.invoke(app, ["inventory", *map(str, sorted((sim / f"campaign_{k}").glob("station_*.laz"))),
                                "-o", str(inv), "-q"])
        assert r.exit_code == 0, r.output
    assert json.loads((inv1 / "summary.json").read_text())["survey_date"] == "2020-06-15"
    assert json.loads((inv2 / "summary.json").read_text())["survey_date"] == "2028-06-15"
    cx, cy = plot_centre(sim / "campaign_1")
    r = runner.invoke(app, ["remeasure", str(inv1), str(inv2), "-o", str(rm), "-q", "--plot-radius", "20",
                            "--plot-centre", f"{cx},{cy}"])
    assert r.exit_code == 0, r.output
    s = score(sim, inv1, inv2, rm)
    assert s["years"] == pytest.approx(8.0, abs=0.01)
    assert s["wrong_matches"] == 0
    assert s["survivors_correct"] >= 0.98 * s["survivors_detected_both"] and s["survivors_detected_both"] >= 25
    assert s["dead_correct"] >= 0.9 * s["dead_detected"] and s["dead_detected"] >= 5
    assert s["ddbh_rmse_cm"] < 1.6
    summ = json.loads((rm / "remeasure.json").read_text())
    assert summ["dbh_change"]["paired_sections"] >= 0.5 * summ["counts"]["survivors"]
