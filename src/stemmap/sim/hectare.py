"""Scenario ``mls-hectare``: a backpack/handheld VLP-16 walked in lanes over a whole hectare, written
tile by tile (never the whole scene in memory), to test tiled processing at scale.

The world (world frame: x up the slope, z up, origin at the centre of the square):

1. **ground** (:mod:`.terrain`): a 5–15° slope (by the seed; ``slope_deg``) with undulation,
   micro-relief and litter, out to the sensor's range round the square;
2. **stand** (:func:`build_square_stand`): the ``size_m`` square (100 m = 1 ha) and ``surround_m``
   (10 m) of forest round it, tiled with 25 m squares cut from rotated, shifted, jittered plots of
   the field tally (:func:`.atv._tile_trees`); every tree a 3D stem of :mod:`.stand` (taper, lean,
   ovality, bark furrows, branches, porous crown), with saplings, shrubs (a third near stems) and
   dead wood; ``in_area`` in the truth marks the trees inside the square.

The walk (:func:`lane_path`, :func:`make_lane_walk`): parallel lanes across the slope
(boustrophedon, ``lane_spacing_m`` ≈ 9 m, half a lane from the square's edges, semicircular
turns), bent round the stems it would hit (``path_clearance_m`` off their bark; saplings, shrubs
and dead wood on the path cleared), walked at ~1.2 m/s (slower in the turns), the scanner
``carry_height_m`` (1.6 m) above the ground with the gait of :mod:`.mls` (bobbing, sway, roll,
pitch, heading wander).

The sensor (:mod:`.velodyne`'s VLP-16 model: 16 lasers ±15°, 10 Hz, 1.5 cm range noise, 2 mm
range resolution, 3 mrad footprint with mixed pixels at depth edges, calibrated reflectivity)
is mounted with its spin axis tilted ``tilt_deg`` (30°) forward, as on handheld and backpack
rigs: the fan looks down ahead, up behind and level to the sides, so every trunk is swept from
its foot to well above breast height as the operator walks past. Every firing has its own pose;
rays are cast from their own firing positions (:meth:`Caster.cast_batch`). Range gate
``max_range_m`` (25 m).

Density: ``points`` is the target count. A pilot (a few coarse sweeps spread over the walk)
measures the returns per beam; the azimuth step is then set so that the whole walk gives the
target (0.2° ≈ the real sensor, ~200 M points per hectare); coarser than ``max_azimuth_step_deg``
(2°) only every n-th turn of the head is kept (a thinned sweep rate). No point is duplicated.

Tiles and memory: the square is cut into ``tile_m`` (25 m) tiles; a tile's share of the walk is
the sweeps whose middle pose lies in it (the lane segments inside; the turns go to the edge
tiles). Tile by tile, only the objects within range of that share of the walk are kept, its
sweeps are cast in batches of consecutive sweeps (``batch_rays`` beams) on forked worker
processes (:func:`stream_batches`: a few batches in flight at a time), and the points are handed
to laspy's streaming LAZ writer in chunks of at most ``chunk_points``: peak memory is set by the
chunk and the batches, not by the scene. (So the points come tile by tile, in time order within
each tile's share of the walk.)

The map (``map.laz``, or ``map_<row>_<col>.laz`` per walk tile with ``split``: they overlap like
the files of a real survey): the points placed with the true poses plus a small smooth drift
(:func:`.mls.drift_model`: ``drift_m``, ``drift_deg``; zero at both ends, as a finished SLAM map);
LAS 1.4, point format 6 with gps_time (``CLOCK_START`` + s) and intensity (reflectivity 0–255,
as mls-loop's map.laz), scale 1 mm, in UTM 33N (EPSG:32633, written into the header): the world
is turned by a random heading and shifted to a site near E 500 000, N 6 700 000 (~250 m a.s.l.).

The truth: ``truth_trees.csv`` (tree_id, x, y (stem centre 1.3 m above the ground), z_ground, dbh_cm,
height_m, crown_base_m, volume_m3, lean_deg, top_visible, in_area, field_plot, axis_ratio,
bark_mm, crown_radius_m, x_world, y_world; LAS coordinates), ``truth_saplings.csv``,
``truth_ground.npz`` and ``truth_stations.csv`` (for :func:`.truth.load_truth`),
``truth_trajectory.tum`` and ``map_trajectory.tum`` (the sensor at each sweep's middle: true and as
the map was built), ``truth.json`` (scenario, seed, points written, files, tiles, seconds,
peak_rss_mb, the sensor and the options).

Casting (:class:`Caster`): every ray starts at its own firing position. Per batch, each object
group's azimuth/elevation span is taken from each sweep's middle (with the sweep's motion as a
margin) and the rays inside it are found per sweep and ring by ``searchsorted``; each group is then
intersected with all its rays of the batch at once (whole stems: the ray is put into the stem's
frame and only the frusta its passage spans are solved; branches: a bounding-sphere test first;
the ground: a march and bisection per ray on the same raster as :meth:`.terrain.Terrain.z_at`).
The Python work per object is paid once per batch, not per sweep. Footprint rays at depth edges
meet only what their beam and its neighbours met (as in :func:`.velodyne.sweep`).

Cost (2 cores, seed 0, 1 ha): 20 M points in ~1 min, 200 M points (the real sensor's 0.21°
azimuth step, ~10 300 sweeps, 1.0 GB of LAZ) in ~9 min with the largest process under 0.9 GB.

Left out: the operator's body, dual returns, intensity saturation, the sensor's clock drift,
the IMU and the raw log (see mls-loop for those).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import re
import resource
import time
from collections import deque
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from types import SimpleNamespace

import laspy
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import StemmapError
from ..io.atomic import atomic_path, write_text
from ..io.las import _add_crs
from ..io.tum import write_tum
from ..parallel import cpu_count
from ..progress import no_step
from .atv import _tile_trees
from .mls import CLOCK_START, Walk, drift_model, gait
from .raycast import BRANCH, FOLIAGE, GROUND, KIND_NAMES, NONE, STEM, Hits, _entry_root, build_scene
from .scenarios import _csv, check_options, clear_stations
from .stand import Stand, _shrub, grow_branches, hardcore_positions, make_stem, read_tally
from .terrain import make_terrain
from .tls import REFLECTANCE, edge_beams, footprint_rays, mix_returns
from .velodyne import VLP16, _refine_ground, firing_pattern

EPSG = 32633                    # WGS 84 / UTM zone 33N
POINT_FORMAT = 6                # LAS 1.4: gps_time, intensity
SCALE_M = 0.001                 # LAS coordinate resolution, m
POINT_DTYPE = laspy.PointFormat(POINT_FORMAT).dtype()
ROWKEY = 8.0                    # azimuth key offset between sweep/ring rows (> 2π + margins), rad


@dataclass
class HectareOptions:
    """Options of the ``mls-hectare`` scenario (all optional; units in the names or comments)."""
    points: int = 20_000_000            # target number of points of the whole map (reached within ±10 %)
    size_m: float = 100.0               # side of the scanned square, m (100 = 1 ha)
    surround_m: float = 10.0            # forest round the square, m
    tile_m: float = 25.0                # walk tiles: at most this side (the square is cut into equal tiles), m
    split: bool = False                 # one LAZ per walk tile (map_<row>_<col>.laz) instead of map.laz
    slope_deg: float | None = None      # ground slope (None: random 5–15° by the seed)
    undulation_m: float | None = None   # ground undulation amplitude (None: random 0.1–0.3 m)
    micro_m: float = 0.02               # σ of the micro-relief, m
    litter: bool = True
    lane_spacing_m: float = 9.0         # between the walked lanes (rounded so that they fill the square), m
    walk_speed_mps: float = 1.2         # mean walking speed, m/s
    carry_height_m: float = 1.6         # scanner above the ground, m
    sway_deg: float = 4.0               # largest roll from the gait and wander, degrees
    bob_m: float = 0.03                 # vertical bobbing amplitude, m
    stride_m: float = 0.6               # step length, m
    tilt_deg: float = 30.0              # spin axis tilted forward (the fan looks down ahead, up behind), degrees
    rate_hz: float = 10.0               # turns of the head per second
    max_azimuth_step_deg: float = 2.0   # coarsest azimuth step; sparser targets keep every n-th turn, degrees
    max_range_m: float = 25.0           # sensor range gate, m
    noise_m: float = 0.015              # range noise σ, m
    divergence_mrad: float = 3.0        # beam divergence, mrad
    sub_rays: int = 8                   # footprint rays at depth edges (1: no mixed pixels)
    drift_m: float = 0.03               # largest translation error of the map poses, m
    drift_deg: float = 0.05             # largest heading error of the map poses, degrees
    path_clearance_m: float = 0.6       # the walk keeps this off the bark; saplings, shrubs, dead wood cleared, m
    tree_jitter_m: float = 0.3          # σ of the shift of every tallied tree, m
    shrubs_per_ha: float = 300.0
    saplings_per_ha: float = 150.0
    near_stem_shrub_fraction: float = 0.35
    deadwood_per_ha: float = 120.0
    max_lean_deg: float = 5.0
    bark_mm: float | None = None        # bark furrow depth (None: random 2–5 mm per tree)
    branches: bool = True
    batch_rays: int = 250_000           # beams cast together (consecutive sweeps of one tile)
    chunk_m: float = 40.0               # stem sections cast as one object group (40: the whole stem), m
    band_m: float = 4.0                 # branches cast as one group per height band, m
    chunk_points: int = 4_000_000       # largest block of points held and handed to the writer
    workers: int = 0                    # processes for the casting (0: one per core)

    def __post_init__(self):
        if not 10_000 <= self.points <= 5_000_000_000:
            raise StemmapError("points must be within 10 K–5 G")
        if not 20 <= self.size_m <= 400 or not 0 <= self.surround_m <= 50:
            raise StemmapError("size_m must be within 20–400 m and surround_m within 0–50 m")
        if not 10 <= self.tile_m <= 200:
            raise StemmapError("tile_m must be within 10–200 m")
        if self.slope_deg is not None and not 0 <= self.slope_deg < 30:
            raise StemmapError("slope_deg must be within 0–30 degrees")
        if not 4 <= self.lane_spacing_m <= 30 or not 0.3 <= self.walk_speed_mps <= 3:
            raise StemmapError("lane_spacing_m must be within 4–30 m and walk_speed_mps within 0.3–3 m/s")
        if not 0 <= self.tilt_deg <= 60 or not 5 <= self.max_range_m <= 100:
            raise StemmapError("tilt_deg must be within 0–60 degrees and max_range_m within 5–100 m")
        if self.chunk_points < 10_000 or self.batch_rays < 1000:
            raise StemmapError("chunk_points must be >= 10 000 and batch_rays >= 1000")


def option_names() -> list[str]:
    return [f.name for f in fields(HectareOptions)]


# ------------------------------------------------------------------ the stand

def build_square_stand(rng: np.random.Generator, terrain, opt: HectareOptions, plot=None) -> tuple[Stand, np.ndarray]:
    """Step 2: trees from tally tiles over the square and its surround (3D stems of :mod:`.stand`),
    saplings, shrubs and dead wood; returns the stand and each tree's tally plot."""
    r_tile, r_tree, r_sap, r_sh, r_dw = rng.spawn(5)
    tally = read_tally()
    if plot is not None:
        if int(plot) not in tally:
            raise StemmapError(f"plot {plot} not in the field tally (plots: {', '.join(map(str, sorted(tally)))})")
        tally = {int(plot): tally[int(plot)]}
    half = opt.size_m / 2 + opt.surround_m
    tiling = SimpleNamespace(stand_m=opt.size_m, surround_m=opt.surround_m, tile_m=25.0,
                             tree_jitter_m=opt.tree_jitter_m)
    xy, dbh, hgt, fplot = _tile_trees(r_tile, tiling, tally)
    keep = np.all(np.abs(xy) <= half, axis=1)
    xy, dbh, hgt, fplot = xy[keep], dbh[keep], hgt[keep], fplot[keep]
    bark = None if opt.bark_mm is None else opt.bark_mm / 1000
    trees = []
    for i, (p, d, h) in enumerate(zip(xy, dbh, hgt)):  # loop over trees (a few hundred per ha)
        st = make_stem(r_tree, terrain, i + 1, "tree", p[0], p[1], round(float(d), 1), float(max(h, 4.0)),
                       max_lean_deg=opt.max_lean_deg, bark_m=bark)
        st.in_plot = bool(np.all(np.abs(p) <= opt.size_m / 2))  # in the square (in_area)
        if opt.branches:
            grow_branches(r_tree, st)
        trees.append(st)
    ha = (2 * half) ** 2 / 1e4
    bounds = (-half, half, -half, half)
    inside = lambda q: np.all(np.abs(q) <= half, axis=1)  # noqa: E731
    sxy = hardcore_positions(r_sap, r_sap.poisson(opt.saplings_per_ha * ha), inside, bounds, 0.8, existing=xy)
    saplings = []
    for j, p in enumerate(sxy):
        hh = r_sap.uniform(1.5, 4.0)
        d = float(np.clip(r_sap.uniform(1.0, 6.9) * (0.5 + hh / 8), 1.0, 6.9))
        st = make_stem(r_sap, terrain, j + 1, "sapling", p[0], p[1], round(d, 1), hh, max_lean_deg=8.0,
                       downhill_bias=False)
        st.in_plot = bool(np.all(np.abs(p) <= opt.size_m / 2))
        saplings.append(st)
    shrubs = []
    for t in trees:  # some shrubs 0.3–1 m from the stems, the rest scattered
        if r_sh.random() < opt.near_stem_shrub_fraction:
            a = r_sh.uniform(0, 2 * np.pi)
            dist = t.dbh_cm / 200 + r_sh.uniform(0.3, 1.0)
            shrubs.append(_shrub(r_sh, terrain, t.x + dist * np.cos(a), t.y + dist * np.sin(a), t.tree_id))
    for p in r_sh.uniform(-half, half, (r_sh.poisson(opt.shrubs_per_ha * ha), 2)):
        shrubs.append(_shrub(r_sh, terrain, p[0], p[1], None))
    n_dw = r_dw.poisson(opt.deadwood_per_ha * ha)
    c = r_dw.uniform(-half, half, (n_dw, 2))
    ang = r_dw.uniform(0, np.pi, n_dw)
    hl = r_dw.uniform(0.5, 2.0, n_dw)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    rad = r_dw.uniform(0.02, 0.06, n_dw)
    a_xy, b_xy = c - hl, c + hl
    dead = np.column_stack([a_xy, terrain.z_at(a_xy) + rad * 0.8, b_xy, terrain.z_at(b_xy) + rad * 0.8, rad])
    return Stand(trees, saplings, shrubs, dead.reshape(-1, 7), None, opt.size_m / 2), fplot


