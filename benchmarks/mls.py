"""Handheld benchmark (issue 4), in one run: plain KISS-ICP against ``stemmap odometry`` on the
raw log, and ``stemmap inventory`` against dendromatics (3DFin's pipeline) on the SLAM map.

    python benchmarks/mls.py [--dirs /tmp/mls_full:1 /tmp/mls_s2:2 /tmp/mls_s3:3] [--reps 3]
                             [--kiss-reps N] [--parts odometry inventory] [--workdir W] [--out DIR]

Datasets: ``stemmap simulate mls-loop`` folders (log.bag, map.laz, truth_*); a folder whose truth
is complete is reused, an absent or empty one is simulated (``DIR:SEED`` names its seed).

1. **Odometry** on ``log.bag`` (ROS 1; the same file for both):
   (a) plain KISS-ICP — the kiss_icp library as its authors ship it: its own rosbag dataloader
   (``kiss_icp.datasets.rosbag.RosbagDataset``) and ``OdometryPipeline`` with its default
   ``KISSConfig`` (nothing set: its max_range of 100 m is the VLP-16's; voxel = max_range / 100),
   its own de-skew from the per-point times, no IMU, no loop closure. KISS-ICP de-skews each
   sweep to its LAST point, so its pose k is stamped with that time (header stamp + the sweep's
   largest per-point time, recorded as its dataloader decodes the message).
   (b) ``stemmap odometry log.bag -o OUT`` (the CLI, in-process in the child).
   Each: wall time of the whole child (interpreter, imports, reading the bag, writing), its ratio
   to the log (× real time = log duration / wall; truth.json's ``log_s``), peak memory (the
   child's ``VmHWM``), ATE RMSE after a best-fit SE3, with the first poses put together
   (``stemmap.odometry.poses.ate_rmse``) and with only the first positions put together, the
   loop gap (first to last position) and the relative pose error over ``RPE_DISTANCE_M`` of path
   (``relative_pose_error``).
2. **Inventory** of ``map.laz`` cropped once (laspy, chunked) to the plot circle of truth.json
   (``plot_centre_xy``, ``plot_radius_m``: the boundary a user gives): ``stemmap inventory
   crop.laz -o OUT --plot-centre X,Y --plot-radius R`` against ``run.py``'s dendromatics worker
   (``peer_dendromatics.run_dendromatics``, 3DFin's defaults) on the same file. Accuracy with
   ``stemmap.evaluate`` against truth trees + saplings (0.5 m gate): targets = trees with DBH ≥
   10 cm inside the plot (truth_trees.csv ``in_plot``), detections = trees with DBH ≥ 10 cm
   located inside it; detection, commission, DBH RMSE / MAE / bias (cm).

Every tool run is its own child process, repeated ``--reps`` times (medians of time and memory;
accuracy from the first run). Writes ``mls_latest.json`` and ``mls_latest.md`` in ``--out``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import run as tls  # noqa: E402  (run.py: the TLS benchmark's children, memory and report helpers)

DEFAULT_DIRS = ["/tmp/mls_full:1", "/tmp/mls_s2:2", "/tmp/mls_s3:3"]
NEEDED = ("truth.json", "truth_trees.csv", "truth_saplings.csv", "truth_trajectory.tum",
          "truth_ground.npz", "map.laz", "log.bag")
RPE_DISTANCE_M = 10.0
MIN_DBH_CM = 10.0  # the targets: DBH ≥ 10 cm inside the plot
GATE_M = 0.5
ODOMETRY_TOOLS = ("kiss-icp", "stemmap")
INVENTORY_TOOLS = ("stemmap", "dendromatics")


# ----------------------------------------------------------------------------------- worker side
def kiss_worker(bag: Path, result: Path, scratch: Path, max_range: float | None = None) -> None:
    """Plain KISS-ICP on a bag through its own dataloader and pipeline; poses → trajectory.tum.
    ``max_range``: its data.max_range (m) through a config file, as its users set it; None: its default."""
    t0 = time.perf_counter()
    from kiss_icp.datasets.rosbag import RosbagDataset
    from kiss_icp.pipeline import OdometryPipeline

    from stemmap.odometry.poses import write_tum
    t_import = time.perf_counter()
    out: dict = {"tool": "kiss-icp", "inputs": [str(bag)]}
    try:
        os.chdir(scratch)  # its pipeline writes results/<date>/ below the working directory
        data = RosbagDataset(bag, None)
        decode, ends = data.read_point_cloud, []

        def read(msg):  # the library's decoder; notes when each de-skewed sweep is (its last point)
            xyz, ts = decode(msg)
            stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            last = float(ts.max()) if len(ts) else 0.0
            ends.append(last if last > 1e8 else stamp + last)  # absolute or relative (s) point times
            return xyz, ts

        data.read_point_cloud = read
        config = None
        if max_range is not None:
            config = scratch / "kiss_icp.yaml"
            config.write_text(f"data:\n  max_range: {max_range}\n")
        pipe = OdometryPipeline(data, config=config)
        pipe.run()
        t_end = time.perf_counter()
        write_tum(scratch / "trajectory.tum", np.array(ends), pipe.poses[:len(ends)])
        out.update(status="ok", message="", n_sweeps=len(ends),
                   config=pipe.config.model_dump(), trajectory=str(scratch / "trajectory.tum"))
    except Exception as exc:  # reported, not raised
        t_end = time.perf_counter()
        out.update(status="error", message=f"{type(exc).__name__}: {exc}")
    out["timings_s"] = {"import": t_import - t0, "compute": t_end - t_import}
    out["vm_hwm_mb"] = tls.vm_hwm_mb()
    result.write_text(json.dumps(out, default=tls._json_default))


def cli_worker(args: list[str], result: Path) -> None:
    """One ``stemmap`` command in this process (so that its VmHWM is its own)."""
    t0 = time.perf_counter()
    from stemmap.cli import app
    t_import = time.perf_counter()
    sys.argv = ["stemmap", *args]
    code, message = 0, ""
    try:
        app(args, prog_name="stemmap")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except Exception as exc:  # a bug of the command: still a result
        code, message = 1, f"{type(exc).__name__}: {exc}"
    t_end = time.perf_counter()
    out = {"tool": "stemmap", "argv": args, "exit_code_inner": code,
           "status": "ok" if code == 0 else "error", "message": message,
           "timings_s": {"import": t_import - t0, "compute": t_end - t_import},
           "vm_hwm_mb": tls.vm_hwm_mb()}
    result.write_text(json.dumps(out, default=tls._json_default))


# ----------------------------------------------------------------------------------- parent side
def child(worker: str, args: list[str], scratch: Path, threads: int) -> dict:
    """A worker of this script in its own process: its result, wall time and peak memory (its
    VmHWM; ``os.wait4``'s ru_maxrss if it died first). ``threads`` > 0 sets OMP/BLAS threads."""
    scratch.mkdir(parents=True, exist_ok=True)
    result = scratch / "result.json"
    result.unlink(missing_ok=True)
    env = dict(os.environ, **({v: str(threads) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                         "MKL_NUM_THREADS")} if threads > 0 else {}))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", worker, "--result", str(result),
           "--scratch", str(scratch), "--", *args]
    with open(scratch / "log.txt", "w") as log:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    res = json.loads(result.read_text()) if result.exists() else {
        "status": "error", "timings_s": {},
        "message": f"worker exited with code {code}: {(scratch / 'log.txt').read_text()[-300:].strip()}"}
    steps = [json.loads(ln) for p in [scratch / "log.jsonl"] if p.exists() for ln in p.read_text().splitlines()]
    if steps:
        res["steps_s"] = {e["step"]: e["seconds"] for e in steps if e.get("event") == "step"}
        scratch.joinpath("log.jsonl").unlink()  # appended to by every run: one run's steps only
    if res["status"] != "ok" and not res.get("message"):
        res["message"] = (scratch / "log.txt").read_text()[-300:].strip()
    res.update(wall_s=wall, exit_code=code, peak_rss_mb=res.get("vm_hwm_mb") or usage.ru_maxrss / 1024.0)
    return res


