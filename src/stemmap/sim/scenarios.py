"""Scenarios: where the stations stand, in which frames the scans are written, and the truth.

``tls-slope``: a belt transect 30 m long and 10 m wide (horizontal distances) running up a 30° slope through the
centre of a real tally plot (radius 20 m; more trees drawn from the plot's own trees surround
it out to the scanner's range, so the scans do not end in a clearing); ``n_stations`` (5)
stations ``spacing_m`` (5 m) apart on the transect's centre line, each jittered by ~0.3 m and
moved clear of stems. ``tls-flat``: the same on ~2° ground.

World frame: x runs up the slope (horizontal), z up, origin at the plot centre. Every station
is written in its OWN levelled frame (origin at the scanner centre, z up, a random heading);
the truth is expressed in station_01's frame (the output frame of a multi-station run).

:func:`run_tls` = :func:`build_tls_world` (ground, stand, stations, headings; deterministic from
the seed) + :func:`write_tls` (scan and write); :mod:`.growth` scans a grown world a second time.
``date`` dates the stations (LAS creation date).
"""
from __future__ import annotations

import csv
import datetime
import io
import json
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from ..cloud import Cloud
from ..errors import StemmapError
from ..geometry.rigid import roll_pitch_deg, yaw_deg
from ..io import write_cloud
from ..io.atomic import atomic_path, write_text
from ..progress import no_step
from .raycast import BRANCH, FOLIAGE, STEM, build_scene
from .stand import PLOT_RADIUS, Stand, build_stand
from .terrain import Terrain, make_terrain
from .tls import Scan, TLSSensor, rot_z, scan

SCENARIOS = {"tls-slope": 30.0, "tls-flat": 2.0,
             "mls-loop": None,  # handheld VLP-16 + IMU (sim/mls.py: its own options; slope 5–10°)
             "atv-2d": None,    # forest machine: 2D laser + DGPS + IMU, a strip-road loop driven twice (sim/atv.py)
             "mls-hectare": None}  # backpack VLP-16 walked in lanes over 1 ha, written tile by tile (sim/hectare.py; slope 5–15°)


@dataclass
class ScenarioOptions:
    """Options of a TLS scenario (all optional; units in the names or the comments)."""
    n_stations: int = 5
    spacing_m: float = 5.0                 # between stations along the transect's centre line (horizontal), m
    slope_deg: float | None = None         # None: 30° (tls-slope) / 2° (tls-flat)
    station_xy: list | None = None         # explicit station positions (world x up the slope, y across), m
    station_jitter_m: float = 0.3          # random shift of each station, m
    angular_step_deg: float = 0.25         # beam step (≈0.4–0.55 M points per station); 1.0 for fast tests
    noise_m: float = 0.01                  # range noise σ, m
    max_range_m: float = 30.0              # scanner range, m
    tilt_deg: float = 0.0                  # scan-plane tilt of the precession, degrees
    divergence_mrad: float = 3.0           # beam divergence, mrad
    sub_rays: int = 8                      # footprint rays at depth edges (1: no mixed pixels)
    mix_span_m: float = 3.0                # returns closer than this merge (mixed pixels), m
    pole_height_m: float = 1.2             # scanner above the ground, m
    belt_length_m: float = 30.0            # belt transect along the slope, m
    belt_width_m: float = 10.0             # belt transect across the slope, m
    surround: bool = True                  # trees beyond the 20 m plot out to the scanner's range
    undulation_m: float | None = None      # amplitude of the ground undulation (None: random 0.1–0.3 m)
    micro_m: float = 0.02                  # σ of the micro-relief, m
    litter: bool = True                    # litter lumps on the ground
    bark_mm: float | None = None           # bark furrow depth (None: random 2–5 mm per tree; 0: smooth)
    max_lean_deg: float = 5.0              # largest stem lean, degrees
    swell_max: float = 0.3                 # largest butt swell of a tree (relative radius at the base; each tree from a third of it up)
    swell_m: float = 0.4                   # length along the stem over which the butt swell fades (1/e), m
    branches: bool = True                  # branches and dead stubs
    shrubs_per_ha: float = 300.0
    saplings_per_ha: float = 150.0
    near_stem_shrub_fraction: float = 0.35  # share of trees with a shrub 0.3–1 m from the stem
    deadwood_per_ha: float = 120.0
    station_clearance_m: float = 0.8       # saplings, shrubs and dead wood this close to a station are cleared, m
    write_point_truth: bool = True         # station_XX_truth.npz: kind, object, true range, mixed flag
    date: str | None = None                # survey date YYYY-MM-DD, the stations' LAS creation date (None: today)

    def __post_init__(self):
        if self.n_stations < 1:
            raise StemmapError("n_stations must be >= 1")
        if self.spacing_m < 0 or self.max_range_m <= 1:
            raise StemmapError("spacing_m must be >= 0 and max_range_m > 1")
        if self.slope_deg is not None and not 0 <= self.slope_deg < 60:
            raise StemmapError("slope_deg must be within 0–60 degrees")
        if self.station_xy is not None:
            xy = np.asarray(self.station_xy, float)
            if xy.ndim != 2 or xy.shape[1] != 2:
                raise StemmapError("station_xy must be a list of (x, y) pairs")
            self.n_stations = len(xy)
        if self.date is not None:
            self.date = parse_date(self.date).isoformat()


