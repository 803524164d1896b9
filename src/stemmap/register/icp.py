"""ICP on trunks (registration step 3): x, y and heading from trunk points, z from the grounds.

Trunks are vertical, so a full 3D ICP on them leaves the vertical translation free to drift.
The trunk points of both stations are therefore taken at the same heights above each
station's own ground model and matched in (x, y, height above ground): the nearest-neighbour
search respects the height (a leaning trunk's section moves with height), while the update is
a planar rigid transform (x, y, heading). Random subsets of the current trunk points are
registered from many restarts (point-to-point, KD-tree on the reference trunk points); the
converged result with the lowest residual over all trunk points is kept. The vertical
translation then comes from the two ground surfaces over their overlap.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..config import RegisterConfig
from ..geometry.rigid import kabsch
from ..stems.station_map import StemMap
from ..terrain import GroundModel

TRUNK_MARGIN_M = 0.05  # trunk points lie within radius + this of a matched stem centre, m
HEIGHT_SCALE = 0.1  # heights count this much in the nearest-neighbour search (scan lines are
# far apart vertically, and a trunk's section changes slowly with height)


@dataclass
class IcpResult:
    T: np.ndarray  # 3x3 planar transform current → reference
    residual: float  # robust σ of the point-to-line distances (trimmed RMS point-to-point without normals), m
    inliers: float  # fraction of the current trunk points that found a reference point
    n_points: int  # current trunk points evaluated
    converged: bool


def trunk_points(xyz: np.ndarray, hag: np.ndarray, stems: StemMap, heights: tuple[float, float],
                 margin: float = TRUNK_MARGIN_M) -> tuple[np.ndarray, np.ndarray]:
    """Step 3a: points within radius + ``margin`` of the stems' centres and between the
    ``heights`` above ground, as (x, y, height above ground); and the stem of each point."""
    m = (hag >= heights[0]) & (hag <= heights[1])
    if len(stems) == 0 or not m.any():
        return np.zeros((0, 3)), np.zeros(0, int)
    idx = np.flatnonzero(m)
    d, j = cKDTree(stems.centres).query(xyz[idx, :2])
    ok = d <= stems.radii[j] + margin
    idx = idx[ok]
    return np.column_stack([xyz[idx, :2], hag[idx]]), j[ok]


def _apply2(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    out = P.copy()
    out[:, :2] = P[:, :2] @ T[:2, :2].T + T[:2, 2]
    return out


def search_space(P: np.ndarray) -> np.ndarray:
    """(x, y, h) → the space of the nearest-neighbour search, heights scaled down."""
    return P * np.array([1.0, 1.0, HEIGHT_SCALE])


def trunk_normals(xy: np.ndarray, stems: StemMap) -> np.ndarray:
    """Horizontal surface normals of trunk points: radial from their stem's centre."""
    _, j = cKDTree(stems.centres).query(xy[:, :2])
    d = xy[:, :2] - stems.centres[j]
    return d / np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]


def icp_point_to_line(tree: cKDTree, ref: np.ndarray, normals: np.ndarray, cur: np.ndarray,
                      T0: np.ndarray, max_dist: float, iterations: int = 30,
                      eps: float = 1e-7) -> tuple[np.ndarray, bool]:
    """Final refinement: point-to-line ICP (distance along the reference trunk's normal), which
    is not pulled by the parts of a trunk that only one station sees."""
    T = T0.copy()
    for _ in range(iterations):
        P = _apply2(T, cur)
        d, j = tree.query(search_space(P), distance_upper_bound=max_dist)
        ok = np.isfinite(d)
        if ok.sum() < 10:
            return T, False
        p, q, n = P[ok, :2], ref[j[ok], :2], normals[j[ok]]
        r = ((p - q) * n).sum(1)
        s = 1.4826 * np.median(np.abs(r)) + 1e-4
        w = 1.0 / np.maximum(1.0, np.abs(r) / (2.0 * s))  # Huber weights
        J = np.column_stack([n[:, 1] * p[:, 0] - n[:, 0] * p[:, 1], n])  # d r / d(θ, tx, ty)
        A = J * w[:, None]
        x = np.linalg.lstsq(A.T @ J, -(A.T @ r), rcond=None)[0]
        dT = np.array([[np.cos(x[0]), -np.sin(x[0]), x[1]], [np.sin(x[0]), np.cos(x[0]), x[2]], [0, 0, 1.0]])
        T = dT @ T
        if abs(x[0]) < eps and np.hypot(x[1], x[2]) < eps:
            return T, True
    return T, False


