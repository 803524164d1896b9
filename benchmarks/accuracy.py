"""Accuracy of the whole multi-station path on simulated tls-slope plots (the issue's protocol).

For every seed: simulate a 30° slope plot (5 stations, field plot chosen by the seed), run
`stemmap inventory` on the raw stations (registration included), evaluate against the truth
for trees with DBH ≥ 10 cm within 15 m of a station, and compare the station poses with the
true ones.

    python benchmarks/accuracy.py [--seeds 1 2 3] [--workdir /tmp/stemmap-bench/accuracy]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from stemmap.config import Config
from stemmap.evaluate import pose_errors, run_evaluate_command
from stemmap.pipeline import inventory
from stemmap.sim import load_truth, simulate


def run_seed(seed: int, work: Path) -> dict:
    scans = work / f"seed{seed}" / "scans"
    if not (scans / "truth_stations.csv").exists():
        simulate("tls-slope", scans, seed=seed)
    stations = sorted(scans.glob("station_??.laz"))
    t0 = time.perf_counter()
    res = inventory(stations, work / f"seed{seed}" / "inventory", Config(), force=True, quiet=True)
    wall = time.perf_counter() - t0
    ev = run_evaluate_command(work / f"seed{seed}" / "inventory" / "trees.csv", scans / "truth_trees.csv",
                              work / f"seed{seed}" / "evaluation", stations=scans / "truth_stations.csv",
                              max_distance_m=15.0, min_dbh_cm=10.0, force=True)
    s = ev["summary"]
    poses = [np.array([[r[f"m{i}{j}"] for j in range(4)] for i in range(4)], float) for r in res.summary["stations"]]
    dt, dyaw = pose_errors(poses, load_truth(scans).matrices)
    return {"seed": seed, "n_reference": s["n_reference"], "n_matched": s["n_matched"],
            "detection": s["detection_rate"], "commission": s["commission_rate"],
            "dbh_rmse_cm": s["dbh_rmse_cm"], "dbh_bias_cm": s["dbh_bias_cm"],
            "crown_base_rmse_m": s.get("crown_base_rmse_m"), "height_top_visible_rmse_m": s.get("height_top_visible_rmse_m"),
            "max_station_translation_cm": float(dt.max() * 100), "max_station_heading_deg": float(dyaw.max()),
            "station_translation_cm": (dt * 100).round(3).tolist(), "station_heading_deg": dyaw.round(4).tolist(),
            "inventory_wall_s": wall, "timings_s": res.summary["run"]["timings_s"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--workdir", default="/tmp/stemmap-bench/accuracy")
    a = ap.parse_args()
    work = Path(a.workdir)
    rows = [run_seed(s, work) for s in a.seeds]
    print("| seed | detection | commission | DBH RMSE cm | DBH bias cm | crown base RMSE m | height RMSE (top visible) m "
          "| max station error cm | max heading error ° | inventory wall s |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['seed']} | {r['n_matched']}/{r['n_reference']} ({r['detection']:.1%}) | {r['commission']:.1%} "
              f"| {r['dbh_rmse_cm']:.2f} | {r['dbh_bias_cm']:+.2f} | {r['crown_base_rmse_m']:.2f} "
              f"| {r['height_top_visible_rmse_m']:.2f} | {r['max_station_translation_cm']:.2f} "
              f"| {r['max_station_heading_deg']:.3f} | {r['inventory_wall_s']:.1f} |")
    (work / "accuracy.json").write_text(json.dumps(rows, indent=2))
    print(f"\nper-station errors and timings: {work / 'accuracy.json'}")


if __name__ == "__main__":
    main()