def parse_date(value) -> datetime.date | None:
    """A survey date from ``YYYY-MM-DD`` (or a ``datetime.date``); None stays None."""
    if value is None or isinstance(value, datetime.date):
        return value
    try:
        return datetime.date.fromisoformat(str(value).strip())
    except ValueError:
        raise StemmapError(f"date {value!r}: expected YYYY-MM-DD, e.g. 2020-06-15") from None


def option_names() -> list[str]:
    return [f.name for f in fields(ScenarioOptions)]


def place_stations(rng: np.random.Generator, opt: ScenarioOptions, stand: Stand, shift_m: float = 0.0) -> np.ndarray:
    """Station positions (world xy): on the centre line, jittered, moved clear of stems.
    ``shift_m``: first shift each centre-line (or explicit) position by a random uniform
    ±shift_m along and across the transect (a later campaign's stations)."""
    if opt.station_xy is not None:
        xy = np.asarray(opt.station_xy, float).copy()
        if shift_m > 0:
            xy += rng.uniform(-shift_m, shift_m, xy.shape)
    else:
        k = np.arange(opt.n_stations) - (opt.n_stations - 1) / 2
        xy = np.column_stack([k * opt.spacing_m, np.zeros(opt.n_stations)])
        if shift_m > 0:
            xy += rng.uniform(-shift_m, shift_m, xy.shape)
        xy += rng.normal(0, opt.station_jitter_m, xy.shape)
    stems = [(t.x, t.y, t.dbh_cm / 200 + 0.6) for t in stand.trees]
    for i in range(len(xy)):  # push each station out of the stems' clearance circles
        for _ in range(20):
            moved = False
            for x, y, c in stems:
                d = np.hypot(xy[i, 0] - x, xy[i, 1] - y)
                if d < c:
                    v = (xy[i] - [x, y]) / max(d, 1e-6) if d > 1e-6 else np.array([0.0, 1.0])
                    xy[i] = np.array([x, y]) + v * (c + 0.05)
                    moved = True
            if not moved:
                break
    return xy


def clear_stations(stand: Stand, xy: np.ndarray, clearance: float) -> Stand:
    """Operators clear the spot of each station: drop saplings, shrubs and dead wood there."""
    def far(px, py, r=0.0):
        return bool(np.all(np.hypot(xy[:, 0] - px, xy[:, 1] - py) > clearance + r))
    stand.saplings = [s for s in stand.saplings if far(s.x, s.y, s.crown_radius_m)]
    stand.shrubs = [s for s in stand.shrubs if far(s.x, s.y, s.radius_m)]
    if len(stand.deadwood):
        mid = (stand.deadwood[:, :2] + stand.deadwood[:, 3:5]) / 2
        half = np.hypot(*(stand.deadwood[:, 3:5] - stand.deadwood[:, :2]).T) / 2
        keep = [far(m[0], m[1], h) for m, h in zip(mid, half)]
        stand.deadwood = stand.deadwood[np.asarray(keep, bool)]
    return stand


