"""The handheld-MLS reference DBH, reported beside stemmap's own (which stays the default).

The reference method (a VLP-16 walked around a plot; RANSAC ground, Euclidean clusters) cuts
every tree into pass-through slices above the ground, fits a circle in each and keeps the most
credible one. Here, per measured tree (after :mod:`.measure`, from its own column points and
its axis and local ground):

1. **Slices** — the tree's points with height above the local ground at the stem (``z0``) in
   each interval of ``measure.reference_slices_m`` (default 1.0–1.1, 1.1–1.2, 1.2–1.4 m) and
   within ``TREE_REACH_M`` of the stem surface (the tree's cluster: bark, and whatever shrub or
   branch touches it), projected on the horizontal plane.
2. **RANSAC circle** (``geometry.circle.fit_ransac``: 3-point hypotheses, inliers within the
   distance threshold, radius limits, least squares on the consensus). Threshold
   ``reference_threshold_m`` (auto: 2.5 × the stem's DBH fit residual, 1 cm to its inlier
   band); radius limits: the DBH range of ``stems`` and ±``RADIUS_SLACK`` around the measured
   radius (a shrub around the foot must not pass for a wider trunk).
3. **Credibility** C = inliers / points of the tree in the slice (0–1).
4. **Choice** — the slice with the highest C; its DBH is the reference DBH.
5. **Footprint correction** (:mod:`.footprint`) of every slice's circle when the scanner's
   divergence and the trajectory (the sensor position at every point's time) are known.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.circle import Circle, fit_ransac
from .axis import StemAxis
from .footprint import Trajectory, corrected_circle, fringe_circle

TREE_REACH_M = 0.3  # points within this of the stem surface are the tree's (its cluster), m
RADIUS_SLACK = 0.5  # the slice circle's radius within (1 ± this) × the measured radius
MAX_RANSAC_POINTS = 3000  # hypotheses are scored on a random subset of a dense slice
MIN_SLICE_POINTS = 8
MIN_THRESHOLD_M = 0.01  # the auto distance threshold is at least this, m
RANSAC_ITERATIONS = 200


@dataclass
class SliceFit:
    """The reference circle of one slice (lo–hi m above the local ground)."""
    lo: float
    hi: float
    n_points: int  # the tree's points in the slice
    n_inliers: int = 0
    circle: Circle | None = None  # after the footprint correction when there was one
    correction_cm: float | None = None  # the diameter the footprint correction took off, cm

    @property
    def credibility(self) -> float | None:
        return self.n_inliers / self.n_points if self.circle is not None and self.n_points else None

    @property
    def dbh_cm(self) -> float | None:
        return None if self.circle is None else 200.0 * self.circle.r


@dataclass
class ReferenceDBH:
    """All slice fits of one tree and the chosen one."""
    fits: list[SliceFit] = field(default_factory=list)
    range_m: float | None = None  # median range of the slice points from the sensor, m

    @property
    def best(self) -> SliceFit | None:
        ok = [f for f in self.fits if f.credibility is not None]
        return max(ok, key=lambda f: f.credibility) if ok else None  # (the first of equals)


def tree_slice(xyz: np.ndarray, column: np.ndarray, axis: StemAxis, r: float, lo: float, hi: float,
               reach: float = TREE_REACH_M) -> np.ndarray:
    """Step 1: indices (into ``xyz``) of the tree's points with height above the local ground
    in [lo, hi) and within ``reach`` of the stem surface (radius ``r`` around the axis)."""
    h = xyz[column, 2] - axis.z0
    col = column[(h >= lo) & (h < hi)]
    d = np.hypot(*(xyz[col, :2] - axis.xy(xyz[col, 2] - axis.z0)).T)
    return col[d <= r + reach]


def fit_slice(xy: np.ndarray, threshold: float, r_lo: float, r_hi: float,
              rng: np.random.Generator) -> tuple[Circle | None, np.ndarray]:
    """Steps 2–3: the RANSAC circle of a slice and its inlier mask over all of ``xy``."""
    n = len(xy)
    if n < MIN_SLICE_POINTS:
        return None, np.zeros(n, bool)
    sub = xy if n <= MAX_RANSAC_POINTS else xy[rng.choice(n, MAX_RANSAC_POINTS, replace=False)]
    c, _ = fit_ransac(sub, threshold, r_lo, r_hi, RANSAC_ITERATIONS, rng)
    if c is None:
        return None, np.zeros(n, bool)
    inl = np.abs(np.hypot(xy[:, 0] - c.cx, xy[:, 1] - c.cy) - c.r) <= threshold
    c.n = int(inl.sum())
    return c, inl


def reference_dbh(xyz: np.ndarray, column: np.ndarray, axis: StemAxis, r_measured: float, *,
                  slices_m, threshold_m: float, r_limits: tuple[float, float],
                  rng: np.random.Generator, gps_time: np.ndarray | None = None,
                  trajectory: Trajectory | None = None, divergence_mrad: float = 0.0,
                  divergence_k: float = 1.0, divergence_model: str = "fringe") -> ReferenceDBH:
    """Steps 1–5 for one tree: every slice's circle and credibility, footprint-corrected when
    ``divergence_mrad`` > 0 and both ``gps_time`` (per point of ``xyz``) and ``trajectory`` (in
    the frame of ``xyz``) are given (``divergence_model``: "fringe" or "nearest", see
    :mod:`.footprint`)."""
    correct_circle = fringe_circle if divergence_model == "fringe" else corrected_circle
    r_lo = max(r_limits[0], (1 - RADIUS_SLACK) * r_measured)
    r_hi = min(r_limits[1], (1 + RADIUS_SLACK) * r_measured)
    correct = divergence_mrad > 0 and gps_time is not None and trajectory is not None
    out = ReferenceDBH()
    ranges = []
    for lo, hi in slices_m:
        idx = tree_slice(xyz, column, axis, r_measured, lo, hi)
        fit = SliceFit(float(lo), float(hi), int(len(idx)))
        out.fits.append(fit)
        c, inl = fit_slice(xyz[idx, :2], threshold_m, r_lo, r_hi, rng) if r_lo < r_hi else (None, None)
        if c is None:
            continue
        fit.circle, fit.n_inliers = c, int(inl.sum())
        if correct:
            p = xyz[idx[inl]]
            sensor = trajectory.position_at(gps_time[idx[inl]])
            fixed = correct_circle(p[:, :2], sensor, p[:, 2], c, 1e-3 * divergence_mrad, divergence_k)
            if fixed is not None:
                fit.correction_cm = 200.0 * (c.r - fixed.r)
                fit.circle = Circle(fixed.cx, fixed.cy, fixed.r, fixed.rmse, c.n, c.arc_deg)
                rho = np.linalg.norm(p - sensor, axis=1)
                ranges.append(rho[np.isfinite(rho)])
    if ranges:
        out.range_m = float(np.median(np.concatenate(ranges)))
    return out


def auto_threshold(fit_rmse_m: float, band_m: float) -> float:
    """Step 2's distance threshold when ``reference_threshold_m`` is 0: 2.5 × the stem's DBH
    fit residual (the bark's noise), between ``MIN_THRESHOLD_M`` and the stem's inlier band
    from the point spacing, m."""
    if not np.isfinite(fit_rmse_m):
        return band_m
    return float(np.clip(2.5 * fit_rmse_m, min(MIN_THRESHOLD_M, band_m), band_m))


def footprint_summary(divergence_mrad: float, divergence_k: float, divergence_model: str,
                      gps_time: np.ndarray | None, trajectory: Trajectory | None) -> dict:
    """summary.json's record of the footprint correction: whether it was applied and, if
    not, why."""
    why = None
    if divergence_mrad <= 0:
        why = "no beam divergence given (--divergence-mrad)"
    elif trajectory is None:
        why = "no trajectory given (--trajectory): the ranges to the stems are unknown"
    elif gps_time is None:
        why = "the cloud has no gps_time per point: the sensor position of a point is unknown"
    return {"applied": why is None, "reason": why, "divergence_mrad": divergence_mrad, "k": divergence_k,
            "model": divergence_model, "trajectory": None if trajectory is None else trajectory.source}
