"""Trunk echoes of one 2D laser scan (the forest machine's first step).

A scan is a fan of ranges at known bearings. A trunk is a run of neighbouring beams nearer than
the background on both sides:

1. ``segments`` — the valid beams (finite, within the sensor's range) cut where the range jumps
   by more than ``jump_m`` plus what the beam spacing allows at that range.
2. ``trunk_echo`` per segment, the diameter from two estimates, weighted by their variances:
   - the **angular width**: a beam whose footprint touches a trunk returns it, so the beams that
     hit span the trunk's angular width plus the footprint's (the exit width seen from the trunk's
     range, e / r, plus the divergence), less one beam spacing on average; with the width 2α and
     the nearest range r, the radius is r sin α / (1 − sin α).
     Uncorrected, this is how 2D-laser diameters ran 40 % high in published work;
   - the **near-arc circle**: the beams inside the edges (the edge beams are the ones the
     footprint widened) fitted by Gauss–Newton with the centre behind them, as seen from the
     laser (a laser sees only the near arc, so the fit keeps the centre on the far side).
3. The gates: 3+ beams, the segment nearer than both neighbours (a trunk partly hidden by a
   nearer object, or cut by the edge of the field of view, is not measured), a diameter within ``min_dbh_cm`` … ``max_dbh_cm``, and a
   residual no larger than the noise allows (a wall or a bush is not a circle).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


MIN_ARC_BEAMS = 6  # inner beams (edges left out) that a free circle fit needs to be trusted


@dataclass(frozen=True)
class EchoConfig:
    min_range_m: float = 0.5
    max_range_m: float = 40.0
    jump_m: float = 0.15           # a range step beyond this (plus the beam spacing's share) cuts a segment, m
    divergence_rad: float = 0.0    # the beam's full divergence (e.g. 0.015 for a SICK LMS1xx), rad
    exit_m: float = 0.0            # the beam's width where it leaves the laser (e.g. 0.008 for a SICK LMS1xx), m
    arc_beam: tuple | None = None  # (exit m, divergence rad) of the widest beam expected, for the near-arc's edges (None: the above)
    noise_m: float = 0.01          # the range noise, m
    min_beams: int = 3
    min_dbh_cm: float = 5.0
    max_dbh_cm: float = 120.0


@dataclass(frozen=True)
class Echo:
    """A trunk seen in one scan, in the laser's frame (x ahead, y left)."""
    x: float
    y: float
    diameter_m: float
    range_m: float          # from the laser to the trunk's centre
    bearing: float          # rad
    n_beams: int
    rmse_m: float           # residual of the near-arc circle (nan with too few inner beams)
    sd_diameter_m: float    # the diameter's standard deviation from the two estimates


def segments(ranges: np.ndarray, angles: np.ndarray, cfg: EchoConfig) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: runs of valid beams without a range jump between neighbours, as the first and
    the last beam index of each run (runs are contiguous)."""
    r = np.asarray(ranges, float)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(r) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    step = np.abs(np.diff(np.asarray(angles, float)[idx]))
    allow = cfg.jump_m + np.minimum(r[idx[1:]], r[idx[:-1]]) * step * 2.0
    cut = np.flatnonzero((np.diff(idx) > 1) | (np.abs(np.diff(r[idx])) > allow))
    return idx[np.concatenate([[0], cut + 1])], idx[np.concatenate([cut, [len(idx) - 1]])]


def compact_beams(ranges: np.ndarray, angle_min: float, angle_increment: float, cfg: EchoConfig,
                  max_extent_m: float = 1.5, segs: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Beams of objects no wider than ``max_extent_m`` (trunks, stumps, saplings): what laser
    odometry can rely on in a forest. The long smooth runs — the ground where the tilted scan plane
    meets it, a thicket's front — move with every pitch of the machine and are left out."""
    r = np.asarray(ranges, float)
    angles = angle_min + angle_increment * np.arange(len(r))
    first, last = segments(r, angles, cfg) if segs is None else segs
    keep = np.zeros(len(r) + 1, np.int32)
    if len(first):
        p0 = r[first, None] * np.column_stack([np.cos(angles[first]), np.sin(angles[first])])
        p1 = r[last, None] * np.column_stack([np.cos(angles[last]), np.sin(angles[last])])
        small = np.hypot(*(p1 - p0).T) <= max_extent_m
        np.add.at(keep, first[small], 1)
        np.add.at(keep, last[small] + 1, -1)
    return np.cumsum(keep[:-1]) > 0


def _sums(g: np.ndarray, k: int, *cols: np.ndarray) -> list[np.ndarray]:
    """Per-segment sums of each column (segment labels ``g`` in 0..k-1)."""
    return [np.bincount(g, c, k) for c in cols]


