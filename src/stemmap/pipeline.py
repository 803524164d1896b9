"""Pipelines: compose the modules into the commands' work. The CLI only parses and calls these.

inventory: read → (register the stations) → merge → ground → stems → measure → outputs.
"""
from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .cloud import Cloud
from .config import Config
from .errors import NoTreesError, StemmapError
from .inventory import Tree, diameter_classes, plot_figures, write_trees_csv
from .io import read_cloud, write_cloud
from .io.atomic import OutputDir, write_text
from .parallel import Background
from .progress import Steps
from .terrain import fit_ground

# classes written to cloud.laz (ASPRS: 2 ground, 3/4/5 low/medium/high vegetation; 64 = stem,
# from the user-definable range of LAS 1.4)
CLASS_GROUND, CLASS_LOW, CLASS_MEDIUM, CLASS_HIGH, CLASS_STEM = 2, 3, 4, 5, 64


@dataclass
class Plot:
    """Optional plot crop in the output frame: a circle (centre, radius in m) or a polygon
    (``plot.PlotPolygon``)."""
    centre: tuple[float, float] | None = None
    radius_m: float | None = None
    polygon: object | None = None

    @property
    def crops(self) -> bool:
        return self.radius_m is not None or self.polygon is not None

    @property
    def area_m2(self) -> float | None:
        if self.polygon is not None:
            return self.polygon.area_m2
        return np.pi * self.radius_m ** 2 if self.radius_m is not None else None

    def mask(self, cloud: Cloud) -> np.ndarray:
        if self.polygon is not None:
            return self.polygon.contains(cloud.xyz, offset=cloud.offset)
        if self.radius_m is None:
            return np.ones(len(cloud), bool)
        xy = cloud.absolute[:, :2]
        c = np.asarray(self.centre) if self.centre is not None else np.median(xy, axis=0)
        return np.hypot(*(xy - c).T) <= self.radius_m


@dataclass
class Result:
    trees: list[Tree]
    summary: dict
    written: list[Path] = field(default_factory=list)


def read_stations(paths: list[Path], steps: Steps) -> list[Cloud]:
    """Read every input file (each checked: exists, readable, non-empty, finite)."""
    clouds = []
    with steps.step(f"Reading {len(paths)} file(s)", total=len(paths)) as advance:
        for p in paths:
            clouds.append(read_cloud(p))
            advance()
    return clouds


def parse_crs(text: str) -> str:
    """A CRS given by the user (``EPSG:32632``, a WKT, a PROJ string) as WKT; a one-line error
    when pyproj does not know it."""
    import pyproj

    try:
        return pyproj.CRS.from_user_input(text).to_wkt()
    except pyproj.exceptions.CRSError:
        raise StemmapError(f"--crs {text!r}: not a coordinate reference system pyproj knows "
                           "(e.g. EPSG:32632 for UTM zone 32N)") from None


def register(clouds: list[Cloud], cfg: Config, steps: Steps):
    """Register every station into the frame of the first; returns (registration, merged cloud)."""
    from .register.stations import merge_stations, register_stations

    with steps.step(f"Registering {len(clouds)} stations", total=len(clouds)) as advance:
        reg = register_stations(clouds, cfg, progress=advance)
    return reg, merge_stations(clouds, reg)


def scanned_area_m2(xyz: np.ndarray, cell: float = 1.0) -> float:
    """Area covered by the scan: occupied cells of a 1 m grid."""
    i = np.floor(xyz[:, 0] / cell).astype(np.int64)  # column by column: no (N, 2) temporaries
    j = np.floor(xyz[:, 1] / cell).astype(np.int64)
    i -= i.min()
    j -= j.min()
    ny = int(j.max()) + 1
    occupied = np.zeros((int(i.max()) + 1) * ny, bool)
    occupied[i * ny + j] = True
    return float(occupied.sum() * cell * cell)


def stand_area_m2(trees: list[Tree]) -> float:
    """Area the stand figures refer to when no plot is given: the convex hull of the stems,
    widened by half the median distance between neighbouring stems (Steiner's formula:
    area + perimeter·b + π b²), since each stem stands for the ground around it."""
    from scipy.spatial import ConvexHull, QhullError, cKDTree

    xy = np.array([[t.x, t.y] for t in trees])
    if len(xy) < 2:
        return float("nan")
    d, _ = cKDTree(xy).query(xy, k=2)
    b = 0.5 * float(np.median(d[:, 1]))
    try:
        hull = ConvexHull(xy)
        area, perimeter = hull.volume, hull.area  # in 2D: volume = area, area = perimeter
    except QhullError:  # stems on a line
        area, perimeter = 0.0, 2 * float(np.ptp(xy, axis=0).max())
    return area + perimeter * b + np.pi * b * b