def summarise(runs: list[dict], keys=("wall_s", "compute_s", "peak_rss_mb")) -> dict:
    """Medians over repetitions (and every repetition's value) of time and memory."""
    for r in runs:
        r.setdefault("compute_s", (r.get("timings_s") or {}).get("compute"))
    out = {k: tls.median(r.get(k) for r in runs) for k in keys}
    out |= {f"{k}_all": [r.get(k) for r in runs] for k in keys}
    return out


def relative_pose_error(times, poses, ref_times, ref_poses, distance_m: float = RPE_DISTANCE_M) -> dict:
    """Relative pose error over ``distance_m`` of (true) path: for every pose i, the pose j where
    the reference has travelled ``distance_m`` further; the error of the motion P_i⁻¹ P_j against
    the reference's Q_i⁻¹ Q_j (independent of the frames of both). RMSE of the translation (m,
    and % of the distance) and of the rotation (deg)."""
    from scipy.spatial.transform import Rotation

    from stemmap.odometry.poses import interpolate

    ref = interpolate(ref_times, ref_poses, times)
    path = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1))]
    j = np.searchsorted(path, path + distance_m)
    i = np.flatnonzero(j < len(times))
    if not len(i):
        return {"n": 0, "distance_m": distance_m, "translation_rmse_m": None,
                "translation_rmse_pct": None, "rotation_rmse_deg": None}
    j = j[i]
    est = np.linalg.inv(poses[i]) @ poses[j]
    true = np.linalg.inv(ref[i]) @ ref[j]
    err = np.linalg.inv(true) @ est
    dt = np.linalg.norm(err[:, :3, 3], axis=1)
    dr = np.degrees(Rotation.from_matrix(err[:, :3, :3]).magnitude())
    moved = path[j] - path[i]
    return {"n": int(len(i)), "distance_m": distance_m,
            "translation_rmse_m": float(np.sqrt(np.mean(dt ** 2))),
            "translation_rmse_pct": float(100 * np.sqrt(np.mean((dt / moved) ** 2))),
            "rotation_rmse_deg": float(np.sqrt(np.mean(dr ** 2)))}


