"""The tiled inventory: one command for a laptop and a cluster, resumable.

read the headers → plan the tiles → (1) first pass over the blocks: boxes and samples →
the survey's ground and slice spacings (on the client, from the samples: the same as an
untiled run's) → (2) every unfinished tile on the Dask workers: its stems measured one by one,
then (with the stand figures of all the tiles' own stems) the trees it owns, kept in
``OUT/tiles/`` as each finishes → merge: tree ids, trees.csv, trees.gpkg, summary.json,
report.html → (3) the classified cloud, one LAZ per tile in ``OUT/cloud/``.

Dask reruns a task whose worker died (``distributed.scheduler.allowed-failures``); a run that
is stopped keeps its finished tiles, and the same command resumes it.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..config import Config
from ..errors import NoTreesError, StemmapError
from ..inventory import diameter_classes, plot_figures, write_trees_csv
from ..io.atomic import write_text
from ..progress import Steps
from . import work
from .layout import make_tiles
from .source import ATTRS, Survey
from .state import WorkFolder, tree_from_json

FIRST_PASS_POINTS = 2_000_000  # points per first-pass task (runs of whole blocks)
MAX_REPORT_POINTS = 200_000


@dataclass
class TiledResult:
    trees: list
    summary: dict
    written: list[Path]


def _client(workers: int, scheduler: str | None, memory_limit: str | None):
    """A Dask client: of the given scheduler, else of a LocalCluster of ``workers`` processes
    with one thread each (the tiles' numpy work holds the GIL in places)."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        import dask

        try:  # (the wait: dask's distributed.comm.timeouts.connect, 30 s by default)
            return Client(scheduler, timeout=dask.config.get("distributed.comm.timeouts.connect")), None
        except (OSError, TimeoutError) as exc:
            raise StemmapError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    from ..parallel import cpu_count
    n = workers or cpu_count()
    # (the dashboard on a free port: a user's own cluster may hold dask's 8787)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                           memory_limit=memory_limit or "auto", silence_logs=50)
    return Client(cluster), cluster


def plan_of(survey: Survey, tile_size: float, buffer: float, cfg: Config) -> dict:
    return {"version": __version__, "inputs": [f.fingerprint() for f in survey.files],
            "tile_size_m": tile_size, "buffer_m": buffer, "settings": cfg.model_dump(mode="json")}


def inventory_tiled(paths: list[Path], out: Path, cfg: Config, *, tile_size: float, buffer: float,
                    workers: int = 0, scheduler: str | None = None, force: bool = False, quiet: bool = False,
                    reference: Path | None = None, write_report: bool = True, cloud: bool = True,
                    memory_limit: str | None = None, crs: str | None = None) -> TiledResult:
    """The inventory of a survey too large for memory, tile by tile on Dask (see the module).

    A LocalCluster starts its workers as new processes that import the caller's main module:
    call this from under ``if __name__ == "__main__":`` in a script."""
    from ..pipeline import parse_crs

    if tile_size <= 0 or buffer < 0:
        raise StemmapError("--tile-size must be positive and --buffer not negative (metres)")
    if buffer < 2.0:
        raise StemmapError(f"--buffer {buffer:g} m is too small: a stem near a tile's edge must be seen whole "
                           "(its column reaches 1 m beyond its bark); use at least 2 m (3 m recommended)")
    t0 = time.time()
    survey = Survey.open(list(paths))
    if crs:
        survey.crs = parse_crs(crs)
    tiles = make_tiles(survey.bounds, tile_size, buffer)
    folder = WorkFolder(out, plan_of(survey, tile_size, buffer, cfg), force)
    info: dict = {"tile_size_m": tile_size, "buffer_m": buffer, "tiles": len(tiles), "resumed": folder.resumed}
    with Steps(quiet) as steps:
        client, cluster = _client(workers, scheduler, memory_limit)
        try:
            info["workers"] = len(client.scheduler_info()["workers"])
            if client.dashboard_link:
                steps.note(f"Dask dashboard: {client.dashboard_link}")
            info["scheduler"] = scheduler or "LocalCluster"
            survey.parts_dir = str(folder.dir / "parts")
            state = folder.load_survey()
            if state is None:
                state = _first_pass(client, survey, tiles, cfg, steps)
                folder.save_survey(state)
            else:
                steps.note("first pass: kept from the interrupted run")
            survey.parts, survey.attrs = state["parts"], state["attrs"]
            trees, counts = _second_pass(client, survey, tiles, state["spacings"], cfg, folder, steps)
            info.update(counts)
            trees = _number(trees)
            if not trees:
                raise NoTreesError(f"no trees found in any of the {len(tiles)} tiles")
            if cloud:
                info.update(_third_pass(client, survey, tiles, trees, folder, steps))
            folder.remove_parts()  # (the tiles' inputs: not needed once every tile is done)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        summary = _summary(paths, survey, trees, state, cfg, info, steps, t0)
        written = _write_outputs(Path(out), trees, summary, survey, state, reference, write_report, steps, t0)
    return TiledResult(trees, summary, written)


def _first_pass(client, survey: Survey, tiles, cfg: Config, steps: Steps) -> dict:
    """(1) Every block cut into the tiles' parts, and the coordinate-hashed samples; the ground
    and the slice spacings."""
    from ..stems.detect import slice_spacings
    from ..terrain import fit_ground

    n = survey.points
    fit_points = cfg.terrain.fit_points
    per = max(1, FIRST_PASS_POINTS // max(1, max((b.count for b in survey.blocks), default=1)))
    runs = [list(range(k, min(k + per, len(survey.blocks)))) for k in range(0, len(survey.blocks), per)]
    # (the survey goes with every task, not scattered: a task whose worker died is rerun from
    # the scheduler's copy, while scattered data dies with the workers that hold it)
    futures = [client.submit(work.sample_blocks, survey, r, tiles, n, fit_points, pure=False) for r in runs]
    copc = [i for i, f in enumerate(survey.files) if f.copc]
    futures += [client.submit(work.sample_copc, survey, i, t, n, fit_points, pure=False) for i in copc for t in tiles]
    results = _gather(client, futures, steps, f"First pass over {n:,} points")
    parts: dict[str, list[int]] = {}
    for r in results:
        for k, names in zip(r["blocks"], r["parts"]):
            for name in names:
                parts.setdefault(name, []).append(k)
    parts = {name: sorted(ks) for name, ks in parts.items()}
    attrs = tuple(a for a in ATTRS if any(a in r["attrs"] for r in results))
    g = np.concatenate([r["ground"] for r in results])
    s = np.concatenate([r["spacing"] for r in results])
    cells = np.unique(np.concatenate([r["cells"] for r in results]))
    with steps.step("Fitting the ground"):
        ground = fit_ground(g, cfg.terrain, sampled=True)
        spacings = slice_spacings(s, ground.height_above(s), cfg.stems, sample=np.ones(len(s), bool))
    pick = np.linspace(0, len(g) - 1, min(len(g), MAX_REPORT_POINTS)).astype(int)
    return {"parts": parts, "attrs": attrs, "ground": ground, "spacings": spacings, "scanned_m2": float(len(cells)),
            "report_sample": g[pick], "first_pass_peak_rss_mb": max(r["peak_rss_mb"] for r in results)}


def _gather(client, futures, steps: Steps, label: str, on_result=None) -> list:
    """Results of ``futures`` in the order given, with a progress bar; ``on_result(r)`` as
    each arrives (in the order they finish)."""
    from dask.distributed import as_completed
    from distributed.scheduler import KilledWorker

    index = {f.key: i for i, f in enumerate(futures)}
    out = [None] * len(futures)
    with steps.step(label, total=len(futures)) as advance:
        for f in as_completed(futures):
            try:
                r = f.result()
            except KilledWorker:
                raise StemmapError(f"{label}: a task killed its worker again and again (out of memory?); the "
                                   "finished tiles are kept: rerun with a larger --memory-limit or fewer "
                                   "--workers and the same -o to resume (or a smaller --tile-size and --force "
                                   "to start over)") from None
            i = index[f.key]
            out[i] = r
            if on_result is not None:
                on_result(r)
            f.release()
            advance()
    return out


def _second_pass(client, survey, tiles, spacings, cfg, folder: WorkFolder, steps: Steps):
    """(2) Every tile without a result: its stems measured one by one (kept in the work
    folder), the survey's stand figures from every tile's own stems, then its trees; each
    result kept in the work folder as it arrives."""
    from ..stems.measure import stand_figures

    todo_a = [t for t in tiles if folder.measured(t.name) is None]
    todo_b = [t for t in tiles if folder.done(t.name) is None]
    reused = len(tiles) - len(todo_b)
    if reused:
        steps.note(f"{reused} of {len(tiles)} tiles finished before: kept")
    ground_file = folder.ground_file()  # (read by each worker from the work folder, once)
    stats: dict[str, dict] = {}

    def keep_a(r):
        folder.save_measured(r)
        stats[r["tile"]] = {k: r[k] for k in ("points", "seconds", "peak_rss_mb")}

    futures = [client.submit(work.measure_tile, survey, t, ground_file, spacings, cfg, str(folder.state_path(t.name)),
                             pure=False) for t in todo_a]
    _gather(client, futures, steps, f"Tiles: {len(todo_a)} to measure", keep_a)
    stand = stand_figures([folder.measured(t.name)["stand"] for t in tiles])

    def keep_b(r):
        folder.save_tile(r)
        s = stats.setdefault(r["tile"], {"points": 0, "seconds": 0.0, "peak_rss_mb": 0.0})
        s["seconds"] += r["seconds"]
        s["peak_rss_mb"] = max(s["peak_rss_mb"], r["peak_rss_mb"])

    futures = [client.submit(work.finish_tile, survey, t, ground_file, stand, cfg, str(folder.state_path(t.name)), pure=False)
               for t in todo_b]
    _gather(client, futures, steps, f"Tiles: {len(todo_b)} to finish", keep_b)
    trees = [tree_from_json(d) for t in tiles for d in folder.done(t.name)["trees"]]
    done = list(stats.values())
    return trees, {"tiles_reused": reused, "tiles_computed": len(todo_b), "tiles_measured": len(todo_a),
                   "points_read": int(sum(s["points"] for s in done)),
                   "worker_peak_rss_mb": max((s["peak_rss_mb"] for s in done), default=None),
                   "tile_seconds": sorted(round(s["seconds"], 3) for s in done),
                   "stand": {"taper": stand.taper, "noise_m": stand.noise_m, "spacing_m": stand.spacing_m}}


def _number(trees: list) -> list:
    """Tree ids 1… in the order of an untiled run's (by y, then x)."""
    trees = sorted(trees, key=lambda t: (t.y, t.x))
    for k, t in enumerate(trees, start=1):
        t.tree_id = k
    return trees


def _third_pass(client, survey, tiles, trees, folder: WorkFolder, steps: Steps) -> dict:
    """(3) The classified cloud, ``OUT/cloud/<tile>.laz``."""
    cloud_dir = folder.out / "cloud"
    cloud_dir.mkdir(exist_ok=True)
    xy = np.array([[t.x, t.y] for t in trees])
    todo = [t for t in tiles if not folder.cloud_done(t.name)]
    ground_file = folder.ground_file()  # (read by each worker from the work folder, once)
    futures = []
    for t in todo:
        x0, y0, x1, y1 = t.box
        near = [trees[i] for i in np.flatnonzero((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))]
        futures.append(client.submit(work.write_tile_cloud, survey, t, ground_file, near, str(cloud_dir / f"{t.name}.laz"),
                                     pure=False))
    res = _gather(client, futures, steps, f"Cloud: {len(todo)} tiles to write", folder.save_cloud)
    return {"cloud_tiles_written": len(todo),
            "cloud_peak_rss_mb": max((r["peak_rss_mb"] for r in res), default=None)}


def _summary(paths, survey: Survey, trees, state, cfg: Config, info: dict, steps: Steps, t0: float) -> dict:
    from ..pipeline import run_info, stand_area_m2

    area = min(stand_area_m2(trees), state["scanned_m2"])
    info["points"] = survey.points
    info["first_pass_peak_rss_mb"] = state.get("first_pass_peak_rss_mb")
    return {"version": __version__, "n_trees": len(trees), "plot": plot_figures(trees, area),
            "diameter_classes": diameter_classes(trees, 5.0, area), "inputs": [str(p) for p in paths],
            "offset": survey.offset.tolist(), "ground_slope_deg": state["ground"].slope_deg(), "crs": survey.crs,
            "survey_date": max((f.date for f in survey.files if f.date), default=None),
            "area_method": "convex hull of the stems widened by half the stem spacing", "tiles": info,
            "run": run_info(paths, cfg, steps, t0)}


def _write_outputs(out: Path, trees, summary, survey: Survey, state, reference, report: bool, steps: Steps,
                   t0: float) -> list[Path]:
    """trees.csv, trees.gpkg, trees.geojson, report.html, summary.json (each atomically)."""
    from ..io.gis import write_trees_gis
    from ..pipeline import _json_default

    written = [out / "trees.csv", out / "trees.gpkg", out / "trees.geojson"]
    evaluation = None
    with steps.step("Writing outputs"):
        write_trees_csv(out / "trees.csv", trees, survey.offset)
        write_trees_gis(out / "trees.gpkg", out / "trees.geojson", trees, survey.offset, survey.crs)
        if reference is not None:
            from ..evaluate import evaluate as run_evaluate, read_reference
            evaluation = run_evaluate(trees, read_reference(reference), offset=survey.offset)
            summary["evaluation"] = evaluation.summary() if hasattr(evaluation, "summary") else None
    if report:
        from ..report.html import write_report
        with steps.step("Writing report.html"):
            sample = state["report_sample"]
            write_report(out / "report.html", trees, summary, stations=None, evaluation=evaluation,
                         cloud_sample=sample, cloud_hag=state["ground"].height_above(sample),
                         run_info=summary.get("run"), offset=survey.offset)
            written.append(out / "report.html")
    summary["run"]["timings_s"]["total"] = round(time.time() - t0, 3)
    write_text(out / "summary.json", json.dumps(summary, indent=2, default=_json_default))
    written.append(out / "summary.json")
    written += sorted((out / "cloud").glob("*.laz"))
    return written
