"""The tree map as a graph (issue 5): trees as nodes, neighbour distances as edges, and the
keyframe poses that saw them — what association, ray casting and relaxation work on.

- **Nodes** — each tree's position (the weighted mean of its sightings in the map frame), its
  diameter (sightings weighted by their variance: closer, better-seen echoes count more), how
  often beams hit it or passed through it, and its status (tentative → confirmed, or removed).
- **Edges** — the distances between each tree and its nearest neighbours (:meth:`TreeMap.edges`),
  the geometry batch gating compares a group of echoes with.
- **Keyframes** — poses every ``keyframe_m`` driven, with the odometry between them and the trees
  each saw (in its own frame): the map-graph least squares of :mod:`.relax` moves them all
  when a loop closes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.rigid import between, compose, to_local, to_world, wrap  # noqa: F401 (the map's frames)

TENTATIVE, CONFIRMED, REMOVED = 0, 1, 2
STATUS_NAMES = {TENTATIVE: "tentative", CONFIRMED: "confirmed", REMOVED: "removed"}


class TreeMap:
    """The nodes: parallel arrays that grow (amortised), indexed by tree id − 1."""

    def __init__(self, capacity: int = 256):
        self.n = 0
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        old = self.__dict__.get("xy")
        keep = self.n

        def grow(name, shape, dtype, fill=0):
            a = np.full((cap,) + shape, fill, dtype)
            if old is not None:
                a[:keep] = getattr(self, name)[:keep]
            setattr(self, name, a)

        grow("xy", (2,), float)
        grow("w_xy", (), float)            # Σ weights of the position sightings, 1/m²
        grow("d_m", (), float)             # diameter, m
        grow("w_d", (), float)             # Σ weights of the diameter sightings, 1/m²
        grow("n_seen", (), np.int32)       # scans with an echo associated
        grow("hits", (), np.int32)         # ray casting: scans whose beams hit it where mapped
        grow("misses", (), np.int32)       # … whose beams passed through where it was mapped
        grow("hit_scans", (), np.int32)    # scans in which beams hit it where mapped
        grow("status", (), np.int8)
        grow("t_first", (), float)
        grow("t_last", (), float)
        grow("nearest_m", (), float, np.inf)  # nearest sighting's range, m
        self.cap = cap
        if old is None:  # every diameter sighting, for the final robust estimate
            self._sight: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    # ------------------------------------------------------------------ nodes
    def add(self, xy: np.ndarray, w_xy: float, d_m: float, w_d: float, t: float, rng: float,
            width: float = np.nan, near: float = np.nan) -> int:
        """A new (tentative) tree; returns its index."""
        if self.n == self.cap:
            self._alloc(2 * self.cap)
        i = self.n
        self.xy[i], self.w_xy[i], self.d_m[i], self.w_d[i] = xy, w_xy, d_m, w_d
        self.n_seen[i], self.hits[i], self.misses[i], self.status[i] = 1, 1, 0, TENTATIVE
        self.t_first[i] = self.t_last[i] = t
        self.nearest_m[i] = rng
        self.n += 1
        self._sight.append((np.array([i]), np.array([d_m]), np.array([w_d]), np.array([rng]),
                            np.array([width]), np.array([near]), np.asarray(xy, float).reshape(1, 2)))
        return i

    def update(self, i: np.ndarray, xy: np.ndarray, w_xy: np.ndarray, d_m: np.ndarray, w_d: np.ndarray,
               t: float, rng: np.ndarray, width: np.ndarray | None = None, near: np.ndarray | None = None) -> None:
        """Sightings of known trees: position and diameter as running weighted means.
        A diameter far off the tree's (a partly hidden trunk, a shrub in front) is left out."""
        wsum = self.w_xy[i] + w_xy
        self.xy[i] = (self.xy[i] * self.w_xy[i, None] + xy * w_xy[:, None]) / wsum[:, None]
        self.w_xy[i] = wsum
        sd = 1 / np.sqrt(self.w_d[i])
        ok = (self.n_seen[i] < 5) | (np.abs(d_m - self.d_m[i]) < 3 * np.sqrt(sd ** 2 + 1 / w_d))
        j, dd, ww = i[ok], d_m[ok], w_d[ok]
        self.d_m[j] = (self.d_m[j] * self.w_d[j] + dd * ww) / (self.w_d[j] + ww)
        self.w_d[j] += ww
        self.n_seen[i] += 1
        self.t_last[i] = t
        self.nearest_m[i] = np.minimum(self.nearest_m[i], rng)
        nan = np.full(len(i), np.nan)
        self._sight.append((np.asarray(i), np.asarray(d_m, float), np.asarray(w_d, float), np.asarray(rng, float),
                            nan if width is None else np.asarray(width, float), nan if near is None else np.asarray(near, float),
                            np.asarray(xy, float).reshape(-1, 2)))

    def scatter(self) -> np.ndarray:
        """Each tree's position scatter: the RMS distance of its sightings (map frame, at the
        time) from its position, m. A trunk's echoes agree within the noise; a shrub's round
        fronts jump from twig to twig as the machine passes."""
        out = np.full(self.n, np.nan)
        if not self._sight:
            return out
        i = np.concatenate([a[0] for a in self._sight])
        xy = np.concatenate([a[6] for a in self._sight])
        n = np.bincount(i, None, self.n)
        m = np.column_stack([np.bincount(i, xy[:, k], self.n) for k in range(2)]) / np.maximum(n, 1)[:, None]
        d2 = ((xy - m[i]) ** 2).sum(1)
        ok = n >= 3
        out[ok] = np.sqrt(np.bincount(i, d2, self.n)[ok] / n[ok])
        return out

    def final_diameters(self, max_range_m: float, widening0: float, spacing: float, k: float = 2.5) -> tuple[np.ndarray, float]:
        """Each tree's diameter from all its sightings nearer than ``max_range_m`` (all of them for
        a tree never seen that close), with the laser's beam widening calibrated on the drive:

        a trunk of radius R seen from its near face at range ρ spans, on average, the angle
        W = 2 asin(R / (ρ + R)) + w, where w is how much wider the beam makes it (its footprint,
        less what the detection threshold takes). The machine drives past each tree, so every
        tree is seen from many ranges, and w (one for the sensor) and every R are told apart:
        alternately R per tree (a trimmed mean over its sightings) and w over all. Starts from
        ``widening0`` (the configured beam width); returns the diameters (m) and w (rad)."""
        if not self._sight:
            return self.d_m[:self.n].copy(), widening0
        i, r, W, near = (np.concatenate([a[k] for a in self._sight]) for k in (0, 3, 4, 5))
        has_near = np.bincount(i, r <= max_range_m, self.n) > 0
        use = ((r <= max_range_m) | ~has_near[i]) & np.isfinite(W) & np.isfinite(near)
        i, W, near = i[use], W[use], near[use]
        est = self.d_m[:self.n].copy()
        if len(i) < 50:
            return est, widening0
        widen = widening0
        keep = np.ones(len(i), bool)
        R = np.maximum(0.5 * est, 0.01)
        sd = spacing / np.sqrt(6)  # (the span's quantisation, and the near range's noise)
        for _trim in range(3):  # least squares of W ≈ w + 2R/ρ, coordinate descent; then trimmed
            for _ in range(60):
                g = 2 / (near + R[i])                          # dW/dR
                num = np.bincount(i[keep], ((W - widen) * g)[keep], self.n)
                den = np.bincount(i[keep], (g * g)[keep], self.n)
                R = np.where(den > 0, num / np.maximum(den, 1e-300), R)
                seen = np.bincount(i[keep], None, self.n)
                shared = keep & (seen[i] >= 5)  # the widening from trees seen five times or more
                if shared.sum() < 30:
                    widen = widening0
                    break
                step = float(np.mean((W - 2 * np.arcsin(np.clip(R[i] / (near + R[i]), 0, 1)) - widen)[shared]))
                widen += step
                if abs(step) < 1e-7:
                    break
            res = W - 2 * np.arcsin(np.clip(R[i] / (near + R[i]), 0, 1)) - widen
            keep = np.abs(res) < k * sd + 0.002
        return np.where(np.bincount(i, None, self.n) > 0, 2 * R, est), float(widen)

    def active(self) -> np.ndarray:
        """Indices of the trees not removed."""
        return np.flatnonzero(self.status[:self.n] != REMOVED)

    def edges(self, idx: np.ndarray | None = None, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Each tree's ``k`` nearest neighbours among ``idx`` (default: all active) and the
        distances: pairs (m, 2) of tree indices and lengths (m,) — the graph's edges."""
        idx = self.active() if idx is None else np.asarray(idx)
        if len(idx) < 2:
            return np.zeros((0, 2), int), np.zeros(0)
        from scipy.spatial import cKDTree
        kk = min(k + 1, len(idx))
        dist, nb = cKDTree(self.xy[idx]).query(self.xy[idx], kk)
        a = np.repeat(np.arange(len(idx)), kk - 1)
        b = nb[:, 1:].ravel()
        pairs = np.unique(np.sort(np.column_stack([a, b]), axis=1), axis=0)
        return idx[pairs], np.hypot(*(self.xy[idx[pairs[:, 0]]] - self.xy[idx[pairs[:, 1]]]).T)


@dataclass
class Keyframes:
    """Poses every so far driven, the odometry between them, and what each saw."""
    poses: list = field(default_factory=list)        # (x, y, θ) in the map frame
    times: list = field(default_factory=list)
    odom: list = field(default_factory=list)         # (Δx, Δy, Δθ) from the previous keyframe
    odom_sd: list = field(default_factory=list)      # (σ xy m, σ θ rad) of that step
    obs_kf: list = field(default_factory=list)       # sightings: keyframe index …
    obs_tree: list = field(default_factory=list)     # … tree index …
    obs_xy: list = field(default_factory=list)       # … the echo's centre in the keyframe's frame …
    obs_sd: list = field(default_factory=list)       # … and its σ, m

    def __len__(self) -> int:
        return len(self.poses)

    def add(self, t: float, pose: np.ndarray, odom: np.ndarray | None, odom_sd=(0.0, 0.0)) -> int:
        self.poses.append(np.asarray(pose, float).copy())
        self.times.append(t)
        self.odom.append(np.zeros(3) if odom is None else np.asarray(odom, float).copy())
        self.odom_sd.append(tuple(odom_sd))
        return len(self.poses) - 1

    def observe(self, kf: int, trees: np.ndarray, xy_local: np.ndarray, sd: np.ndarray) -> None:
        self.obs_kf.extend([kf] * len(trees))
        self.obs_tree.extend(np.asarray(trees).tolist())
        self.obs_xy.extend(np.asarray(xy_local).tolist())
        self.obs_sd.extend(np.asarray(sd).tolist())
