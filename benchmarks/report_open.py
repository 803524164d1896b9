"""report.html of a 10 M-point plot: file size and the time to open it in headless Chromium.

The report's cost depends on the 3D view's sample (≤ 200 000 points, whatever the plot's size)
and the number of trees, so the plot is a real inventory (the `tls-slope` seed 1 plot of
benchmarks/accuracy.py: five stations, ~80 trees) whose output cloud is made dense: copies
jittered by a few millimetres up to ``--points``. `write_report` gets the whole dense cloud
(it decimates it itself) and the inventory's trees, stations, summary and run information.
The open time is from `driver.get(file://…)` until the page sets ``<html data-drawn="1">`` (every
plotly figure drawn and the 3D view's first frame), median of ``--reps`` runs, each in a fresh
headless Chromium (selenium 4; --headless=new --no-sandbox --disable-gpu: software WebGL).

    python benchmarks/report_open.py [--points 10000000] [--reps 5] [--workdir /tmp/stemmap-bench/report]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from stemmap.config import Config
from stemmap.io import read_cloud
from stemmap.pipeline import inventory
from stemmap.report import write_report
from stemmap.sim import simulate

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def plot_inventory(work: Path, seed: int) -> Path:
    """The inventory of a simulated slope plot (reusing accuracy.py's scans when present)."""
    scans = Path("/tmp/stemmap-bench/accuracy") / f"seed{seed}" / "scans"
    if not (scans / "truth_stations.csv").exists():
        scans = work / f"seed{seed}" / "scans"
        if not (scans / "truth_stations.csv").exists():
            simulate("tls-slope", scans, seed=seed)
    out = work / f"seed{seed}" / "inventory"
    if not (out / "summary.json").exists():
        inventory(sorted(scans.glob("station_??.laz")), out, Config(), force=True, quiet=True)
    return out


def dense_cloud(cloud_laz: Path, n_points: int, seed: int = 0) -> np.ndarray:
    """The output cloud (absolute coordinates) repeated with 3 mm jitter up to ``n_points``."""
    c = read_cloud(cloud_laz)
    xyz = c.xyz + c.offset
    reps = int(np.ceil(n_points / len(xyz)))
    rng = np.random.default_rng(seed)
    dense = np.concatenate([xyz + (rng.normal(0, 0.003, xyz.shape) if k else 0) for k in range(reps)])
    return dense[:n_points]


def open_time(path: Path) -> tuple[float, float]:
    """(wall s from driver.get to drawn, in-page ms from navigation start to drawn) in a fresh browser."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.support.ui import WebDriverWait

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,1000"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        t0 = time.perf_counter()
        d.get(path.resolve().as_uri())
        WebDriverWait(d, 120, poll_frequency=0.02).until(
            lambda d: d.execute_script("return document.documentElement.dataset.drawn === '1'"))
        wall = time.perf_counter() - t0
        page_ms = float(d.execute_script("return +document.documentElement.dataset.drawnMs"))
        severe = [e for e in d.get_log("browser") if e["level"] == "SEVERE"]
        if severe:
            raise RuntimeError(f"JavaScript errors: {severe}")
        return wall, page_ms
    finally:
        d.quit()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/stemmap-bench/report"))
    a = ap.parse_args()
    inv = plot_inventory(a.workdir, a.seed)
    summary = json.loads((inv / "summary.json").read_text())
    xyz = dense_cloud(inv / "cloud.laz", a.points)
    out = a.workdir / f"report_{len(xyz) // 1_000_000}M.html"
    t0 = time.perf_counter()
    write_report(out, inv / "trees.csv", summary, stations=inv / "stations.csv", cloud_sample=xyz,
                 run_info=summary.get("run"))
    render_s = time.perf_counter() - t0
    size_mb = out.stat().st_size / 1e6
    runs = [open_time(out) for _ in range(a.reps)]
    wall = statistics.median(r[0] for r in runs)
    page = statistics.median(r[1] for r in runs) / 1000
    print(f"report: {out}")
    print(f"runs (wall s / in-page s): {', '.join(f'{w:.2f}/{p / 1000:.2f}' for w, p in runs)}")
    print("| plot points | 3D view points | trees | report.html (MB) | write_report (s) | open to drawn, "
          f"median of {a.reps} (s) | in-page, navigation → drawn (s) |")
    print("|---|---|---|---|---|---|---|")
    n_trees = summary.get("n_trees", "?")
    print(f"| {len(xyz):,} | {min(len(xyz), 200_000):,} | {n_trees} | {size_mb:.1f} | {render_s:.2f} | "
          f"{wall:.2f} | {page:.2f} |")


if __name__ == "__main__":
    main()