# ------------------------------------------------------------------ the walk

def lane_path(rng: np.random.Generator, stems: np.ndarray, size: float, spacing: float, clearance: float,
              ds: float = 0.1) -> np.ndarray:
    """The walked line (n, 2): boustrophedon lanes along y, ``size / round(size / spacing)`` apart,
    half a lane from the edges, joined by semicircles; bent round the stems (x, y, r) so that it
    stays ``clearance`` off their bark (pushed off, smoothed, until clear)."""
    n = max(1, int(round(size / spacing)))
    d = size / n
    xs = -size / 2 + (np.arange(n) + 0.5) * d
    y0, y1 = -size / 2 + d / 2, size / 2 - d / 2
    parts = []
    for i, x in enumerate(xs):
        ya, yb = (y0, y1) if i % 2 == 0 else (y1, y0)
        m = max(2, int(np.ceil(abs(yb - ya) / ds)))
        parts.append(np.column_stack([np.full(m, x), np.linspace(ya, yb, m, endpoint=False)]))
        if i + 1 < n:  # the turn: a semicircle round (x + d/2, yb), away from the square's inside
            m = max(4, int(np.ceil(np.pi * d / 2 / ds)))
            phi = np.linspace(np.pi, 0.0, m, endpoint=False)
            sgn = 1.0 if yb > 0 else -1.0
            parts.append(np.column_stack([x + d / 2 + d / 2 * np.cos(phi), yb + sgn * d / 2 * np.sin(phi)]))
    xy = np.vstack(parts + [[[xs[-1], y1 if (n - 1) % 2 == 0 else y0]]])
    if rng.random() < 0.5:  # start in a random corner
        xy[:, 0] = -xy[:, 0]
    if rng.random() < 0.5:
        xy[:, 1] = -xy[:, 1]
    if len(stems):
        tree = cKDTree(stems[:, :2])
        rmax = float(stems[:, 2].max()) + clearance + 0.1
        for _ in range(80):  # push off the stems, smooth, until clear
            dist, j = tree.query(xy, k=4, distance_upper_bound=rmax)
            ok = np.isfinite(dist)
            jj = np.where(ok, j, 0)
            dv = xy[:, None, :] - stems[jj, :2]
            dist = np.maximum(np.where(ok, dist, np.inf), 1e-6)
            push = np.where(ok, np.clip(stems[jj, 2] + clearance + 0.05 - dist, 0, None), 0.0)
            if not push.any():
                break
            xy = xy + np.sum(push[..., None] * dv / dist[..., None], axis=1)
            xy = gaussian_filter1d(xy, 2.0, axis=0, mode="nearest")
    return xy


