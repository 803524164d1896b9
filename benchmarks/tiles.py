"""Tiled inventory on Dask: throughput and memory, side by side with the untiled run.

    python benchmarks/tiles.py --plot PLOT.laz --big BIG.laz [--tile-size 20] [--buffer 3]

1. On PLOT (a scan that fits in memory): the untiled ``stemmap inventory`` and the tiled one
   on 1 and 2 local workers, in one run; points/s of each, their ratio, and whether the
   tiled trees are the untiled ones (same trees, DBH and position differences).
2. On BIG (e.g. ``stemmap simulate mls-hectare --points 200M``): the tiled run on 1 and 2
   workers (``--big-workers``); points/s, every worker's peak memory (from summary.json) and
   the whole process tree's peak (sampled every 0.5 s).

Results: benchmarks/results/tiles_latest.{md,json}. Wall times include starting the
cluster and writing every output (the classified cloud too, unless ``--no-cloud``).
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
STEMMAP = [sys.executable, "-c", "import sys; from stemmap.cli import app; sys.argv = ['stemmap'] + sys.argv[1:]; app()"]


def run_tree(cmd: list[str]) -> dict:
    """Run ``cmd``; wall time and the peak of the summed RSS of its process tree."""
    import psutil

    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peak = [0.0]
    done = threading.Event()

    def sample():
        p = psutil.Process(proc.pid)
        while not done.is_set():
            try:
                rss = p.memory_info().rss + sum(c.memory_info().rss for c in p.children(recursive=True))
                peak[0] = max(peak[0], rss / 2 ** 20)
            except psutil.Error:
                pass
            done.wait(0.5)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, _ = proc.communicate()
    done.set()
    th.join()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"failed: {' '.join(map(str, cmd))}\n{out[-3000:]}")
    return {"wall_s": round(wall, 2), "tree_peak_rss_mb": round(peak[0], 1)}


def points_of(path: Path) -> int:
    import laspy

    with laspy.open(str(path)) as r:
        return int(r.header.point_count)


def trees(path: Path) -> np.ndarray:
    rows = list(csv.DictReader(open(path)))
    return np.array([[float(r["x"]), float(r["y"]), float(r["dbh_cm"])] for r in rows]).reshape(-1, 3)


def compare(a: np.ndarray, b: np.ndarray) -> dict:
    from scipy.spatial import cKDTree

    d, j = cKDTree(b[:, :2]).query(a[:, :2])
    m = d < 0.05
    return {"untiled": len(a), "tiled": len(b), "matched": int(m.sum()),
            "max_position_mm": round(float(d[m].max() * 1000), 3) if m.any() else None,
            "max_dbh_mm": round(float(np.abs(a[m, 2] - b[j[m], 2]).max() * 10), 3) if m.any() else None}


def tiled(scan: Path, out: Path, workers: int, args) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cmd = STEMMAP + ["inventory", str(scan), "-o", str(out), "--tile-size", str(args.tile_size),
                     "--buffer", str(args.buffer), "--workers", str(workers), "--quiet"]
    if args.no_cloud:
        cmd.append("--no-cloud")
    r = run_tree(cmd)
    s = json.loads((out / "summary.json").read_text())
    t = s["tiles"]
    r.update(workers=workers, tiles=t["tiles"], points=t["points"], points_read=t["points_read"],
             n_trees=s["n_trees"], worker_peak_rss_mb=t["worker_peak_rss_mb"],
             first_pass_peak_rss_mb=round(t["first_pass_peak_rss_mb"], 1), cloud_peak_rss_mb=t.get("cloud_peak_rss_mb"),
             timings_s=s["run"]["timings_s"], median_tile_s=float(np.median(t["tile_seconds"])))
    r["points_per_s"] = round(t["points"] / r["wall_s"])
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plot", type=Path, required=True, help="a scan that fits in memory (LAS/LAZ)")
    ap.add_argument("--big", type=Path, help="a scan larger than memory would allow untiled")
    ap.add_argument("--tile-size", type=float, default=20.0, help="tile side, m")
    ap.add_argument("--buffer", type=float, default=3.0, help="tile buffer, m")
    ap.add_argument("--big-workers", type=int, nargs="+", default=[2, 1], help="worker counts for --big")
    ap.add_argument("--no-cloud", action="store_true", help="skip the classified cloud (third pass)")
    ap.add_argument("--scratch", type=Path, default=Path("/tmp/stemmap_bench_tiles"))
    args = ap.parse_args()
    args.scratch.mkdir(parents=True, exist_ok=True)
    res = {"command": " ".join(["python", "benchmarks/tiles.py"] + sys.argv[1:]), "date": time.strftime("%Y-%m-%d"),
           "tile_size_m": args.tile_size, "buffer_m": args.buffer}
    n = points_of(args.plot)
    out_u = args.scratch / "untiled"
    shutil.rmtree(out_u, ignore_errors=True)
    u = run_tree(STEMMAP + ["inventory", str(args.plot), "-o", str(out_u), "--quiet"])
    u.update(points=n, points_per_s=round(n / u["wall_s"]), n_trees=json.loads((out_u / "summary.json").read_text())["n_trees"])
    plot = {"scan": str(args.plot), "untiled": u}
    for w in (1, 2):
        r = tiled(args.plot, args.scratch / f"tiled{w}", w, args)
        r["same_as_untiled"] = compare(trees(out_u / "trees.csv"), trees(args.scratch / f"tiled{w}" / "trees.csv"))
        r["ratio_to_untiled"] = round(r["points_per_s"] / u["points_per_s"], 3)
        plot[f"tiled_{w}"] = r
    res["plot"] = plot
    if args.big:
        big = {"scan": str(args.big), "points": points_of(args.big)}
        for w in args.big_workers:
            big[f"tiled_{w}"] = tiled(args.big, args.scratch / f"big{w}", w, args)
            shutil.rmtree(args.scratch / f"big{w}" / "cloud", ignore_errors=True)  # (GBs)
        res["big"] = big
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "tiles_latest.json").write_text(json.dumps(res, indent=1))
    (HERE / "results" / "tiles_latest.md").write_text(markdown(res))
    print(markdown(res))


def markdown(res: dict) -> str:
    p = res["plot"]
    u = p["untiled"]
    lines = [f"# Tiled inventory — {res['date']}", "", f"`{res['command']}`", "",
             f"Tiles {res['tile_size_m']:g} m, buffer {res['buffer_m']:g} m.", "",
             f"## A plot that fits in memory ({u['points']:,} points: {p['scan']})", "",
             "| run | wall s | points/s | ratio to untiled | peak RSS, process tree MB | worker peak MB | trees | same trees | max Δpos mm | max ΔDBH mm |",
             "|---|---:|---:|---:|---:|---:|---:|---|---:|---:|",
             f"| untiled (2 cores) | {u['wall_s']} | {u['points_per_s']:,} | 1 | {u['tree_peak_rss_mb']} | – | {u['n_trees']} | – | – | – |"]
    for w in (1, 2):
        r = p[f"tiled_{w}"]
        c = r["same_as_untiled"]
        same = c["matched"] == c["untiled"] == c["tiled"]
        lines.append(f"| tiled, {w} worker{'s' if w > 1 else ''} | {r['wall_s']} | {r['points_per_s']:,} | "
                     f"{r['ratio_to_untiled']} | {r['tree_peak_rss_mb']} | {r['worker_peak_rss_mb']} | {r['n_trees']} | "
                     f"{'yes' if same else 'no'} ({c['matched']}/{c['untiled']}) | {c['max_position_mm']} | {c['max_dbh_mm']} |")
    if "big" in res:
        b = res["big"]
        lines += ["", f"## The large scan ({b['points']:,} points: {b['scan']})", "",
                  "| workers | wall s | points/s | tiles | points read (with buffers) | worker peak MB (tiles / first pass / cloud) | process tree peak MB | trees | median tile s |",
                  "|---:|---:|---:|---:|---:|---|---:|---:|---:|"]
        for k in sorted(k for k in b if k.startswith("tiled_")):
            r = b[k]
            lines.append(f"| {r['workers']} | {r['wall_s']} | {r['points_per_s']:,} | {r['tiles']} | {r['points_read']:,} | "
                         f"{r['worker_peak_rss_mb']} / {r['first_pass_peak_rss_mb']} / {r['cloud_peak_rss_mb']} | "
                         f"{r['tree_peak_rss_mb']} | {r['n_trees']} | {r['median_tile_s']:.1f} |")
        lines += ["", "Step timings (s) of each run:", ""]
        for k in sorted(k for k in b if k.startswith("tiled_")):
            lines.append(f"- {b[k]['workers']} worker(s): " + ", ".join(f"{n} {v}" for n, v in b[k]["timings_s"].items()))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
