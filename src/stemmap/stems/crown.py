"""Crowns: which stem every point above breast height belongs to, tree heights from the canopy
raster (step 4 of :mod:`.measure`) and the crown base (step 5)."""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..config import Config
from .axis import StemAxis, StemSlice

CROWN_NEAR_M = 1.0  # crown base: the tree's own branches within this of the bark, m (farther
# away a neighbour's crown may reach in)
TOP_REACH_M = 1.5  # the highest point of a tree lies within this of its axis, m
BASIN_SMOOTH = 3  # canopy tops: the raster is smoothed over this many cells
OWN_TOP_FRACTION = 0.5  # a tree's own canopy top is at least this fraction of its column's top
TOP_GAP_M = 0.5  # an empty height band of this above a tree's canopy ends the tree, m
CROWN_SECTORS = 8  # crown base: branches must show in at least half of these azimuth sectors
CROWN_SPREAD = 0.6  # crown base: the mean direction (resultant length, 0..1) of the branch voxels
# (their unit directions from the axis) is at most this: they spread over more than a half circle (2/π ≈ 0.64)
CROWN_SPREAD_BAND_M = 0.5  # ... over this height band from the base up, m


def _axis_distance(xyz_h: np.ndarray, axes: list[StemAxis], radii: np.ndarray,
                   k: int = 4, cand: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest stem axis of each point (x, y, h) and the horizontal distance beyond the stem
    surface; k nearest breast-height positions are the candidates (``cand``, (N, k): given
    when already known, see ``axis_candidates``)."""
    if cand is None:
        cand = axis_candidates(xyz_h[:, :2], axes, k)
    par = np.array([[a.x0, a.y0, a.bx, a.by, a.h_top] for a in axes])
    hh = np.minimum(xyz_h[:, 2:3], par[cand, 4])
    dx = xyz_h[:, 0:1] - par[cand, 0] - par[cand, 2] * hh
    dy = xyz_h[:, 1:2] - par[cand, 1] - par[cand, 3] * hh
    d = np.hypot(dx, dy) - radii[cand]
    j = d.argmin(axis=1)
    rows = np.arange(len(xyz_h))
    return cand[rows, j], d[rows, j]


def axis_candidates(xy: np.ndarray, axes: list[StemAxis], k: int = 4, workers: int = -1) -> np.ndarray:
    """The k stems whose breast-height positions are nearest to each point, (N, k), nearest
    first (a KD-tree query on ``workers`` threads, -1: all cores)."""
    k = min(k, len(axes))
    base = np.array([a.xy(1.3) for a in axes])
    _, cand = cKDTree(base).query(xy, k=k, workers=workers)  # millions of points
    return cand.reshape(len(xy), k)


def crown_reach(h: np.ndarray) -> np.ndarray:
    """Largest horizontal distance of a crown point from its stem at height h: 1 m plus a
    third of the height (crowns widen downward from the top; m)."""
    return 1.0 + h / 3.0


def canopy_basins(grid: np.ndarray, size: int = BASIN_SMOOTH) -> np.ndarray:
    """Step 4a: the canopy top (local maximum) that each cell of the canopy raster climbs
    to by steepest ascent over its 8 neighbours, on the raster smoothed over ``size`` cells
    (a median: the roughness of one crown's surface makes no tops, a crown's edge
    does not bleed into the one below it); flat indices, -1 for empty cells."""
    fin = np.isfinite(grid)
    low = float(grid[fin].min(initial=0.0)) - 1.0  # empty cells: below every return
    g = np.where(fin, ndimage.median_filter(np.where(fin, grid, low), size, mode="nearest"), -np.inf)
    nx, ny = g.shape
    pad = np.pad(g, 1, constant_values=-np.inf)
    best = np.arange(nx * ny).reshape(nx, ny)
    bestv = g.copy()
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            v = pad[1 + di:1 + di + nx, 1 + dj:1 + dj + ny]
            up = v > bestv
            bestv = np.where(up, v, bestv)
            best = np.where(up, (ii + di) * ny + (jj + dj), best)
    ptr = best.ravel()
    for _ in range(64):  # pointer jumping: log2 of the longest climb
        nxt = ptr[ptr]
        if np.array_equal(nxt, ptr):
            break
        ptr = nxt
    return np.where(fin.ravel(), ptr, -1)


def _continuous_top(qz: np.ndarray, key: np.ndarray, cells: np.ndarray, cell_tree: np.ndarray,
                    z0: np.ndarray, ztop: np.ndarray, n_cells: int, cfg: Config,
                    gap_m: float = TOP_GAP_M) -> np.ndarray:
    """Step 4b: each tree's top lowered to the top of the canopy that runs up continuously
    from its stem: scanning its raster cells' returns upward from breast height, the first
    empty height band of ``gap_m`` ends the tree (a neighbour's crown above it is not its top)."""
    owner = np.full(n_cells, -1)
    owner[cells] = cell_tree
    pt = owner[key]
    sel = pt >= 0
    t, z = pt[sel], qz[sel]
    step = cfg.measure.track_step_m
    b = np.floor((z - z0[t] - cfg.measure.breast_height_m) / step).astype(np.int64)
    keep = b >= 0
    t, b = t[keep], b[keep]
    out = ztop.copy()
    if not len(t):
        return out
    nb = int(b.max()) + 1
    occ = np.zeros((len(ztop), nb), bool)
    occ[t, b] = True
    need = max(1, int(np.ceil(gap_m / step)))
    for i in np.flatnonzero(occ.any(axis=1)):
        filled = np.flatnonzero(occ[i])
        gaps = np.flatnonzero(np.diff(filled) > need)
        if len(gaps):
            last = filled[gaps[0]]  # the highest band of the lower, continuous part
            cap = z0[i] + cfg.measure.breast_height_m + (last + 1) * step
            out[i] = min(out[i], float(z[keep][(t == i) & (b <= last)].max(initial=-np.inf)), cap)
    return out


def assign_crowns(xyz: np.ndarray, hag: np.ndarray, axes: list[StemAxis], radii: np.ndarray,
                  cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Step 4: tree heights and top visibility from a canopy-height raster.

    The highest point of every raster cell (spikes — a lone return far above all neighbours —
    removed) goes to the nearest stem axis; a tree's height is its highest cell within
    ``TOP_REACH_M`` of the axis, above the local ground at the stem; its top is visible when
    at least three of its returns lie within 1 m of that top."""
    T = len(axes)
    heights = np.full(T, np.nan)
    visible = np.zeros(T, bool)
    up = hag > cfg.measure.breast_height_m
    if not up.any():
        return heights, visible
    # 1D coordinate arrays: the column-wise ops on millions of points run contiguous
    qx, qy, qz = xyz[up, 0], xyz[up, 1], xyz[up, 2]
    hq = hag[up]
    lo = np.array([qx.min(), qy.min()])
    ext = np.array([qx.max(), qy.max()]) - lo
    cell = max(0.2, float(ext.max()) / 3000.0)
    lo = np.floor(lo / cell) * cell  # cells of a grid through the origin: a tile's are the whole's
    i_ = ((qx - lo[0]) / cell).astype(np.int64)  # ≥ 0: floor
    j_ = ((qy - lo[1]) / cell).astype(np.int64)
    nx, ny = int(i_.max()) + 1, int(j_.max()) + 1
    key = i_ * ny + j_
    top = np.full(nx * ny, -np.inf)
    np.maximum.at(top, key, qz)
    top_h = np.full(nx * ny, -np.inf)
    np.maximum.at(top_h, key, hq)
    near_top = qz >= top[key] - 1.0
    cnt = np.bincount(key[near_top], minlength=nx * ny)
    # spike removal: a cell with ≤ 1 return near its top and > 1 m above every neighbour
    grid = top.reshape(nx, ny)
    fp = np.ones((3, 3), bool)
    fp[1, 1] = False
    neigh = ndimage.maximum_filter(np.where(np.isfinite(grid), grid, -1e9), footprint=fp, mode="constant", cval=-1e9)
    spike = (cnt.reshape(nx, ny) <= 1) & (grid > neigh + 1.0)
    grid = np.where(spike, -np.inf, grid)
    occ = np.flatnonzero(np.isfinite(grid.ravel()))
    if not len(occ):
        return heights, visible
    ci, cj = np.divmod(occ, ny)
    cxy = lo + (np.column_stack([ci, cj]) + 0.5) * cell
    z0 = np.array([a.z0 for a in axes])
    # height of each cell's top: above the ground of the candidate tree (refined below)
    zc = grid.ravel()[occ]
    tree, dist = _axis_distance(np.column_stack([cxy, top_h[occ]]), axes, radii)
    hc = zc - z0[tree]
    # the top of a tree is near its (extrapolated) axis; farther cells may be a neighbour's
    ok = dist <= np.minimum(crown_reach(hc), TOP_REACH_M)
    # a cell whose canopy climbs to a top nearer another stem is that neighbour's crown
    # reaching over the axis (kept for a tree with no cell of its own)
    peak = canopy_basins(grid)
    where = np.full(nx * ny, -1)
    where[occ] = np.arange(len(occ))
    own = tree[where[peak[occ]]] == tree
    mine = ok & own
    h_all = np.full(T, -np.inf)
    np.maximum.at(h_all, tree[ok], hc[ok])
    h_own = np.full(T, -np.inf)
    np.maximum.at(h_own, tree[mine], hc[mine])
    alone = h_own < OWN_TOP_FRACTION * h_all  # none, or a shrub's or a stub's at the foot
    reach = ok  # the column whose continuity bounds the top
    ok = (mine & ~alone[tree]) | (ok & alone[tree])
    ztop = np.full(T, -np.inf)
    np.maximum.at(ztop, tree[ok], zc[ok])
    ztop = _continuous_top(qz, key, occ[reach], tree[reach], z0, ztop, nx * ny, cfg)
    found = np.isfinite(ztop)
    heights[found] = ztop[found] - z0[found]
    # returns of the tree within 1 m of its top: several make the top "visible"
    cell_tree = np.full(nx * ny, -1)
    cell_tree[occ[ok]] = tree[ok]
    pt = cell_tree[key]
    hit = (pt >= 0) & (qz >= ztop[np.maximum(pt, 0)] - 1.0)
    visible = np.bincount(pt[hit], minlength=T) >= 3
    return heights, visible


def _sums_upward(v: np.ndarray, k: int) -> np.ndarray:
    """Sums of v over the windows [i, i + k)."""
    return np.convolve(v, np.ones(k))[k - 1:k - 1 + len(v)]


def branch_fraction(p: np.ndarray, h: np.ndarray, axis: StemAxis, slices: list[StemSlice],
                    top: float, cfg: Config, voxel: float = 0.05,
                    band_m: float = CROWN_SPREAD_BAND_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 5a: per slice of ``track_step_m`` from the bottom of the detection slice to ``top``,
    the fraction of the occupied voxels (one point per ``voxel``, so that it measures occupied
    space, not point density) that lie farther than r(h) + ``crown_gap_m`` from the axis,
    within ``CROWN_NEAR_M`` of the bark (0 where they show in fewer than half the
    ``CROWN_SECTORS`` azimuth sectors), and how one-sided these branch voxels are over the
    ``band_m`` from the slice up: the length of the mean of their unit directions from the axis
    (0: all round the stem, 1: all on one side). Returns (slice bottoms, fractions — NaN where
    < 5 voxels —, one-sidedness — 1 where there are no branch voxels)."""
    m = cfg.measure
    step = m.track_step_m
    edges = np.arange(cfg.stems.slice_low_m, top + step, step)
    if len(edges) < 2 or not len(p):
        n = max(len(edges) - 1, 0)
        return edges[:-1], np.full(n, np.nan), np.ones(n)
    ijk = np.floor((p - p.min(axis=0)) / voxel).astype(np.int64)
    span = ijk.max(axis=0) + 1
    _, first = np.unique((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2], return_index=True)
    hp, pp = h[first], p[first]
    Hs = np.array([s.h for s in slices])
    Rs = np.array([s.r for s in slices])
    rel = pp[:, :2] - axis.xy(hp)
    rho = np.hypot(rel[:, 0], rel[:, 1])
    d = rho - np.interp(hp, Hs, Rs)
    inside = d <= CROWN_NEAR_M
    nb = len(edges) - 1
    b = np.digitize(hp[inside], edges) - 1
    valid = (b >= 0) & (b < nb)
    far = valid & (d[inside] > m.crown_gap_m)
    total = np.bincount(b[valid], minlength=nb).astype(float)
    out = np.bincount(b[far], minlength=nb).astype(float)
    # the own crown surrounds the stem; a neighbour's crown reaching in comes from one side:
    # azimuth sectors holding branch voxels, and the mean of their directions
    ang = np.arctan2(rel[inside, 1], rel[inside, 0])
    sector = ((ang + np.pi) / (2 * np.pi) * CROWN_SECTORS).astype(int) % CROWN_SECTORS
    occ = np.zeros((nb, CROWN_SECTORS), bool)
    occ[b[far], sector[far]] = True
    frac = np.where(total >= 5, out / np.maximum(total, 1), np.nan)
    frac = np.where(occ.sum(axis=1) >= CROWN_SECTORS // 2, frac, np.minimum(frac, 0.0))
    u = rel[inside][far] / np.maximum(rho[inside][far], 1e-9)[:, None]
    k = max(1, int(round(band_m / step)))
    ux = _sums_upward(np.bincount(b[far], u[:, 0], minlength=nb), k)
    uy = _sums_upward(np.bincount(b[far], u[:, 1], minlength=nb), k)
    n = _sums_upward(out, k)
    side = np.where(n > 0, np.hypot(ux, uy) / np.maximum(n, 1), 1.0)
    return edges[:-1], frac, side


def crown_base(p: np.ndarray, h: np.ndarray, axis: StemAxis, slices: list[StemSlice],
               height: float | None, cfg: Config, voxel: float = 0.05,
               window_m: float = 4.0) -> float | None:
    """Step 5: the lowest slice whose branch voxels surround the stem (one-sidedness ≤
    ``CROWN_SPREAD``) from which at least 70 % of the slices in the next ``window_m`` (or up to
    the top) have a branch fraction ≥ ``crown_fraction``.

    ``p``, ``h``: this stem's own column points (nearest axis) and heights. A shrub at the
    stem foot or a dead stub raises the fraction for a slice or two, the crown for good; a
    neighbour's crown wrapping round the stem below its own comes from the neighbour's side."""
    if not slices:
        return None
    top = height if height is not None else float(h.max(initial=0.0))
    lo, frac, side = branch_fraction(p, h, axis, slices, top, cfg, voxel)
    crown = frac >= cfg.measure.crown_fraction
    win = max(2, int(round(window_m / cfg.measure.track_step_m)))
    for i in np.flatnonzero(crown & (side <= CROWN_SPREAD)):
        w = frac[i:i + win]
        ok = np.isfinite(w)
        if ok.sum() and crown[i:i + win][ok].mean() >= 0.7:
            return float(lo[i])
    return None