def icp_point_to_point(tree: cKDTree, ref: np.ndarray, cur: np.ndarray, T0: np.ndarray,
                       max_dist: float, iterations: int = 40, eps: float = 1e-7) -> tuple[np.ndarray, bool]:
    """Step 3b: point-to-point ICP with planar updates; the rejection distance shrinks from
    ``max_dist`` to three times the median match distance as the fit converges."""
    T = T0.copy()
    thr = max_dist
    for _ in range(iterations):
        P = _apply2(T, cur)
        d, j = tree.query(search_space(P), distance_upper_bound=thr)
        ok = np.isfinite(d)
        if ok.sum() < 3:
            return T, False
        dT = kabsch(P[ok, :2], ref[j[ok], :2])
        T = dT @ T
        thr = max(min(thr, 3.0 * float(np.median(d[ok]))), 0.005)
        if abs(np.arctan2(dT[1, 0], dT[0, 0])) < eps and np.hypot(*dT[:2, 2]) < eps:
            return T, True
    return T, False


def trimmed_residual(tree: cKDTree, cur: np.ndarray, T: np.ndarray, max_dist: float,
                     keep: float = 0.8) -> tuple[float, float]:
    """RMS of the ``keep`` fraction of closest matches, and the fraction within ``max_dist``."""
    d, _ = tree.query(search_space(_apply2(T, cur)), distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    if ok.sum() < 3:
        return float("inf"), 0.0
    ds = np.sort(d[ok])[: max(3, int(keep * ok.sum()))]
    return float(np.sqrt(np.mean(ds ** 2))), float(ok.mean())


def icp_trunks(ref: np.ndarray, cur: np.ndarray, T0: np.ndarray, cfg: RegisterConfig | None = None,
               rng: np.random.Generator | None = None, max_dist: float | None = None,
               evaluate: int = 2000, ref_normals: np.ndarray | None = None) -> IcpResult:
    """Step 3b–c: ICP from random subsets (``icp_subset`` points, ``icp_restarts`` restarts);
    keeps the converged result with the lowest trimmed residual over the trunk points. With
    the reference trunks' normals, that result is refined point-to-line on all the points."""
    cfg = cfg or RegisterConfig()
    rng = rng or np.random.default_rng(0)
    max_dist = max_dist or cfg.pair_tolerance_m
    if len(ref) < 10 or len(cur) < 10:
        return IcpResult(T0, float("inf"), 0.0, len(cur), False)
    tree = cKDTree(search_space(ref))
    ev = cur if len(cur) <= evaluate else cur[rng.choice(len(cur), evaluate, replace=False)]
    best_res, _ = trimmed_residual(tree, ev, T0, max_dist)
    best = (best_res, T0, False)
    n_sub = min(cfg.icp_subset, len(cur))
    for _ in range(cfg.icp_restarts):
        sub = cur[rng.choice(len(cur), n_sub, replace=False)]
        T, conv = icp_point_to_point(tree, ref, sub, T0, max_dist)
        if not conv:
            continue
        res, _ = trimmed_residual(tree, ev, T, max_dist)
        if res < best[0]:
            best = (res, T, True)
    res, frac = trimmed_residual(tree, ev, best[1], max_dist)
    if ref_normals is not None:
        T, conv = icp_point_to_line(tree, ref, ref_normals, ev, best[1], max_dist / 2)
        if conv:
            d, j = tree.query(search_space(_apply2(T, ev)), distance_upper_bound=max_dist / 2)
            ok = np.isfinite(d)
            r = ((_apply2(T, ev[ok])[:, :2] - ref[j[ok], :2]) * ref_normals[j[ok]]).sum(1)
            return IcpResult(T, float(1.4826 * np.median(np.abs(r))), float(ok.mean()), len(ev), True)
    return IcpResult(best[1], res, frac, len(ev), best[2])


def ground_overlap(ref_ground: GroundModel, cur_ground: GroundModel, T: np.ndarray,
                   max_gap: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ground vertices of the current station (mapped by T) that lie within ``max_gap`` of a
    reference ground vertex: their positions in the current and in the reference frame."""
    xy_cur = cur_ground.points[:, :2]
    xy_ref = xy_cur @ T[:2, :2].T + T[:2, 2]
    gap = max_gap or 1.5 * max(ref_ground.cell, cur_ground.cell)
    d, _ = cKDTree(ref_ground.points[:, :2]).query(xy_ref, distance_upper_bound=gap)
    ok = np.isfinite(d)
    return xy_cur[ok], xy_ref[ok]


def z_from_grounds(ref_ground: GroundModel, cur_ground: GroundModel, T: np.ndarray,
                   near_m: float = 12.0, min_samples: int = 100) -> tuple[float, int]:
    """Step 3d: vertical translation current → reference, the median difference of the two
    ground surfaces over their overlap (after the x–y–heading transform), and the overlap size.
    Where the overlap allows, only ground within ``near_m`` of both scanners is compared (the
    ground models are densest and most accurate there)."""
    xy_cur, xy_ref = ground_overlap(ref_ground, cur_ground, T)
    if len(xy_cur) == 0:
        return float("nan"), 0
    near = (np.hypot(*xy_cur.T) <= near_m) & (np.hypot(*xy_ref.T) <= near_m)
    if near.sum() >= min_samples:
        xy_cur, xy_ref = xy_cur[near], xy_ref[near]
    dz = ref_ground.z_at(xy_ref) - cur_ground.z_at(xy_cur)
    return float(np.median(dz)), len(dz)
