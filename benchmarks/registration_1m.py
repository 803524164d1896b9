"""Registration of 5 stations of about 1 M points each: wall time (median of repetitions) and
the pose errors against the simulator's truth.

    python benchmarks/registration_1m.py [--seed 0] [--step 0.17] [--reps 3]
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from stemmap.config import Config
from stemmap.evaluate import pose_errors
from stemmap.io import read_cloud
from stemmap.register.stations import register_stations
from stemmap.sim import load_truth, simulate


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step", type=float, default=0.17, help="scanner angular step, degrees")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--workdir", default="/tmp/stemmap-bench/reg1m")
    a = ap.parse_args()
    work = Path(a.workdir) / f"seed{a.seed}_step{a.step}"
    if not (work / "truth_stations.csv").exists():
        simulate("tls-slope", work, seed=a.seed, angular_step_deg=a.step)
    clouds = [read_cloud(p) for p in sorted(work.glob("station_??.laz"))]
    times = []
    for _ in range(a.reps):
        t0 = time.perf_counter()
        reg = register_stations(clouds, Config())
        times.append(time.perf_counter() - t0)
    dt, dyaw = pose_errors(reg.poses, load_truth(work).matrices)
    n = [len(c) for c in clouds]
    print(f"points per station: {', '.join(f'{k/1e6:.2f} M' for k in n)}")
    print(f"registration wall time: median {statistics.median(times):.2f} s of {a.reps} ({', '.join(f'{t:.2f}' for t in times)})")
    print(f"max translation error {max(dt)*100:.2f} cm, max heading error {max(dyaw):.3f} deg")


if __name__ == "__main__":
    main()
