"""Slope ground: minimum z per grid cell, robust rejection of low outliers and shrub tops,
a Delaunay (TIN) surface through the surviving minima, and height above ground for every point.

The TIN is sampled once onto a fine raster so that heights of millions of points are a
bilinear lookup; outside the TIN's hull the surface continues as a robust plane plus the
residual of the nearest ground point.

``method = "ransac-plane"`` (the handheld-MLS reference's ground removal) fits one RANSAC
plane through the grid minima instead (``PlaneGround``: a GroundModel whose heights are the
plane's everywhere), for comparison on flat ground; the terrain model stays the default.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import LinearNDInterpolator
from scipy.ndimage import map_coordinates
from scipy.spatial import Delaunay, cKDTree

from .config import TerrainConfig
from .errors import StemmapError
from .sampling import ground_sample, point_uniform


def point_spacing(xyz: np.ndarray, sample: int = 20000, seed: int = 0, max_tree: int = 300_000) -> float:
    """Median nearest-neighbour distance of a sample of points, m.

    Large clouds are thinned to about ``max_tree`` points first; on surfaces spacing scales
    with density^-1/2, so the thinned spacing is scaled back by sqrt(fraction). Both the
    thinning and the sample are chosen by the points' coordinates (``sampling``), so the
    answer does not depend on the points' order (a COPC file's tiles come in its octree's
    order). (``seed`` is kept for the callers.)"""
    n = len(xyz)
    if n < 2:
        return float("nan")
    scale = 1.0
    u = point_uniform(xyz)
    if n > max_tree:
        rate = max_tree / n
        keep = u < rate
        xyz, u = xyz[keep], u[keep] / rate  # (the kept numbers, uniform on [0, 1) again)
        scale = np.sqrt(len(xyz) / n)
        n = len(xyz)
    idx = np.flatnonzero(u < sample / n) if n > sample else np.arange(n)
    if n < 2 or len(idx) == 0:
        return float("nan")
    # only distances are used, which do not depend on the tree's shape: the unbalanced tree
    # builds twice as fast
    d, _ = cKDTree(xyz, balanced_tree=False, compact_nodes=False).query(xyz[idx], k=2, workers=-1)
    return float(np.median(d[:, 1]) * scale)


def auto_cell_size(xyz: np.ndarray) -> float:
    """Grid cell for the minima: ten point spacings, kept between 0.5 and 2 m."""
    return float(np.clip(10.0 * point_spacing(xyz), 0.5, 2.0))


def grid_minima(xyz: np.ndarray, cell: float) -> np.ndarray:
    """Step 1: the lowest point of every occupied grid cell (its real x, y, z), (M, 3), in
    cell order; of equally low points the first. One pass of ``np.minimum.at`` per cell
    instead of sorting all points (the sort was a third of the ground fit)."""
    i = np.floor(xyz[:, 0] / cell).astype(np.int64)
    j = np.floor(xyz[:, 1] / cell).astype(np.int64)
    i -= i.min()
    j -= j.min()
    key = i * (int(j.max()) + 1) + j
    z = xyz[:, 2]
    n_cells = int(key.max()) + 1
    if n_cells > 4 * len(key) + 1_000_000:  # a sparse cloud over a huge extent: sort instead
        zr = max(float(np.ptp(z)), 1e-9) * 1.0001
        order = np.argsort(key + (z - z.min()) / zr, kind="stable")  # cell, then height inside it
        first = np.ones(len(order), bool)
        first[1:] = key[order][1:] != key[order][:-1]
        return xyz[order[first]]
    zmin = np.full(n_cells, np.inf)
    np.minimum.at(zmin, key, z)
    low = np.flatnonzero(z == zmin[key])  # the lowest point(s) of every cell, in point order
    k = key[low]
    order = np.argsort(k, kind="stable")
    first = np.ones(len(order), bool)
    first[1:] = k[order][1:] != k[order][:-1]
    return xyz[low[order[first]]]


def _local_plane_residuals(pts: np.ndarray, keep: np.ndarray, k: int) -> np.ndarray:
    """Residual of each point to the least-squares plane of its k nearest kept neighbours."""
    kp = pts[keep]
    if len(kp) < 4:
        return np.zeros(len(pts))
    k = min(k, len(kp) - 1)
    _, nb = cKDTree(kp[:, :2]).query(pts[:, :2], k=k + 1, workers=-1)
    nbp = kp[nb[:, 1:]]  # exclude the nearest (the point itself when it is kept)
    d = nbp - pts[:, None, :]
    A = np.concatenate([d[:, :, :2], np.ones(d.shape[:2] + (1,))], axis=2)
    AtA = np.einsum("nki,nkj->nij", A, A) + 1e-9 * np.eye(3)
    Atb = np.einsum("nki,nk->ni", A, d[:, :, 2])
    coef = np.linalg.solve(AtA, Atb[..., None])[..., 0]
    return -coef[:, 2]  # point z minus plane z at the point


def robust_minima(minima: np.ndarray, outlier_m: float, max_slope_deg: float, k: int = 12,
                  iterations: int = 3) -> np.ndarray:
    """Step 2 (robust variant): reject minima far above (shrub tops, logs) or below (noise,
    mixed pixels) the plane of their neighbours; the tolerance grows with the neighbourhood's
    spacing times the steepest plausible slope."""
    keep = np.ones(len(minima), bool)
    if len(minima) < 5:
        return keep
    _, d = None, cKDTree(minima[:, :2]).query(minima[:, :2], k=2)[0][:, 1]
    tol = outlier_m + 0.25 * d * np.tan(np.radians(max_slope_deg))
    for _ in range(iterations):
        res = _local_plane_residuals(minima, keep, k)
        new = np.abs(res) <= tol
        if np.array_equal(new, keep):
            break
        keep = new
    return keep


def reject_canopy_minima(minima: np.ndarray, keep: np.ndarray, min_height_m: float = 1.5) -> np.ndarray:
    """Where occlusion hides the ground over whole patches, the cell minima are crowns and
    stems that agree with each other; reject minima far above a robust quadratic trend of the
    whole terrain (beyond ``min_height_m`` and 5 robust σ)."""
    p = minima[keep]
    if len(p) < 12:
        return keep
    c = p[:, :2].mean(axis=0)
    x, y = (minima[:, 0] - c[0]), (minima[:, 1] - c[1])
    A = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    Ak, zk = A[keep], minima[keep, 2]
    w = np.ones(len(zk))
    for _ in range(6):
        coef, *_ = np.linalg.lstsq(Ak * w[:, None], zk * w, rcond=None)
        r = zk - Ak @ coef
        s = max(1.4826 * np.median(np.abs(r - np.median(r))), 0.02)
        w = np.where(r > 2 * s, 0.05, 1.0)  # canopy minima lie above: down-weight them
    resid = minima[:, 2] - A @ coef
    return keep & (resid <= max(min_height_m, 5 * s))


@dataclass
class GroundModel:
    """A ground surface z(x, y): TIN of robust grid minima, rasterised for fast lookup."""
    points: np.ndarray  # (M, 3) ground points used for the TIN
    origin: np.ndarray  # raster origin (x0, y0)
    step: float  # raster step, m
    grid: np.ndarray  # (nx, ny) ground heights
    plane: np.ndarray  # a, b, c of z = a x + b y + c (extrapolation)
    cell: float  # minima grid cell, m

    def z_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground height at planimetric positions (N, 2) by bilinear lookup in the raster."""
        xy = np.atleast_2d(np.asarray(xy, float))[:, :2]
        nx, ny = self.grid.shape
        u = (xy[:, 0] - self.origin[0]) / self.step
        v = (xy[:, 1] - self.origin[1]) / self.step
        z = map_coordinates(self.grid, [u, v], order=1, mode="nearest")
        out = (u < 0) | (v < 0) | (u > nx - 1) | (v > ny - 1) | ~np.isfinite(z)
        if out.any():
            z[out] = self._extrapolate(xy[out])
        return z

    def _extrapolate(self, xy: np.ndarray) -> np.ndarray:
        a, b, c = self.plane
        _, nn = cKDTree(self.points[:, :2]).query(xy, workers=-1)
        p = self.points[nn]
        resid = p[:, 2] - (a * p[:, 0] + b * p[:, 1] + c)
        return a * xy[:, 0] + b * xy[:, 1] + c + resid

    def height_above(self, xyz: np.ndarray) -> np.ndarray:
        """Height of every point above the local ground, m."""
        return xyz[:, 2] - self.z_at(xyz[:, :2])

    def ground_mask(self, xyz: np.ndarray, tol_m: float = 0.15) -> np.ndarray:
        """Points within ``tol_m`` of the ground surface."""
        return np.abs(self.height_above(xyz)) <= tol_m

    def slope_deg(self) -> float:
        """Mean slope of the fitted plane, degrees."""
        a, b, _ = self.plane
        return float(np.degrees(np.arctan(np.hypot(a, b))))