def classify_points(hag: np.ndarray, tree_id: np.ndarray) -> np.ndarray:
    """Classification per point: ground 2, vegetation 3/4/5 by height, 64 for stem points
    (those with a tree_id above the ground)."""
    cls = np.full(len(hag), CLASS_HIGH, np.uint8)
    cls[hag < 2.0] = CLASS_MEDIUM
    cls[hag < 0.5] = CLASS_LOW
    cls[np.abs(hag) <= 0.1] = CLASS_GROUND
    cls[(tree_id > 0) & (hag > 0.1)] = CLASS_STEM
    return cls


def run_info(paths, cfg: Config, steps: Steps, t0: float) -> dict:
    import laspy
    import scipy

    return {"inputs": [str(p) for p in paths], "version": __version__,
            "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "laspy": laspy.__version__, "started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t0)),
            "timings_s": steps.timings, "settings": cfg.model_dump(mode="json")}


def inventory(paths: list[Path], out: Path, cfg: Config, *, force: bool = False, quiet: bool = False,
              plot: Plot | None = None, reference: Path | None = None, write_report: bool = True,
              crs: str | None = None, trajectory: Path | None = None) -> Result:
    """The whole inventory of one plot: stations → registered cloud → trees and outputs.
    ``crs``: the CRS of the input coordinates (overrides the files' own); ``trajectory``: the
    sensor's TUM trajectory of a mobile map (with the points' gps_time: the range to each
    stem, for the beam-divergence correction of the reference slices)."""
    from .stems.detect import detect_stems
    from .stems.measure import measure_stems
    from .stems.reference import footprint_summary

    t0 = time.time()
    crs = parse_crs(crs) if crs else None
    outdir = OutputDir(out, force)
    try:
        with Steps(quiet) as steps:
            clouds = read_stations(paths, steps)
            if crs is not None:
                for c in clouds:
                    if c.crs and not _same_crs(c.crs, crs):
                        steps.log(f"{Path(c.source).name}: its CRS is replaced by --crs")
                    c.crs = crs
            reg = None
            if len(clouds) > 1:
                reg, cloud = register(clouds, cfg, steps)
            else:
                cloud = clouds[0]
            if plot is not None and plot.crops:
                cloud = cloud.subset(plot.mask(cloud))
                if len(cloud) == 0:
                    raise StemmapError("the plot crop contains no points")
            traj = None
            if trajectory is not None:
                from .stems.footprint import read_tum
                traj = read_tum(trajectory).shifted(cloud.offset)
            xyz = cloud.xyz
            with steps.step("Fitting the ground"):
                # the column index of the measurement and the scanned area need x, y only: both
                # are computed beside the ground fit
                columns = Background(_columns_and_area, xyz, bool(plot and plot.crops))
                ground = fit_ground(xyz, cfg.terrain)
                hag = ground.height_above(xyz)
                index, scanned = columns.result()  # (ready before the detection forks its workers)
            where = Path(cloud.source).name if reg is None else f"registered cloud of {len(clouds)} stations"
            try:
                with steps.step("Detecting stems"):
                    candidates = detect_stems(xyz, hag, cfg.stems, seed=cfg.seed, workers=cfg.workers)
                with steps.step("Measuring stems", total=len(candidates)) as advance:
                    trees = measure_stems(xyz, ground, candidates, cfg, hag=hag, seed=cfg.seed, progress=advance,
                                          intensity=cloud.attrs.get("intensity"),
                                          source=cloud.attrs.get("point_source_id"), index=index,
                                          gps_time=cloud.attrs.get("gps_time"), trajectory=traj)
            except NoTreesError as exc:
                raise NoTreesError(f"{where}: no trees found: {exc}") from None
            if plot and plot.crops:
                area, area_method = plot.area_m2, "plot polygon" if plot.polygon is not None else "plot circle"
            else:
                area = min(stand_area_m2(trees), scanned)
                area_method = "convex hull of the stems widened by half the stem spacing"
            summary = {
                "version": __version__, "n_trees": len(trees), "plot": plot_figures(trees, area),
                "diameter_classes": diameter_classes(trees, 5.0, area),
                "inputs": [str(p) for p in paths], "offset": cloud.offset.tolist(),
                "ground_slope_deg": ground.slope_deg(), "crs": cloud.crs, "area_method": area_method,
                # the survey date: the inputs' latest LAS creation date (remeasure's default date)
                "survey_date": cloud.date.isoformat() if cloud.date else None,
                **({"trajectory": _trajectory_xy(traj, cloud.offset)} if traj is not None else {}),
                "footprint_correction": footprint_summary(cfg.measure.divergence_mrad, cfg.measure.divergence_k,
                                                          cfg.measure.divergence_model, cloud.attrs.get("gps_time"),
                                                          traj),
            }
            rows = None
            if reg is not None:
                rows = reg.rows()
                reg.write_csv(outdir.path("stations.csv"))
                summary["stations"] = rows
            evaluation = None
            if reference is not None:
                from .evaluate import evaluate as run_evaluate, read_reference
                evaluation = run_evaluate(trees, read_reference(reference), offset=cloud.offset)
                summary["evaluation"] = evaluation.summary() if hasattr(evaluation, "summary") else None
            summary["run"] = run_info(paths, cfg, steps, t0)
            write_tree_outputs(outdir, steps, trees, summary, cloud, hag, index=index, stations=rows,
                               evaluation=evaluation, report=write_report, t0=t0)
        written = outdir.commit()
    except BaseException:
        outdir.abort()
        raise
    return Result(trees, summary, written)