def trajectory_errors(tum: Path, truth: Path) -> dict:
    """ATE (best-fit SE3; first poses put together; first positions only), the gap between the
    first and the last position (drift over a closed loop: the truth's is ~0) and RPE."""
    from stemmap.odometry.poses import ate_rmse, interpolate, read_tum

    t, P = read_tum(tum)
    rt, R = read_tum(truth)
    ref = interpolate(rt, R, t)[:, :3, 3]
    origin = (P[:, :3, 3] - P[0, :3, 3]) - (ref - ref[0])
    return {"n_poses": int(len(t)), "span_s": float(t[-1] - t[0]),
            "ate_se3_m": ate_rmse(t, P, rt, R, align="se3"),
            "ate_first_m": ate_rmse(t, P, rt, R, align="first"),
            "ate_origin_m": float(np.sqrt(np.mean(np.sum(origin ** 2, axis=1)))),
            "loop_gap_m": float(np.linalg.norm(P[-1, :3, 3] - P[0, :3, 3])),
            "loop_gap_true_m": float(np.linalg.norm(ref[-1] - ref[0])),
            "rpe": relative_pose_error(t, P, rt, R)}


def crop_plot(src: Path, dst: Path, centre, radius: float) -> int:
    """The map's points within the plot circle, copied with laspy in chunks (kept: reused)."""
    import laspy

    if not dst.exists() or dst.stat().st_mtime < src.stat().st_mtime:
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(dst.stem + ".part.laz")
        with laspy.open(src) as reader, laspy.open(tmp, mode="w", header=reader.header) as writer:
            for pts in reader.chunk_iterator(2_000_000):
                keep = np.hypot(pts.x - centre[0], pts.y - centre[1]) <= radius
                if keep.any():
                    writer.write_points(pts[keep])
        tmp.replace(dst)
    with laspy.open(dst) as f:
        return int(f.header.point_count)


def inventory_accuracy(trees: list[dict], sim_dir: Path, centre, radius: float) -> dict:
    """Match trees (dicts: tree_id, x, y, dbh_cm) to the truth trees and saplings of the map
    (``stemmap.evaluate``, 0.5 m gate); in-plot targets and detections with DBH ≥ 10 cm."""
    import csv

    from stemmap.evaluate import evaluate

    ref, _ = tls.read_truth(sim_dir)
    rows = [dict(t, tree_id=t.get("tree_id") or k + 1) for k, t in enumerate(trees)]
    ev = evaluate(rows, ref, min_dbh_cm=MIN_DBH_CM, stations=np.array([centre], float),
                  max_distance_m=radius, gate_m=GATE_M)
    with open(sim_dir / "truth_trees.csv", newline="") as f:
        in_plot = sum(r.get("in_plot") == "1" for r in csv.DictReader(f))
    n_comm = sum(r["status"] == "commission" for r in ev.rows)
    nan = lambda v: None if v is None or not np.isfinite(v) else float(v)  # noqa: E731
    return {"n_in_plot": in_plot, "n_reference": ev.n_reference, "n_found": len(trees),
            "n_detected": ev.n_detected, "n_matched": ev.n_matched, "n_commission": n_comm,
            "detection_rate": nan(ev.detection_rate), "commission_rate": nan(ev.commission_rate),
            "dbh_n": ev.dbh.n, "dbh_rmse_cm": nan(ev.dbh.rmse), "dbh_mae_cm": nan(ev.dbh.mae),
            "dbh_bias_cm": nan(ev.dbh.bias), "position_rmse_m": nan(ev.position_rmse_m),
            "omitted": [r["ref_id"] for r in ev.rows if r["status"] == "omission"],
            "commission": [r["tree_id"] for r in ev.rows if r["status"] == "commission"]}


