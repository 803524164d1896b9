"""Circle fits in the plane: algebraic (Kåsa), geometric least squares, robust and RANSAC."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Circle:
    cx: float
    cy: float
    r: float
    rmse: float = float("nan")  # RMS of geometric residuals, metres
    n: int = 0  # points used (inliers)
    arc_deg: float = float("nan")  # angular coverage of the points around the centre

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.cx, self.cy])


def residuals(xy: np.ndarray, cx: float, cy: float, r: float) -> np.ndarray:
    """Signed geometric distances of points to the circle."""
    return np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - r


def arc_coverage_deg(xy: np.ndarray, cx: float, cy: float, bins: int = 36) -> float:
    """Angular coverage of the points around the centre, in 10° bins."""
    return offsets_arc_deg(xy[:, 0] - cx, xy[:, 1] - cy, bins)


def offsets_arc_deg(dx: np.ndarray, dy: np.ndarray, bins: int = 36) -> float:
    """Angular coverage of offsets (dx, dy) from a centre: occupied 10° bins, counted with
    ``np.bincount`` (cheaper than ``np.unique`` on the thousands of small fits)."""
    if len(dx) == 0:
        return 0.0
    b = ((np.arctan2(dy, dx) + np.pi) / (2 * np.pi) * bins).astype(int) % bins
    return 360.0 * np.count_nonzero(np.bincount(b, minlength=bins)) / bins


def fit_algebraic(xy: np.ndarray) -> Circle:
    """Kåsa fit: linear least squares on x² + y² + Dx + Ey + F = 0 (centred for conditioning)."""
    m = xy.mean(axis=0)
    p = xy - m
    A = np.column_stack([p, np.ones(len(p))])
    b = -(p ** 2).sum(axis=1)
    (D, E, F), *_ = np.linalg.lstsq(A, b, rcond=None)
    cx, cy = -D / 2, -E / 2
    r = np.sqrt(max(cx * cx + cy * cy - F, 0.0))
    c = Circle(cx + m[0], cy + m[1], r, n=len(xy))
    c.rmse = float(np.sqrt(np.mean(residuals(xy, c.cx, c.cy, c.r) ** 2)))
    return c


def fit_geometric(xy: np.ndarray, start: Circle | None = None, loss: str = "linear",
                  f_scale: float = 0.01) -> Circle:
    """Geometric least squares (orthogonal distances), started from the algebraic fit."""
    from scipy.optimize import least_squares  # (imported on use: a tenth of a second, off the inventory's path)

    s = start or fit_algebraic(xy)
    res = least_squares(lambda q: residuals(xy, *q), x0=[s.cx, s.cy, max(s.r, 1e-3)],
                        loss=loss, f_scale=f_scale, method="trf" if loss != "linear" else "lm")
    cx, cy, r = res.x
    r = abs(r)
    e = residuals(xy, cx, cy, r)
    return Circle(cx, cy, r, float(np.sqrt(np.mean(e ** 2))), len(xy), arc_coverage_deg(xy, cx, cy))


def fit_robust(xy: np.ndarray, k: float = 2.5, min_sigma: float = 0.003, iterations: int = 4) -> tuple[Circle, np.ndarray]:
    """Algebraic start, geometric least squares, then rejection of points beyond k·σ (MAD).

    Returns the circle and the inlier mask.
    """
    inl = np.ones(len(xy), bool)
    c = fit_geometric(xy, loss="soft_l1", f_scale=0.01)
    for _ in range(iterations):
        e = residuals(xy, c.cx, c.cy, c.r)
        sigma = max(1.4826 * np.median(np.abs(e[inl] - np.median(e[inl]))), min_sigma)
        new = np.abs(e) <= k * sigma
        if new.sum() < 5 or np.array_equal(new, inl):
            break
        inl = new
        c = fit_geometric(xy[inl], start=c)
    c.n = int(inl.sum())
    c.arc_deg = arc_coverage_deg(xy[inl], c.cx, c.cy)
    return c, inl


def fit_ransac(xy: np.ndarray, threshold: float, r_min: float, r_max: float,
               iterations: int = 200, rng: np.random.Generator | None = None) -> tuple[Circle | None, np.ndarray]:
    """RANSAC circle: 3-point hypotheses (vectorised), inliers within ``threshold`` metres,
    radius in [r_min, r_max]; the best consensus is refined by geometric least squares."""
    n = len(xy)
    if n < 3:
        return None, np.zeros(n, bool)
    rng = rng or np.random.default_rng(0)
    idx = rng.integers(0, n, size=(iterations, 3))
    a, b, c = xy[idx[:, 0]], xy[idx[:, 1]], xy[idx[:, 2]]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-12
    a2, b2, c2 = (a ** 2).sum(1), (b ** 2).sum(1), (c ** 2).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
        uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    r = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    ok &= (r >= r_min) & (r <= r_max) & np.isfinite(r)
    if not ok.any():
        return None, np.zeros(n, bool)
    ux, uy, r = ux[ok], uy[ok], r[ok]
    # score all hypotheses in chunks to bound memory
    best, best_count = 0, -1
    for s in range(0, len(r), 64):
        dist = np.abs(np.hypot(xy[None, :, 0] - ux[s:s + 64, None], xy[None, :, 1] - uy[s:s + 64, None]) - r[s:s + 64, None])
        cnt = (dist <= threshold).sum(axis=1)
        j = int(cnt.argmax())
        if cnt[j] > best_count:
            best, best_count = s + j, int(cnt[j])
    inl = np.abs(residuals(xy, ux[best], uy[best], r[best])) <= threshold
    if inl.sum() < 3:
        return None, inl
    circ = fit_geometric(xy[inl], start=Circle(ux[best], uy[best], r[best]))
    inl = np.abs(residuals(xy, circ.cx, circ.cy, circ.r)) <= threshold
    circ.n = int(inl.sum())
    if not (r_min <= circ.r <= r_max):
        return None, inl
    return circ, inl