def make_lane_walk(rng: np.random.Generator, terrain, path_xy: np.ndarray, opt: HectareOptions,
                   dt: float = 0.02) -> Walk:
    """Walk ``path_xy`` once: speed as a function of the distance walked (slow changes, slower in
    the turns, a smooth start and stop), times from ``∫ ds / v``; the gait of :func:`.mls.make_walk`
    (bobbing at the step frequency, sway and roll at half of it, pitch, slow wander)."""
    seg = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    path_xy = path_xy[keep]
    s_k = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_xy, axis=0), axis=1))])
    L = float(s_k[-1])
    curve = CubicSpline(s_k, path_xy)
    r_v, r_ph, r_sl = rng.spawn(3)
    sg = np.linspace(0.0, L, int(L / 0.05) + 2)
    tan = curve(sg, 1)
    head = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    head = gaussian_filter1d(head, 10, mode="nearest")  # 0.5 m: the body does not follow every kink
    kappa = gaussian_filter1d(np.abs(np.gradient(head, sg)), 20, mode="nearest")
    v0 = opt.walk_speed_mps
    L1, L2 = r_v.uniform(15, 30, 2) * v0
    q1, q2 = r_v.uniform(0, 2 * np.pi, 2)
    v = v0 * (1 + 0.12 * np.sin(2 * np.pi * sg / L1 + q1) + 0.08 * np.sin(2 * np.pi * sg / L2 + q2)) / (1 + 1.5 * kappa)
    ramp = np.clip(np.minimum(sg, L - sg) / 1.5, 0, 1)
    v = np.maximum(v * ramp * ramp * (3 - 2 * ramp), 0.15)
    t_s = np.concatenate([[0.0], np.cumsum(np.diff(sg) * 2 / (v[1:] + v[:-1]))])
    tt = np.arange(0.0, t_s[-1], dt)
    s = np.interp(tt, t_s, sg)
    w = np.clip(np.interp(s, sg, v) / v0, 0, 1.3)  # gait intensity
    c = curve(s)
    heading = np.interp(s, sg, head)
    nrm = np.column_stack([-np.sin(heading), np.cos(heading)])
    return Walk(gait(terrain, opt, tt, s, w, c, nrm, heading, r_ph, r_sl), float(tt[-1]), L)


# ------------------------------------------------------------------ casting (rays with their own origins)