def ensure_dataset(spec: str, say) -> Path | None:
    """``DIR[:SEED]``: reuse DIR when its truth is complete; simulate an absent or empty one."""
    path, _, seed = spec.partition(":")
    d = Path(path)
    if all((d / f).exists() for f in NEEDED):
        return d
    if d.exists() and any(d.iterdir()):
        say(f"[{d}] incomplete (being written?): missing "
            f"{', '.join(f for f in NEEDED if not (d / f).exists())}; skipped")
        return None
    if not seed:
        say(f"[{d}] not a simulated mls-loop folder and no seed given (DIR:SEED); skipped")
        return None
    say(f"[{d}] simulating mls-loop seed {seed} (~9 min)")
    subprocess.run([str(Path(sys.executable).with_name("stemmap")), "simulate", "mls-loop", "-o", str(d),
                    "--seed", seed, "-q"], check=True)
    return d


def odometry_part(d: Path, log_s: float, work: Path, reps: dict, threads: int, say,
                  kiss_range: float | None = None) -> dict:
    """Both odometries on log.bag, ``reps[tool]`` times each."""
    bag = d / "log.bag"
    res = {}
    for tool in ODOMETRY_TOOLS:
        runs = []
        for k in range(reps[tool]):
            scratch = work / "odometry" / tool / f"rep{k + 1}"
            if tool == "kiss-icp":
                r = child("kiss", [str(bag)] + ([] if kiss_range is None else [str(kiss_range)]), scratch, threads)
                tum = scratch / "trajectory.tum"
            else:
                r = child("cli", ["odometry", str(bag), "-o", str(scratch / "out"), "--force", "-q",
                                  "--log-json", str(scratch / "log.jsonl")], scratch, threads)
                tum = scratch / "out" / "trajectory.tum"
            if r["status"] == "ok" and tum.exists():
                r["errors"] = trajectory_errors(tum, d / "truth_trajectory.tum")
            runs.append(r)
            e = r.get("errors") or {}
            say(f"    {tool} rep {k + 1}: {r['status']}, wall {r['wall_s']:.1f} s "
                f"({log_s / r['wall_s']:.2f}× real time), peak {r['peak_rss_mb']:.0f} MB, ATE "
                f"{_cm(e.get('ate_se3_m'))} cm (SE3) / {_cm(e.get('ate_first_m'))} cm (first) "
                f"{r.get('message', '')[:160]}")
        first = runs[0]
        s = summarise(runs)
        res[tool] = {"status": first["status"], "message": first.get("message", ""),
                     "errors": first.get("errors"), "config": first.get("config"),
                     "steps_s": first.get("steps_s"),
                     "ate_se3_m_all": [(r.get("errors") or {}).get("ate_se3_m") for r in runs],
                     "realtime": log_s / s["wall_s"] if s["wall_s"] else None, **s}
    return res


