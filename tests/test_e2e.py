"""End-to-end: simulated slope plots through the CLI, and the real scan.

The realistic-density runs are slow (about a minute each) and marked so; CI runs them all.
"""
import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.evaluate import pose_errors, read_station_poses
from stemmap.sim import simulate
from conftest import REAL_LAZ

runner = CliRunner()


def cli(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r


def read_csv(p):
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


def station_errors(stations_csv, truth_csv):
    """Translation (m) and heading (deg) error of every station against the truth matrices."""
    return pose_errors(read_station_poses(stations_csv), read_station_poses(truth_csv))


def test_two_stations_sharing_only_five_trees(tmp_path):
    sim = tmp_path / "sim"
    simulate("tls-flat", sim, seed=0, plot=1, station_xy=[(-4, 0), (4, 0)], max_range_m=10, angular_step_deg=0.5)
    from stemmap.sim import shared_trees
    assert len(shared_trees(sim, "station_01", "station_02", min_points_bh=10)) == 5
    cli("register", sim / "station_01.laz", sim / "station_02.laz", "-o", tmp_path / "reg", "--quiet")
    dt, dyaw = station_errors(tmp_path / "reg" / "stations.csv", sim / "truth_stations.csv")
    assert dt.max() < 0.03 and dyaw.max() < 0.1


def test_stations_without_common_trees_fail_clearly(tmp_path):
    sim = tmp_path / "sim"
    simulate("tls-flat", sim, seed=0, plot=1, station_xy=[(-12, 0), (12, 0)], max_range_m=8, angular_step_deg=0.5)
    r = runner.invoke(app, ["register", str(sim / "station_01.laz"), str(sim / "station_02.laz"), "-o", str(tmp_path / "reg"), "--quiet"])
    assert r.exit_code != 0 and r.output.startswith("error:") and "station_02" in r.output
    assert not (tmp_path / "reg").exists()


@pytest.mark.slow
@pytest.mark.parametrize("seed,plot", [(1, None)])
def test_slope_plot_inventory_meets_targets(tmp_path, seed, plot):
    sim = tmp_path / "sim"
    simulate("tls-slope", sim, seed=seed, plot=plot)
    out = tmp_path / "inv"
    stations = sorted(sim.glob("station_??.laz"))
    cli("inventory", *stations, "-o", out, "--quiet")
    dt, dyaw = station_errors(out / "stations.csv", sim / "truth_stations.csv")
    assert dt.max() <= 0.01 and dyaw.max() <= 0.05
    cli("evaluate", out / "trees.csv", "--reference", sim / "truth_trees.csv", "-o", tmp_path / "ev",
        "--stations", sim / "truth_stations.csv", "--max-distance", 15, "--min-dbh", 10)
    ev = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    s = ev.get("summary", ev)
    assert s["detection_rate"] >= 0.98
    assert s["commission_rate"] <= 0.02
    # the target; measured 0.95 cm (bias −0.14) on this seed (benchmarks/RESULTS.md)
    assert s["dbh_rmse_cm"] <= 1.0 and abs(s["dbh_bias_cm"]) <= 0.3
    assert s["crown_base_rmse_m"] <= 0.3  # measured 0.10
    assert s["height_top_visible_rmse_m"] <= 1.0
    for f in ("trees.csv", "summary.json", "cloud.laz", "report.html", "stations.csv"):
        assert (out / f).exists()
    import laspy

    las = laspy.read(out / "cloud.laz")  # every point keeps its station and intensity
    assert set(np.unique(las.point_source_id)) == set(range(1, len(stations) + 1))
    assert np.asarray(las.intensity).any() and np.asarray(las.tree_id).max() > 0


@pytest.mark.slow
def test_real_scan_finds_its_stems(tmp_path):
    out = tmp_path / "pine"
    cli("inventory", REAL_LAZ, "-o", out, "--quiet")
    trees = read_csv(out / "trees.csv")
    dbh = np.array([float(t["dbh_cm"]) for t in trees])
    h = np.array([float(t["height_m"]) for t in trees if t["height_m"]])
    # the 16 stems counted by eye in the 1.0–1.6 m slice (plantation rows at x ≈ 0.4, 3.5, 6.3,
    # 8.0 and 9.3 m); shrubs at (1.2, 9.7) and (6.3, 2.9) and a branch at (6.4, 8.0) are not stems
    counted = np.array([[0.40, -0.04], [6.21, 1.02], [9.41, 1.24], [3.45, 1.51], [0.28, 2.04], [9.36, 3.40],
                        [3.39, 3.54], [0.42, 3.99], [8.04, 4.62], [6.43, 4.71], [9.28, 5.42], [3.44, 5.72],
                        [0.49, 6.13], [9.26, 7.52], [3.51, 7.69], [0.41, 8.24]])
    xy = np.array([[float(t["x"]), float(t["y"])] for t in trees])
    d = np.hypot(*(xy[:, None, :] - counted[None]).transpose(2, 0, 1)).min(axis=0)
    assert np.all(d < 0.10), d
    assert len(trees) == len(counted)
    assert np.all((dbh > 7) & (dbh < 35))
    assert len(h) == len(trees) and np.all((h > 14) & (h < 21))
