"""Two TLS campaigns of the same stand years apart (``simulate ... grow_years``): the growth
truth is consistent, the stations are dated, campaign 1 is the plain simulation, the CLI."""
from __future__ import annotations

import csv
import datetime
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.errors import StemmapError
from stemmap.io import read_cloud
from stemmap.sim import load_truth, simulate
from stemmap.sim.growth import grow_stand, later_date, regrow
from stemmap.sim.raycast import STEM
from stemmap.sim.scenarios import build_tls_world, tls_options
from stemmap.sim.stand import BREAST_HEIGHT, make_stem
from stemmap.sim.terrain import make_terrain

OPTS = dict(n_stations=2, angular_step_deg=1.0, max_range_m=20.0)
KW = dict(plot=2, **OPTS)
SEED = 5
YEARS = 10.0


@pytest.fixture(scope="module")
def growth_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("growth")
    summary = simulate("tls-slope", out, seed=SEED, grow_years=YEARS, date="2020-02-29", **KW)
    with open(out / "truth_growth.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    info = json.loads((out / "truth_growth.json").read_text())
    return out, summary, rows, info


def _num(v):
    return None if v == "" else float(v)


def _trees(path):
    with open(path, newline="") as f:
        return {int(r["tree_id"]): r for r in csv.DictReader(f)}


def test_growth_truth_consistent(growth_run):
    out, _, rows, info = growth_run
    t1, t2 = _trees(out / "campaign_1" / "truth_trees.csv"), _trees(out / "campaign_2" / "truth_trees.csv")
    by = {s: [r for r in rows if r["status"] == s] for s in ("survivor", "dead", "ingrowth")}
    surv = {int(r["tree_id"]) for r in by["survivor"]}
    dead = {int(r["tree_id"]) for r in by["dead"]}
    ing = {int(r["tree_id"]) for r in by["ingrowth"]}
    # ids: campaign 1 = survivors + dead, campaign 2 = survivors + ingrowth (ids after the largest)
    assert set(t1) == surv | dead and not surv & dead
    assert set(t2) == surv | ing and min(ing) == max(t1) + 1
    n1 = len(t1)
    assert info["n_trees_1"] == n1 and info["n_trees_2"] == len(t2) == n1 - len(dead) + len(ing)
    assert info["n_dead"] == len(dead) and abs(len(dead) - 0.2 * n1) <= 0.5
    assert info["n_ingrowth"] == len(ing) and abs(len(ing) - 0.1 * n1) <= 0.5
    assert info["n_survivors"] == len(surv) >= 30
    assert (info["date_1"], info["date_2"]) == ("2020-02-29", "2030-02-28")
    broken = {int(r["tree_id"]) for r in rows if r["broken_top"] == "1"}
    assert 1 <= len(broken) <= max(1, round(0.03 * len(surv))) and broken <= surv
    for r in by["survivor"]:
        d1, d2 = float(r["dbh_1_cm"]), float(r["dbh_2_cm"])
        assert d2 > d1 and d2 - d1 < 0.3 * YEARS * 6  # grows (broken tops too), not absurdly
        tid = int(r["tree_id"])
        assert d2 == pytest.approx(float(t2[tid]["dbh_cm"]), abs=1e-9)
        assert float(r["height_1_m"]) == pytest.approx(float(t1[tid]["height_m"]), abs=1e-9)
        if tid not in broken:
            assert float(r["height_2_m"]) > float(r["height_1_m"])
            assert float(r["volume_2_m3"]) > float(r["volume_1_m3"])
        # the truth rows carry each campaign's truth_trees positions
        assert (float(r["x_1"]), float(r["y_1"])) == pytest.approx((float(t1[tid]["x"]), float(t1[tid]["y"])), abs=1e-9)
        assert (float(r["x_2"]), float(r["y_2"])) == pytest.approx((float(t2[tid]["x"]), float(t2[tid]["y"])), abs=1e-9)
        assert r["in_plot"] == t1[tid]["in_plot"] and r["in_belt"] == t1[tid]["in_belt"]
        assert t2[tid]["x_world"] == t1[tid]["x_world"]
    for r in by["dead"]:
        assert r["x_2"] == r["dbh_2_cm"] == "" and r["x_1"] != ""
    for r in by["ingrowth"]:
        assert r["x_1"] == r["dbh_1_cm"] == "" and 8.0 <= float(r["dbh_2_cm"]) <= 11.0
        assert float(r["height_2_m"]) >= 4.0
        assert r["in_plot"] == str(int(np.hypot(float(t2[int(r["tree_id"])]["x_world"]),
                                                 float(t2[int(r["tree_id"])]["y_world"])) <= 20.0))
    # broken tops: 3–6 m off the height the tree would otherwise have (at most +0.3 m/yr × LN)
    for tid in broken:
        r = next(r for r in rows if int(r["tree_id"]) == tid)
        assert float(r["height_2_m"]) < float(r["height_1_m"]) + 0.3 * YEARS * 2.5 - 3.0


def test_T_2_to_1_maps_survivors(growth_run):
    _, _, rows, info = growth_run
    T = np.array(info["T_2_to_1"])
    assert T.shape == (3, 3) and np.allclose(T[2], [0, 0, 1])
    assert np.allclose(T[:2, :2] @ T[:2, :2].T, np.eye(2), atol=1e-12)
    s = [r for r in rows if r["status"] == "survivor"]
    p2 = np.array([[float(r["x_2"]), float(r["y_2"]), 1.0] for r in s])
    p1 = np.array([[float(r["x_1"]), float(r["y_1"])] for r in s])
    assert np.abs((p2 @ T.T)[:, :2] - p1).max() < 1e-6
    # the second campaign's output frame is another one (its own station_01, elsewhere)
    assert np.hypot(*T[:2, 2]) > 0.05 or abs(np.degrees(np.arctan2(T[1, 0], T[0, 0]))) > 1.0
    assert np.abs(p2[:, :2] - p1).max() > 0.05


def test_station_dates_written_and_read_back(growth_run):
    out, summary, _, _ = growth_run
    for c, day in ((1, datetime.date(2020, 2, 29)), (2, datetime.date(2030, 2, 28))):
        files = sorted((out / f"campaign_{c}").glob("station_*.laz"))
        assert len(files) == KW["n_stations"]
        for f in files:
            assert read_cloud(f).date == day
    assert json.loads((out / "campaign_2" / "truth.json").read_text())["options"]["date"] == "2030-02-28"


def test_campaign_1_is_the_plain_simulation(growth_run, tmp_path):
    out, _, _, _ = growth_run
    simulate("tls-slope", tmp_path, seed=SEED, date="2020-02-29", **KW)
    names = ["station_01.laz", "station_02.laz", "station_01_truth.npz", "truth_trees.csv", "truth_saplings.csv",
             "truth_stations.csv", "truth_visibility.csv", "truth_ground.npz"]
    for name in names:
        assert (out / "campaign_1" / name).read_bytes() == (tmp_path / name).read_bytes(), name
    a, b = read_cloud(out / "campaign_1" / "station_01.laz"), read_cloud(tmp_path / "station_01.laz")
    assert np.array_equal(a.absolute, b.absolute)


def test_campaign_2_scans_the_grown_stand(growth_run):
    out, _, rows, _ = growth_run
    c2 = out / "campaign_2"
    truth = load_truth(c2)
    trees = {int(t["tree_id"]): t for t in truth.trees}
    dead = {int(r["tree_id"]) for r in rows if r["status"] == "dead"}
    dbh1 = {int(r["tree_id"]): float(r["dbh_1_cm"]) for r in rows if r["status"] == "survivor"}
    checked = 0
    for k, M in enumerate(truth.matrices):
        cloud = read_cloud(c2 / f"station_{k + 1:02d}.laz")
        pt = np.load(c2 / f"station_{k + 1:02d}_truth.npz")
        p = cloud.absolute @ M[:3, :3].T + M[:3, 3]
        stem = (pt["kind"] == STEM) & ~pt["mixed"]
        assert not set(np.unique(pt["obj"][stem]).tolist()) & dead  # the dead are gone
        hag = p[:, 2] - truth.ground_z(p[:, :2])
        for tid in np.unique(pt["obj"][stem]):
            t = trees[int(tid)]
            m = stem & (pt["obj"] == tid) & (np.abs(hag - BREAST_HEIGHT) < 0.15)
            if m.sum() < 12 or t["dbh_cm"] - dbh1.get(int(tid), np.inf) < 2.0:
                continue
            r = np.median(np.hypot(p[m, 0] - t["x"], p[m, 1] - t["y"]))
            assert r == pytest.approx(t["dbh_cm"] / 200, abs=0.006)
            assert abs(r - t["dbh_cm"] / 200) < abs(r - dbh1[int(tid)] / 200)  # the new DBH, not the old
            checked += 1
    assert checked >= 2
    # stations placed afresh: not where the first campaign's stood (world positions)
    w1 = np.load(out / "campaign_1" / "truth_ground.npz")["T_world_to_out"]
    w2 = np.load(c2 / "truth_ground.npz")["T_world_to_out"]
    assert np.hypot(*(np.linalg.inv(w1)[:2, 3] - np.linalg.inv(w2)[:2, 3])) > 0.05


def test_regrow_keeps_axis_and_hits_the_new_dbh():
    rng = np.random.default_rng(2)
    ter = make_terrain(rng, (-10, 10, -10, 10), 30.0, undulation_m=0.2, micro_m=0.0, litter=False)
    st = make_stem(rng, ter, 1, "tree", 1.0, 2.0, 30.0, 18.0)
    g = regrow(st, ter, 33.0, 20.0, crown_base_m=st.crown_base_m + 1.0)
    assert np.array_equal(g.axis, st.axis) and (g.x, g.y) == (st.x, st.y)
    assert np.array_equal(g.e1, st.e1) and (g.axis_ratio, g.bark_m) == (st.axis_ratio, st.bark_m)
    assert (g.taper_p, g.swell) == (st.taper_p, st.swell) and 0.6 <= g.taper_p <= 0.8
    assert np.interp(g.s_bh, g.s, g.r) == pytest.approx(0.33 / 2, abs=1e-12)
    bh = g.point(g.s_bh)
    assert bh[:2] == pytest.approx([1.0, 2.0], abs=1e-9)
    assert bh[2] - ter.z_smooth_at(np.array([1.0, 2.0])) == pytest.approx(BREAST_HEIGHT, abs=1e-6)
    assert g.point(g.length)[2] == pytest.approx(g.z_ground + 20.0, abs=1e-9) and g.r[-1] == 0
    assert g.volume_m3() > st.volume_m3()
    # the same DBH and height give the same stem back
    same = regrow(st, ter, st.dbh_cm, st.height_m)
    assert np.allclose(same.s, st.s) and np.allclose(same.r, st.r)
    # a broken top: cut at 15 m, a flat top of the radius there
    b = regrow(st, ter, 33.0, 20.0, top_m=15.0)
    assert b.height_m == 15.0 and b.point(b.length)[2] == pytest.approx(b.z_ground + 15.0, abs=1e-9)
    assert b.r[-1] > 0.02 and b.volume_m3() < g.volume_m3()
    assert np.interp(b.s_bh, b.s, b.r) == pytest.approx(0.33 / 2, abs=1e-12)


def test_grow_stand_mortality_ingrowth_logs():
    opt = tls_options("tls-slope", OPTS)
    w = build_tls_world("tls-slope", SEED, 2, opt)
    before = {t.tree_id: t for t in w.stand.trees}
    n = len(before)
    dbh0 = [t.dbh_cm for t in w.stand.trees]
    g, rec = grow_stand(np.random.default_rng(1), w.terrain, w.stand, YEARS, 0.3, 1.0, w.r_all)
    assert [t.dbh_cm for t in w.stand.trees] == dbh0  # the first campaign's stand is not changed
    assert len(rec.dead) == round(0.3 * n) and len(rec.ingrowth) == n
    assert [t.tree_id for t in g.trees] == rec.survivors + rec.ingrowth
    # ingrowth: saplings first (they leave the list), then new positions >= 1 m from every stem
    sap_xy = {(s.x, s.y) for s in w.stand.saplings}
    ing = [t for t in g.trees if t.tree_id in rec.ingrowth]
    assert len(rec.from_saplings) == min(len(w.stand.saplings), n)
    assert all((t.x, t.y) in sap_xy for t in ing if t.tree_id in rec.from_saplings)
    assert not {(s.x, s.y) for s in g.saplings} & {(t.x, t.y) for t in ing}
    new = np.array([(t.x, t.y) for t in ing if t.tree_id not in rec.from_saplings])
    assert len(new) > 0
    others = np.array([(t.x, t.y) for t in g.trees if t.tree_id in rec.survivors or t.tree_id in rec.from_saplings]
                      + [(s.x, s.y) for s in g.saplings])
    dmin = np.hypot(*(new[:, None, :] - others[None, :, :]).transpose(2, 0, 1)).min()
    assert dmin >= 1.0
    assert np.all(np.hypot(*new.T) <= w.r_all)
    # fallen logs: appended after the old dead wood, 0.9 r_bh, at most 10 m, starting at the stump
    n_old = len(w.stand.deadwood)
    assert np.array_equal(g.deadwood[:n_old], w.stand.deadwood)
    logs = g.deadwood[n_old:]
    assert len(logs) == len(rec.logs) and 0.25 * len(rec.dead) <= len(logs) <= 0.75 * len(rec.dead)
    for row, tid in zip(logs, rec.logs):
        t = before[tid]
        assert row[6] == pytest.approx(0.9 * t.dbh_cm / 200)
        assert np.hypot(*(row[3:5] - row[:2])) == pytest.approx(min(t.height_m, 10.0))
        assert row[:2] == pytest.approx(t.base[:2])
    # shrubs redrawn: about a third of the trees with one near the stem
    near = sum(s.near_tree is not None for s in g.shrubs)
    assert 0.15 * len(g.trees) <= near <= 0.55 * len(g.trees)


def test_mortality_favours_small_trees():
    opt = tls_options("tls-slope", OPTS)
    w = build_tls_world("tls-slope", SEED, "synthetic", opt)  # DBH 30 ± 6 cm
    d = {t.tree_id: t.dbh_cm for t in w.stand.trees}
    dead, alive = [], []
    for s in range(8):
        _, rec = grow_stand(np.random.default_rng(100 + s), w.terrain, w.stand, 5.0, 0.3, 0.0, w.r_all,
                            branches=False)
        dead += [d[i] for i in rec.dead]
        alive += [d[i] for i in rec.survivors]
    assert np.mean(dead) < np.mean(alive) - 0.5


def test_later_date():
    assert later_date(datetime.date(2020, 6, 15), 10) == datetime.date(2030, 6, 15)
    assert later_date(datetime.date(2020, 2, 29), 1) == datetime.date(2021, 2, 28)
    assert later_date(datetime.date(2020, 2, 29), 4) == datetime.date(2024, 2, 29)
    assert later_date(datetime.date(2020, 1, 1), 0.5) == datetime.date(2020, 7, 2)


def test_bad_growth_options(tmp_path):
    with pytest.raises(StemmapError, match="years"):
        simulate("tls-flat", tmp_path, grow_years=0)
    with pytest.raises(StemmapError, match="mortality"):
        simulate("tls-flat", tmp_path, grow_years=5, mortality=0.95)
    with pytest.raises(StemmapError, match="not of mls-loop"):
        simulate("mls-loop", tmp_path, grow_years=5)
    with pytest.raises(StemmapError, match="grow_years"):
        simulate("tls-flat", tmp_path, ingrowth=0.2)
    with pytest.raises(StemmapError, match="YYYY-MM-DD"):
        simulate("tls-flat", tmp_path, date="15.06.2020")
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------- the command line

runner = CliRunner()


def _one_line_error(r, *needles):
    assert r.exit_code != 0, r.output
    text = r.output.strip()
    assert text.startswith("error:") and len(text.splitlines()) == 1, text
    for n in needles:
        assert n in text, text


def test_cli_grow_end_to_end(tmp_path):
    out = tmp_path / "o"
    r = runner.invoke(app, ["simulate", "tls-flat", "-o", str(out), "--grow", "3", "--stations", "1", "--step", "2",
                            "--seed", "1", "--plot", "1", "--date", "2021-05-01", "--mortality", "0.1",
                            "--ingrowth", "0.05", "--quiet"])
    assert r.exit_code == 0, r.output
    info = json.loads((out / "truth_growth.json").read_text())
    assert (info["date_1"], info["date_2"], info["years"]) == ("2021-05-01", "2024-05-01", 3.0)
    assert (info["mortality"], info["ingrowth"]) == (0.1, 0.05)
    assert abs(info["n_dead"] - 0.1 * info["n_trees_1"]) <= 0.5
    assert read_cloud(out / "campaign_2" / "station_01.laz").date == datetime.date(2024, 5, 1)
    assert (out / "campaign_1" / "truth_trees.csv").exists() and (out / "truth_growth.csv").exists()
    # plain simulate with --date dates its stations
    r = runner.invoke(app, ["simulate", "tls-flat", "-o", str(tmp_path / "p"), "--stations", "1", "--step", "2",
                            "--date", "2019-09-30", "--quiet"])
    assert r.exit_code == 0, r.output
    assert read_cloud(tmp_path / "p" / "station_01.laz").date == datetime.date(2019, 9, 30)


@pytest.mark.parametrize("args,needle", [
    (["tls-slope", "--grow", "0"], "--grow"),
    (["tls-slope", "--grow", "-2"], "--grow"),
    (["tls-slope", "--grow", "51"], "at most 50"),
    (["tls-slope", "--grow", "5", "--date", "2020-13-01"], "--date"),
    (["tls-slope", "--date", "June 2020"], "YYYY-MM-DD"),
    (["mls-loop", "--grow", "5"], "not of mls-loop"),
    (["tls-slope", "--grow", "5", "--mortality", "1.5"], "--mortality"),
    (["tls-slope", "--ingrowth", "0.2"], "--grow"),
])
def test_cli_bad_growth_options_one_line(tmp_path, args, needle):
    out = tmp_path / "o"
    r = runner.invoke(app, ["simulate", *args[:1], "-o", str(out), *args[1:], "--quiet"])
    _one_line_error(r, needle)
    assert not out.exists() or not any(out.iterdir())