def inventory_part(d: Path, truth: dict, work: Path, reps: int, threads: int, say) -> dict:
    centre, radius = truth["plot_centre_xy"], float(truth["plot_radius_m"])
    crop = work / f"plot_{centre[0]:.2f}_{centre[1]:.2f}_r{radius:g}.laz"
    n = crop_plot(d / "map.laz", crop, centre, radius)
    say(f"    cropped map.laz to the {radius:g} m plot: {n:,} points → {crop}")
    res = {"crop": str(crop), "n_points": n}
    for tool in INVENTORY_TOOLS:
        if tool == "dendromatics":
            r = tls.bench("dendromatics", [crop], work / "inventory" / tool, reps, threads)
        else:
            runs = []
            for k in range(reps):
                scratch = work / "inventory" / tool / f"rep{k + 1}"
                runs.append(child("cli", ["inventory", str(crop), "-o", str(scratch / "out"), "--force",
                                          "-q", "--plot-centre", f"{centre[0]!r},{centre[1]!r}",
                                          "--plot-radius", repr(radius), "--log-json",
                                          str(scratch / "log.jsonl")], scratch, threads))
            first = runs[0]
            r = {"status": first["status"], "message": first.get("message", ""),
                 "steps_s": first.get("steps_s"), **summarise(runs)}
            csv_path = work / "inventory" / tool / "rep1" / "out" / "trees.csv"
            if first["status"] == "ok" and csv_path.exists():
                from stemmap.inventory import read_trees_csv
                r["trees"] = read_trees_csv(csv_path)
            r["n_trees"] = len(r.get("trees") or [])
        r["accuracy"] = inventory_accuracy(r.get("trees") or [], d, centre, radius)
        res[tool] = r
        a = r["accuracy"]
        say(f"    {tool}: {r['status']}, {a['n_matched']}/{a['n_reference']} in-plot trees, "
            f"commission {a['n_commission']}, DBH RMSE {_f(a['dbh_rmse_cm'])} cm, wall "
            f"{_f(r['wall_s'])} s, peak {_f(r['peak_rss_mb'], '{:.0f}')} MB {r.get('message', '')[:160]}")
    return res


# ------------------------------------------------------------------------------------- report
_f = tls._f


def _cm(v):
    return _f(None if v is None else 100 * v, "{:.1f}")