def _csv(header: list[str], rows: list[list]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (f"{v:.15g}" if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


def check_options(options: dict, names: list[str]) -> None:
    """A one-line error for options a scenario does not have (naming the valid ones)."""
    unknown = set(options) - set(names)
    if unknown:
        raise StemmapError(f"unknown simulate option(s): {', '.join(sorted(unknown))} (valid: {', '.join(names)})")


TRUTH_TREE_COLUMNS = ["tree_id", "x", "y", "z_ground", "dbh_cm", "height_m", "crown_base_m", "volume_m3", "lean_deg",
                      "top_visible", "in_plot", "in_belt", "field_tree", "height_measured", "axis_ratio", "bark_mm",
                      "crown_radius_m", "x_world", "y_world"]


def write_truth_trees(out: Path, stand, R: np.ndarray, t: np.ndarray, top_visible, in_plot, in_belt) -> None:
    """truth_trees.csv and truth_saplings.csv: the stand in the output frame (``R``, ``t``: world →
    output) with the scenario's flags (``top_visible``, ``in_plot``, ``in_belt``: functions of a
    stem); x_world, y_world keep the world position."""
    rows = []
    for s in stand.trees:
        p = R @ np.array([s.x, s.y, s.z_ground]) + t
        rows.append([s.tree_id, float(p[0]), float(p[1]), float(p[2]), s.dbh_cm, s.height_m, s.crown_base_m,
                     s.volume_m3(), s.lean_deg, int(bool(top_visible(s))), int(bool(in_plot(s))),
                     int(bool(in_belt(s))), s.field_tree, int(s.height_measured), s.axis_ratio, s.bark_m * 1000,
                     s.crown_radius_m, float(s.x), float(s.y)])
    write_text(out / "truth_trees.csv", _csv(TRUTH_TREE_COLUMNS, rows))
    saps = []
    for s in stand.saplings:
        p = R @ np.array([s.x, s.y, s.z_ground]) + t
        saps.append([s.tree_id, float(p[0]), float(p[1]), float(p[2]), s.dbh_cm, s.height_m, s.lean_deg,
                     int(bool(in_plot(s)))])
    write_text(out / "truth_saplings.csv", _csv(
        ["sapling_id", "x", "y", "z_ground", "dbh_cm", "height_m", "lean_deg", "in_plot"], saps))


@dataclass
class TLSWorld:
    """A prepared TLS campaign: the world (terrain, stand), the station positions and headings,
    and the generator of the scan noise; :func:`write_tls` scans it and writes the files."""
    scenario: str
    seed: int
    opt: ScenarioOptions
    slope: float
    terrain: Terrain
    stand: Stand
    st_xy: np.ndarray          # station positions (world xy)
    yaws: np.ndarray           # station headings, rad
    r_scan: np.random.Generator
    half: float                # half side of the terrain square, m
    r_all: float               # radius of the vegetated disc (plot and surround), m


def tls_sensor(opt: ScenarioOptions) -> TLSSensor:
    return TLSSensor(angular_step_deg=opt.angular_step_deg, tilt_deg=opt.tilt_deg, max_range_m=opt.max_range_m,
                     noise_m=opt.noise_m, divergence_mrad=opt.divergence_mrad, sub_rays=opt.sub_rays,
                     mix_span_m=opt.mix_span_m, pole_height_m=opt.pole_height_m)


def tls_options(scenario: str, options: dict) -> ScenarioOptions:
    """Check the scenario and its options (one-line errors)."""
    if scenario not in SCENARIOS or SCENARIOS[scenario] is None:
        tls = [k for k, v in SCENARIOS.items() if v is not None]
        if scenario not in SCENARIOS:
            raise StemmapError(f"unknown scenario {scenario!r} (choose from {', '.join(SCENARIOS)})")
        raise StemmapError(f"{scenario} is not a TLS scenario (choose from {', '.join(tls)})")
    check_options(options, option_names())
    return ScenarioOptions(**options)


def build_tls_world(scenario: str, seed: int, plot, opt: ScenarioOptions) -> TLSWorld:
    """The world of a TLS scenario (deterministic from ``seed``): ground, stand, stations
    (placed, cleared) and their headings."""
    slope = SCENARIOS[scenario] if opt.slope_deg is None else float(opt.slope_deg)
    r_ter, r_stand, r_st, r_yaw, r_scan = np.random.default_rng(seed).spawn(5)
    # the world: ground, then the stand on it
    if opt.station_xy is not None:
        reach = float(np.max(np.hypot(*np.asarray(opt.station_xy, float).T))) + opt.max_range_m
    else:
        reach = (opt.n_stations - 1) / 2 * opt.spacing_m + 1.0 + opt.max_range_m
    surround = reach + 3.0 if opt.surround else 0.0
    half = max(reach, PLOT_RADIUS) + 5.0
    terrain = make_terrain(r_ter, (-half, half, -half, half), slope, opt.undulation_m, opt.micro_m, opt.litter)
    stand = build_stand(r_stand, terrain, plot, surround_m=surround, shrubs_per_ha=opt.shrubs_per_ha,
                        saplings_per_ha=opt.saplings_per_ha, near_stem_shrub_fraction=opt.near_stem_shrub_fraction,
                        max_lean_deg=opt.max_lean_deg, bark_m=None if opt.bark_mm is None else opt.bark_mm / 1000,
                        branches=opt.branches, deadwood_per_ha=opt.deadwood_per_ha,
                        swell_max=opt.swell_max, swell_m=opt.swell_m)
    st_xy = place_stations(r_st, opt, stand)
    stand = clear_stations(stand, st_xy, opt.station_clearance_m)
    yaws = r_yaw.uniform(-np.pi, np.pi, len(st_xy))  # levelled stations, random headings
    return TLSWorld(scenario, seed, opt, slope, terrain, stand, st_xy, yaws, r_scan, half,
                    max(surround, PLOT_RADIUS))


def run_tls(scenario: str, out_dir: str | Path, seed: int = 0, plot=None, steps=None, **options) -> dict:
    """Simulate a multi-station TLS scenario and write the scans and the truth into ``out_dir``
    (``steps``: a ``progress.Steps`` showing the progress)."""
    opt = tls_options(scenario, options)
    t_start = time.time()
    step = steps.step if steps is not None else no_step
    with step("Building the stand"):
        world = build_tls_world(scenario, seed, plot, opt)
        scene = build_scene(world.stand, world.terrain)
    return write_tls(out_dir, world, scene, steps=steps, t_start=t_start)


def station_poses(world: TLSWorld, sensor: TLSSensor) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Scanner centres (world), station → world matrices and the world → output (station_01) matrix."""
    origins = np.column_stack([world.st_xy, world.terrain.z_at(world.st_xy) + sensor.pole_height_m])
    T_w = []
    for o, y in zip(origins, world.yaws):
        T = np.eye(4)
        T[:3, :3] = rot_z(y)
        T[:3, 3] = o
        T_w.append(T)
    return origins, T_w, np.linalg.inv(T_w[0])


def write_tls(out_dir: str | Path, world: TLSWorld, scene=None, steps=None, t_start: float | None = None) -> dict:
    """Scan a prepared world from its stations and write the station files and the truth into
    ``out_dir`` (the scene is built from the world's stand when not given); returns the summary."""
    t_start = time.time() if t_start is None else t_start
    opt, stand, terrain, st_xy, slope, half = world.opt, world.stand, world.terrain, world.st_xy, world.slope, world.half
    scenario, seed = world.scenario, world.seed
    step = steps.step if steps is not None else no_step
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "truth.json").exists():  # a previous simulation here: drop its surplus stations
        for f in list(out.glob("station_*.laz")) + list(out.glob("station_*_truth.npz")):
            if int(f.name[8:10]) > opt.n_stations:
                f.unlink()
    if scene is None:
        with step("Building the scene"):
            scene = build_scene(stand, terrain)
    sensor = tls_sensor(opt)
    origins, T_w, T_out = station_poses(world, sensor)
    date = parse_date(opt.date)

    files, scans, n_points = [], [], []
    rngs = world.r_scan.spawn(len(st_xy))
    with step(f"Scanning {len(origins)} stations", total=len(origins)) as advance:
        for i, (o, y) in enumerate(zip(origins, world.yaws)):  # loop over stations
            s = scan(scene, o, y, sensor, rngs[i])
            name = f"station_{i + 1:02d}.laz"
            write_cloud(out / name, Cloud(s.xyz, np.zeros(3), {"intensity": s.intensity,
                                                               "gps_time": s.gps_time + 600.0 * i},
                                          source=name, date=date))
            if opt.write_point_truth:
                with atomic_path(out / f"station_{i + 1:02d}_truth.npz") as tmp:
                    with open(tmp, "wb") as f:
                        np.savez_compressed(f, kind=s.kind, obj=s.obj, range_true=s.range_true.astype(np.float32),
                                            mixed=s.mixed)
            files.append(name)
            scans.append(s)
            n_points.append(len(s.xyz))

            advance(1)
    with step("Writing the truth"):
        # truth: stations
        rows = []
        for i, T in enumerate(T_w):
            M = T_out @ T
            roll, pitch = roll_pitch_deg(M)
            rows.append([f"station_{i + 1:02d}", files[i], float(M[0, 3]), float(M[1, 3]), float(M[2, 3]),
                         yaw_deg(M), roll, pitch, *[float(v) for v in M.ravel()]])
        write_text(out / "truth_stations.csv", _csv(
            ["station", "file", "x", "y", "z", "yaw_deg", "roll_deg", "pitch_deg"]
            + [f"m{r}{c}" for r in range(4) for c in range(4)], rows))

        # truth: trees (and which stations saw them)
        vis = visibility(stand, terrain, scans, T_w)
        R_out, t_out = T_out[:3, :3], T_out[:3, 3]
        belt = (opt.belt_length_m / 2, opt.belt_width_m / 2)
        write_truth_trees(out, stand, R_out, t_out, top_visible=lambda t: vis["top"].get(t.tree_id, 0) >= 3,
                          in_plot=lambda t: t.in_plot,
                          in_belt=lambda t: abs(t.x) <= belt[0] and abs(t.y) <= belt[1])
        write_text(out / "truth_visibility.csv", _csv(
            ["tree_id", "station", "distance_m", "n_stem_points", "n_points_bh", "arc_deg_bh"], vis["rows"]))

        # truth: ground (the world raster and the map into the output frame; sample points too)
        g = np.arange(-half + 1, half - 1, 0.5)
        gx, gy = np.meshgrid(g, g)
        gxy = np.column_stack([gx.ravel(), gy.ravel()])
        near = np.min(np.hypot(gxy[:, None, 0] - st_xy[None, :, 0], gxy[:, None, 1] - st_xy[None, :, 1]), axis=1)
        gxy = gxy[near <= opt.max_range_m]
        gp = np.column_stack([gxy, terrain.z_smooth_at(gxy)]) @ R_out.T + t_out
        with atomic_path(out / "truth_ground.npz") as tmp:
            with open(tmp, "wb") as f:
                # the surface as smooth ground + micro-relief/litter in whole millimetres (compact)
                relief = np.clip(np.round((terrain.z - terrain.z_smooth) * 1000), -127, 127).astype(np.int8)
                np.savez_compressed(f, waves=terrain.waves, relief_mm=relief,
                                    x0=terrain.x0, y0=terrain.y0, dx=terrain.dx, slope_deg=slope,
                                    T_world_to_out=T_out, xyz_smooth=gp)

    elapsed = time.time() - t_start
    summary = {
        "scenario": scenario, "seed": seed, "plot": stand.plot, "slope_deg": slope,
        "n_trees": len(stand.trees), "n_trees_in_plot": int(sum(t.in_plot for t in stand.trees)),
        "n_trees_in_belt": int(sum(abs(t.x) <= belt[0] and abs(t.y) <= belt[1] for t in stand.trees)), "n_saplings": len(stand.saplings),
        "n_shrubs": len(stand.shrubs), "stations": files, "points_per_station": n_points,
        "beams_per_station": scans[0].n_beams if scans else 0,
        "mixed_fraction": [float(s.mixed.mean()) for s in scans],
        "seconds": round(elapsed, 2), "sensor": asdict(sensor), "options": asdict(opt),
    }
    write_text(out / "truth.json", json.dumps(summary, indent=2, default=str))
    summary["paths"] = {
        "stations": [str(out / f) for f in files],
        "truth_trees": str(out / "truth_trees.csv"), "truth_saplings": str(out / "truth_saplings.csv"),
        "truth_stations": str(out / "truth_stations.csv"), "truth_ground": str(out / "truth_ground.npz"),
        "truth_visibility": str(out / "truth_visibility.csv"), "truth_json": str(out / "truth.json"),
    }
    return summary


def visibility(stand: Stand, terrain, scans: list[Scan], T_w: list[np.ndarray]) -> dict:
    """Which station saw which tree: stem points, stem points 1.0–1.6 m above the ground and
    the arc they cover around the stem centre; returns of a tree within 1 m of its top."""
    rows, top = [], {}
    trees = {t.tree_id: t for t in stand.trees}
    for i, (s, T) in enumerate(zip(scans, T_w)):
        pw = s.xyz @ T[:3, :3].T + T[:3, 3]
        part = np.isin(s.kind, (STEM, BRANCH, FOLIAGE))
        for tid in np.unique(s.obj[part]):
            t = trees.get(int(tid))
            if t is None:
                continue
            m = part & (s.obj == tid)
            ztop = t.z_ground + t.height_m
            top[int(tid)] = top.get(int(tid), 0) + int(np.sum(pw[m, 2] >= ztop - 1.0))
            ms = m & (s.kind == STEM)
            hag = pw[ms, 2] - terrain.z_smooth_at(pw[ms, :2])
            bh = (hag >= 1.0) & (hag <= 1.6)
            ang = np.degrees(np.arctan2(pw[ms, 1][bh] - t.y, pw[ms, 0][bh] - t.x))
            arc = 5.0 * len(np.unique(np.floor(ang / 5.0))) if bh.any() else 0.0
            dist = float(np.hypot(t.x - T[0, 3], t.y - T[1, 3]))
            rows.append([int(tid), f"station_{i + 1:02d}", dist, int(ms.sum()), int(bh.sum()), arc])
    rows.sort(key=lambda r: (r[0], r[1]))
    return {"rows": rows, "top": top}