def _robust_plane(p: np.ndarray) -> np.ndarray:
    A = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    w = np.ones(len(p))
    for _ in range(5):
        coef, *_ = np.linalg.lstsq(A * w[:, None], p[:, 2] * w, rcond=None)
        r = p[:, 2] - A @ coef
        s = max(1.4826 * np.median(np.abs(r)), 1e-3)
        w = 1.0 / np.maximum(1.0, np.abs(r) / (2 * s))
    return coef


def refine_to_surface(xyz: np.ndarray, model: "GroundModel", pts: np.ndarray, band_m: float) -> np.ndarray:
    """Step 4: the minimum of a cell sits in the low tail of the range noise; move each TIN
    vertex by the mean residual of the points within ``band_m`` of the surface in its cell,
    which removes that density-dependent bias."""
    r = model.height_above(xyz)
    near = np.abs(r) <= band_m
    if not near.any():
        return pts
    cell = model.cell
    keys_pts = np.floor(pts[:, :2] / cell).astype(np.int64)
    keys_near = np.column_stack([np.floor(xyz[near, 0] / cell), np.floor(xyz[near, 1] / cell)]).astype(np.int64)
    lo = np.minimum(keys_pts.min(0), keys_near.min(0))
    span = np.maximum(keys_pts.max(0), keys_near.max(0)) - lo + 1
    kp = (keys_pts[:, 0] - lo[0]) * span[1] + (keys_pts[:, 1] - lo[1])
    kn = (keys_near[:, 0] - lo[0]) * span[1] + (keys_near[:, 1] - lo[1])
    n_cells = int(span[0] * span[1])
    if n_cells <= 4 * len(kn) + 1_000_000:  # a dense count per cell: no sort of the points
        cnt = np.bincount(kn, minlength=n_cells)
        sum_r = np.bincount(kn, weights=r[near], minlength=n_cells)
        hit = cnt[kp] >= 3
        mean_r, pos = sum_r / np.maximum(cnt, 1), kp
    else:
        uk, inv, cnt = np.unique(kn, return_inverse=True, return_counts=True)
        mean_r = np.bincount(inv, weights=r[near]) / cnt
        pos = np.clip(np.searchsorted(uk, kp), 0, len(uk) - 1)
        hit = (uk[pos] == kp) & (cnt[pos] >= 3)
    out = pts.copy()
    out[hit, 2] += mean_r[pos[hit]]
    return out