MAX_REPORT_POINTS = 200_000  # the report's 3D view: a random sample of the cloud


def write_tree_outputs(outdir: OutputDir, steps: Steps, trees: list[Tree], summary: dict, cloud: Cloud,
                       hag: np.ndarray, *, index=None, stations: list[dict] | None = None, evaluation=None,
                       report: bool = True, t0: float | None = None) -> None:
    """Step 6, the same for every command that produces trees: trees.csv, trees.gpkg,
    trees.geojson, cloud.laz (classes, ``tree_id``, the CRS), report.html and summary.json
    into ``outdir`` (``summary["run"]`` made by the caller; ``stations`` for the report's
    map). cloud.laz is compressed in a thread meanwhile, and always
    finished before this returns or raises, so the folder is never removed under it."""
    from .io.gis import write_trees_gis
    from .stems.measure import label_points

    cloud_job = None
    try:
        with steps.step("Writing outputs"):
            tid = label_points(cloud.xyz, hag, trees, index=index).astype(np.uint32)
            cls = classify_points(hag, tid)
            kept = {k: cloud.attrs[k] for k in ("intensity", "point_source_id") if k in cloud.attrs}
            out_cloud = Cloud(cloud.xyz, cloud.offset, {"classification": cls, "tree_id": tid, **kept}, cloud.crs)
            # the cloud (compressed on other threads: the GIL is free) beside the other files
            cloud_job = Background(write_cloud, outdir.path("cloud.laz"), out_cloud)
            write_trees_csv(outdir.path("trees.csv"), trees, cloud.offset)
            write_trees_gis(outdir.path("trees.gpkg"), outdir.path("trees.geojson"), trees, cloud.offset, cloud.crs)
        if report:
            from .report.html import write_report
            with steps.step("Writing report.html"):
                n = len(cloud)
                pick = np.random.default_rng(0).choice(n, MAX_REPORT_POINTS, replace=False) if n > MAX_REPORT_POINTS \
                    else slice(None)
                write_report(outdir.path("report.html"), trees, summary, stations=stations, evaluation=evaluation,
                             cloud_sample=cloud.xyz[pick], cloud_hag=hag[pick], run_info=summary.get("run"),
                             offset=cloud.offset)
        with steps.step("Finishing cloud.laz"):  # (the rest of its compression, if any)
            cloud_job.result()
        if t0 is not None and "run" in summary:
            summary["run"]["timings_s"]["total"] = round(time.time() - t0, 3)
        write_text(outdir.path("summary.json"), json.dumps(summary, indent=2, default=_json_default))
    finally:
        if cloud_job is not None:  # (a no-op when it has finished; on an error: let it end first)
            try:
                cloud_job.result()
            except BaseException:
                pass


def _trajectory_xy(traj, offset, most: int = 2000) -> dict:
    """The sensor's path for the report's map (output frame, at most ``most`` points)."""
    step = max(1, len(traj.t) // most)
    xy = traj.xyz[::step, :2] + np.asarray(offset, float)[:2]
    return {"x": xy[:, 0].round(3).tolist(), "y": xy[:, 1].round(3).tolist()}


def _same_crs(a: str, b: str) -> bool:
    import pyproj

    try:
        return pyproj.CRS.from_user_input(a).equals(pyproj.CRS.from_user_input(b))
    except pyproj.exceptions.CRSError:
        return False


def _columns_and_area(xyz: np.ndarray, cropped: bool):
    """The ``ColumnIndex`` of the cloud and its ``scanned_area_m2`` (None for a plot crop,
    whose area is the circle's)."""
    from .stems.measure import ColumnIndex

    return ColumnIndex(xyz[:, :2]), (None if cropped else scanned_area_m2(xyz))


def register_only(paths: list[Path], out: Path, cfg: Config, *, force: bool = False, quiet: bool = False) -> Result:
    """Registration only: stations.csv and merged.laz."""
    if len(paths) < 2:
        raise StemmapError("register needs at least two station files")
    outdir = OutputDir(out, force)
    try:
        with Steps(quiet) as steps:
            clouds = read_stations(paths, steps)
            reg, merged = register(clouds, cfg, steps)
            with steps.step("Writing outputs"):
                rows = reg.rows()
                reg.write_csv(outdir.path("stations.csv"))
                write_cloud(outdir.path("merged.laz"), merged)
        written = outdir.commit()
    except BaseException:
        outdir.abort()
        raise
    return Result([], {"stations": rows}, written)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "__dataclass_fields__"):
        return asdict(o)
    raise TypeError(type(o))