def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def surface_z(terrain, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``terrain.z_at`` at (x, y) (the same bilinear arithmetic), on the flat raster."""
    ny, nx = terrain.z.shape
    fx = np.clip((x - terrain.x0) / terrain.dx, 0, nx - 1.000001)
    fy = np.clip((y - terrain.y0) / terrain.dx, 0, ny - 1.000001)
    ix = fx.astype(np.intp)
    iy = fy.astype(np.intp)
    ax = fx - ix
    ay = fy - iy
    i = iy * nx + ix
    flat = terrain.z.reshape(-1)
    z00, z01, z10, z11 = flat.take(i), flat.take(i + 1), flat.take(i + nx), flat.take(i + nx + 1)
    return (z00 * (1 - ax) + z01 * ax) * (1 - ay) + (z10 * (1 - ax) + z11 * ax) * ay


def surface_normal(terrain, xy: np.ndarray) -> np.ndarray:
    """``terrain.normal_at`` (central differences of the surface) on the flat raster."""
    h = terrain.dx
    x, y = xy[:, 0], xy[:, 1]
    gx = (surface_z(terrain, x + h, y) - surface_z(terrain, x - h, y)) / (2 * h)
    gy = (surface_z(terrain, x, y + h) - surface_z(terrain, x, y - h)) / (2 * h)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def hit_ground_rays(terrain, O: np.ndarray, D: np.ndarray, t_max: float, step_h: float = 0.25,
                    step_v: float = 0.08) -> np.ndarray:
    """Ground along rays ``O + t D`` (each its own origin): march through the slab round the plane,
    bisect the first sign change of ``z_ray - g(xy_ray)`` (:func:`.raycast.hit_ground` per ray)."""
    n = len(D)
    t_hit = np.full(n, np.inf)
    tan = terrain.tan_slope
    h0 = O[:, 2] - tan * O[:, 0]
    s = D[:, 2] - tan * D[:, 0]
    A = terrain.bound_m
    idx = np.nonzero(s < -1e-6)[0]
    ta = np.maximum((h0[idx] - A) / -s[idx], 0.0)
    tb = np.minimum((h0[idx] + A) / -s[idx], t_max)
    ok = ta < tb
    idx, ta, tb = idx[ok], ta[ok], tb[ok]
    step = np.minimum(step_h / np.maximum(np.hypot(D[idx, 0], D[idx, 1]), 1e-6), step_v / np.abs(s[idx]))
    cols = [O[idx, 0], O[idx, 1], O[idx, 2], D[idx, 0], D[idx, 1], D[idx, 2]]

    def f(c, t):
        ox, oy, oz, dx, dy, dz = c
        return oz + t * dz - surface_z(terrain, ox + t * dx, oy + t * dy)

    t_prev = ta
    while len(idx):
        t_cur = np.minimum(t_prev + step, tb)
        crossed = f(cols, t_cur) <= 0
        if crossed.any():
            cc = [v[crossed] for v in cols]
            lo, hi = t_prev[crossed], t_cur[crossed]
            for _ in range(12):
                mid = 0.5 * (lo + hi)
                below = f(cc, mid) <= 0
                hi = np.where(below, mid, hi)
                lo = np.where(below, lo, mid)
            t_hit[idx[crossed]] = 0.5 * (lo + hi)
        cont = ~crossed & (t_cur < tb)
        idx, t_prev, tb, step = idx[cont], t_cur[cont], tb[cont], step[cont]
        cols = [v[cont] for v in cols]
    return t_hit


def _first_per_ray(r: np.ndarray, t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest of the (ray, candidate) pairs (``r`` sorted): per ray the least ``t`` (inf: none) and
    the index of the pair that gives it (-1: none)."""
    tmin = np.full(n, np.inf)
    best = np.full(n, -1, np.int64)
    ok = np.isfinite(t)
    if ok.any():
        r, t, idx = r[ok], t[ok], np.flatnonzero(ok)
        starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
        tm = np.minimum.reduceat(t, starts)
        im = np.flatnonzero(t == np.repeat(tm, np.diff(np.r_[starts, len(r)])))
        rm = r[im]
        first = im[np.r_[True, rm[1:] != rm[:-1]]]
        tmin[r[first]] = t[first]
        best[r[first]] = idx[first]
    return tmin, best


def hit_frusta_rays(g, O: np.ndarray, D: np.ndarray):
    """Stem chunk (:func:`.raycast.hit_frusta` with an origin per ray): (t, cos incidence).

    The chunk's frusta lie end to end on one axis (``u``, section axes ``e1s``, ``e2s``), so each
    ray is put into the stem's frame once; only the frusta its passage through the enclosing
    (scaled-section) cylinder spans are solved (the quadratic per frustum)."""
    u, e1, e2 = g.u[0], g.e1s[0], g.e2s[0]
    n = len(D)
    w = O - (g.p0[0] - g.s0[0] * u)              # from the axis point at s = 0
    a1, a2, g0 = w @ e1, w @ e2, w @ u
    b1, b2, dl = D @ e1, D @ e2, D @ u
    qa, qb, aa = b1 * b1 + b2 * b2, a1 * b1 + a2 * b2, a1 * a1 + a2 * a2
    rmax = float(np.maximum(g.r0, g.r0 + g.k * g.length).max()) + 1e-4
    disc = qb * qb - qa * (aa - rmax * rmax)
    cand = np.nonzero((disc > 0) & (qa > 1e-12))[0]
    sq = np.sqrt(disc[cand])
    tA = np.maximum((-qb[cand] - sq) / qa[cand], 0.0)
    tB = (-qb[cand] + sq) / qa[cand]
    keep = tB > 1e-3
    cand, tA, tB = cand[keep], tA[keep], tB[keep]
    z1, z2 = g0[cand] + tA * dl[cand], g0[cand] + tB * dl[cand]
    ends = g.s0 + g.length
    j0 = np.searchsorted(ends, np.minimum(z1, z2), side="left")
    j1 = np.searchsorted(g.s0, np.maximum(z1, z2), side="right")
    jp, cnt = _expand(j0, np.maximum(j1, j0))
    rp = np.repeat(cand, cnt)
    gm = g0[rp] - g.s0[jp]
    R0 = g.r0[jp] + g.k[jp] * gm
    R1 = g.k[jp] * dl[rp]
    t = _entry_root(qa[rp] - R1 * R1, 2 * (qb[rp] - R0 * R1), aa[rp] - R0 * R0)
    z = gm + t * dl[rp]
    t = np.where((t > 1e-3) & (z >= 0) & (z <= g.length[jp]) & (R0 + R1 * t >= 0), t, np.inf)
    tb, best = _first_per_ray(rp, t, n)
    cosi = np.ones(n)
    hit = best >= 0
    if hit.any():
        pb = best[hit]
        r_, j_ = rp[pb], jp[pb]
        tt = tb[hit]
        x1 = a1[r_] + tt * b1[r_]
        x2 = a2[r_] + tt * b2[r_]
        zz = gm[pb] + tt * dl[r_]
        nv = (x1[:, None] * e1 + x2[:, None] * e2) / np.maximum(np.hypot(x1, x2), 1e-9)[:, None]
        nv -= g.k[j_][:, None] * u
        nv /= np.linalg.norm(nv, axis=1, keepdims=True)
        c = np.abs(np.einsum("ij,ij->i", nv, D[r_]))
        cosi[hit] = c
        if g.bark_m > 0:  # the bark furrows, cut into the envelope
            th = np.arctan2(x2, x1)
            f = (0.5 + 0.5 * np.sin(g.bark_n * th + g.bark_phase[0]
                                    + 1.5 * np.sin(2 * np.pi * (zz + g.s0[j_]) / 0.35 + g.bark_phase[1]))) ** 3
            tb[hit] = tt + g.bark_m * f / np.maximum(c, 0.25)
    return tb, cosi


def hit_cylinders_rays(g, O: np.ndarray, D: np.ndarray):
    """Branches and dead wood (:func:`.raycast.hit_cylinders` per ray): (t, cos incidence, index).
    A bounding-sphere test per (ray, cylinder) first; the exact test only where the line passes
    through the sphere."""
    ax = g.b - g.a
    L = np.linalg.norm(ax, axis=1)
    u = ax / L[:, None]
    c = (g.a + g.b) / 2
    c0 = c.mean(axis=0)
    cj = (c - c0).astype(np.float32)
    o = (O - c0).astype(np.float32)
    d = D.astype(np.float32)
    rho = (L / 2 + g.r + 0.01).astype(np.float32)  # (float32: a centimetre to spare)
    cd = d @ cj.T                                  # (c - o)·d
    cd -= np.einsum("ij,ij->i", o, d)[:, None]
    near = cd > -rho
    cc = o @ cj.T                                  # |c - o|²
    cc *= -2
    cc += np.einsum("ij,ij->i", cj, cj)[None, :]
    cc += np.einsum("ij,ij->i", o, o)[:, None]
    cd *= cd
    cc -= cd
    near &= cc <= rho * rho
    rp, jp = np.nonzero(near)
    n = len(D)
    m_ = O[rp] - g.a[jp]
    uj = u[jp]
    mu = np.einsum("ij,ij->i", m_, uj)
    mp = m_ - mu[:, None] * uj
    dr = D[rp]
    du = np.einsum("ij,ij->i", dr, uj)
    t = _entry_root(1 - du * du, 2 * np.einsum("ij,ij->i", dr, mp), np.einsum("ij,ij->i", mp, mp) - g.r[jp] ** 2)
    z = mu + t * du
    t = np.where((t > 1e-3) & (z >= 0) & (z <= L[jp]), t, np.inf)
    tb, best = _first_per_ray(rp, t, n)
    cosi = np.ones(n)
    j = np.zeros(n, np.intp)
    hit = best >= 0
    if hit.any():
        jj = jp[best[hit]]
        j[hit] = jj
        p = O[hit] + tb[hit, None] * D[hit] - g.a[jj]
        rad = p - np.einsum("ij,ij->i", p, u[jj])[:, None] * u[jj]
        rad /= np.maximum(np.linalg.norm(rad, axis=1, keepdims=True), 1e-12)
        cosi[hit] = np.abs(np.einsum("ij,ij->i", rad, D[hit]))
    return tb, cosi, j


def hit_porous_rays(v, O: np.ndarray, D: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Crowns and shrubs (:func:`.raycast.hit_porous` per ray): exponential free path inside."""
    sc = np.array([v.rh, v.rh, v.rv])
    op = (O - v.c) / sc
    dp = D / sc
    A = np.einsum("ij,ij->i", dp, dp)
    B = 2 * np.einsum("ij,ij->i", dp, op)
    C = np.einsum("ij,ij->i", op, op) - 1
    disc = B * B - 4 * A * C
    sq = np.sqrt(np.maximum(disc, 0))
    t1, t2 = (-B - sq) / (2 * A), (-B + sq) / (2 * A)
    t = np.maximum(t1, 0.0) + rng.exponential(1.0 / v.mu, len(D))
    return np.where((disc > 0) & (t2 > 0) & (t < t2), t, np.inf)


def view_bounds(box: np.ndarray, o: np.ndarray, margin: np.ndarray):
    """The boxes (G, 6) as seen from origins ``o`` (B, 3), conservative for rays starting within
    ``margin`` (B,) of them (:meth:`.velodyne.SceneIndex.visible`, vectorised over the origins):
    (B, G) arrays nearest horizontal distance, elevation span, azimuth centre and half width,
    and whether the origin is inside the box's footprint."""
    ox, oy, oz = (o[:, k, None] for k in range(3))
    mg = margin[:, None]
    x0, x1, y0, y1, z0, z1 = (box[None, :, k] for k in range(6))
    inside = (x0 - mg <= ox) & (ox <= x1 + mg) & (y0 - mg <= oy) & (oy <= y1 + mg)
    dh_min = np.hypot(np.maximum(np.maximum(x0 - ox, ox - x1), 0), np.maximum(np.maximum(y0 - oy, oy - y1), 0))
    cx = np.stack([x0 - ox, x1 - ox, x1 - ox, x0 - ox])
    cy = np.stack([y0 - oy, y0 - oy, y1 - oy, y1 - oy])
    dh_max = np.hypot(cx, cy).max(axis=0) + mg
    near = np.maximum(dh_min - mg, 0.0)
    dz_hi, dz_lo = z1 - oz + mg, z0 - oz - mg
    el_hi = np.where(dz_hi > 0, np.arctan2(dz_hi, near), np.arctan2(dz_hi, dh_max))
    el_lo = np.where(dz_lo < 0, np.arctan2(dz_lo, near), np.arctan2(dz_lo, dh_max))
    ac = np.arctan2((y0 + y1) / 2 - oy, (x0 + x1) / 2 - ox)
    rel = _wrap(np.arctan2(cy, cx) - ac)
    mid = _wrap(ac + (rel.max(axis=0) + rel.min(axis=0)) / 2)
    half = (rel.max(axis=0) - rel.min(axis=0)) / 2 + mg / np.maximum(dh_min, mg)
    return near, el_lo, el_hi, mid, half, inside


def _expand(i0: np.ndarray, i1: np.ndarray):
    """All integers of the ranges [i0, i1) in order, and the count of each range."""
    n = np.maximum(i1 - i0, 0)
    return np.repeat(i0 - (np.cumsum(n) - n), n) + np.arange(int(n.sum())), n


@dataclass
class Caster:
    """Everything a batch of sweeps needs (inherited by the forked workers): the scene's object
    groups, the ground, the walk, the mount, the sensor's pattern, the map's drift and the output
    frame."""
    groups: list
    family: np.ndarray          # 0 frusta, 1 cylinders, 2 porous
    box: np.ndarray             # (G, 6)
    terrain: object
    walk: Walk
    R_mount: np.ndarray         # sensor → body
    sensor: VLP16
    stride: int                 # every stride-th turn of the head is cast
    drift: object               # t -> (n, 6) map pose error
    R_out: np.ndarray           # world → output (LAS) frame
    t_out: np.ndarray
    offsets: np.ndarray         # LAS header offsets
    top_z: np.ndarray           # tree top heights by tree id (world)
    seed: int
    n_trees: int

    def __post_init__(self):
        self.dirs_s, self.tau, self.t_fire = firing_pattern(self.sensor)
        self.n_f = len(self.t_fire)
        self.sigma = self.sensor.divergence_mrad * 1e-3 / 4  # 1/e² radius = div/2 = 2σ
        self.delta = 4 * self.sigma + 1e-4                    # angular margin for the footprint rays
        # each group's object (kind << 32 | id), as the hits name them
        self.key = np.array([int(g.kind) << 32 | int(np.atleast_1d(g.owner)[0]) for g in self.groups], np.int64)

    def turn_start(self, j) -> np.ndarray:
        return np.asarray(j, float) * self.stride / self.sensor.rate_hz

    def poses(self, turns: np.ndarray):
        """Firing positions (F, 3), rotations sensor → world (F, 3, 3) and times (F,) of the turns."""
        t = (self.turn_start(turns)[:, None] + self.t_fire[None, :]).ravel()
        v = self.walk.spline(t)
        R = Rotation.from_euler("ZYX", v[:, 3:6]).as_matrix() @ self.R_mount
        return v[:, :3], R, t

    def near_groups(self, p: np.ndarray, pad: float = 1.0, among: np.ndarray | None = None) -> np.ndarray:
        """Groups (of ``among``, default all) whose box comes within range of the positions ``p``."""
        lo, hi = p.min(axis=0) - self.sensor.max_range_m - pad, p.max(axis=0) + self.sensor.max_range_m + pad
        idx = np.arange(len(self.box)) if among is None else among
        b = self.box[idx]
        return idx[(b[:, 1] >= lo[0]) & (b[:, 0] <= hi[0]) & (b[:, 3] >= lo[1]) & (b[:, 2] <= hi[1])]

    def candidates(self, sel: np.ndarray, O: np.ndarray, D: np.ndarray, n_sweeps: int):
        """(ray, group) pairs whose ray may meet the group's box, grouped by group: per sweep the
        groups' azimuth/elevation spans from the sweep's middle (:func:`view_bounds`), per sweep
        and ring the rays inside the azimuth span (sorted keys, ``searchsorted``), then each ray's
        elevation against the span."""
        nf, n_rays = self.n_f, len(D)
        az = np.arctan2(D[:, 1], D[:, 0])
        el = np.arcsin(np.clip(D[:, 2], -1, 1))
        # rows (sweep, ring), each sorted by azimuth; row r's keys are az + ROWKEY * r
        ray_of = np.arange(n_rays).reshape(n_sweeps, nf, 16).transpose(0, 2, 1).reshape(-1, nf)
        a_rows = az[ray_of]
        order = np.argsort(a_rows, axis=1)
        ray_sorted = np.take_along_axis(ray_of, order, axis=1).ravel()
        keys = (np.take_along_axis(a_rows, order, axis=1) + ROWKEY * np.arange(n_sweeps * 16)[:, None]).ravel()
        o_mid = O[(np.arange(n_sweeps) * nf + nf // 2) * 16]
        p_sw = O[::16].reshape(n_sweeps, nf, 3)
        margin = np.linalg.norm(p_sw - o_mid[:, None, :], axis=2).max(axis=1) + 0.01
        el_sw = el.reshape(n_sweeps, -1)
        near, el_lo, el_hi, mid, half, inside = view_bounds(self.box[sel], o_mid, margin)
        el_lo, el_hi = el_lo - self.delta, el_hi + self.delta
        ok = ((near <= self.sensor.max_range_m) & (el_hi >= el_sw.min(axis=1)[:, None])
              & (el_lo <= el_sw.max(axis=1)[:, None]))
        k, g = np.nonzero(ok.T)[::-1]  # pairs ordered by group, then sweep
        half = half[k, g] + self.delta
        full = inside[k, g] | (half >= np.pi)
        lo, hi = mid[k, g] - half, mid[k, g] + half
        lo, hi = np.where(full, -4.0, np.maximum(lo, -np.pi)), np.where(full, 4.0, np.minimum(hi, np.pi))
        # intervals crossing ±π get a second part on the other side
        w1 = ~full & (mid[k, g] - half < -np.pi)
        w2 = ~full & (mid[k, g] + half > np.pi)
        ik = np.concatenate([k, k[w1], k[w2]])
        ig = np.concatenate([g, g[w1], g[w2]])
        ilo = np.concatenate([lo, (mid[k, g] - half)[w1] + 2 * np.pi, np.full(w2.sum(), -np.pi)])
        ihi = np.concatenate([hi, np.full(w1.sum(), np.pi), (mid[k, g] + half)[w2] - 2 * np.pi])
        ie_lo = np.concatenate([el_lo[k, g], el_lo[k[w1], g[w1]], el_lo[k[w2], g[w2]]])
        ie_hi = np.concatenate([el_hi[k, g], el_hi[k[w1], g[w1]], el_hi[k[w2], g[w2]]])
        srt = np.argsort(ig, kind="stable")
        ik, ig, ilo, ihi, ie_lo, ie_hi = ik[srt], ig[srt], ilo[srt], ihi[srt], ie_lo[srt], ie_hi[srt]
        row = ik[:, None] * 16 + np.arange(16)[None, :]
        i0 = np.searchsorted(keys, (ilo[:, None] + ROWKEY * row).ravel(), side="left")
        i1 = np.searchsorted(keys, (ihi[:, None] + ROWKEY * row).ravel(), side="right")
        pos, cnt = _expand(i0, i1)
        ray = ray_sorted[pos]
        which = np.repeat(np.repeat(np.arange(len(ig)), 16), cnt)
        e = el[ray]
        m = (e >= ie_lo[which]) & (e <= ie_hi[which])
        return ray[m], sel[ig[which[m]]]

    def hit_groups(self, O, D, ray, grp, t, kind, obj, cosi, rng, max_pairs: int = 2_000_000) -> None:
        """Nearest hit of the rays over their candidate groups (``grp`` sorted), in place."""
        if not len(ray):
            return
        cuts = np.flatnonzero(np.diff(grp)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(grp)]):  # loop over the groups met (hundreds)
            gi = int(grp[a])
            g = self.groups[gi]
            fam = self.family[gi]
            m = len(g.p0) if fam == 0 else (len(g.r) if fam == 1 else 1)
            step = max(1, max_pairs // m)
            for c in range(a, b, step):
                ii = ray[c:min(b, c + step)]
                if fam == 0:
                    tt, cc = hit_frusta_rays(g, O[ii], D[ii])
                    ob = g.owner
                elif fam == 1:
                    tt, cc, j = hit_cylinders_rays(g, O[ii], D[ii])
                    ob = g.owner[j]
                else:
                    tt = hit_porous_rays(g, O[ii], D[ii], rng)
                    cc = rng.uniform(0.2, 1.0, len(ii))
                    ob = g.owner
                better = tt < t[ii]
                if better.any():
                    jj = ii[better]
                    t[jj], cosi[jj], kind[jj] = tt[better], cc[better], g.kind
                    obj[jj] = ob[better] if np.ndim(ob) else ob

    def cast_batch(self, turns: np.ndarray, sel: np.ndarray | None = None):
        """Scan consecutive turns of the head; returns the LAS records (output frame, with the
        map's drift), the count of returns by kind and the tree-top hits (tree id, count)."""
        sen = self.sensor
        rng = np.random.default_rng([self.seed, 11, int(turns[0]), len(turns)])
        r_cast, r_sub, r_noise, r_int = rng.spawn(4)
        B, nf = len(turns), self.n_f
        p_f, R_f, t_f = self.poses(turns)
        D = np.einsum("fab,frb->fra", R_f, np.broadcast_to(self.dirs_s[None], (B, nf, 16, 3)).reshape(-1, 16, 3))
        D = D.reshape(-1, 3)
        O = np.repeat(p_f, 16, axis=0)
        n = len(D)
        sel = self.near_groups(p_f, 0.1, sel)
        ray, grp = self.candidates(sel, O, D, B)
        # step 1: the ground, then the stand's objects (nearest hit wins)
        t = hit_ground_rays(self.terrain, O, D, sen.max_range_m)
        t_ground = np.where(np.isfinite(t), t, np.nan)
        kind = np.where(np.isfinite(t), GROUND, NONE).astype(np.uint8)
        obj = np.zeros(n, np.int32)
        cosi = np.ones(n)
        g = np.isfinite(t)
        if g.any():
            q = O[g] + t[g, None] * D[g]
            cosi[g] = np.abs(np.einsum("ij,ij->i", surface_normal(self.terrain, q[:, :2]), D[g]))
        self.hit_groups(O, D, ray, grp, t, kind, obj, cosi, r_cast)
        far = ~(t <= sen.max_range_m)
        t[far], kind[far], obj[far] = np.inf, NONE, 0
        share = np.ones(n)
        # step 2: footprints of the beams at depth edges (mixed pixels), cast over the beam's candidates
        k = sen.sub_rays
        if k > 1 and sen.divergence_mrad > 0:
            e = edge_beams(Hits(t, kind, obj, cosi), B * nf, 16, max(0.05, 6 * sen.noise_m))
            if len(e):
                sub = footprint_rays(D[e], k, self.sigma, r_sub)
                Os = np.repeat(O[e], k, axis=0)
                ns = len(sub)
                ts = np.full(ns, np.inf)
                ks = np.full(ns, NONE, np.uint8)
                os_ = np.zeros(ns, np.int32)
                cs = np.ones(ns)
                tg0 = np.repeat(t_ground[e], k)
                gi = np.nonzero(np.isfinite(tg0))[0]
                if len(gi):
                    tr = _refine_ground(self.terrain, Os[gi], sub[gi], tg0[gi])
                    fine = np.isfinite(tr) & (tr > 0)
                    gi, tr = gi[fine], tr[fine]
                    ts[gi], ks[gi] = tr, GROUND
                    q = Os[gi] + tr[:, None] * sub[gi]
                    cs[gi] = np.abs(np.einsum("ij,ij->i", surface_normal(self.terrain, q[:, :2]), sub[gi]))
                # a footprint meets what its beam and the neighbours (along the sweep, across rings) met
                ident = np.where(kind == NONE, 0, kind.astype(np.int64) << 32 | obj.astype(np.int64))
                ident = ident.reshape(B * nf, 16)
                near = np.stack([ident, np.roll(ident, 1, 0), np.roll(ident, -1, 0),
                                 np.pad(ident[:, 1:], ((0, 0), (0, 1))), np.pad(ident[:, :-1], ((0, 0), (1, 0)))], -1)
                near = near.reshape(-1, 5)[e]
                pos = np.full(n, -1, np.int64)
                pos[e] = np.arange(len(e))
                m = np.nonzero(pos[ray] >= 0)[0]
                pe = pos[ray[m]]
                m = m[np.any(near[pe] == self.key[grp[m]][:, None], axis=1)]
                sray = (pos[ray[m]][:, None] * k + np.arange(k)[None, :]).ravel()
                sgrp = np.repeat(grp[m], k)
                self.hit_groups(Os, sub, sray, sgrp, ts, ks, os_, cs, r_cast)
                ts[~(ts <= sen.max_range_m)] = np.inf
                ts = ts.reshape(-1, k)
                w = (REFLECTANCE[ks] * (0.3 + 0.7 * cs)).reshape(-1, k) / np.maximum(ts, 1.0) ** 2
                rr, sh, mem, _ = mix_returns(ts, w, sen.mix_span_m, sen.min_fraction)
                dom = np.argmax(np.where(mem, w, -1.0), axis=1)
                pick = np.arange(len(e)) * k + dom
                hit = np.isfinite(rr)
                t[e] = rr
                kind[e] = np.where(hit, ks[pick], NONE)
                obj[e] = np.where(hit, os_[pick], 0)
                cosi[e] = cs[pick]
                share[e] = sh
        # step 3: noise, resolution, range gate
        rm = t + r_noise.normal(0.0, sen.noise_m, n)
        if sen.resolution_m > 0:
            rm = np.round(rm / sen.resolution_m) * sen.resolution_m
        keep = np.nonzero(np.isfinite(t) & (rm >= sen.min_range_m) & (rm <= sen.max_range_m))[0]
        fj = keep // 16
        world = O[keep] + rm[keep, None] * D[keep]
        kk = kind[keep]
        # the map: each sweep's points with the drift of its pose (rotation about the sensor)
        sw = fj // nf
        e6 = self.drift(self.turn_start(turns) + sen.period_s / 2)
        Rd = Rotation.from_rotvec(e6[:, 3:]).as_matrix()
        pm = p_f[fj]
        mapped = pm + e6[sw, :3] + np.einsum("iab,ib->ia", Rd[sw], world - pm)
        out = mapped @ self.R_out.T + self.t_out
        # step 4: calibrated reflectivity (0–255, as the VLP-16 sends it)
        refl = 100 * REFLECTANCE[kk] * (0.3 + 0.7 * cosi[keep]) * share[keep]
        refl = np.clip(np.round(refl * r_int.lognormal(0.0, 0.1, len(kk))), 0, 255)
        rec = np.zeros(len(keep), POINT_DTYPE)
        for c, name in enumerate("XYZ"):
            rec[name] = np.round((out[:, c] - self.offsets[c]) / SCALE_M)
        rec["intensity"] = refl
        rec["bit_fields"] = 0x11  # return 1 of 1
        rec["gps_time"] = CLOCK_START + t_f[fj] + (self.tau - self.t_fire[:, None])[fj % nf, keep % 16]
        # tree tops seen (within 1 m of the top)
        tree = np.isin(kk, (STEM, BRANCH, FOLIAGE)) & (obj[keep] <= self.n_trees)
        ob = obj[keep][tree]
        top = ob[world[tree, 2] >= self.top_z[ob] - 1.0]
        ids, cnt = np.unique(top, return_counts=True)
        return rec, np.bincount(kk, minlength=9), ids, cnt, n


_STATE = None  # the Caster, inherited by the forked workers


def _batch_job(task):
    turns, sel = task
    return _STATE.cast_batch(turns, sel)


def stream_batches(caster: Caster, tasks, workers: int, window: int = 0):
    """``caster.cast_batch(turns, sel)`` of each task (turns, sel), in order, on ``workers`` forked
    processes that inherit the caster (copy-on-write); at most ``window`` batches are in flight
    or waiting, so the results held at any time are bounded whatever the size of the scene. In
    this process when one worker is asked for, ``fork`` is not available or inside a daemonic
    worker."""
    global _STATE
    workers = cpu_count() if workers <= 0 else workers
    _STATE = caster
    try:
        if workers <= 1 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
            for task in tasks:
                yield _batch_job(task)
            return
        window = window or 2 * workers
        with mp.get_context("fork").Pool(workers) as pool:
            pending: deque = deque()
            for task in tasks:
                pending.append(pool.apply_async(_batch_job, (task,)))
                if len(pending) >= window:
                    yield pending.popleft().get()
            while pending:
                yield pending.popleft().get()
    finally:
        _STATE = None


# ------------------------------------------------------------------ the scenario

def parse_points(text: str) -> int:
    """A point count with an optional K/M/G suffix (``200M``, ``2.5G``, ``20000000``)."""
    s = str(text).strip().upper().replace("_", "")
    mult = {"K": 1e3, "M": 1e6, "G": 1e9}.get(s[-1:], 1.0)
    if s and s[-1] in "KMG":
        s = s[:-1].strip()
    if "," in s and re.fullmatch(r"\d{1,3}(,\d{3})+", s):  # thousands separators (a decimal comma is ambiguous)
        s = s.replace(",", "")
    try:
        v = float(s) * mult
    except ValueError:
        v = float("nan")
    if not np.isfinite(v) or v < 1:
        raise StemmapError(f"--points {text!r}: expected a number of points, e.g. 20000000, 200M or 1.5G "
                           "(K = thousand, M = million, G = billion)")
    return int(round(v))


def _peak_rss_mb() -> float:
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(self_kb, child_kb) / 1024, 1)


def _tiles(xy: np.ndarray, size: float, tile_m: float) -> tuple[int, np.ndarray]:
    """Walk tiles: the square cut into n × n equal tiles of at most ``tile_m``; (n, tile index of
    each position, row-major by world y then x; outside the square: the nearest edge tile)."""
    n = max(1, int(np.ceil(size / tile_m - 1e-9)))
    ij = np.clip(np.floor((xy + size / 2) / (size / n)).astype(int), 0, n - 1)
    return n, ij[:, 1] * n + ij[:, 0]


def _runs(turns: np.ndarray, per_batch: int) -> list[np.ndarray]:
    """Consecutive turns cut into batches of at most ``per_batch`` (a gap starts a new batch)."""
    out = []
    for run in np.split(turns, np.flatnonzero(np.diff(turns) != 1) + 1):
        for a in range(0, len(run), per_batch):
            out.append(run[a:a + per_batch])
    return [b for b in out if len(b)]


def run_hectare(scenario: str, out_dir: str | Path, seed: int = 0, plot=None, steps=None, **options) -> dict:
    """Simulate the ``mls-hectare`` scenario into ``out_dir``: map.laz (or map_<row>_<col>.laz with
    ``split``), truth_trees.csv, truth_saplings.csv, truth_ground.npz, truth_stations.csv,
    truth_trajectory.tum, map_trajectory.tum, truth.json. Returns the summary."""
    if scenario != "mls-hectare":
        raise StemmapError(f"run_hectare simulates the mls-hectare scenario, not {scenario!r}")
    check_options(options, option_names())
    opt = HectareOptions(**options)
    t_start = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for f in out.glob("map*.laz"):  # a previous simulation's maps
        f.unlink()
    r_ter, r_stand, r_path, r_walk, r_drift, r_slope, r_site = np.random.default_rng(seed).spawn(7)
    step = steps.step if steps is not None else no_step
    S = opt.size_m

    with step("Building the stand and the walk"):
        slope = float(r_slope.uniform(5.0, 15.0)) if opt.slope_deg is None else float(opt.slope_deg)
        h = S / 2 + max(opt.surround_m, opt.max_range_m) + 2.0
        terrain = make_terrain(r_ter, (-h, h, -h, h), slope, opt.undulation_m, opt.micro_m, opt.litter)
        stand, field_plot = build_square_stand(r_stand, terrain, opt, plot)
        stems = np.array([[t.x, t.y, t.dbh_cm / 200] for t in stand.trees]).reshape(-1, 3)
        path = lane_path(r_path, stems, S, opt.lane_spacing_m, opt.path_clearance_m)
        walk = make_lane_walk(r_walk, terrain, path, opt)
        dense = walk.spline(np.arange(0.0, walk.t_end, 0.2))[:, :2]
        stand = clear_stations(stand, dense, opt.path_clearance_m)
        scene = build_scene(stand, terrain, chunk_m=opt.chunk_m, band_m=opt.band_m)
        groups = list(scene.frusta) + list(scene.cylinders) + list(scene.porous)
        family = np.repeat([0, 1, 2], [len(scene.frusta), len(scene.cylinders), len(scene.porous)])
        box = np.array([g.box for g in groups]).reshape(-1, 6)
        drift = drift_model(r_drift, walk.t_end, opt.drift_m, opt.drift_deg)
        # the output frame: UTM 33N, turned by a random heading, at a site near E 500 km, N 6700 km
        heading = float(r_site.uniform(0, 2 * np.pi))
        c, s_ = np.cos(heading), np.sin(heading)
        R_out = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        t_out = np.round([r_site.uniform(480_000, 520_000), r_site.uniform(6_680_000, 6_720_000),
                          r_site.uniform(180, 320)]).astype(float)
        corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h)
                            for z in (terrain.z.min() - 5, terrain.z.max() + 40)])
        offsets = np.floor((corners @ R_out.T + t_out).min(axis=0))
        top_z = np.zeros(len(stand.trees) + 1)
        for t in stand.trees:
            top_z[t.tree_id] = t.z_ground + t.height_m
        R_mount = Rotation.from_euler("y", opt.tilt_deg, degrees=True).as_matrix()
        n_turns = int(np.floor(walk.t_end * opt.rate_hz - 1e-9))

        def caster(az: float, stride: int) -> Caster:
            sen = VLP16(azimuth_step_deg=az, rate_hz=opt.rate_hz, max_range_m=opt.max_range_m, noise_m=opt.noise_m,
                        divergence_mrad=opt.divergence_mrad, sub_rays=opt.sub_rays)
            return Caster(groups, family, box, terrain, walk, R_mount, sen, stride, drift, R_out, t_out, offsets,
                          top_z, seed, len(stand.trees))

    with step("Pilot: returns per beam"):
        # a few coarse sweeps spread over the walk give the returns per beam, hence the azimuth step
        pilot = caster(1.0, 1)
        spots = np.unique(np.linspace(0, max(n_turns - 2, 0), min(24, n_turns)).astype(int))
        tasks = [(np.arange(j, min(j + 2, n_turns)), None) for j in spots]  # two turns at each of 24 spots
        n_pts = n_beams = 0
        for r in stream_batches(pilot, tasks, opt.workers):
            n_pts, n_beams = n_pts + len(r[0]), n_beams + r[4]
        per_beam = n_pts / max(n_beams, 1)
        if per_beam <= 0:
            raise StemmapError("the pilot sweeps returned no points (check max_range_m)")
        beams = opt.points / per_beam
        az = 360.0 * n_turns * 16 / beams  # at every turn
        if az < 0.05:
            raise StemmapError(f"{opt.points:,} points do not fit a {S:g} m square: at most about "
                               f"{int(360.0 * n_turns * 16 / 0.05 * per_beam):,} (the finest azimuth step, 0.05°)")
        stride = max(1, int(np.ceil(az / opt.max_azimuth_step_deg - 1e-9)))
        # keep turns 0, stride, 2·stride, …: the azimuth step that gives the target over those
        n_kept = (n_turns - 1) // stride + 1
        az = 360.0 * n_kept * 16 / beams
        cast = caster(min(max(az, 0.05), 5.0), stride)

    # the walk tiles: the sweeps (kept turns) by the tile of their middle pose
    kept = np.arange(n_kept)
    mid_xy = walk.spline(cast.turn_start(kept) + cast.sensor.period_s / 2)[:, :2]
    n_side, tile_of = _tiles(mid_xy, S, opt.tile_m)
    per_batch = max(1, min(50, int(round(opt.batch_rays / (cast.n_f * 16)))))
    counts = np.zeros(9, np.int64)
    top_hits = np.zeros(len(top_z), np.int64)
    files, tiles, n_chunks, largest = [], [], 0, 0
    n_written = 0
    hdr = _header(offsets)

    # the tasks, tile by tile: batches of consecutive sweeps, with the objects in range of the tile's walk
    plan = []
    for tix in range(n_side * n_side):
        turns = kept[tile_of == tix]
        if len(turns):
            plan.append((tix, turns, _runs(turns, per_batch)))

    def tasks():
        for tix, turns, batches in plan:
            ends = np.concatenate([cast.turn_start(b[[0, -1]]) + [0.0, cast.sensor.period_s] for b in batches])
            p = walk.spline(ends)[:, :3]
            sel = cast.near_groups(p, pad=2.0)
            for b in batches:
                yield b, sel

    with step(f"Scanning {len(plan)} tiles ({n_kept} sweeps, azimuth step {cast.sensor.azimuth_step_deg:.3f}°)",
              total=len(plan)) as advance:
        results = stream_batches(cast, tasks(), opt.workers)
        writer = None if opt.split else _Writer(out / "map.laz", hdr)
        try:
            for tix, turns, batches in plan:
                row, col = divmod(tix, n_side)
                name = f"map_{row}_{col}.laz" if opt.split else "map.laz"
                if opt.split:
                    writer = _Writer(out / name, hdr)
                held, n_held, n_tile = [], 0, 0
                for _ in batches:  # this tile's batches, in order; a write whenever a chunk is full
                    rec, by_kind, ids, cnt, _ = next(results)
                    counts += by_kind
                    np.add.at(top_hits, ids, cnt)
                    if held and n_held + len(rec) > opt.chunk_points:
                        n_chunks, largest = n_chunks + 1, max(largest, n_held)
                        writer.write(np.concatenate(held))
                        n_tile, held, n_held = n_tile + n_held, [], 0
                    held.append(rec)
                    n_held += len(rec)
                if n_held:
                    n_chunks, largest = n_chunks + 1, max(largest, n_held)
                    writer.write(np.concatenate(held))
                    n_tile, held, n_held = n_tile + n_held, [], 0
                if opt.split:
                    writer.close()
                    files.append(name)
                n_written += n_tile
                tiles.append({"row": row, "col": col, "sweeps": int(len(turns)), "points": int(n_tile), "file": name})
                advance(1)
        finally:
            results.close()
            if writer is not None:
                writer.close()
        if not opt.split:
            files.append("map.laz")

    with step("Writing the truth"):
        _write_truth(out, stand, field_plot, terrain, walk, cast, kept, drift, R_out, t_out, top_hits, S, opt)

    summary = {
        "scenario": scenario, "seed": seed, "plot": plot, "slope_deg": slope, "size_m": S,
        "surround_m": opt.surround_m, "crs": f"EPSG:{EPSG}", "T_world_to_out": _T(R_out, t_out).tolist(),
        "n_trees": len(stand.trees), "n_trees_in_area": int(sum(t.in_plot for t in stand.trees)),
        "n_saplings": len(stand.saplings), "n_shrubs": len(stand.shrubs),
        "walk_length_m": round(walk.length_m, 1), "walk_s": round(walk.t_end, 2),
        "lanes": max(1, int(round(S / opt.lane_spacing_m))),
        "points_target": int(opt.points), "points": int(n_written),
        "points_by_kind": {KIND_NAMES[k]: int(v) for k, v in enumerate(counts)},
        "returns_per_beam_pilot": round(per_beam, 4), "sweeps": int(n_kept), "turn_stride": int(stride),
        "azimuth_step_deg": round(cast.sensor.azimuth_step_deg, 5),
        "files": files, "tiles_per_side": n_side, "tile_m": S / n_side, "tiles": tiles,
        "chunks_written": n_chunks, "largest_chunk_points": int(largest),
        "sensor": {**asdict(cast.sensor), "tilt_deg": opt.tilt_deg},
        "clock_start_s": CLOCK_START,
        "seconds": round(time.time() - t_start, 2), "peak_rss_mb": _peak_rss_mb(), "options": asdict(opt),
    }
    write_text(out / "truth.json", json.dumps(summary, indent=2, default=str))
    names = ["truth_trees.csv", "truth_saplings.csv", "truth_ground.npz", "truth_stations.csv",
             "truth_trajectory.tum", "map_trajectory.tum", "truth.json"]
    summary["paths"] = {"maps": [str(out / f) for f in files], **{n.split(".")[0]: str(out / n) for n in names}}
    return summary


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _header(offsets: np.ndarray) -> laspy.LasHeader:
    hdr = laspy.LasHeader(point_format=POINT_FORMAT, version="1.4")
    hdr.scales = np.full(3, SCALE_M)
    hdr.offsets = offsets
    hdr.generating_software = "stemmap simulate mls-hectare"
    _add_crs(hdr, f"EPSG:{EPSG}")
    return hdr


