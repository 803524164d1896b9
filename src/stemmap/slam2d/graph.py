"""The tree map as a graph: trees as nodes, neighbour distances as edges, and the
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
            width: float = np.nan, near: float = np.nan, arc: float = np.nan, arc_sd: float = np.nan) -> int:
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
                            np.array([width]), np.array([near]), np.asarray(xy, float).reshape(1, 2),
                            np.array([arc], float), np.array([arc_sd], float)))
        return i

    def update(self, i: np.ndarray, xy: np.ndarray, w_xy: np.ndarray, d_m: np.ndarray, w_d: np.ndarray,
               t: float, rng: np.ndarray, width: np.ndarray | None = None, near: np.ndarray | None = None,
               arc: np.ndarray | None = None, arc_sd: np.ndarray | None = None) -> None:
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
                            np.asarray(xy, float).reshape(-1, 2), nan if arc is None else np.asarray(arc, float),
                            nan if arc_sd is None else np.asarray(arc_sd, float)))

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

    def final_diameters(self, max_range_m: float, widening0: float, spacing: float, k: float = 2.5,
                        exit0: float = 0.0, prior_sd: tuple[float, float] | None = None,
                        use_arcs: bool = True) -> tuple[np.ndarray, float]:
        """Each tree's diameter from all its sightings nearer than ``max_range_m`` (all of them for
        a tree never seen that close), with the laser's beam calibrated on the drive.

        A trunk of radius R whose near face is at range ρ spans, on average, the angle
        2 asin(R / (ρ + R)) + δ + c / ρ: the part of the footprint that returns an echo is c wide
        at the window and widens by δ (the exit width and divergence less what the detection
        threshold takes). The machine drives past each tree, so δ (the constant) is told apart
        from every R. But c / ρ is collinear with 2R / ρ (to within R / ρ): the spans give only
        the apparent radius R' = R + c / 2, W = 2 asin(R' / (ρ + R')) + δ, and c comes from the
        near-arc circles (their curvature does not depend on the beam, A ≈ R' − c / 2) of trees
        seen close with many beams — or, without them, from the prior. One least-squares fit of
        every R', δ and c (each R' eliminated per tree), then trimmed; ``widening0``, ``exit0``
        are the start and, with ``prior_sd`` (σ δ rad, σ c m), the prior. Returns the diameters
        2R' − c (m) and δ (rad); the fit with its standard errors is in :attr:`beam`."""
        self.beam = {"divergence_rad": widening0, "exit_m": exit0, "sd_divergence_rad": np.nan,
                     "sd_exit_m": np.nan, "n_spans": 0, "n_arcs": 0, "n_trees": 0}
        if not self._sight:
            return self.d_m[:self.n].copy(), widening0
        i, r, W, near, arc, arc_sd = (np.concatenate([a[k] for a in self._sight]) for k in (0, 3, 4, 5, 7, 8))
        has_near = np.bincount(i, r <= max_range_m, self.n) > 0
        use = ((r <= max_range_m) | ~has_near[i]) & np.isfinite(W) & np.isfinite(near)
        arc_ok = use & np.isfinite(arc) & np.isfinite(arc_sd) & (arc > 0) & use_arcs
        ia, A, sa = i[arc_ok], 0.5 * arc[arc_ok], np.maximum(0.5 * arc_sd[arc_ok], 0.003)
        i, W, near = i[use], W[use], near[use]
        est = self.d_m[:self.n].copy()
        if len(i) < 50:
            return est, widening0
        n = self.n
        R = np.maximum(0.5 * est, 0.01)
        x0 = np.array([widening0, exit0])
        P = np.diag(1 / np.square(prior_sd if prior_sd is not None else (1.0, 0.02)))
        x = x0.copy()
        sd = spacing / np.sqrt(6)  # (the span's quantisation, and the near range's noise)
        keep, keep_a = np.ones(len(i), bool), np.ones(len(ia), bool)
        for _trim in range(3):
            for _ in range(30):  # Gauss–Newton, the R per tree eliminated (Schur complement)
                s_ = np.clip(R[i] / (near + R[i]), 0, 1)
                res = W - 2 * np.arcsin(s_) - x[0]
                g = 2 * near / ((near + R[i]) * np.sqrt(near * (near + 2 * R[i])))   # dW/dR'
                w = keep / sd ** 2
                wa = keep_a / sa ** 2
                ra = A - R[ia] + 0.5 * x[1]
                hrr = np.bincount(i, w * g * g, n) + np.bincount(ia, wa, n)
                br = np.bincount(i, w * g * res, n) + np.bincount(ia, wa * ra, n)
                hrg = np.column_stack([np.bincount(i, w * g, n), -0.5 * np.bincount(ia, wa, n)])
                hgg = np.array([[w.sum(), 0.0], [0.0, 0.25 * wa.sum()]]) + P
                bg = np.array([np.sum(w * res), -0.5 * np.sum(wa * ra)]) - P @ (x - x0)
                ok = hrr > 0
                inv = np.where(ok, 1 / np.where(ok, hrr, 1), 0)
                S = hgg - (hrg * inv[:, None]).T @ hrg
                dx = np.linalg.solve(S, bg - hrg.T @ (inv * br))
                dR = inv * (br - hrg @ dx)
                x += dx
                R = np.clip(R + dR, 0.005, 2.0)
                if np.abs(dx).max() < 1e-8 and np.abs(dR).max() < 1e-6:
                    break
            s_ = np.clip(R[i] / (near + R[i]), 0, 1)
            res = W - 2 * np.arcsin(s_) - x[0]
            ra = A - R[ia] + 0.5 * x[1]
            keep = np.abs(res) < k * sd + 0.002
            keep_a = np.abs(ra) < k * sa + 0.005
        # standard errors: the inverse Schur complement, scaled by the residuals' own spread
        chi2 = float(np.sum((res[keep] / sd) ** 2) + np.sum((ra[keep_a] / sa[keep_a]) ** 2))
        dof = max(int(keep.sum() + keep_a.sum()) - int((np.bincount(i[keep], None, n) > 0).sum()) - 2, 1)
        cov = np.linalg.inv(S) * max(chi2 / dof, 1.0)
        seen = np.bincount(i[keep], None, n)
        self.beam = {"divergence_rad": float(x[0]), "exit_m": float(x[1]),
                     "sd_divergence_rad": float(np.sqrt(cov[0, 0])), "sd_exit_m": float(np.sqrt(cov[1, 1])),
                     "n_spans": int(keep.sum()), "n_arcs": int(keep_a.sum()),
                     "n_trees": int((seen > 0).sum()), "n_trees_with_arcs": int((np.bincount(ia[keep_a], None, n) > 0).sum())}
        return np.where(np.bincount(i, None, n) > 0, 2 * R - x[1], est), float(x[0])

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


ARC_SYSTEMATIC_M = 0.016  # the near arcs' systematic error on simulated drives (elliptic, leaning stems), m


def calibrate_beam(trees: TreeMap, beam: dict, max_range_m: float, spacing: float) -> tuple[np.ndarray, float, dict]:
    """The diameters with the beam calibrated on the drive (:meth:`TreeMap.final_diameters`) and
    the summary's beam block. ``beam``: :meth:`Slam2DConfig.beam` (the sensor, its datasheet and
    the values configured). The fit estimates the *effective* exit width and divergence (the part
    of the footprint that widens an echo, about ``ECHO_FRACTION`` of the datasheet's). A named
    sensor (or a beam set in the configuration) is the prior, ECHO_FRACTION ± ECHO_FRACTION_SD of
    its values; the estimate from the drive alone is computed beside it as a check. With
    ``unknown`` both come from the drive alone (the exit width 0 ± 10 mm without near arcs)."""
    from ..sensors.table import ECHO_FRACTION, ECHO_FRACTION_SD
    div0, exit0 = beam["divergence_mrad"] * 1e-3, beam["exit_mm"] * 1e-3
    trees.final_diameters(max_range_m, ECHO_FRACTION * div0, spacing, exit0=ECHO_FRACTION * exit0, prior_sd=(1.0, 0.05))
    free = dict(trees.beam)  # the check: the exit width from the near arcs, their systematic error added
    free["sd_exit_m"] = float(np.hypot(free["sd_exit_m"], ARC_SYSTEMATIC_M))
    d_free, w_free = trees.final_diameters(max_range_m, ECHO_FRACTION * div0, spacing, exit0=ECHO_FRACTION * exit0,
                                           prior_sd=(1.0, 0.01), use_arcs=False)
    spans = dict(trees.beam)
    named = beam["sensor"] != "unknown" or beam["divergence_mrad"] != beam["datasheet"]["divergence_mrad"] \
        or beam["exit_mm"] != beam["datasheet"]["exit_mm"]
    if named:
        prior = (ECHO_FRACTION_SD * div0 + 5e-4, ECHO_FRACTION_SD * exit0 + 1e-3)
        diam, widening = trees.final_diameters(max_range_m, ECHO_FRACTION * div0, spacing,
                                               exit0=ECHO_FRACTION * exit0, prior_sd=prior, use_arcs=False)
        used = dict(trees.beam)
    else:
        diam, widening, used = d_free, w_free, spans

    def block(f: dict) -> dict:
        return {"exit_mm": round(1e3 * f["exit_m"], 2), "sd_exit_mm": round(1e3 * f["sd_exit_m"], 2),
                "divergence_mrad": round(1e3 * f["divergence_rad"], 3),
                "sd_divergence_mrad": round(1e3 * f["sd_divergence_rad"], 3)}

    out = {"sensor": beam["sensor"], "datasheet": beam["datasheet"],
           "configured": {"exit_mm": beam["exit_mm"], "divergence_mrad": beam["divergence_mrad"], "noise_m": beam["noise_m"]},
           "effective_fraction_prior": [ECHO_FRACTION, ECHO_FRACTION_SD],
           "estimate": {**block(free), "divergence_mrad": round(1e3 * spans["divergence_rad"], 3),
                        "sd_divergence_mrad": round(1e3 * spans["sd_divergence_rad"], 3),
                        "n_trees": spans["n_trees"], "n_near_arcs": free["n_arcs"],
                        "n_trees_with_arcs": free.get("n_trees_with_arcs", 0),
                        "exit_from": "the near-arc circles against the spans (± their systematic error)"},
           "used": {**block(used), "how": ("the drive's estimate with the configured beam "
                                           f"× {ECHO_FRACTION} ± {ECHO_FRACTION_SD} as prior") if named
                    else "the divergence from the drive; the exit width 0 ± 10 mm (the near arcs cannot tell it more closely)"},
           "note": "exit_mm and divergence_mrad are effective: the part of the footprint that widens a trunk's echo"}
    return diam, widening, out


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