def _circle_fits(p: np.ndarray, g: np.ndarray, k: int, c0: np.ndarray, iterations: int = 6):
    """Gauss–Newton circles (centre, radius) of all segments at once from centres ``c0`` (k, 2);
    returns centres, radii, rmse and σ(radius) (that of a unit residual: scale by the rmse)."""
    c = c0.copy()
    d = p - c[g]
    rad = np.bincount(g, np.hypot(d[:, 0], d[:, 1]), k) / np.maximum(np.bincount(g, None, k), 1)
    for _ in range(iterations):
        d = p - c[g]
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        res = dist - rad[g]
        j0, j1 = -d[:, 0] / dist, -d[:, 1] / dist
        a00, a01, a02, a11, a12, n, b0, b1, b2 = _sums(g, k, j0 * j0, j0 * j1, -j0, j1 * j1, -j1,
                                                       np.ones(len(p)), -j0 * res, -j1 * res, res)
        H = np.stack([np.stack([a00, a01, a02], -1), np.stack([a01, a11, a12], -1), np.stack([a02, a12, n], -1)], -2)
        H += np.eye(3) * 1e-12
        step = np.linalg.solve(H, np.stack([b0, b1, b2], -1)[..., None])[..., 0]
        c += step[:, :2]
        rad += step[:, 2]
        if np.abs(step).max() < 1e-6:
            break
    d = p - c[g]
    dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    res = dist - rad[g]
    n = np.bincount(g, None, k)
    rmse = np.sqrt(np.bincount(g, res ** 2, k) / np.maximum(n - 3, 1))
    j0, j1 = -d[:, 0] / dist, -d[:, 1] / dist
    a00, a01, a02, a11, a12 = _sums(g, k, j0 * j0, j0 * j1, -j0, j1 * j1, -j1)
    H = np.stack([np.stack([a00, a01, a02], -1), np.stack([a01, a11, a12], -1), np.stack([a02, a12, n], -1)], -2)
    det_ok = np.abs(np.linalg.det(H)) > 1e-18
    H[~det_ok] = np.eye(3)
    sd_r = np.where(det_ok, np.sqrt(np.maximum(np.linalg.inv(H)[:, 2, 2], 0)), np.inf)
    return c, rad, rmse, sd_r