def _surface(xyz: np.ndarray, pts: np.ndarray, cell: float) -> GroundModel:
    """Rasterise the Delaunay surface through ``pts`` over the extent of ``xyz``."""
    plane = _robust_plane(pts)
    step = cell / 4.0
    lo = np.array([xyz[:, 0].min(), xyz[:, 1].min()])  # (per column: 5× faster than axis=0)
    hi = np.array([xyz[:, 0].max(), xyz[:, 1].max()])
    nx = int(np.ceil((hi[0] - lo[0]) / step)) + 2
    ny = int(np.ceil((hi[1] - lo[1]) / step)) + 2
    gx = lo[0] + step * np.arange(nx)
    gy = lo[1] + step * np.arange(ny)
    GX, GY = np.meshgrid(gx, gy, indexing="ij")
    grid = np.full((nx, ny), np.nan)
    if len(pts) >= 3 and np.linalg.matrix_rank(pts[:, :2] - pts[:, :2].mean(0)) == 2:
        tin = LinearNDInterpolator(Delaunay(pts[:, :2]), pts[:, 2])
        grid = tin(GX, GY)
    model = GroundModel(pts, lo, step, grid, plane, cell)
    miss = ~np.isfinite(grid)
    if miss.any():
        grid[miss] = model._extrapolate(np.column_stack([GX[miss], GY[miss]]))
    return model


