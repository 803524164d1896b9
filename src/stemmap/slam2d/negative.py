"""False-tree removal by ray casting (issue 5): a mapped tree is negative evidence's target.

For every mapped tree in the scan's field of view, the beams whose centre line passes through its
*core* (the trunk less its position uncertainty, so a beam that may only graze it is left out;
such a beam's footprint lies on the trunk, so a real trunk returns it) are cast against where
the tree is mapped:

- a beam that returns at the trunk's near face (within the noise and the tree's own position
  uncertainty) **hits** it;
- a beam that returns beyond the trunk's far side, or not at all, **passes through** it;
- a beam that returns nearer is occluded: no evidence.

A mapped tree that more beams pass through than hit (and at least ``min_misses``) is removed —
a shrub's momentary round front, a stump seen while pitched down, a mixed-pixel ghost.
"""
from __future__ import annotations

import numpy as np


def cast_through(tree_local: np.ndarray, radius: np.ndarray, ranges: np.ndarray, angle_min: float,
                 angle_increment: float, tol_m: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Hits and pass-throughs per tree (counts of core beams) for trees in the laser's frame."""
    rho = np.hypot(tree_local[:, 0], tree_local[:, 1])
    bearing = np.arctan2(tree_local[:, 1], tree_local[:, 0])
    ok = (rho > radius + 0.3) & (rho < max_range - 1.0)
    half = np.arcsin(np.clip(radius / np.maximum(rho, 1e-6), 0, 1))
    n = len(ranges)
    i0 = np.ceil((bearing - half - angle_min) / angle_increment).astype(int)
    i1 = np.floor((bearing + half - angle_min) / angle_increment).astype(int)
    lo, hi = np.minimum(i0, i1), np.maximum(i0, i1)
    ok &= (half > 0) & (lo >= 0) & (hi < n) & (hi >= lo)
    hits = np.zeros(len(rho), np.int32)
    miss = np.zeros(len(rho), np.int32)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return hits, miss
    span = hi[idx] - lo[idx] + 1
    beam = np.repeat(lo[idx], span) + (np.arange(span.sum()) - np.repeat(np.cumsum(span) - span, span))
    owner = np.repeat(np.arange(len(idx)), span)
    r = ranges[beam].astype(float)
    near = rho[idx][owner] - radius[idx][owner]
    t = tol_m[idx][owner]
    r = np.where(np.isnan(r), -1.0, r)  # NaN: no evidence
    hit = np.abs(r - near) <= t + 0.5 * radius[idx][owner]
    through = (r > rho[idx][owner] + radius[idx][owner] + t) | np.isinf(r)
    hits[idx] = np.bincount(owner, hit, len(idx)).astype(np.int32)
    miss[idx] = np.bincount(owner, through, len(idx)).astype(np.int32)
    return hits, miss