def markdown(report: dict) -> str:
    L = ["# Handheld (mls-loop): plain KISS-ICP vs stemmap odometry; stemmap vs dendromatics on the map",
         "", f"Command: `{report['command']}`  ", f"Date: {report['date']}  ",
         f"Machine: {report['machine']}  ",
         f"Versions: {', '.join(f'{k} {v}' for k, v in report['versions'].items())}  ",
         f"Repetitions: {report['reps']} (plain KISS-ICP: {report.get('kiss_reps', report['reps'])}; "
         "medians of wall time and peak memory; accuracy from the first "
         f"run); OMP/BLAS threads per inventory child: {report['threads']} (the odometries: not set)", ""]
    ds = report["datasets"]
    odo = [x for x in ds if x.get("odometry")]
    if odo:
        L += ["## Odometry on log.bag", "",
              "| dataset | tool | status | poses | log s | wall s | × real time | compute s | peak MB "
              "| ATE SE3 cm | ATE first pose cm | ATE first position cm | loop gap cm (true) | RPE 10 m cm "
              "| RPE % | RPE deg |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

        def orow(name, tool, status, walk, r, e):
            p = e.get("rpe") or {}
            return (f"| {name} | {tool} | {status} | {e.get('n_poses', '–')} | {_f(walk, '{:.1f}')} "
                    f"| {_f(r.get('wall_s'), '{:.1f}')} | {_f(r.get('realtime'))} "
                    f"| {_f(r.get('compute_s'), '{:.1f}')} | {_f(r.get('peak_rss_mb'), '{:.0f}')} "
                    f"| {_cm(e.get('ate_se3_m'))} | {_cm(e.get('ate_first_m'))} "
                    f"| {_cm(e.get('ate_origin_m'))} | {_cm(e.get('loop_gap_m'))} ({_cm(e.get('loop_gap_true_m'))}) "
                    f"| {_cm(p.get('translation_rmse_m'))} "
                    f"| {_f(p.get('translation_rmse_pct'))} | {_f(p.get('rotation_rmse_deg'), '{:.3f}')} |")
        for x in odo:
            for tool, r in x["odometry"].items():
                L.append(orow(x["name"], tool, r["status"], x["log_s"], r, r.get("errors") or {}))
        if len(odo) > 1:
            for tool in ODOMETRY_TOOLS:
                rs = [x["odometry"][tool] for x in odo if tool in x["odometry"]]
                m = lambda f: tls.median(f(r) for r in rs)  # noqa: E731
                e = lambda k: m(lambda r: (r.get("errors") or {}).get(k))  # noqa: E731
                rp = lambda k: m(lambda r: ((r.get("errors") or {}).get("rpe") or {}).get(k))  # noqa: E731
                L.append(orow(f"**median of {len(rs)}**", tool, "", tls.median(x["log_s"] for x in odo),
                              {k: m(lambda r: r.get(k)) for k in ("wall_s", "realtime", "compute_s", "peak_rss_mb")},
                              {k: e(k) for k in ("ate_se3_m", "ate_first_m", "ate_origin_m", "loop_gap_m",
                                                 "loop_gap_true_m")} | {
                               "rpe": {k: rp(k) for k in ("translation_rmse_m", "translation_rmse_pct",
                                                          "rotation_rmse_deg")}}))
        kc = next((x["odometry"]["kiss-icp"].get("config") for x in odo
                   if (x["odometry"].get("kiss-icp") or {}).get("config")), None)
        if kc:
            set_ = (f"its defaults but data.max_range = {report['kiss_max_range']:g} m"
                    if report.get("kiss_max_range") is not None else "its defaults, nothing set")
            L += ["", f"KISS-ICP configuration ({set_}): "
                  + ", ".join(f"{sec}.{k} = {v}" for sec, vals in kc.items() if isinstance(vals, dict)
                              for k, v in vals.items()) + "."]
        L.append("")
    inv = [x for x in ds if x.get("inventory")]
    if inv:
        L += ["## Inventory of map.laz cropped to the plot", "",
              "| dataset | tool | status | points | in-plot trees | found | DBH ≥ 10 in plot | matched "
              "| detection | commission | DBH n | DBH RMSE cm | DBH MAE cm | DBH bias cm | wall s | compute s "
              "| peak MB |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

        def irow(name, tool, status, n, r, a):
            return (f"| {name} | {tool} | {status} | {_f(n, '{:,.0f}')} | {_f(a.get('n_reference'), '{:.0f}')} "
                    f"| {_f(a.get('n_found'), '{:.0f}')} | {_f(a.get('n_detected'), '{:.0f}')} "
                    f"| {_f(a.get('n_matched'), '{:.0f}')} | {_f(a.get('detection_rate'), '{:.1f}', True)} "
                    f"| {_f(a.get('commission_rate'), '{:.1f}', True)} | {_f(a.get('dbh_n'), '{:.0f}')} "
                    f"| {_f(a.get('dbh_rmse_cm'))} "
                    f"| {_f(a.get('dbh_mae_cm'))} | {_f(a.get('dbh_bias_cm'))} | {_f(r.get('wall_s'), '{:.1f}')} "
                    f"| {_f(r.get('compute_s'), '{:.1f}')} | {_f(r.get('peak_rss_mb'), '{:.0f}')} |")
        for x in inv:
            for tool in INVENTORY_TOOLS:
                r = x["inventory"][tool]
                L.append(irow(x["name"], tool, r["status"], x["inventory"]["n_points"], r, r["accuracy"]))
        if len(inv) > 1:
            for tool in INVENTORY_TOOLS:
                rs = [x["inventory"][tool] for x in inv]
                m = lambda f: tls.median(f(r) for r in rs)  # noqa: E731
                keys = ("n_reference", "n_found", "n_detected", "n_matched", "detection_rate", "dbh_n",
                        "commission_rate", "dbh_rmse_cm", "dbh_mae_cm", "dbh_bias_cm")
                L.append(irow(f"**median of {len(rs)}**", tool, "", tls.median(x["inventory"]["n_points"] for x in inv),
                              {k: m(lambda r: r.get(k)) for k in ("wall_s", "compute_s", "peak_rss_mb")},
                              {k: m(lambda r: r["accuracy"].get(k)) for k in keys}))
        L.append("")
    notes = [(x["name"], part, tool, r["message"]) for x in ds for part in ("odometry", "inventory")
             for tool, r in (x.get(part) or {}).items() if isinstance(r, dict) and r.get("message")]
    notes += [(x["name"], "", "", m) for x in ds for m in x.get("skipped", [])]
    if notes:
        L += ["## Messages", ""] + [f"- {' / '.join(filter(None, (n, p, t)))}: {m}" for n, p, t, m in notes] + [""]
    L += ["Notes: both odometries read the same ROS 1 bag; wall = the whole child process "
          "(interpreter, imports, reading the bag, processing, writing: KISS-ICP its poses, stemmap "
          "trajectory.tum and map.laz); × real time = walk duration / wall; compute = the child "
          "after its imports. ATE = RMSE of the positions against truth_trajectory.tum interpolated "
          "at the poses' times, after the best-fit rigid motion (SE3) or with the first poses put "
          "together (position and orientation) or only the first positions; loop gap = distance between "
          "the first and the last position (the walk is a closed loop: the truth's in brackets); "
          "RPE = RMSE of the relative motion's error over "
          f"{RPE_DISTANCE_M:g} m of true path, from every pose. Inventory: both tools read the same "
          "cropped LAZ; detection = matched in-plot trees (DBH ≥ 10 cm) / such trees; commission = "
          "unmatched detections (DBH ≥ 10 cm, inside the plot) / detections; matching with "
          "stemmap.evaluate (optimal one-to-one, 0.5 m gate) against all truth trees and saplings. "
          "Peak memory = the child's VmHWM (stemmap's forked per-stem workers not included).", ""]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dirs", nargs="+", default=DEFAULT_DIRS,
                    help="mls-loop folders, DIR or DIR:SEED (simulated when absent)")
    ap.add_argument("--reps", type=int, default=3, help="repetitions per tool and dataset (medians)")
    ap.add_argument("--parts", nargs="+", default=["odometry", "inventory"], choices=["odometry", "inventory"])
    ap.add_argument("--threads", type=int, default=1,
                    help="OMP/BLAS threads per inventory child (as run.py; the odometries use the machine)")
    ap.add_argument("--kiss-reps", type=int, default=None,
                    help="repetitions of plain KISS-ICP (default: --reps; its run is the longest by far)")
    ap.add_argument("--kiss-max-range", type=float, default=None,
                    help="KISS-ICP's data.max_range, m (default: its own, 100 m = the VLP-16's range)")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/stemmap-bench/mls"))
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--render", type=Path, metavar="JSON", help="only re-write the markdown of a saved mls_latest.json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--scratch", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("args", nargs="*", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker == "kiss":
        kiss_worker(Path(a.args[0]), a.result, a.scratch, float(a.args[1]) if len(a.args) > 1 else None)
        return 0
    if a.worker == "cli":
        cli_worker(a.args, a.result)
        return 0

    if a.render:
        text = markdown(json.loads(a.render.read_text()))
        a.render.with_suffix(".md").write_text(text)
        print(text)
        return 0

    import importlib.metadata as md

    import stemmap

    def say(msg):
        print(msg, flush=True)

    command = "python " + " ".join(shlex.quote(x) for x in [os.path.relpath(__file__)] + sys.argv[1:])
    versions = {"stemmap": stemmap.__version__, "kiss-icp": md.version("kiss-icp"),
                "dendromatics": md.version("dendromatics"), "python": platform.python_version()}
    report = {"command": command, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
              "machine": f"{platform.machine()}, {os.cpu_count()} CPU(s), {platform.platform()}",
              "versions": versions, "reps": a.reps, "kiss_reps": a.kiss_reps or a.reps, "threads": a.threads,
              "parts": a.parts,
              "kiss_max_range": a.kiss_max_range,
              "datasets": []}
    for spec in a.dirs:
        d = ensure_dataset(spec, say)
        if d is None:
            report["datasets"].append({"name": spec.partition(":")[0], "skipped": ["incomplete or absent: skipped"]})
            continue
        truth = json.loads((d / "truth.json").read_text())
        name = f"{d.name} (seed {truth.get('seed')})"
        work = a.workdir / d.name
        x = {"name": name, "dir": str(d), "log_s": float(truth.get("log_s") or truth["walk_s"]),
             "plot_centre_xy": truth["plot_centre_xy"], "plot_radius_m": truth["plot_radius_m"]}
        if "odometry" in a.parts:
            say(f"[{name}] odometry on log.bag ({x['log_s']:.1f} s log)")
            x["odometry"] = odometry_part(d, x["log_s"], work, {"kiss-icp": a.kiss_reps or a.reps,
                                                                 "stemmap": a.reps}, 0, say, a.kiss_max_range)
        if "inventory" in a.parts:
            say(f"[{name}] inventory of map.laz × {a.reps}")
            x["inventory"] = inventory_part(d, truth, work, a.reps, a.threads, say)
        report["datasets"].append(x)

    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "mls_latest.json").write_text(json.dumps(report, indent=1, default=tls._json_default))
    text = markdown(report)
    (a.out / "mls_latest.md").write_text(text)
    print()
    print(text)
    print(f"wrote {a.out / 'mls_latest.md'} and {a.out / 'mls_latest.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
