"""Peer benchmark: stemmap against dendromatics (3DFin's engine) on the same clouds, in one run.

    python benchmarks/run.py [--seeds 1 2 3] [--reps 3] [--quick] [--threads 1]

Datasets: (a) simulated ``tls-slope`` plots (one per seed), the 5 stations merged with the
TRUTH poses of ``truth_stations.csv`` (dendromatics does not register) and written as one LAZ;
(b) the real thinned TLS scan ``/work/shared/data/pine_plot_tls.laz`` (no tally: counts only).
Every tool run is its own subprocess (``--worker``), so its wall time and its peak resident
memory (the child's own ``VmHWM``, read by the child at its end; ``os.wait4``'s ``ru_maxrss``
if it died first) are its own; each is repeated
``--reps`` times and the medians are reported. Both children read the same LAZ and start from
the same Python interpreter, so interpreter start-up, imports and reading are in both walls;
the compute time (inside the child: reading + processing, without imports and without
stemmap's writing of its outputs) is reported beside it.
Also timed: stemmap's registration of the 5 raw stations (``register_stations``), with its
pose errors against the truth.

Accuracy: each tool's trees are matched to ``truth_trees.csv`` with ``stemmap.evaluate``
(optimal one-to-one assignment, 0.5 m gate): detection rate, commission rate, DBH RMSE/bias,
height RMSE, position RMSE. Writes ``benchmarks/results/latest.md`` and ``latest.json``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REAL = Path("/work/shared/data/pine_plot_tls.laz")
TOOLS = ("stemmap", "dendromatics")


# ----------------------------------------------------------------------------------- worker side
def worker(tool: str, inputs: list[Path], result: Path, scratch: Path, dendro_set: dict | None = None) -> None:
    """One tool on one dataset, in this (child) process; writes a JSON result file."""
    t0 = time.perf_counter()
    import stemmap  # noqa: F401  (same import cost on both sides: both read with stemmap.io)
    from stemmap.io import read_cloud

    out: dict = {"tool": tool, "inputs": [str(p) for p in inputs]}
    try:  # every import before t_import: imports are not compute
        if tool == "dendromatics":
            sys.path.insert(0, str(HERE))
            import dendromatics  # noqa: F401
            from peer_dendromatics import run_dendromatics
        else:
            from stemmap.config import Config
            from stemmap.errors import NoTreesError
            from stemmap.inventory import read_trees_csv
            from stemmap.pipeline import inventory
            if tool == "stemmap":  # imported lazily by inventory()
                from stemmap.allocator import keep_freed_memory
                keep_freed_memory()  # as the CLI does
                import stemmap.stems.detect  # noqa: F401
                import stemmap.stems.measure  # noqa: F401
            else:  # (a single merged cloud is not registered: `stemmap inventory` does not import it)
                from stemmap.register.stations import register_stations
    except ImportError as exc:
        out.update(status="error", message=f"ImportError: {exc}", trees=[], timings_s={})
        result.write_text(json.dumps(out, default=_json_default))
        return
    t_import = time.perf_counter()
    try:
        if tool == "dendromatics":
            xyz = read_cloud(inputs[0]).absolute
            t_read = time.perf_counter()
            res = run_dendromatics(xyz, **(dendro_set or {}))
            out.update(status=res["status"], message=res["message"], trees=res["trees"],
                       details={k: v for k, v in res.items() if k not in ("trees", "params", "log_tail")})
        elif tool == "stemmap":
            t_read = time.perf_counter()  # stemmap reads inside inventory(): counted as compute
            try:
                r = inventory(list(inputs), scratch / "out", Config(), force=True, quiet=True,
                              write_report=False)
                rows = read_trees_csv(scratch / "out" / "trees.csv")
                out.update(status="ok", message="", trees=rows,
                           details={"timings_s": r.summary.get("run", {}).get("timings_s")})
            except Exception as exc:  # NoTreesError and any failure: reported, not raised
                out.update(status="no trees" if isinstance(exc, NoTreesError) else "error",
                           message=f"{type(exc).__name__}: {exc}", trees=[])
        elif tool == "stemmap-register":
            clouds = [read_cloud(p) for p in inputs]
            t_read = time.perf_counter()
            try:
                reg = register_stations(clouds, Config())
                out.update(status="ok", message="", trees=[],
                           poses=[np.asarray(T).tolist() for T in reg.poses])
            except Exception as exc:
                out.update(status="error", message=f"{type(exc).__name__}: {exc}", trees=[])
        else:
            raise SystemExit(f"unknown tool {tool!r}")
    except Exception as exc:  # e.g. an unreadable input: still a result, never a hang
        t_read = locals().get("t_read", time.perf_counter())
        out.update(status="error", message=f"{type(exc).__name__}: {exc}", trees=[])
    t_end = time.perf_counter()
    # compute = from the file to the trees: reading included (the same reader on both sides),
    # writing of outputs excluded (stemmap's "Writing outputs" step; dendromatics writes none)
    write_s = ((out.get("details") or {}).get("timings_s") or {}).get("Writing outputs", 0.0)
    out["timings_s"] = {"import": t_import - t0, "read": t_read - t_import,
                        "process": t_end - t_read, "write": write_s,
                        "compute": t_end - t_import - write_s}
    out["vm_hwm_mb"] = vm_hwm_mb()
    result.write_text(json.dumps(out, default=_json_default))


def vm_hwm_mb() -> float | None:
    """Peak resident set of this process's own address space (``VmHWM``), MB.

    Unlike ``ru_maxrss``, which on Linux keeps the high-water mark of the address space the
    process had before ``exec`` (the parent's, after fork/vfork), VmHWM belongs to the current
    image only, so the parent's memory does not leak into the child's figure."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ----------------------------------------------------------------------------------- parent side
def run_child(tool: str, inputs: list[Path], scratch: Path, threads: int, dendro_set: list[str] = ()) -> dict:
    """Run one worker subprocess; its wall time (s) and peak RSS (MB) from ``os.wait4``."""
    scratch.mkdir(parents=True, exist_ok=True)
    result = scratch / "result.json"
    result.unlink(missing_ok=True)
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        env[var] = str(threads)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", tool, "--result", str(result),
           "--scratch", str(scratch), *(["--dendro-set", *dendro_set] if dendro_set else []),
           "--", *map(str, inputs)]
    with open(scratch / "log.txt", "w") as log:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if result.exists():
        res = json.loads(result.read_text())
    else:
        tail = (scratch / "log.txt").read_text()[-800:]
        res = {"tool": tool, "status": "error", "trees": [], "timings_s": {},
               "message": f"worker exited with code {proc.returncode}: {tail.strip()[-300:]}"}
    res["wall_s"] = wall
    # the child's own VmHWM; ru_maxrss (kB) only when the child died before reporting it
    res["peak_rss_mb"] = res.get("vm_hwm_mb") or usage.ru_maxrss / 1024.0
    res["ru_maxrss_mb"] = usage.ru_maxrss / 1024.0
    res["exit_code"] = proc.returncode
    return res


