"""The stem axis: slices' circles, the straight line through their centres (the lean) and the
frame normal to it (steps 1–2 of :mod:`.measure`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StemSlice:
    """A circle fitted in a thin horizontal slice; h above the local ground, x, y centre."""
    h: float
    x: float
    y: float
    r: float
    rmse: float
    arc_deg: float
    n: int


@dataclass
class StemAxis:
    """x(h) = x0 + bx·h, y(h) = y0 + by·h (h above the local ground z0); frozen above h_top."""
    x0: float
    y0: float
    bx: float
    by: float
    z0: float
    h_top: float

    def xy(self, h) -> np.ndarray:
        h = np.minimum(np.asarray(h, float), self.h_top)
        return np.stack([self.x0 + self.bx * h, self.y0 + self.by * h], axis=-1)

    @property
    def direction(self) -> np.ndarray:
        u = np.array([self.bx, self.by, 1.0])
        return u / np.linalg.norm(u)

    @property
    def lean_deg(self) -> float:
        return float(np.degrees(np.arctan(np.hypot(self.bx, self.by))))


def fit_axis(slices: list[StemSlice], z0: float, h_range: tuple[float, float] | None = None) -> StemAxis:
    """Step 2: robust straight line x(h), y(h) through the slice centres (3·MAD rejection)."""
    s = [q for q in slices if h_range is None or h_range[0] <= q.h <= h_range[1]]
    if len(s) < 3:
        s = slices
    H = np.array([q.h for q in s])
    X = np.array([q.x for q in s])
    Y = np.array([q.y for q in s])
    h_top = max(q.h for q in slices)
    if len(s) < 3 or np.ptp(H) < 0.5:
        return StemAxis(float(np.median(X)), float(np.median(Y)), 0.0, 0.0, z0, h_top)
    keep = np.ones(len(H), bool)
    for _ in range(3):
        A = np.column_stack([np.ones(keep.sum()), H[keep]])
        (x0, bx), *_ = np.linalg.lstsq(A, X[keep], rcond=None)
        (y0, by), *_ = np.linalg.lstsq(A, Y[keep], rcond=None)
        e = np.hypot(X - x0 - bx * H, Y - y0 - by * H)
        tol = max(3 * 1.4826 * np.median(e[keep]), 0.01)
        new = e <= tol
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    return StemAxis(float(x0), float(y0), float(bx), float(by), z0, h_top)


def axis_frame(p: np.ndarray, axis: StemAxis, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points in the frame of the axis at height h: (s along the axis, uv in the normal
    plane, centre3d, basis (2, 3))."""
    u = axis.direction
    c3 = np.array([*axis.xy(h), axis.z0 + h])
    e1 = np.cross([0.0, 1.0, 0.0], u)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    d = p - c3
    return d @ u, np.column_stack([d @ e1, d @ e2]), c3, np.stack([e1, e2])
