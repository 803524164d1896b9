"""Trunk echoes of one 2D laser scan (issue 5, the forest machine's first step).

A scan is a fan of ranges at known bearings. A trunk is a run of neighbouring beams nearer than
the background on both sides:

1. ``segments`` — the valid beams (finite, within the sensor's range) cut where the range jumps
   by more than ``jump_m`` plus what the beam spacing allows at that range.
2. ``trunk_echo`` per segment, the diameter from two estimates, weighted by their variances:
   - the **angular width**: a beam whose footprint touches a trunk returns it, so the beams that
     hit span the trunk's angular width plus the beam's divergence, less one beam spacing on
     average; with the width 2α and the nearest range r, the radius is r sin α / (1 − sin α).
     Uncorrected, this is how 2D-laser diameters ran 40 % high in published work;
   - the **near-arc circle**: the beams inside the edges (the edge beams are the ones the
     footprint widened) fitted by Gauss–Newton with the centre behind them, as seen from the
     laser (a laser sees only the near arc, so the fit keeps the centre on the far side).
3. The gates: 3+ beams, the segment nearer than both neighbours (a trunk partly hidden by a
   nearer object is not measured), a diameter within ``min_dbh_cm`` … ``max_dbh_cm``, and a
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
    divergence_rad: float = 0.0    # the beam's full width (e.g. 0.0087 for a SICK LMS5xx), rad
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


def segments(ranges: np.ndarray, angles: np.ndarray, cfg: EchoConfig) -> list[np.ndarray]:
    """Step 1: index runs of valid beams without a range jump between neighbours."""
    r = np.asarray(ranges, float)
    valid = np.isfinite(r) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return []
    step = np.abs(np.diff(np.asarray(angles, float)[idx]))
    allow = cfg.jump_m + np.minimum(r[idx[1:]], r[idx[:-1]]) * step * 2.0
    cut = (np.diff(idx) > 1) | (np.abs(np.diff(r[idx])) > allow)
    return np.split(idx, np.flatnonzero(cut) + 1)


def _nearer_than_neighbours(seg: np.ndarray, r: np.ndarray, cfg: EchoConfig) -> bool:
    """A trunk's run is in front of what lies beside it (or nothing lies there)."""
    near = float(np.median(r[seg]))
    for j in (seg[0] - 1, seg[-1] + 1):
        if 0 <= j < len(r) and np.isfinite(r[j]) and cfg.min_range_m <= r[j] <= cfg.max_range_m \
                and r[j] < near + cfg.jump_m:
            return False
    return True


def _centre_fit(p: np.ndarray, c0: np.ndarray, iterations: int = 6) -> tuple[np.ndarray, float, float, float]:
    """Gauss–Newton circle (centre, radius) from ``c0``; returns centre, radius, rmse, σ(radius)."""
    c = c0.astype(float).copy()
    r = float(np.mean(np.hypot(*(p - c).T)))
    for _ in range(iterations):
        d = p - c
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        res = dist - r
        J = np.column_stack([-d[:, 0] / dist, -d[:, 1] / dist, -np.ones(len(p))])
        try:
            step = np.linalg.lstsq(J, -res, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        c += step[:2]
        r += step[2]
        if np.abs(step).max() < 1e-6:
            break
    d = p - c
    res = np.hypot(d[:, 0], d[:, 1]) - r
    dof = max(len(p) - 3, 1)
    rmse = float(np.sqrt(np.sum(res ** 2) / dof))
    dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    J = np.column_stack([-d[:, 0] / dist, -d[:, 1] / dist, -np.ones(len(p))])
    try:
        cov = np.linalg.inv(J.T @ J + 1e-12 * np.eye(3))
        sd_r = float(np.sqrt(max(cov[2, 2], 0.0)))
    except np.linalg.LinAlgError:
        sd_r = np.inf
    return c, r, rmse, sd_r


def _centre_at_radius(p: np.ndarray, c0: np.ndarray, radius: float, iterations: int = 5) -> np.ndarray:
    """The centre of a circle of the given radius through ``p`` (Gauss–Newton from ``c0``, which
    lies behind the arc; a step never takes it more than a radius away)."""
    c = c0.astype(float).copy()
    for _ in range(iterations):
        d = p - c
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        J = -d / dist[:, None]
        step = np.linalg.lstsq(J, radius - dist, rcond=None)[0]
        n = np.hypot(*step)
        if n > radius:
            step *= radius / n
        c += step
        if n < 1e-6:
            break
    return c


def trunk_echo(seg: np.ndarray, ranges: np.ndarray, angles: np.ndarray, spacing: float,
               cfg: EchoConfig) -> Echo | None:
    """Step 2–3 for one segment; None when it fails a gate."""
    if len(seg) < cfg.min_beams or not _nearer_than_neighbours(seg, ranges, cfg):
        return None
    r, a = ranges[seg], angles[seg]
    p = np.column_stack([r * np.cos(a), r * np.sin(a)])
    # the angular width: the hits span 2α + divergence − one spacing on average
    width = abs(a[-1] - a[0]) + spacing - cfg.divergence_rad
    if width <= 0:
        return None
    s = np.sin(min(width / 2, 1.2))
    r_near = float(np.min(r)) + cfg.noise_m  # (the minimum of noisy ranges lies low)
    r_width = r_near * s / (1 - s)
    bearing = float(0.5 * (a[0] + a[-1]))
    sd_width = (r_near + r_width) * spacing / np.sqrt(24)
    radius, sd, rmse = r_width, sd_width, float("nan")
    centre = (r_near + r_width) * np.array([np.cos(bearing), np.sin(bearing)])
    inner = p[1:-1]
    if len(inner) >= MIN_ARC_BEAMS:
        c, r_fit, rmse, sd_fit = _centre_fit(inner, centre)
        if np.hypot(*c) <= float(np.median(r)):
            return None  # curved towards the laser: not a trunk
        if rmse > max(3 * cfg.noise_m, 0.1 * r_width):
            return None  # not a circle: a wall, a bush's front
        if np.isfinite(sd_fit) and 0.5 * r_width <= r_fit <= 2 * r_width:
            sd_fit = max(sd_fit * max(rmse, cfg.noise_m), 1e-4)
            w_fit, w_width = 1 / sd_fit ** 2, 1 / sd_width ** 2
            radius = (w_fit * r_fit + w_width * r_width) / (w_fit + w_width)
            sd = float(np.sqrt(1 / (w_fit + w_width)))
    centre = _centre_at_radius(inner if len(inner) >= 2 else p, centre, radius)
    d_cm = 200 * radius
    if not cfg.min_dbh_cm <= d_cm <= cfg.max_dbh_cm:
        return None
    rng = float(np.hypot(*centre))
    return Echo(float(centre[0]), float(centre[1]), 2 * radius, rng, float(np.arctan2(centre[1], centre[0])),
                len(seg), rmse, 2 * sd)


def trunk_echoes(ranges: np.ndarray, angle_min: float, angle_increment: float,
                 cfg: EchoConfig | None = None) -> list[Echo]:
    """The trunk echoes of one scan (sensor_msgs/LaserScan's ranges, angle_min, angle_increment)."""
    cfg = cfg or EchoConfig()
    r = np.asarray(ranges, float)
    angles = angle_min + angle_increment * np.arange(len(r))
    spacing = abs(float(angle_increment))
    out = []
    for seg in segments(r, angles, cfg):
        e = trunk_echo(seg, r, angles, spacing, cfg)
        if e is not None:
            out.append(e)
    return out
