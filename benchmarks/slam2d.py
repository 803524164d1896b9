"""The forest machine's 2D-laser SLAM (issue 5) on simulated drives: accuracy, speed, ablation.

    python benchmarks/slam2d.py [--seeds 0 1 2] [--variants all|default] [--data /tmp/atv]

For each seed, ``stemmap simulate atv-2d`` (cached in ``--data``: a ~1 ha stand, a ~500 m loop
driven twice in ~5 minutes, SICK-like laser, DGPS with canopy errors, IMU) and then
``stemmap slam2d log.bag`` in a subprocess per variant (one core: ``OMP_NUM_THREADS=1`` etc.;
the wall time of the SLAM step is read from summary.json, the whole command's too), each
evaluated against the truth with :func:`stemmap.slam2d.metrics.evaluate_run`.

Variants (the ablation): the default (odometry "icp", batch gating, ray casting, relaxation,
GNSS fusion), odometry "sog" and "both", and without batch gating / ray casting / relaxation /
GNSS fusion; and the laser odometry alone (no trees) with each method. Writes ``benchmarks/results/slam2d_latest.json`` and ``.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
STEMMAP = [sys.executable, "-m", "stemmap.cli"]
VARIANTS = {
    "default": [],
    "odometry sog": ["--odometry", "sog"],
    "odometry both": ["--odometry", "both"],
    "no batch gating": ["--no-batch-gating"],
    "no ray casting": ["--no-ray-casting"],
    "no relaxation": ["--no-relaxation"],
    "no GNSS fusion": ["--no-gnss"],
}
ONE_CORE = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def simulate(seed: int, data: Path) -> Path:
    d = data / f"atv_seed{seed}"
    if not (d / "truth.json").exists():
        subprocess.run(STEMMAP + ["simulate", "atv-2d", "-o", str(d), "--seed", str(seed), "--force", "-q"], check=True)
    return d


def run_variant(sim: Path, out: Path, args: list[str]) -> dict:
    env = dict(os.environ, **ONE_CORE)
    t0 = time.perf_counter()
    subprocess.run(STEMMAP + ["slam2d", str(sim / "log.bag"), "-o", str(out), "--force", "-q"] + args,
                   check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    from stemmap.slam2d.metrics import evaluate_run
    res = evaluate_run(out, sim)
    summ = json.loads((out / "summary.json").read_text())
    res["speed"] = {"drive_s": summ["drive"]["duration_s"], "slam_s": summ["run"]["slam_s"], "command_s": round(wall, 2),
                    "real_time_factor": summ["drive"]["real_time_factor"],
                    "command_real_time_factor": round(summ["drive"]["duration_s"] / wall, 2)}
    res["map"] = summ["map"]
    return res


ROWS = [("trajectory", "relative_rmse_m", "path RMSE after rigid alignment, m", "{:.3f}"),
        ("trajectory", "absolute_rmse_m", "absolute path RMSE (UTM), m", "{:.3f}"),
        ("trajectory", "raw_dgps_rmse_m", "raw DGPS fixes RMSE, m", "{:.3f}"),
        ("trajectory", "max_jump_m", "largest jump of the real-time path, m", "{:.3f}"),
        ("trees", "found_near_pct", "trees within 15 m of the path found, %", "{:.1f}"),
        ("trees", "false_pct", "false trees, % of mapped", "{:.1f}"),
        ("trees", "false_on_distractors", "… of them on distractors (count)", "{:.0f}"),
        ("trees", "position_rmse_m", "tree position RMSE after alignment, m", "{:.3f}"),
        ("trees", "diameter_rmse_cm", "diameter RMSE (trees seen within 15 m), cm", "{:.2f}"),
        ("trees", "diameter_bias_cm", "diameter bias, cm", "{:+.2f}"),
        ("speed", "real_time_factor", "SLAM speed, × real time (one core)", "{:.1f}"),
        ("speed", "command_real_time_factor", "whole command (reading, outputs), × real time", "{:.1f}")]


def _get(r, sec, key):
    v = r.get(sec, {}).get(key)
    return float("nan") if v is None else v


def odometry_only(sim: Path, method: str) -> dict:
    """The laser odometry alone (no trees): the SLAM's own front end — the compact objects of
    each scan, levelled with the IMU's tilt — through ScanOdometry; the drift at the end of the
    drive (start pose imposed) as % of the distance, and ms per scan."""
    import numpy as np
    from stemmap.io.log2d import open_log2d
    from stemmap.slam2d.echoes import EchoConfig, compact_beams, segments
    from stemmap.slam2d.metrics import _table
    from stemmap.slam2d.scanmatch import ScanOdometry
    from stemmap.slam2d.tilt import TiltFilter, level
    log, tru = open_log2d(sim / "log.bag"), _table(sim / "truth_trajectory.csv")
    odo, tilt, cfg = ScanOdometry(method=method), TiltFilter(), EchoConfig()
    P, T, dt = [], [], 0.0
    for kind, ev in log.events():
        if kind == "imu":
            tilt.add(*ev)
            continue
        if kind != "scan":
            continue
        t0 = time.perf_counter()
        r = np.where(np.isnan(ev.ranges), np.inf, ev.ranges).astype(float)
        a = ev.angle_min + ev.angle_increment * np.arange(len(r))
        keep = np.isfinite(r) & (r > 0.5) & (r < 40) & compact_beams(r, ev.angle_min, ev.angle_increment, cfg,
                                                                       segs=segments(r, a, cfg))
        pts = level(np.column_stack([r[keep] * np.cos(a[keep]), r[keep] * np.sin(a[keep])]), tilt.roll, tilt.pitch)[0]
        P.append(odo.step(ev, points=pts))
        dt += time.perf_counter() - t0
        T.append(ev.t)
    P, T = np.array(P), np.array(T)
    i = np.clip(np.searchsorted(tru["t"], T - 1e-6), 0, len(tru["t"]) - 1)
    Q = np.column_stack([tru["x"], tru["y"]])[i]
    th = np.radians(tru["yaw_deg"][i[0]]) - P[0, 2]
    c, s_ = np.cos(th), np.sin(th)
    Pa = P[:, :2] @ np.array([[c, -s_], [s_, c]]).T + (Q[0] - P[0, :2] @ np.array([[c, -s_], [s_, c]]).T)
    dist = float(np.hypot(*np.diff(Q, axis=0).T).sum())
    err = np.hypot(*(Pa - Q).T)
    return {"drift_end_pct": 100 * float(err[-1]) / dist, "drift_max_m": float(err.max()), "distance_m": dist,
            "ms_per_scan": 1e3 * dt / len(P)}


class GappyLog:
    """A log whose laser and IMU fall silent for ``length`` scans from each of ``starts`` (a
    sensor that dropped out and came back while the machine drove on); GNSS goes on."""

    def __init__(self, path: Path, starts=(1500, 3000, 4500, 6000), length: int = 100):
        from stemmap.io.log2d import open_log2d
        self.log, self.path, self.kind = open_log2d(path), path, "ros1"
        self.n_scans, self.laser_topic, self.gnss_topic = self.log.n_scans, None, None
        self.starts, self.length = starts, length

    def events(self):
        k = 0
        for kind, ev in self.log.events():
            k += kind == "scan"
            if kind != "fix" and any(a <= k < a + self.length for a in self.starts):
                continue
            yield kind, ev


def gaps_run(sim: Path, out: Path) -> dict:
    """The default SLAM on the drive with four 4 s gaps in the laser: relocalisation on the map."""
    from stemmap.config import Config
    from stemmap.slam2d.metrics import evaluate_run
    from stemmap.slam2d.pipeline import run
    s = run(GappyLog(sim / "log.bag"), out, Config(), quiet=True, force=True)
    r = evaluate_run(out, sim)
    r["gaps"] = s["counts"]["gaps"]
    return r


def markdown(results: dict, seeds: list[int]) -> str:
    lines = ["| variant | figure | " + " | ".join(f"seed {s}" for s in seeds) + " | median |",
             "|---|---|" + "---|" * (len(seeds) + 1)]
    for name, per_seed in results.items():
        for sec, key, label, fmt in ROWS:
            vals = [_get(per_seed[str(s)], sec, key) for s in seeds]
            med = statistics.median(vals)
            lines.append(f"| {name} | {label} | " + " | ".join(fmt.format(v) for v in vals) + f" | {fmt.format(med)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--variants", default="all", help="all, default, or a comma-separated list of variant names")
    ap.add_argument("--data", type=Path, default=Path("/tmp/stemmap_atv"))
    ap.add_argument("--no-odometry", dest="odometry", action="store_false", help="skip the odometry-alone table")
    ap.add_argument("--no-gaps", dest="gaps", action="store_false", help="skip the run with gaps in the laser")
    a = ap.parse_args()
    names = list(VARIANTS) if a.variants == "all" else ["default"] if a.variants == "default" else a.variants.split(",")
    a.data.mkdir(parents=True, exist_ok=True)
    results: dict = {n: {} for n in names}
    for s in a.seeds:
        sim = simulate(s, a.data)
        for n in names:
            results[n][str(s)] = run_variant(sim, a.data / f"out_seed{s}_{n.replace(' ', '_')}", VARIANTS[n])
            r = results[n][str(s)]
            print(f"seed {s} {n}: rel {r['trajectory']['relative_rmse_m']:.3f} m, abs "
                  f"{r['trajectory'].get('absolute_rmse_m', float('nan')):.3f} m, jump {r['trajectory']['max_jump_m']:.3f} m, "
                  f"found {r['trees'].get('found_near_pct', 0):.1f} %, false {r['trees'].get('false_pct', 0):.1f} %, "
                  f"pos {r['trees'].get('position_rmse_m', float('nan')):.3f} m, d {r['trees'].get('diameter_rmse_cm', float('nan')):.2f} cm, "
                  f"{r['speed']['real_time_factor']}× real time", flush=True)
    gaps = {}
    if a.gaps:
        for sd in a.seeds:
            g = gaps_run(simulate(sd, a.data), a.data / f"out_seed{sd}_gaps")
            gaps[str(sd)] = g
            print(f"seed {sd} with {g['gaps']} laser gaps of 4 s: rel {g['trajectory']['relative_rmse_m']:.3f} m, "
                  f"found {g['trees']['found_near_pct']:.1f} %, false {g['trees']['false_pct']:.1f} % "
                  f"({g['trees']['false_on_distractors']} of {g['trees']['false']} on distractors), "
                  f"pos {g['trees']['position_rmse_m']:.3f} m, d {g['trees']['diameter_rmse_cm']:.2f} cm", flush=True)
    odo = {}
    if a.odometry:
        for m in ("icp", "sog", "both"):
            odo[m] = {str(s): odometry_only(simulate(s, a.data), m) for s in a.seeds}
            print(f"odometry alone, {m}: " + ", ".join(f"seed {s} {v['drift_end_pct']:.2f} % ({v['ms_per_scan']:.2f} ms/scan)"
                                                      for s, v in odo[m].items()), flush=True)
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    cmd = "python benchmarks/slam2d.py " + " ".join(sys.argv[1:])
    md = markdown(results, a.seeds)
    if odo:
        md += "\nLaser odometry alone (no trees), drift at the end of the drive, % of the distance (ms per scan):\n\n"
        md += "| method | " + " | ".join(f"seed {s}" for s in a.seeds) + " |\n|---|" + "---|" * len(a.seeds) + "\n"
        for m, per in odo.items():
            md += f"| {m} | " + " | ".join(f"{per[str(s)]['drift_end_pct']:.2f} ({per[str(s)]['ms_per_scan']:.2f})" for s in a.seeds) + " |\n"
    if gaps:
        md += "\nFour 4 s gaps in the laser (and IMU) at scans 1500, 3000, 4500, 6000: the default SLAM relocalises:\n\n"
        md += "| seed | path RMSE m | found % | false % (on distractors) | position m | diameter cm |\n|---|---|---|---|---|---|\n"
        for sd, g in gaps.items():
            tr, tm = g["trajectory"], g["trees"]
            md += (f"| {sd} | {tr['relative_rmse_m']:.3f} | {tm['found_near_pct']:.1f} | {tm['false_pct']:.1f} "
                   f"({tm['false_on_distractors']} of {tm['false']}) | {tm['position_rmse_m']:.3f} | {tm['diameter_rmse_cm']:.2f} |\n")
    (out / "slam2d_latest.json").write_text(json.dumps({"command": cmd, "results": results, "odometry_only": odo,
                                                        "laser_gaps": gaps}, indent=1))
    (out / "slam2d_latest.md").write_text(f"`{cmd}`\n\n" + md)
    print(md)


if __name__ == "__main__":
    main()