@dataclass
class PlaneGround(GroundModel):
    """A single plane z = a x + b y + c as a GroundModel (``method = "ransac-plane"``): the
    raster and the points are kept for the callers that read them; heights are the plane's."""

    def z_at(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(np.asarray(xy, float))[:, :2]
        a, b, c = self.plane
        return a * xy[:, 0] + b * xy[:, 1] + c


def ransac_plane(pts: np.ndarray, threshold: float, rng: np.random.Generator,
                 iterations: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC plane z = a x + b y + c through ``pts`` (N, 3): 3-point hypotheses (vectorised),
    the one with most points within ``threshold`` (vertical distance), least squares on its
    inliers. Returns ((a, b, c), inlier mask)."""
    n = len(pts)
    idx = rng.integers(0, n, (iterations, 3))
    p0, p1, p2 = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    nrm = np.cross(p1 - p0, p2 - p0)
    ok = np.abs(nrm[:, 2]) > 1e-9 * np.maximum(np.linalg.norm(nrm, axis=1), 1e-12)
    nrm, p0 = nrm[ok], p0[ok]
    if not len(nrm):
        return _robust_plane(pts), np.ones(n, bool)
    a, b = -nrm[:, 0] / nrm[:, 2], -nrm[:, 1] / nrm[:, 2]
    c = p0[:, 2] - a * p0[:, 0] - b * p0[:, 1]
    best, best_n = 0, -1
    for s in range(0, len(a), 64):  # chunks bound the (hypotheses × points) arrays
        e = pts[None, :, 2] - (a[s:s + 64, None] * pts[None, :, 0] + b[s:s + 64, None] * pts[None, :, 1]
                               + c[s:s + 64, None])
        cnt = np.count_nonzero(np.abs(e) <= threshold, axis=1)
        j = int(cnt.argmax())
        if cnt[j] > best_n:
            best, best_n = s + j, int(cnt[j])
    inl = np.abs(pts[:, 2] - (a[best] * pts[:, 0] + b[best] * pts[:, 1] + c[best])) <= threshold
    A = np.column_stack([pts[inl, 0], pts[inl, 1], np.ones(int(inl.sum()))])
    coef, *_ = np.linalg.lstsq(A, pts[inl, 2], rcond=None)
    inl = np.abs(pts[:, 2] - _design(pts) @ coef) <= threshold
    return coef, inl


def _design(pts: np.ndarray) -> np.ndarray:
    """The plane's design matrix [x, y, 1]."""
    return np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])


def fit_ground_plane(xyz: np.ndarray, cfg: TerrainConfig | None = None) -> PlaneGround:
    """The reference's ground: a RANSAC plane (``ransac_plane``, inliers within
    ``plane_threshold_m``) through the grid minima (the lowest return of each cell: the ground,
    not the crowns), then moved to the mean of the returns within ``refine_band_m`` of it (a
    minimum sits in the low tail of the range noise). (Subsampled by ``fit_ground``.)"""
    cfg = cfg or TerrainConfig()
    xyz = np.asarray(xyz, float)
    if len(xyz) < 10:
        raise StemmapError("too few points to model the ground")
    cell = cfg.cell_size_m or auto_cell_size(xyz)
    minima = grid_minima(xyz, cell)
    if len(minima) < 3:
        raise StemmapError("too few ground cells to fit a plane")
    coef, inl = ransac_plane(minima, cfg.plane_threshold_m, np.random.default_rng(0))
    if cfg.refine_band_m > 0:
        r = xyz[:, 2] - _design(xyz) @ coef
        near = np.abs(r) <= cfg.refine_band_m
        if near.any():
            coef = coef + np.array([0.0, 0.0, float(r[near].mean())])
    lo = np.array([xyz[:, 0].min(), xyz[:, 1].min()])
    hi = np.array([xyz[:, 0].max(), xyz[:, 1].max()])
    nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 2)
    gx, gy = np.meshgrid(lo[0] + cell * np.arange(nx), lo[1] + cell * np.arange(ny), indexing="ij")
    grid = coef[0] * gx + coef[1] * gy + coef[2]
    pts = minima[inl].copy()
    pts[:, 2] = _design(pts) @ coef
    return PlaneGround(pts, lo, cell, grid, np.asarray(coef, float), cell)


def fit_ground(xyz: np.ndarray, cfg: TerrainConfig | None = None, sampled: bool = False) -> GroundModel:
    """Slope ground: grid minima (1), robust rejection (2), Delaunay surface (3), refinement
    of the vertices to the centre of the ground returns (4). With ``cfg.method =
    "ransac-plane"``: ``fit_ground_plane``.

    A cloud of more than ``cfg.fit_points`` is fitted to the subset ``sampling.ground_sample``
    (chosen by the points' coordinates, so a tiled run gathers the same one from its tiles and
    passes it with ``sampled=True``)."""
    cfg = cfg or TerrainConfig()
    xyz = np.asarray(xyz, float)
    if not sampled and len(xyz) > cfg.fit_points:  # a subset keeps ground returns in every cell
        xyz = xyz[ground_sample(xyz, len(xyz), cfg.fit_points)]
    if cfg.method == "ransac-plane":
        return fit_ground_plane(xyz, cfg)
    if len(xyz) < 10:
        raise StemmapError("too few points to model the ground")
    cell = cfg.cell_size_m or auto_cell_size(xyz)
    minima = grid_minima(xyz, cell)
    keep = robust_minima(minima, cfg.outlier_m, cfg.max_slope_deg)
    keep = reject_canopy_minima(minima, keep)
    pts = minima[keep] if keep.sum() >= 3 else minima
    model = _surface(xyz, pts, cell)
    if cfg.refine_band_m > 0:
        model = _surface(xyz, refine_to_surface(xyz, model, pts, cfg.refine_band_m), cell)
    return model