class _Writer:
    """A LAZ file written in chunks (laspy's streaming writer, lazrs), renamed into place on close."""

    def __init__(self, path: Path, hdr: laspy.LasHeader):
        self.path = path
        self._ctx = atomic_path(path)
        tmp = self._ctx.__enter__()
        backend = laspy.LazBackend.LazrsParallel if laspy.LazBackend.LazrsParallel.is_available() else None
        self._w = laspy.open(tmp, mode="w", header=hdr, do_compress=True, laz_backend=backend)
        self.n = 0

    def write(self, rec: np.ndarray) -> None:
        if len(rec):
            self._w.write_points(laspy.PackedPointRecord(rec, self._w.header.point_format))
            self.n += len(rec)

    def close(self) -> None:
        if self._w is not None:
            ok = True
            try:
                self._w.close()
            except BaseException:
                ok = False
                raise
            finally:
                self._w = None
                self._ctx.__exit__(None if ok else RuntimeError, None, None)


def _write_truth(out: Path, stand: Stand, field_plot, terrain, walk: Walk, cast: Caster, kept, drift, R_out, t_out,
                 top_hits, S, opt) -> None:
    """truth_trees.csv, truth_saplings.csv, truth_stations.csv, truth_ground.npz and the trajectories."""
    rows = []
    for s, fp in zip(stand.trees, field_plot):
        p = R_out @ np.array([s.x, s.y, s.z_ground]) + t_out
        rows.append([s.tree_id, float(p[0]), float(p[1]), float(p[2]), s.dbh_cm, s.height_m, s.crown_base_m,
                     s.volume_m3(), s.lean_deg, int(top_hits[s.tree_id] >= 3), int(s.in_plot), int(fp), s.axis_ratio,
                     s.bark_m * 1000, s.crown_radius_m, float(s.x), float(s.y)])
    write_text(out / "truth_trees.csv", _csv(
        ["tree_id", "x", "y", "z_ground", "dbh_cm", "height_m", "crown_base_m", "volume_m3", "lean_deg", "top_visible",
         "in_area", "field_plot", "axis_ratio", "bark_mm", "crown_radius_m", "x_world", "y_world"], rows))
    saps = []
    for s in stand.saplings:
        p = R_out @ np.array([s.x, s.y, s.z_ground]) + t_out
        saps.append([s.tree_id, float(p[0]), float(p[1]), float(p[2]), s.dbh_cm, s.height_m, s.lean_deg,
                     int(s.in_plot)])
    write_text(out / "truth_saplings.csv", _csv(
        ["sapling_id", "x", "y", "z_ground", "dbh_cm", "height_m", "lean_deg", "in_area"], saps))
    T = _T(R_out, t_out)
    write_text(out / "truth_stations.csv", _csv(
        ["station", "file", "x", "y", "z", "yaw_deg", "roll_deg", "pitch_deg"]
        + [f"m{r}{c}" for r in range(4) for c in range(4)],
        [["map", "map.laz", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *[float(v) for v in np.eye(4).ravel()]]]))
    half = S / 2 + opt.surround_m
    g = np.arange(-half, half + 1e-9, 0.5)
    gx, gy = np.meshgrid(g, g)
    gxy = np.column_stack([gx.ravel(), gy.ravel()])
    gp = np.column_stack([gxy, terrain.z_smooth_at(gxy)]) @ R_out.T + t_out
    with atomic_path(out / "truth_ground.npz") as tmp:
        with open(tmp, "wb") as f:
            relief = np.clip(np.round((terrain.z - terrain.z_smooth) * 1000), -127, 127).astype(np.int8)
            np.savez_compressed(f, waves=terrain.waves, relief_mm=relief, x0=terrain.x0, y0=terrain.y0, dx=terrain.dx,
                                slope_deg=terrain.slope_deg, T_world_to_out=T, xyz_smooth=gp)
    ts = cast.turn_start(kept) + cast.sensor.period_s / 2
    v = walk.spline(ts)
    R_w = Rotation.from_euler("ZYX", v[:, 3:6]).as_matrix() @ cast.R_mount
    p_o = v[:, :3] @ R_out.T + t_out
    R_o = np.einsum("ab,ibc->iac", R_out, R_w)
    write_tum(out / "truth_trajectory.tum", CLOCK_START + ts, p_o, Rotation.from_matrix(R_o).as_quat(),
              "t x y z qx qy qz qw (true sensor poses at each sweep's middle, LAS frame EPSG:32633)")
    e = drift(ts)
    R_e = np.einsum("ab,ibc,icd->iad", R_out, Rotation.from_rotvec(e[:, 3:]).as_matrix(), R_w)
    write_tum(out / "map_trajectory.tum", CLOCK_START + ts, (v[:, :3] + e[:, :3]) @ R_out.T + t_out,
              Rotation.from_matrix(R_e).as_quat(), "t x y z qx qy qz qw (poses map.laz was built with)")


__all__ = ["HectareOptions", "run_hectare", "parse_points", "lane_path", "make_lane_walk", "build_square_stand",
           "Caster", "view_bounds", "hit_ground_rays"]
