"""Samples of a cloud that do not depend on how it is split or ordered.

The ground is fitted to a subset of the points and the stem detection's sizes are set from
the point spacing of a sample; a tiled run (:mod:`.tiles`) must draw the very same samples
from its tiles as an untiled run draws from the whole cloud, or their results would differ.
So a point is chosen by a hash of its own coordinates (quantised to 1 mm), and a column of
the spacing sample by a hash of its 1 m grid cell — never by a random draw over the point
indices. ``u < rate`` keeps a share ``rate`` of the points (or columns), in their order.
"""
from __future__ import annotations

import numpy as np

COLUMN_M = 1.0  # side of the spacing sample's columns, m
SPACING_SAMPLE = 1_000_000  # points in the columns of the spacing sample (about)

_M1, _M2, _M3 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x165667B19E3779F9)


def _mix(h: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: every input bit reaches every output bit."""
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return h


def _uniform(*cols: np.ndarray) -> np.ndarray:
    """A number in [0, 1) per row of integer columns, the same for the same integers."""
    h = np.zeros(len(cols[0]), np.uint64)
    with np.errstate(over="ignore"):
        for c, m in zip(cols, (_M1, _M2, _M3)):
            h ^= c.astype(np.int64).view(np.uint64) * m
            h = _mix(h)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 2 ** 53)


def point_uniform(xyz: np.ndarray) -> np.ndarray:
    """Per point, a uniform number from its coordinates (mm)."""
    return _uniform(*(np.round(xyz[:, k] * 1000.0) for k in range(3)))


def column_uniform(xyz: np.ndarray, cell: float = COLUMN_M) -> np.ndarray:
    """Per point, the uniform number of its grid column (all points of a column share it)."""
    return _uniform(np.floor(xyz[:, 0] / cell), np.floor(xyz[:, 1] / cell))


def ground_rate(n_total: int, fit_points: int) -> float:
    """Share of the points the ground is fitted to: at most ``fit_points`` of ``n_total``."""
    return 1.0 if n_total <= fit_points else fit_points / n_total


def spacing_rate(n_total: int, target: int = SPACING_SAMPLE) -> float:
    """Share of the columns in the spacing sample: about ``target`` points of ``n_total``."""
    return 1.0 if n_total <= target else target / n_total


def ground_sample(xyz: np.ndarray, n_total: int, fit_points: int) -> np.ndarray:
    """Mask of the points the ground is fitted to."""
    rate = ground_rate(n_total, fit_points)
    return np.ones(len(xyz), bool) if rate >= 1.0 else point_uniform(xyz) < rate


def spacing_sample(xyz: np.ndarray, n_total: int, target: int = SPACING_SAMPLE) -> np.ndarray:
    """Mask of the points in the columns of the spacing sample (whole 1 m columns keep the
    scan's local pattern, which thinning the points would not)."""
    rate = spacing_rate(n_total, target)
    return np.ones(len(xyz), bool) if rate >= 1.0 else column_uniform(xyz) < rate


def spatial_seed(x: float, y: float) -> int:
    """A random-stream key for an object at (x, y) (cm): the same object gets the same stream
    whichever tile or list it is found in."""
    u = _uniform(np.array([np.floor(x * 100.0)]), np.array([np.floor(y * 100.0)]))
    return int(u[0] * 2 ** 53)