def _centres_at_radius(p: np.ndarray, g: np.ndarray, k: int, c0: np.ndarray, radius: np.ndarray,
                       iterations: int = 5) -> np.ndarray:
    """The centre of each segment's circle of the given radius through its points (Gauss–Newton
    from ``c0``, which lies behind the arc; a step never takes it more than a radius away)."""
    c = c0.copy()
    for _ in range(iterations):
        d = p - c[g]
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        j0, j1 = -d[:, 0] / dist, -d[:, 1] / dist
        res = radius[g] - dist
        a00, a01, a11, b0, b1 = _sums(g, k, j0 * j0, j0 * j1, j1 * j1, j0 * res, j1 * res)
        det = a00 * a11 - a01 ** 2
        det = np.where(np.abs(det) > 1e-15, det, np.inf)
        step = np.column_stack([(a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det])
        n = np.hypot(step[:, 0], step[:, 1])
        step *= np.minimum(1.0, radius / np.maximum(n, 1e-12))[:, None]
        c += step
        if n.max() < 1e-6:
            break
    return c


@dataclass
class Echoes:
    """All trunk echoes of one scan as arrays (the fields of :class:`Echo`)."""
    x: np.ndarray
    y: np.ndarray
    diameter_m: np.ndarray
    range_m: np.ndarray
    bearing: np.ndarray
    n_beams: np.ndarray
    rmse_m: np.ndarray
    sd_diameter_m: np.ndarray
    width_rad: np.ndarray = None   # the hits' angular span: beams × spacing (= 2α + the beam's widening)
    near_m: np.ndarray = None      # the nearest range of the hits, m
    arc_m: np.ndarray = None       # the near-arc circle's own diameter (independent of the beam; nan: none), m
    arc_sd_m: np.ndarray = None    # … and its standard deviation, m

    def __len__(self) -> int:
        return len(self.x)

    def to_list(self) -> list[Echo]:
        return [Echo(*(float(getattr(self, f)[i]) for f in ("x", "y", "diameter_m", "range_m", "bearing")),
                     int(self.n_beams[i]), float(self.rmse_m[i]), float(self.sd_diameter_m[i]))
                for i in range(len(self))]


def _empty() -> Echoes:
    z = np.zeros(0)
    return Echoes(z, z, z, z, z, np.zeros(0, int), z, z, z, z, z, z)


def find_echoes(ranges: np.ndarray, angle_min: float, angle_increment: float,
                cfg: EchoConfig | None = None, segs: tuple[np.ndarray, np.ndarray] | None = None) -> Echoes:
    """Steps 1–3 for a whole scan at once (sensor_msgs/LaserScan's ranges, angle_min,
    angle_increment); every segment's fits run side by side."""
    cfg = cfg or EchoConfig()
    r = np.asarray(ranges, float)
    n_all = len(r)
    angles = angle_min + angle_increment * np.arange(n_all)
    spacing = abs(float(angle_increment))
    first, last = segments(r, angles, cfg) if segs is None else segs
    long_enough = last - first + 1 >= cfg.min_beams
    first, last = first[long_enough], last[long_enough]
    if not len(first):
        return _empty()
    k = len(first)
    n = last - first + 1  # (segments are runs without gaps)
    g = np.repeat(np.arange(k), n)
    beams = first[g] + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    rb, ab = r[beams], angles[beams]
    # the run is in front of what lies beside it (or nothing lies there)
    near = np.bincount(g, rb, k) / n
    front = (first > 0) & (last < n_all - 1)  # a trunk cut by the field of view's edge is not measured
    for j in (first - 1, last + 1):
        inside = (j >= 0) & (j < n_all)
        rj = np.where(inside, r[np.clip(j, 0, n_all - 1)], np.inf)
        seen = inside & np.isfinite(rj) & (rj >= cfg.min_range_m) & (rj <= cfg.max_range_m)
        front &= ~(seen & (rj < near + cfg.jump_m))
    r_min = np.full(k, np.inf)
    np.minimum.at(r_min, g, rb)
    r_near = r_min + cfg.noise_m  # (the minimum of noisy ranges lies low)
    # the angular width: the hits span 2α + the footprint's angle − one spacing on average
    width = np.abs(angles[last] - angles[first]) + spacing - cfg.divergence_rad - cfg.exit_m / r_near
    s = np.sin(np.clip(width / 2, 1e-9, 1.2))
    r_width = r_near * s / (1 - s)
    bearing = 0.5 * (angles[first] + angles[last])
    sd_width = (r_near + r_width) * spacing / np.sqrt(24)
    u = np.column_stack([np.cos(bearing), np.sin(bearing)])
    centre0 = (r_near + r_width)[:, None] * u
    p = np.column_stack([rb * np.cos(ab), rb * np.sin(ab)])
    keep = front & (width > 0)
    radius, sd, rmse = r_width.copy(), sd_width.copy(), np.full(k, np.nan)
    r_arc, sd_arc = np.full(k, np.nan), np.full(k, np.nan)
    # the near-arc circle on the inner beams (the edge beams are the ones the footprint widened)
    inner = (beams != first[g]) & (beams != last[g])
    # … less the beams whose footprint reaches past the trunk's edge (a partial footprint returns
    # the part nearer the centre: the arc would look flatter); about one footprint from each edge
    ex, dv = cfg.arc_beam if cfg.arc_beam is not None else (cfg.exit_m, cfg.divergence_rad)
    trim = np.maximum(1, np.round((dv + ex / r_near) / max(spacing, 1e-9))).astype(int)
    pos = beams - first[g]
    in_arc = (pos >= trim[g]) & (pos <= (n - 1 - trim)[g])
    arc = keep & (n - 2 * trim >= MIN_ARC_BEAMS)
    sel = in_arc & arc[g]
    if sel.any():
        ids = np.flatnonzero(arc)
        remap = np.full(k, -1)
        remap[ids] = np.arange(len(ids))
        gi = remap[g[sel]]
        c, r_fit, rm, sd_fit = _circle_fits(p[sel], gi, len(ids), centre0[ids])
        med = near[ids]
        behind = np.hypot(c[:, 0], c[:, 1]) > med          # curved towards the laser: not a trunk
        round_ = rm <= np.maximum(3 * cfg.noise_m, 0.1 * r_width[ids])  # a wall, a bush's front
        keep[ids[~(behind & round_)]] = False
        rmse[ids] = rm
        good = behind & round_ & np.isfinite(sd_fit) & (r_fit >= 0.5 * r_width[ids]) & (r_fit <= 2 * r_width[ids])
        gi2 = ids[good]
        sdf = np.maximum(sd_fit[good] * np.maximum(rm[good], cfg.noise_m), 1e-4)
        w_fit, w_width = 1 / sdf ** 2, 1 / sd_width[gi2] ** 2
        radius[gi2] = (w_fit * r_fit[good] + w_width * r_width[gi2]) / (w_fit + w_width)
        r_arc[gi2], sd_arc[gi2] = r_fit[good], sdf
        sd[gi2] = np.sqrt(1 / (w_fit + w_width))
    # the centre at that radius (inner beams when there are two or more, else all)
    use = np.where((n - 2 >= 2)[g], inner, True) & keep[g]
    centre = centre0.copy()
    if use.any():
        ids = np.flatnonzero(keep)
        remap = np.full(k, -1)
        remap[ids] = np.arange(len(ids))
        centre[ids] = _centres_at_radius(p[use], remap[g[use]], len(ids), centre0[ids], radius[ids])
    d_cm = 200 * radius
    keep &= (d_cm >= cfg.min_dbh_cm) & (d_cm <= cfg.max_dbh_cm)
    i = np.flatnonzero(keep)
    cx, cy = centre[i, 0], centre[i, 1]
    return Echoes(cx, cy, 2 * radius[i], np.hypot(cx, cy), np.arctan2(cy, cx), n[i], rmse[i], 2 * sd[i],
                  n[i] * spacing, r_near[i], 2 * r_arc[i], 2 * sd_arc[i])


def trunk_echoes(ranges: np.ndarray, angle_min: float, angle_increment: float,
                 cfg: EchoConfig | None = None) -> list[Echo]:
    """The trunk echoes of one scan as a list of :class:`Echo` (see :func:`find_echoes`)."""
    return find_echoes(ranges, angle_min, angle_increment, cfg).to_list()
