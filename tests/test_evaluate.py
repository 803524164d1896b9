"""stemmap.evaluate: reading tallies, optimal matching, alignment and the error figures."""
from __future__ import annotations

import csv
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stemmap.errors import InputError, StemmapError
from stemmap.evaluate import (TreeSet, evaluate, match_trees, read_reference, read_trees,
                              write_evaluation)
from stemmap.geometry.rigid import apply, se2
from stemmap.inventory import Tree, write_trees_csv

FIELD = Path("/work/shared/data/field_plots_pinus.csv")
if not FIELD.exists():  # CI keeps a copy of shared/ beside the clone
    FIELD = Path(__file__).resolve().parents[2] / "shared" / "data" / "field_plots_pinus.csv"


def stand(n=30, seed=0):
    """Reference trees on a jittered 2.5 m grid (no two closer than ~1.5 m)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(6), np.arange(6)), -1).reshape(-1, 2)[:n] * 2.5
    xy = g + rng.uniform(-0.4, 0.4, g.shape)
    dbh = rng.uniform(12, 45, n)
    h = 8 + 0.4 * dbh
    return TreeSet([f"r{k}" for k in range(n)], xy, dbh, h, 0.4 * h, np.full(n, np.nan), source="synthetic")


def trees_like(ref: TreeSet, ddbh=0.0, dxy=(0.0, 0.0), dh=0.0) -> list[Tree]:
    return [Tree(k + 1, float(x + dxy[0]), float(y + dxy[1]), 0.0, float(d + ddbh), height_m=float(h + dh),
                 n_points=100, fit_rmse_cm=0.4) for k, ((x, y), d, h) in enumerate(zip(ref.xy, ref.dbh_cm, ref.height_m))]


def write_csv(path: Path, header, rows, delim=","):
    with open(path, "w", newline="") as f:
        w = csv.writer(f, delimiter=delim)
        w.writerow(header)
        w.writerows(rows)
    return path


# --------------------------------------------------------------------------- scores
def test_dbh_shift_gives_bias_and_rmse_of_one_cm():
    ref = stand()
    ev = evaluate(trees_like(ref, ddbh=1.0), ref)
    assert (ev.n_reference, ev.n_detected, ev.n_matched) == (30, 30, 30)
    assert ev.detection_rate == 1.0 and ev.commission_rate == 0.0
    assert ev.dbh.bias == pytest.approx(1.0, abs=1e-9)
    assert ev.dbh.rmse == pytest.approx(1.0, abs=1e-9)
    assert ev.dbh.mae == pytest.approx(1.0, abs=1e-9)
    assert ev.dbh.rel_bias_pct == pytest.approx(np.mean(100.0 / ref.dbh_cm), rel=1e-9)
    assert ev.position_rmse_m == pytest.approx(0.0, abs=1e-12)
    assert ev.height.n == 30 and ev.height.rmse == pytest.approx(0.0, abs=1e-12)


def test_position_and_height_errors():
    ref = stand()
    ev = evaluate(trees_like(ref, dxy=(0.03, -0.04), dh=-0.5), ref)
    assert ev.position_rmse_m == pytest.approx(0.05, abs=1e-9)
    assert ev.position_bias_m == pytest.approx((0.03, -0.04), abs=1e-9)
    assert ev.height.bias == pytest.approx(-0.5, abs=1e-9)
    assert ev.height.rmse == pytest.approx(0.5, abs=1e-9)


def test_dropped_tree_lowers_detection():
    ref = stand()
    trees = trees_like(ref)
    del trees[7]
    ev = evaluate(trees, ref)
    assert ev.n_matched == 29
    assert ev.detection_rate == pytest.approx(29 / 30)
    assert ev.omission_rate == pytest.approx(1 / 30)
    assert ev.to_dict()["omitted_ref_ids"] == ["r7"]
    assert ev.commission_rate == 0.0


def test_false_tree_is_a_commission():
    ref = stand()
    trees = trees_like(ref) + [Tree(99, 40.0, 40.0, 0.0, 20.0)]
    ev = evaluate(trees, ref)
    assert ev.n_detected == 31 and ev.n_matched == 30
    assert ev.commission_rate == pytest.approx(1 / 31)
    assert ev.to_dict()["commission_tree_ids"] == ["99"]


def test_ambiguous_neighbours_are_matched_optimally():
    # Detection a is closest to ref 1, but b can only pair with ref 1: greedy nearest-first
    # pairing (a-1) leaves b and ref 2 unmatched; the optimal assignment pairs b-1 and a-2.
    ref = TreeSet(["1", "2"], np.array([[0.0, 0.0], [0.4, 0.0]]), np.array([30.0, 30.0]),
                  np.full(2, np.nan), np.full(2, np.nan), np.full(2, np.nan))
    trees = [Tree(1, 0.15, 0.0, 0.0, 30.0), Tree(2, -0.4, 0.0, 0.0, 30.0)]
    ev = evaluate(trees, ref, gate_m=0.5)
    assert ev.n_matched == 2
    pairs = {(r["tree_id"], r["ref_id"]) for r in ev.matched}
    assert pairs == {("1", "2"), ("2", "1")}


def test_dbh_breaks_a_distance_tie():
    ref_xy = np.array([[0.0, 0.0], [0.6, 0.0]])
    det_xy = np.array([[0.3, 0.0], [0.3, 0.01]])
    i, j, _ = match_trees(det_xy, ref_xy, np.array([39.0, 21.0]), np.array([20.0, 40.0]), gate_m=0.5)
    assert dict(zip(i.tolist(), j.tolist())) == {0: 1, 1: 0}


def test_gate_limits_pairs():
    ref = TreeSet(["a"], np.array([[0.0, 0.0]]), np.array([30.0]), *(np.full(1, np.nan),) * 3)
    trees = [Tree(1, 0.6, 0.0, 0.0, 30.0)]
    assert evaluate(trees, ref, gate_m=0.5).n_matched == 0
    ev = evaluate(trees, ref, gate_m=0.7)
    assert ev.n_matched == 1 and ev.matched[0]["distance_m"] == pytest.approx(0.6)


def brute_force(det, ref, gate, w, ddbh):
    """Best (most pairs, then least cost) matching by enumeration."""
    best = (0, 0.0)
    nd, nr = len(det), len(ref)
    d = np.linalg.norm(det[:, None] - ref[None], axis=2)
    cost = d + w * ddbh
    for k in range(min(nd, nr), 0, -1):
        found = None
        for rows in itertools.combinations(range(nd), k):
            for cols in itertools.permutations(range(nr), k):
                if all(d[r, c] <= gate for r, c in zip(rows, cols)):
                    c_ = sum(cost[r, c] for r, c in zip(rows, cols))
                    found = c_ if found is None else min(found, c_)
        if found is not None:
            return (k, found)
    return best


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 5), st.integers(1, 5))
def test_matching_is_optimal_against_brute_force(seed, nd, nr):
    rng = np.random.default_rng(seed)
    det, ref = rng.uniform(0, 1.2, (nd, 2)), rng.uniform(0, 1.2, (nr, 2))
    dd, rd = rng.uniform(10, 40, nd), rng.uniform(10, 40, nr)
    i, j, dist = match_trees(det, ref, dd, rd, gate_m=0.5, dbh_weight_m_per_cm=0.01)
    assert len(set(i)) == len(i) and len(set(j)) == len(j)
    assert np.all(dist <= 0.5)
    k, cost = brute_force(det, ref, 0.5, 0.01, np.abs(dd[:, None] - rd[None]))
    assert len(i) == k
    assert float(np.sum(dist + 0.01 * np.abs(dd[i] - rd[j]))) == pytest.approx(cost, abs=1e-9)


def test_min_dbh_and_region_filters(tmp_path):
    ref = stand()
    xy = np.vstack([ref.xy, [[6.0, 6.0], [30.0, 0.0]]])  # a 5 cm tree, a tree 30 m away
    dbh = np.concatenate([ref.dbh_cm, [5.0, 30.0]])
    nan = np.full(len(xy), np.nan)
    ref2 = TreeSet(ref.ids + ["small", "far"], xy, dbh, nan, nan, nan)
    trees = trees_like(ref) + [Tree(50, 6.02, 6.0, 0.0, 7.5)]  # the small tree measured as 7.5 cm
    stations = write_csv(tmp_path / "stations.csv", ["station", "file", "x", "y", "z"],
                         [[1, "s1.laz", 0.0, 0.0, 0.0], [2, "s2.laz", 12.0, 12.0, 0.0]])
    ev = evaluate(trees, ref2, min_dbh_cm=7.0, stations=stations, max_distance_m=15.0)
    assert ev.n_reference == 30  # small excluded by DBH, far by distance
    assert ev.n_matched == 30 and ev.detection_rate == 1.0
    # the 7.5 cm detection of the 5 cm reference tree is neither a commission nor scored
    assert ev.commission_rate == 0.0
    assert [r["tree_id"] for r in ev.rows if r["status"] == "excluded"] == ["50"]
    ev = evaluate(trees, ref2, min_dbh_cm=7.0)
    assert ev.n_reference == 31 and ev.n_matched == 30  # now the far tree is an omission


def test_top_visible_heights_from_truth_csv(tmp_path):
    ref = stand(20)
    header = ["tree_id", "x", "y", "z_ground", "dbh_cm", "height_m", "crown_base_m", "volume_m3", "lean_deg", "top_visible"]
    vis = np.arange(20) % 2 == 0
    rows = [[k + 1, x, y, 0.0, d, h, 0.4 * h, 0.5, 1.0, int(v)]
            for k, ((x, y), d, h, v) in enumerate(zip(ref.xy, ref.dbh_cm, ref.height_m, vis))]
    path = write_csv(tmp_path / "truth_trees.csv", header, rows)
    truth = read_reference(path)
    assert truth.top_visible.tolist() == vis.tolist()
    trees = trees_like(ref, dh=0.5)
    for t, v in zip(trees, vis):
        if not v:
            t.height_m -= 3.5  # occluded tops measured 3 m low
        t.crown_base_m = 0.4 * t.height_m
    ev = evaluate(trees, path)
    assert ev.height_top_visible.n == 10
    assert ev.height_top_visible.bias == pytest.approx(0.5, abs=1e-9)
    assert ev.height.bias == pytest.approx(-1.25, abs=1e-9)
    assert ev.height.rmse == pytest.approx(math.sqrt((0.25 + 9) / 2), abs=1e-9)
    assert ev.crown_base.n == 20
    d = ev.to_dict()
    assert d["height_top_visible_bias_m"] == pytest.approx(0.5)


# --------------------------------------------------------------------------- reading
def test_field_tally_plot_selector():
    ref = read_reference(FIELD, plot=3)
    assert len(ref) == 46
    with open(FIELD) as f:
        first = next(r for r in csv.DictReader(f) if r["plot"] == "3")
    assert ref.ids[0] == first["tree"]
    assert ref.xy[0] == pytest.approx([float(first["x_m"]), float(first["y_m"])])
    assert ref.dbh_cm[0] == pytest.approx(float(first["dbh_cm"]))
    assert len(read_reference(FIELD, plot="7")) == 35
    with pytest.raises(InputError, match="8 plots"):
        read_reference(FIELD)
    with pytest.raises(InputError, match="no plot 9"):
        read_reference(FIELD, plot=9)


def test_field_tally_self_evaluation_is_perfect():
    ref = read_reference(FIELD, plot=1)
    trees = trees_like(ref)
    ev = evaluate(trees, FIELD, plot=1, min_dbh_cm=10.0, max_distance_m=15.0)
    inside = (ref.dbh_cm >= 10) & (np.linalg.norm(ref.xy, axis=1) <= 15)
    assert ev.n_reference == int(inside.sum()) and ev.detection_rate == 1.0
    assert ev.dbh.rmse == 0.0


def test_generic_csv_with_semicolons_and_decimal_commas(tmp_path):
    p = tmp_path / "tally.csv"
    p.write_text("ID;X;Y;DBH\n1;0,5;1,5;23,4\n2;3;4;31\n")
    ref = read_reference(p)
    assert ref.ids == ["1", "2"]
    assert ref.xy[0] == pytest.approx([0.5, 1.5]) and ref.dbh_cm[0] == pytest.approx(23.4)
    assert np.isnan(ref.height_m).all()


def test_reading_errors(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(InputError, match="empty file"):
        read_reference(empty)
    head = write_csv(tmp_path / "head.csv", ["tree_id", "x", "y", "dbh_cm"], [])
    with pytest.raises(InputError, match="no trees"):
        read_reference(head)
    nodbh = write_csv(tmp_path / "nodbh.csv", ["tree_id", "x", "y", "height_m"], [[1, 0, 0, 12]])
    with pytest.raises(InputError, match=r"missing column\(s\): dbh_cm") as e:
        read_reference(nodbh)
    assert "\n" not in str(e.value) and str(nodbh) in str(e.value)
    noxy = write_csv(tmp_path / "noxy.csv", ["id", "dbh_cm"], [[1, 20]])
    with pytest.raises(InputError, match=r"x_m \(or x\), y_m \(or y\)"):
        read_reference(noxy)
    bad = write_csv(tmp_path / "bad.csv", ["tree_id", "x", "y", "dbh_cm"], [[1, 0, 0, 20], [2, 1, 1, "thick"]])
    with pytest.raises(InputError, match=r"line 3, column dbh_cm: 'thick' is not a number"):
        read_reference(bad)
    with pytest.raises(InputError, match="file not found"):
        read_reference(tmp_path / "nope.csv")
    badtrees = write_csv(tmp_path / "trees.csv", ["tree_id", "x", "y"], [[1, 0, 0]])
    with pytest.raises(InputError, match="dbh_cm"):
        read_trees(badtrees)


def test_trees_csv_path_round_trip(tmp_path):
    ref = stand()
    path = tmp_path / "trees.csv"
    write_trees_csv(path, trees_like(ref, ddbh=-0.5))
    ev = evaluate(path, ref)
    assert ev.n_matched == 30 and ev.dbh.bias == pytest.approx(-0.5, abs=1e-3)
    assert ev.matched[0]["n_points"] == 100 and ev.matched[0]["fit_rmse_cm"] == pytest.approx(0.4)


# --------------------------------------------------------------------------- alignment
def test_rigid_alignment_recovers_a_frame_change():
    ref = read_reference(FIELD, plot=4)
    T = se2(np.radians(4.0), 0.9, -0.6)  # stem map frame → reference frame
    xy = apply(np.linalg.inv(T), ref.xy)
    trees = [Tree(k + 1, float(x), float(y), 0.0, float(d)) for k, ((x, y), d) in enumerate(zip(xy, ref.dbh_cm))]
    assert evaluate(trees, ref).detection_rate < 0.2
    ev = evaluate(trees, ref, align=True)
    assert ev.detection_rate == 1.0
    a = ev.alignment.to_dict()
    assert a["yaw_deg"] == pytest.approx(4.0, abs=1e-6)
    assert (a["tx_m"], a["ty_m"]) == pytest.approx((0.9, -0.6), abs=1e-6)
    assert ev.position_rmse_m < 1e-6


def test_alignment_failure_is_a_clear_error():
    ref = stand()
    trees = [Tree(1, 100.0, 100.0, 0.0, 20.0), Tree(2, 105.0, 100.0, 0.0, 20.0)]
    with pytest.raises(StemmapError, match="alignment failed"):
        evaluate(trees, ref, align=True)


# --------------------------------------------------------------------------- outputs
def test_write_evaluation_outputs(tmp_path):
    ref = stand()
    trees = trees_like(ref, ddbh=1.0)[:-1] + [Tree(99, 40.0, 40.0, 0.0, 20.0)]
    ev = evaluate(trees, ref)
    paths = write_evaluation(tmp_path, ev)
    assert sorted(p.name for p in paths) == ["dbh_errors.png", "dbh_scatter.png", "evaluation.json", "evaluation_trees.csv"]
    d = json.loads((tmp_path / "evaluation.json").read_text())
    assert d["n_reference"] == 30 and d["n_matched"] == 29 and d["n_commission"] == 1
    assert d["dbh_bias_cm"] == pytest.approx(1.0) and d["dbh_rmse_cm"] == pytest.approx(1.0)
    assert d["volume_bias_m3"] is None  # NaN written as null
    with open(tmp_path / "evaluation_trees.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows].count("matched") == 29
    assert [r["status"] for r in rows].count("omission") == 1
    assert [r["status"] for r in rows].count("commission") == 1
    m = next(r for r in rows if r["status"] == "matched")
    assert float(m["error_cm"]) == pytest.approx(1.0) and m["n_points"] == "100"
    for name in ("dbh_scatter.png", "dbh_errors.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*part*"))


def test_write_evaluation_into_output_dir(tmp_path):
    from stemmap.io.atomic import OutputDir
    ref = stand()
    with OutputDir(tmp_path / "out") as out:
        write_evaluation(out, evaluate(trees_like(ref), ref))
    assert (tmp_path / "out" / "evaluation.json").is_file()


def test_no_detections_is_scored_not_crashed():
    ref = stand()
    ev = evaluate([], ref)
    assert ev.n_matched == 0 and ev.detection_rate == 0.0 and math.isnan(ev.commission_rate)
    assert ev.to_dict()["commission_rate"] is None


def test_import_is_cheap():
    code = "import sys, stemmap.evaluate; print(any(m in sys.modules for m in ('plotly', 'matplotlib')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_offset_is_added_to_tree_records():
    ref = stand()
    off = np.array([500_000.0, 4_000_000.0, 300.0])
    trees = trees_like(ref, dxy=(-off[0], -off[1]))  # held relative to a cloud origin
    assert evaluate(trees, ref).n_matched == 0
    ev = evaluate(trees, ref, offset=off)
    assert ev.n_matched == 30 and ev.position_rmse_m < 1e-6


def test_evaluate_command_writes_a_folder(tmp_path):
    from stemmap.evaluate import run_evaluate_command
    ref = stand()
    write_trees_csv(tmp_path / "trees.csv", trees_like(ref, ddbh=0.5)[1:])
    write_csv(tmp_path / "tally.csv", ["plot", "tree", "x_m", "y_m", "dbh_cm"],
              [[1, k, x, y, d] for k, ((x, y), d) in enumerate(zip(ref.xy, ref.dbh_cm))]
              + [[2, 0, 0.0, 0.0, 30.0]])
    res = run_evaluate_command(tmp_path / "trees.csv", tmp_path / "tally.csv", tmp_path / "ev", plot=1)
    names = sorted(p.name for p in res["written"])
    assert names == ["dbh_errors.png", "dbh_scatter.png", "evaluation.json", "evaluation_trees.csv", "report.html"]
    assert res["summary"]["detection_rate"] == pytest.approx(29 / 30)
    assert res["summary"]["dbh_bias_cm"] == pytest.approx(0.5, abs=1e-3)
    assert "Evaluation against the reference" in (tmp_path / "ev" / "report.html").read_text()
    with pytest.raises(StemmapError, match="not empty"):
        run_evaluate_command(tmp_path / "trees.csv", tmp_path / "tally.csv", tmp_path / "ev", plot=1)


@pytest.mark.parametrize("plot,yaw,shift", [(5, 137.0, (6.0, -3.5)), (8, -64.0, (-2.0, 9.0))])
def test_global_alignment_finds_an_unknown_heading(plot, yaw, shift):
    ref = read_reference(FIELD, plot=plot)
    rng = np.random.default_rng(plot)
    T = se2(np.radians(yaw), *shift)
    keep = rng.random(len(ref)) > 0.15  # 15 % of the tally not detected
    xy = apply(np.linalg.inv(T), ref.xy[keep]) + rng.normal(0, 0.03, (keep.sum(), 2))
    trees = [Tree(k + 1, float(x), float(y), 0.0, float(d + rng.normal(0, 1)))
             for k, ((x, y), d) in enumerate(zip(xy, ref.dbh_cm[keep]))]
    trees.append(Tree(999, 1.0, 1.0, 0.0, 15.0))
    try:  # from the identity the ICP cannot find such a turn: it fails or says it is doubtful
        bad = evaluate(trees, ref, align=True)
        assert any("alignment paired only" in w for w in bad.warnings)
    except StemmapError as exc:
        assert "alignment failed" in str(exc)
    ev = evaluate(trees, ref, align=True, align_rotation_deg=180.0)
    a = ev.alignment.to_dict()
    assert a["yaw_deg"] == pytest.approx(yaw, abs=0.3)
    assert (a["tx_m"], a["ty_m"]) == pytest.approx(shift, abs=0.1)
    assert ev.n_matched == int(keep.sum()) and ev.position_rmse_m < 0.06
