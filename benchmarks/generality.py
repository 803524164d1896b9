"""Generality: every workflow on randomised draws of the simulator, worst draw beside the median.

    python benchmarks/generality.py [--workflows machine tls handheld-map handheld-raw]
                                    [--draws 10] [--first-seed 100] [--work /tmp/generality]

Each draw is ``stemmap simulate SCENARIO --randomize --seed S`` (sensor beam, spacing, noise,
dropouts, mounts, clocks, GNSS quality, undergrowth, slope, lean drawn per run by
``stemmap.sim.randomize``; the draw is in truth_draw.json), then the workflow as a user runs it
with default settings (the CLI in a subprocess), scored against the truth:

- ``machine``: atv-2d → ``stemmap slam2d log.bag`` → ``stemmap.slam2d.metrics.evaluate_run``
  (path RMSE after a rigid 2D alignment, absolute RMSE ÷ raw DGPS RMSE, the real-time path's
  largest jump, trees found among those within 15 m, false trees, position RMSE, diameter RMSE
  and bias at the laser's height, × real time);
- ``tls``: tls-slope → ``stemmap inventory station_*.laz`` → ``stemmap.evaluate`` (DBH ≥ 10 cm
  within 15 m of a station: detection, commission, DBH RMSE / bias, registration error);
- ``handheld-map``: mls-loop → ``stemmap inventory map.laz --plot-centre --plot-radius`` (the
  simulator's SLAM-quality map) → DBH ≥ 10 cm in the plot;
- ``handheld-raw``: the same walk's log.bag → ``stemmap odometry --inventory`` → ATE (best-fit
  SE3 against truth_trajectory.tum), the trees moved into the truth's frame by that fit → DBH.

Writes ``benchmarks/results/generality_latest.json`` and ``.md`` (per draw and per target:
median and worst).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
STEMMAP = [sys.executable, "-m", "stemmap.cli"]
SCENARIO = {"machine": "atv-2d", "tls": "tls-slope", "handheld-map": "mls-loop", "handheld-raw": "mls-loop"}

# target: (key in the scores, "max" | "min" | "abs", limit) — "abs": |value| ≤ limit
TARGETS = {
    "machine": [("relative_rmse_m", "max", 0.15), ("abs_over_dgps", "max", 0.5), ("max_jump_m", "max", 0.2),
                ("found_near_pct", "min", 95.0), ("false_pct", "max", 3.0), ("position_rmse_m", "max", 0.10),
                ("diameter_rmse_cm", "max", 2.0), ("diameter_bias_cm", "abs", 0.3), ("real_time_factor", "min", 10.0)],
    "tls": [("detection_pct", "min", 98.0), ("commission_pct", "max", 2.0), ("dbh_rmse_cm", "max", 1.0),
            ("dbh_bias_cm", "abs", 0.3), ("registration_mm", "max", 10.0), ("registration_deg", "max", 0.05)],
    "handheld-map": [("detection_pct", "min", 98.0), ("dbh_rmse_cm", "max", 0.7), ("dbh_mae_cm", "max", 0.45),
                     ("dbh_bias_cm", "abs", 0.3)],
    "handheld-raw": [("ate_cm", "max", 5.0), ("detection_pct", "min", 98.0), ("dbh_rmse_cm", "max", 1.0),
                     ("dbh_bias_cm", "abs", 0.3)],
}


def cli(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(STEMMAP + args, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def simulate(workflow: str, seed: int, work: Path, extra: list[str]) -> Path:
    scen = SCENARIO[workflow]
    d = work / f"{scen}_{seed}"
    if not (d / "truth_draw.json").exists():
        cli(["simulate", scen, "-o", str(d), "--seed", str(seed), "--randomize", "--force", "-q"] + extra)
    return d


def machine(sim: Path, out: Path) -> dict:
    from stemmap.slam2d.metrics import evaluate_run
    cli(["slam2d", str(sim / "log.bag"), "-o", str(out), "--force", "-q"])
    r = evaluate_run(out, sim)
    s = json.loads((out / "summary.json").read_text())
    tr, te = r["trajectory"], r["trees"]
    return {"relative_rmse_m": tr["relative_rmse_m"], "max_jump_m": tr["max_jump_m"],
            "absolute_rmse_m": tr.get("absolute_rmse_m"), "raw_dgps_rmse_m": tr.get("raw_dgps_rmse_m"),
            "abs_over_dgps": (tr["absolute_rmse_m"] / tr["raw_dgps_rmse_m"]
                              if tr.get("absolute_rmse_m") is not None and tr.get("raw_dgps_rmse_m") else None),
            "found_near_pct": te.get("found_near_pct"), "false_pct": te.get("false_pct"),
            "position_rmse_m": te.get("position_rmse_m"), "diameter_rmse_cm": te.get("diameter_rmse_cm"),
            "diameter_bias_cm": te.get("diameter_bias_cm"), "real_time_factor": s["drive"]["real_time_factor"],
            "beam": s.get("beam") or s["map"].get("beam"), "frames": s.get("frames"),
            "gnss": s.get("gnss")}


def tls(sim: Path, out: Path) -> dict:
    from stemmap.evaluate import pose_errors, run_evaluate_command
    from stemmap.sim import load_truth
    stations = sorted(sim.glob("station_??.laz"))
    cli(["inventory", *map(str, stations), "-o", str(out / "inventory"), "--force", "-q"])
    ev = run_evaluate_command(out / "inventory" / "trees.csv", sim / "truth_trees.csv", out / "evaluation",
                              stations=sim / "truth_stations.csv", max_distance_m=15.0, min_dbh_cm=10.0, force=True)
    s = ev["summary"]
    summ = json.loads((out / "inventory" / "summary.json").read_text())
    poses = [np.array([[r[f"m{i}{j}"] for j in range(4)] for i in range(4)], float) for r in summ["stations"]]
    dt, dyaw = pose_errors(poses, load_truth(sim).matrices)
    return {"detection_pct": 100 * s["detection_rate"], "commission_pct": 100 * s["commission_rate"],
            "dbh_rmse_cm": s.get("dbh_rmse_cm"), "dbh_bias_cm": s.get("dbh_bias_cm"),
            "registration_mm": 1000 * float(np.max(dt[1:])) if len(dt) > 1 else 0.0,
            "registration_deg": float(np.max(np.abs(dyaw[1:]))) if len(dyaw) > 1 else 0.0}


def _accuracy(trees: list[dict], sim: Path) -> dict:
    from mls import inventory_accuracy
    truth = json.loads((sim / "truth.json").read_text())
    a = inventory_accuracy(trees, sim, truth["plot_centre_xy"], float(truth["plot_radius_m"]))
    return {"detection_pct": 100 * a["detection_rate"] if a["detection_rate"] is not None else None,
            "commission": a["n_commission"], "dbh_rmse_cm": a["dbh_rmse_cm"], "dbh_mae_cm": a["dbh_mae_cm"],
            "dbh_bias_cm": a["dbh_bias_cm"], "n_matched": a["n_matched"], "n_reference": a["n_reference"]}


def handheld_map(sim: Path, out: Path) -> dict:
    from stemmap.inventory import read_trees_csv
    truth = json.loads((sim / "truth.json").read_text())
    (cx, cy), r = truth["plot_centre_xy"], float(truth["plot_radius_m"])
    cli(["inventory", str(sim / "map.laz"), "-o", str(out), "--force", "-q",
         "--plot-centre", f"{cx!r},{cy!r}", "--plot-radius", repr(r)])
    return _accuracy(read_trees_csv(out / "trees.csv"), sim)


def handheld_raw(sim: Path, out: Path) -> dict:
    from mls import trajectory_errors

    from stemmap.geometry.rigid import kabsch
    from stemmap.inventory import read_trees_csv
    from stemmap.odometry.poses import interpolate, read_tum
    cli(["odometry", str(sim / "log.bag"), "-o", str(out), "--inventory", "--force", "-q"])
    e = trajectory_errors(out / "trajectory.tum", sim / "truth_trajectory.tum")
    t, P = read_tum(out / "trajectory.tum")
    rt, R = read_tum(sim / "truth_trajectory.tum")
    T = kabsch(P[:, :3, 3], interpolate(rt, R, t)[:, :3, 3])
    trees = read_trees_csv(next(out.rglob("trees.csv")))
    for tr in trees:  # into the truth's frame by the trajectory's fit
        p = T[:3, :3] @ np.array([tr["x"], tr["y"], tr.get("z_ground") or 0.0]) + T[:3, 3]
        tr["x"], tr["y"] = float(p[0]), float(p[1])
    return {"ate_cm": 100 * e["ate_se3_m"], **_accuracy(trees, sim)}


RUN = {"machine": machine, "tls": tls, "handheld-map": handheld_map, "handheld-raw": handheld_raw}


def _ok(v, kind, limit) -> bool | None:
    if v is None or not np.isfinite(v):
        return None
    return v <= limit if kind == "max" else v >= limit if kind == "min" else abs(v) <= limit


def summarise(workflow: str, runs: list[dict]) -> list[dict]:
    rows = []
    for key, kind, limit in TARGETS[workflow]:
        vals = [r["scores"].get(key) for r in runs if r.get("scores")]
        vals = [v for v in vals if v is not None and np.isfinite(v)]
        if not vals:
            rows.append({"target": key, "kind": kind, "limit": limit, "n": 0})
            continue
        worst = max(vals) if kind == "max" else min(vals) if kind == "min" else max(vals, key=abs)
        rows.append({"target": key, "kind": kind, "limit": limit, "n": len(vals),
                     "median": statistics.median(vals), "worst": worst,
                     "held": sum(bool(_ok(v, kind, limit)) for v in vals)})
    return rows


def markdown(report: dict) -> str:
    sym = {"max": "≤", "min": "≥", "abs": "|·| ≤"}
    out = [f"# Generality on randomised draws ({report['date']})", "", f"`{report['command']}`", ""]
    for wf, res in report["workflows"].items():
        out += [f"## {wf} ({len(res['runs'])} draws, seeds {res['seeds'][0]}–{res['seeds'][-1]})", "",
                "| target | limit | median | worst | draws within |", "|---|---|---:|---:|---:|"]
        for r in res["summary"]:
            if not r["n"]:
                out.append(f"| {r['target']} | {sym[r['kind']]} {r['limit']:g} | – | – | 0/0 |")
                continue
            out.append(f"| {r['target']} | {sym[r['kind']]} {r['limit']:g} | {r['median']:.3g} | {r['worst']:.3g} "
                       f"| {r['held']}/{r['n']} |")
        failed = [r for r in res["runs"] if r.get("error")]
        if failed:
            out += ["", "Failed draws: " + "; ".join(f"seed {r['seed']}: {r['error'][:200]}" for r in failed)]
        out += ["", "| seed | " + " | ".join(k for k, _, _ in TARGETS[wf]) + " |",
                "|---:|" + "---:|" * len(TARGETS[wf])]
        for r in res["runs"]:
            sc = r.get("scores") or {}
            out.append(f"| {r['seed']} | " + " | ".join(
                "–" if sc.get(k) is None else f"{sc[k]:.3g}" for k, _, _ in TARGETS[wf]) + " |")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workflows", nargs="+", default=list(RUN), choices=list(RUN))
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--work", type=Path, default=Path("/tmp/generality"))
    ap.add_argument("--duration", type=float, default=None, help="shorter logs (atv-2d, mls-loop), s")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    a = ap.parse_args(argv)
    seeds = list(range(a.first_seed, a.first_seed + a.draws))
    report = {"date": time.strftime("%Y-%m-%d %H:%M"), "command": "python benchmarks/generality.py " +
              " ".join(argv if argv is not None else sys.argv[1:]), "workflows": {}}
    extra = [] if a.duration is None else ["--duration", str(a.duration)]
    for wf in a.workflows:
        runs = []
        for seed in seeds:
            rec = {"seed": seed}
            try:
                sim = simulate(wf, seed, a.work, extra if SCENARIO[wf] != "tls-slope" else [])
                rec["draw"] = json.loads((sim / "truth_draw.json").read_text())["used"]
                t0 = time.perf_counter()
                rec["scores"] = RUN[wf](sim, a.work / f"{wf}_{seed}_out")
                rec["seconds"] = round(time.perf_counter() - t0, 1)
            except (subprocess.CalledProcessError, OSError, KeyError, ValueError) as exc:
                rec["error"] = f"{type(exc).__name__}: {exc}"
            runs.append(rec)
            print(wf, seed, json.dumps(rec.get("scores") or rec.get("error"), default=str), flush=True)
        report["workflows"][wf] = {"seeds": seeds, "runs": runs, "summary": summarise(wf, runs)}
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "generality_latest.json").write_text(json.dumps(report, indent=1, default=str))
        (a.out / "generality_latest.md").write_text(markdown(report))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