def merge_stations(sim_dir: Path, merged: Path) -> int:
    """All stations of a simulated plot in station_01's frame, by the TRUE poses; → one LAZ."""
    import csv

    from stemmap.io import read_cloud, write_cloud
    from stemmap.register import Registration, merge_stations as merge

    with open(sim_dir / "truth_stations.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    clouds = [read_cloud(sim_dir / r["file"]) for r in rows]
    poses = [np.array([[float(r[f"m{i}{j}"]) for j in range(4)] for i in range(4)]) for r in rows]
    cloud = merge(clouds, Registration(poses, [r["file"] for r in rows], []))
    # as a registered export keeps them: the intensity and the station of every point
    cloud.attrs = {k: v for k, v in cloud.attrs.items() if k in ("intensity", "point_source_id")}
    write_cloud(merged, cloud)
    return len(cloud)


def station_files(sim_dir: Path) -> list[Path]:
    import csv

    with open(sim_dir / "truth_stations.csv", newline="") as f:
        return [sim_dir / r["file"] for r in csv.DictReader(f)]


def truth_poses(sim_dir: Path) -> list[np.ndarray]:
    from stemmap.evaluate import read_station_poses

    return read_station_poses(sim_dir / "truth_stations.csv")


def pose_errors(poses: list, truth: list[np.ndarray]) -> dict:
    """Largest translation (m) and heading (deg) error of estimated against true poses."""
    from stemmap.evaluate import pose_errors as errors

    dt, dr = errors([np.asarray(P) for P in poses], truth)
    return {"max_translation_error_m": float(dt.max()), "max_rotation_error_deg": float(dr.max()),
            "translation_errors_m": dt.tolist(), "rotation_errors_deg": dr.tolist()}


def simulate_plot(seed: int, sim_dir: Path, quick: bool) -> bool:
    """The simulated plot of one seed (cached: simulation time is not benchmarked); True if new."""
    import hashlib
    import shutil

    try:
        import stemmap.sim as sim
    except ImportError as exc:
        raise SystemExit(f"stemmap.sim.simulate is not available yet ({exc})") from None
    options = {"write_point_truth": False, **(QUICK_SIM if quick else {})}
    # the cache is valid for this seed, these options and this simulator source only
    h = hashlib.sha256(repr((seed, sorted(options.items()))).encode())
    for f in sorted(Path(sim.__file__).parent.glob("*.py")):
        h.update(f.read_bytes())
    key, key_file = h.hexdigest(), sim_dir / "bench_key.txt"
    if key_file.exists() and key_file.read_text() == key and (sim_dir / "truth_trees.csv").exists():
        return False
    shutil.rmtree(sim_dir, ignore_errors=True)
    sim.simulate("tls-slope", sim_dir, seed=seed, **options)
    key_file.write_text(key)
    return True


QUICK_SIM: dict = {}  # filled by --quick from what stemmap.sim.simulate accepts (see main)


REGIONS = {  # scored regions of a simulated plot, in the simulator's world frame (plot centre)
    "plot": "the 20 m tally plot (radius 20 m around the plot centre)",
    "belt": "the 30 × 10 m belt transect along the slope",
}


def _in_region(region: str, xy_world: np.ndarray) -> np.ndarray:
    x, y = xy_world[:, 0], xy_world[:, 1]
    return np.hypot(x, y) <= 20.0 if region == "plot" else (np.abs(x) <= 15.0) & (np.abs(y) <= 5.0)


def read_truth(sim_dir: Path):
    """Truth trees and saplings as one reference TreeSet (saplings are matchable non-targets,
    so a detected sapling is not a commission) and the output → world transform."""
    import csv

    from stemmap.evaluate import TreeSet

    def rows(name):
        with open(sim_dir / name, newline="") as f:
            return list(csv.DictReader(f))

    trees, saps = rows("truth_trees.csv"), rows("truth_saplings.csv")
    allr = trees + saps
    f = lambda k: np.array([float(r[k]) if r.get(k) not in (None, "") else np.nan for r in allr])  # noqa: E731
    ref = TreeSet(ids=[r["tree_id"] for r in trees] + ["s" + r["sapling_id"] for r in saps],
                  xy=np.column_stack([f("x"), f("y")]), dbh_cm=f("dbh_cm"), height_m=f("height_m"),
                  crown_base_m=f("crown_base_m"), volume_m3=f("volume_m3"),
                  top_visible=np.array([r.get("top_visible") == "1" for r in allr]),
                  source=str(sim_dir / "truth_trees.csv"))
    T_out = np.load(sim_dir / "truth_ground.npz")["T_world_to_out"]
    return ref, np.linalg.inv(T_out)


def accuracy(trees: list[dict], sim_dir: Path) -> dict:
    """Match trees (dicts with x, y, dbh_cm, height_m) to the truth with stemmap.evaluate
    (whole scan), then score each region of ``REGIONS``: targets are truth trees with DBH
    ≥ 7 cm inside it; detections are those (DBH ≥ 7 cm) whose position lies inside it."""
    from stemmap.evaluate import TreeSet, error_stats, evaluate

    def col(name):
        return np.array([np.nan if t.get(name) is None else float(t[name]) for t in trees], float)

    ref, T_world = read_truth(sim_dir)
    det = TreeSet(ids=[str(t.get("tree_id", k + 1)) for k, t in enumerate(trees)],
                  xy=np.array([[t["x"], t["y"]] for t in trees], float).reshape(-1, 2),
                  dbh_cm=col("dbh_cm"), height_m=col("height_m"),
                  crown_base_m=np.full(len(trees), np.nan), volume_m3=np.full(len(trees), np.nan))
    ev = evaluate(det, ref, min_dbh_cm=7.0, gate_m=0.5)
    to_world = lambda xy: xy @ T_world[:2, :2].T + T_world[:2, 3]  # noqa: E731
    ref_world = dict(zip(ref.ids, to_world(ref.xy)))
    det_world = dict(zip(det.ids, to_world(det.xy))) if len(det) else {}
    ref_dbh = dict(zip(ref.ids, ref.dbh_cm))
    out = {"n_detected_total": len(trees), "gate_m": 0.5, "min_dbh_cm": 7.0}
    for region in REGIONS:
        inside_ref = {i for i, w in ref_world.items() if _in_region(region, w[None])[0] and ref_dbh[i] >= 7.0}
        matched = [r for r in ev.rows if r["status"] == "matched" and r["ref_id"] in inside_ref]
        det_in = {i for i, w in det_world.items() if _in_region(region, w[None])[0]}
        counted = [i for i, d in zip(det.ids, det.dbh_cm) if i in det_in and d >= 7.0]
        comm = [r for r in ev.rows if r["status"] == "commission" and r["tree_id"] in det_in]
        g = lambda k: np.array([np.nan if r[k] is None else r[k] for r in matched], float)  # noqa: E731
        dbh, hgt = error_stats(g("dbh_cm"), g("dbh_ref_cm")), error_stats(g("height_m"), g("height_ref_m"))
        dxy = np.column_stack([g("x") - g("x_ref"), g("y") - g("y_ref")]) if matched else np.zeros((0, 2))
        out[region] = {
            "n_reference": len(inside_ref), "n_found": len(det_in), "n_detected": len(counted),
            "n_matched": len(matched),
            "n_commission": len(comm),
            "detection_rate": len(matched) / len(inside_ref) if inside_ref else None,
            "commission_rate": len(comm) / len(counted) if counted else None,
            "n_matched_without_dbh": int(np.isnan(g("dbh_cm")).sum()) if matched else 0,
            "dbh_n": dbh.n, "dbh_rmse_cm": dbh.rmse, "dbh_bias_cm": dbh.bias,
            "height_n": hgt.n, "height_rmse_m": hgt.rmse, "height_bias_m": hgt.bias,
            "position_rmse_m": float(np.sqrt(np.mean(np.sum(dxy ** 2, 1)))) if len(dxy) else None,
        }
    return out


def median(values):
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.median(vals) if vals else None


def bench(tool: str, inputs: list[Path], scratch: Path, reps: int, threads: int, dendro_set=()) -> dict:
    """``reps`` runs of one tool on one dataset → the first result plus median time/memory."""
    runs = [run_child(tool, inputs, scratch / f"rep{r + 1}", threads, dendro_set) for r in range(reps)]
    first = runs[0]
    return {
        "tool": tool, "status": first["status"], "message": first.get("message", ""),
        "trees": first["trees"], "details": first.get("details"), "poses": first.get("poses"),
        "n_trees": len(first["trees"]),
        "n_trees_all_reps": [len(r["trees"]) for r in runs],
        "wall_s": median(r["wall_s"] for r in runs),
        "compute_s": median(r["timings_s"].get("compute") for r in runs),
        "peak_rss_mb": median(r["peak_rss_mb"] for r in runs),
        "wall_s_all": [r["wall_s"] for r in runs], "peak_rss_mb_all": [r["peak_rss_mb"] for r in runs],
    }


# ------------------------------------------------------------------------------------- report
def _f(v, fmt="{:.2f}", pct=False):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return (fmt.format(100 * v) + " %") if pct else fmt.format(v)


def pooled(datasets: list[dict], tool: str, region: str) -> dict | None:
    """Accuracy over several simulated plots: counts summed, RMSEs pooled, biases weighted."""
    acc = [ds["tools"][tool]["accuracy"][region] for ds in datasets
           if tool in ds["tools"] and ds["tools"][tool].get("accuracy")]
    if not acc:
        return None
    S = lambda k: sum(a[k] for a in acc)  # noqa: E731

    def pool(n, rmse=None, bias=None):
        pairs = [(a[n], a[rmse or bias]) for a in acc if a[n] and a[rmse or bias] is not None
                 and math.isfinite(a[rmse or bias])]
        tot = sum(k for k, _ in pairs)
        if not tot:
            return None
        if rmse:
            return math.sqrt(sum(k * v * v for k, v in pairs) / tot)
        return sum(k * v for k, v in pairs) / tot

    return {"n_reference": S("n_reference"), "n_found": S("n_found"), "n_detected": S("n_detected"),
            "n_matched": S("n_matched"), "n_matched_without_dbh": S("n_matched_without_dbh"),
            "n_commission": S("n_commission"),
            "detection_rate": S("n_matched") / S("n_reference") if S("n_reference") else None,
            "commission_rate": S("n_commission") / S("n_detected") if S("n_detected") else None,
            "dbh_rmse_cm": pool("dbh_n", rmse="dbh_rmse_cm"), "dbh_bias_cm": pool("dbh_n", bias="dbh_bias_cm"),
            "height_rmse_m": pool("height_n", rmse="height_rmse_m"),
            "position_rmse_m": pool("n_matched", rmse="position_rmse_m")}


def markdown(report: dict) -> str:
    L = ["# stemmap vs dendromatics (3DFin defaults)", "",
         f"Command: `{report['command']}`  ", f"Date: {report['date']}  ",
         f"Machine: {report['machine']}  ",
         f"Versions: {', '.join(f'{k} {v}' for k, v in report['versions'].items())}  ",
         f"Threads per tool (OMP/BLAS): {report['threads']}; repetitions: {report['reps']} "
         "(medians of wall time and peak RSS; accuracy from the first run)"
         + ("; QUICK run (coarse simulation)" if report["quick"] else ""), ""]
    if report.get("dendro_set"):
        L[-1:-1] = [f"**dendromatics with NON-default parameters** {report['dendro_set']} "
                    "(all others: 3DFin's defaults)  "]
    sims = [ds for ds in report["datasets"] if ds.get("truth")]
    if sims:
        L += ["## Accuracy against the simulator's truth", "",
              "Regions: " + "; ".join(f"**{k}** = {v}" for k, v in REGIONS.items()) + ".", "",
              "| dataset | region | tool | status | truth trees | found | with DBH ≥ 7 | matched "
              "| matched, no DBH | detection | commission | DBH RMSE cm | DBH bias cm | height RMSE m "
              "| position RMSE m |",
              "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

        def row(name, region, tool, status, a):
            a = a or {}
            return (f"| {name} | {region} | {tool} | {status} | {a.get('n_reference', '–')} "
                    f"| {a.get('n_found', '–')} | {a.get('n_detected', '–')} | {a.get('n_matched', '–')} "
                    f"| {a.get('n_matched_without_dbh', '–')} "
                    f"| {_f(a.get('detection_rate'), '{:.1f}', True)} "
                    f"| {_f(a.get('commission_rate'), '{:.1f}', True)} "
                    f"| {_f(a.get('dbh_rmse_cm'))} | {_f(a.get('dbh_bias_cm'))} "
                    f"| {_f(a.get('height_rmse_m'))} | {_f(a.get('position_rmse_m'), '{:.3f}')} |")
        for region in REGIONS:
            for ds in sims:
                for tool, r in ds["tools"].items():
                    L.append(row(ds["name"], region, tool, r["status"], (r.get("accuracy") or {}).get(region)))
            if len(sims) > 1:
                for tool in TOOLS:
                    p = pooled(sims, tool, region)
                    if p:
                        L.append(row(f"**all {len(sims)} seeds**", region, tool, "pooled", p))
        L.append("")
    L += ["## Time and memory", "",
          "| dataset | tool | status | trees found | wall s | compute s | peak RSS MB |",
          "|---|---|---|---:|---:|---:|---:|"]
    for ds in report["datasets"]:
        for tool, r in ds["tools"].items():
            L.append(f"| {ds['name']} | {tool} | {r['status']} | {r['n_trees']} | {_f(r['wall_s'])} "
                     f"| {_f(r['compute_s'])} | {_f(r['peak_rss_mb'], '{:.0f}')} |")
    L += ["", "## Ratios (dendromatics ÷ stemmap; > 1: stemmap is faster / smaller)", "",
          "| dataset | wall time | compute time | peak RSS |", "|---|---:|---:|---:|"]
    for ds in report["datasets"]:
        q = ds.get("ratios")
        if q:
            L.append(f"| {ds['name']} | {_f(q['wall'])} | {_f(q['compute'])} | {_f(q['peak_rss'])} |")
        else:
            L.append(f"| {ds['name']} | n/a: a tool failed | – | – |")
    regs = [ds for ds in report["datasets"] if ds.get("registration")]
    if regs:
        L += ["", "## stemmap registration of the raw stations", "",
              "| dataset | status | wall s | compute s | peak RSS MB | max translation error m "
              "| max heading error deg |", "|---|---|---:|---:|---:|---:|---:|"]
        for ds in regs:
            g = ds["registration"]
            e = g.get("pose_errors") or {}
            L.append(f"| {ds['name']} | {g['status']} | {_f(g['wall_s'])} | {_f(g['compute_s'])} "
                     f"| {_f(g['peak_rss_mb'], '{:.0f}')} | {_f(e.get('max_translation_error_m'), '{:.3f}')} "
                     f"| {_f(e.get('max_rotation_error_deg'), '{:.3f}')} |")
    notes = [(ds["name"], t, r["message"]) for ds in report["datasets"]
             for t, r in list(ds["tools"].items()) + [("stemmap-register", ds.get("registration") or {})]
             if r and r.get("message")]
    for ds in report["datasets"]:
        det = (ds["tools"].get("dendromatics") or {}).get("details") or {}
        if det.get("normalization_warning"):
            notes.append((ds["name"], "dendromatics", "3DFin's normalisation check warns (area "
                          f"discrepancy {det['normalization_discrepancy_pct']:.1f} %: 3DFin prints "
                          "'potential error in the terrain modelling')"))
    if notes:
        L += ["", "## Messages", ""] + [f"- {n} / {t}: {m}" for n, t, m in notes]
    L += ["", "Notes: matching by optimal one-to-one assignment within a 0.5 m gate "
          "(stemmap.evaluate) against all truth trees and saplings of the scan. Per region: found = "
          "trees a tool reports located inside it; with DBH ≥ 7 = those with a measured DBH of at "
          "least 7 cm (the detections); detection = matched truth trees with DBH ≥ 7 cm inside it "
          "/ such trees; commission = unmatched detections / detections. "
          "dendromatics trees whose DBH 3DFin could not compute (located from the axis, DBH 0) "
          "count in detection when matched, but not among the detections. wall = whole child "
          "process (interpreter, imports, reading the LAZ, processing; stemmap also writes "
          "trees.csv and cloud.laz); compute = from the file to the trees, timed inside the child: "
          "reading the LAZ (the same reader for both) and processing, without imports and "
          "without stemmap's writing of its outputs. The simulated stations are "
          "merged with the true poses; stemmap's own registration is timed separately.", ""]
    return "\n".join(L)


def ratios(tools: dict) -> dict | None:
    s, d = tools.get("stemmap"), tools.get("dendromatics")
    if not s or not d or s["status"] != "ok" or d["status"] != "ok":
        return None  # a ratio against a failed run would mean nothing

    def q(k):
        return d[k] / s[k] if s.get(k) and d.get(k) else None
    return {"wall": q("wall_s"), "compute": q("compute_s"), "peak_rss": q("peak_rss_mb")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 3], help="simulated plots (none: real scan only)")
    ap.add_argument("--reps", type=int, default=3, help="repetitions per tool and dataset (medians)")
    ap.add_argument("--quick", action="store_true", help="coarse simulation, 1 repetition: a smoke run")
    ap.add_argument("--threads", type=int, default=1, help="OMP/BLAS threads per tool process")
    ap.add_argument("--tools", nargs="+", default=list(TOOLS), choices=TOOLS)
    ap.add_argument("--real", type=Path, default=REAL, help="real scan (no tally); '' to skip")
    ap.add_argument("--no-register", action="store_true", help="skip stemmap's registration timing")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/stemmap-bench"))
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--dendro-set", nargs="+", default=[], metavar="NAME=VALUE",
                    help="NON-default dendromatics parameters (names of peer_dendromatics.DEFAULTS), "
                         "for a sensitivity run; the default is 3DFin's defaults")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--scratch", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("inputs", nargs="*", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        worker(a.worker, a.inputs, a.result, a.scratch, parse_overrides(a.dendro_set))
        return 0

    import importlib.metadata as md

    import stemmap

    command = "python " + " ".join(shlex.quote(x) for x in [os.path.relpath(__file__)] + sys.argv[1:])
    reps = 1 if a.quick and a.reps == 3 else a.reps
    if a.quick:
        QUICK_SIM.update(_quick_options())
    work = a.workdir / ("quick" if a.quick else "full")
    versions = {"stemmap": stemmap.__version__, "dendromatics": md.version("dendromatics"),
                "numpy": np.__version__, "python": platform.python_version()}
    report = {"command": command, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
              "machine": f"{platform.machine()}, {os.cpu_count()} CPU(s), {platform.platform()}",
              "versions": versions, "threads": a.threads, "reps": reps, "quick": a.quick,
              "quick_sim_options": dict(QUICK_SIM), "dendro_set": parse_overrides(a.dendro_set),
              "datasets": []}

    def say(msg):
        print(msg, flush=True)

    for seed in a.seeds:
        name = f"tls-slope seed {seed}"
        sim_dir = work / f"sim_seed{seed}"
        say(f"[{name}] simulating → {sim_dir}")
        fresh = simulate_plot(seed, sim_dir, a.quick)
        merged = work / f"merged_seed{seed}.laz"
        if fresh or not merged.exists():
            n = merge_stations(sim_dir, merged)
            say(f"[{name}] merged {n} points (true poses) → {merged}")
        ds = {"name": name, "cloud": str(merged), "truth": str(sim_dir / "truth_trees.csv"), "tools": {}}
        for tool in a.tools:
            say(f"[{name}] {tool} × {reps}")
            r = bench(tool, [merged], work / f"seed{seed}" / tool, reps, a.threads, a.dendro_set)
            r["accuracy"] = accuracy(r["trees"], sim_dir)
            ds["tools"][tool] = r
            say(f"    {r['status']}: {r['n_trees']} trees, wall {r['wall_s']:.2f} s, "
                f"peak {r['peak_rss_mb']:.0f} MB {r['message'][:120]}")
        if "stemmap" in a.tools and not a.no_register:
            say(f"[{name}] stemmap registration of {len(station_files(sim_dir))} stations × {reps}")
            g = bench("stemmap-register", station_files(sim_dir), work / f"seed{seed}" / "register",
                      reps, a.threads)
            if g["poses"]:
                g["pose_errors"] = pose_errors(g["poses"], truth_poses(sim_dir))
            ds["registration"] = g
            say(f"    {g['status']}: wall {g['wall_s']:.2f} s {g['message'][:120]}")
        ds["ratios"] = ratios(ds["tools"])
        report["datasets"].append(ds)

    if str(a.real) not in ("", "."):
        name = f"real {a.real.name}"
        ds = {"name": name, "cloud": str(a.real), "truth": None, "tools": {}}
        for tool in a.tools:
            say(f"[{name}] {tool} × {reps}")
            r = bench(tool, [a.real], work / "real" / tool, reps, a.threads, a.dendro_set)
            r["accuracy"] = None
            ds["tools"][tool] = r
            say(f"    {r['status']}: {r['n_trees']} trees, wall {r['wall_s']:.2f} s, "
                f"peak {r['peak_rss_mb']:.0f} MB {r['message'][:160]}")
        ds["ratios"] = ratios(ds["tools"])
        report["datasets"].append(ds)

    text = markdown(report)
    a.out.mkdir(parents=True, exist_ok=True)
    stem = "latest-quick" if a.quick else "latest"
    (a.out / f"{stem}.md").write_text(text)
    (a.out / f"{stem}.json").write_text(json.dumps(report, indent=1, default=_json_default))
    print()
    print(text)
    print(f"wrote {a.out / (stem + '.md')} and {a.out / (stem + '.json')}")
    return 0


def parse_overrides(items: list[str]) -> dict:
    """``["number_points_section=20", ...]`` → typed overrides of peer_dendromatics.DEFAULTS."""
    sys.path.insert(0, str(HERE))
    from peer_dendromatics import DEFAULTS

    out = {}
    for it in items or []:
        k, sep, v = it.partition("=")
        if not sep or k not in DEFAULTS:
            raise SystemExit(f"--dendro-set: {it!r} is not NAME=VALUE with NAME one of {', '.join(DEFAULTS)}")
        out[k] = type(DEFAULTS[k])(float(v)) if isinstance(DEFAULTS[k], int) else float(v)
    return out


def _quick_options() -> dict:
    """Coarse-simulation options for --quick (0.5° beam step instead of 0.25°: ~4× fewer points)."""
    from dataclasses import fields

    from stemmap.sim import ScenarioOptions

    names = {f.name for f in fields(ScenarioOptions)}
    return {k: v for k, v in {"angular_step_deg": 0.5}.items() if k in names}


if __name__ == "__main__":
    sys.exit(main())
