"""A small ray-cast TLS scene for the registration tests (vertical, slightly leaning and
tapering cylinders on a sloping plane, bushes as clutter), and the tests of the station map.

The scene knows its truth; the code under test only sees the points of each station, in the
station's own levelled frame (scanner at the origin, random heading).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from stemmap.cloud import Cloud
from stemmap.config import Config
from stemmap.stems.station_map import station_map, suppress_diffuse_density, polar_histogram
from stemmap.terrain import fit_ground


@dataclass
class Forest:
    xy: np.ndarray  # (K, 2) stem centre at the ground
    r: np.ndarray  # (K,) radius at the ground, m
    lean: np.ndarray  # (K, 2) horizontal displacement per metre of height
    height: np.ndarray  # (K,)
    slope_deg: float

    def ground(self, xy: np.ndarray) -> np.ndarray:
        return np.tan(np.radians(self.slope_deg)) * xy[..., 1]

    def centre_at(self, h: float) -> np.ndarray:
        return self.xy + self.lean * h


def make_forest(rng, n=60, extent=(-15, 15, -15, 15), slope_deg=30.0, r=(0.06, 0.22),
                min_gap=1.2, lean_deg=4.0) -> Forest:
    pts = []
    while len(pts) < n:
        p = rng.uniform([extent[0], extent[2]], [extent[1], extent[3]])
        if all(np.hypot(*(p - q)) > min_gap for q in pts):
            pts.append(p)
    xy = np.array(pts)
    ang = rng.uniform(0, 2 * np.pi, n)
    tilt = np.tan(np.radians(rng.uniform(0, lean_deg, n)))
    lean = np.column_stack([np.cos(ang), np.sin(ang)]) * tilt[:, None]
    return Forest(xy, rng.uniform(*r, n), lean, rng.uniform(8, 15, n), slope_deg)


def _circle_hit(S, u, c, rad):
    """Nearest forward intersection distance of 2D rays S + t u with circles (c, rad)."""
    d = c - S
    b = (d * u).sum(-1)
    q = b * b - ((d * d).sum(-1) - rad * rad)
    t = b - np.sqrt(np.where(q >= 0, q, np.nan))
    return np.where((q >= 0) & (t > 0), t, np.inf)


def scan(forest: Forest, scanner_xy, rng, step_deg=0.3, noise=0.003, max_range=25.0,
         h_inst=1.4, bushes=40, el=(-70.0, 50.0)) -> np.ndarray:
    """World-frame points of a levelled scanner at ``scanner_xy`` (ray cast, occlusion)."""
    S = np.asarray(scanner_xy, float)
    z0 = forest.ground(S) + h_inst
    az = np.radians(np.arange(0, 360, step_deg))
    ev = np.radians(np.arange(el[0], el[1], step_deg))
    tan_e = np.tan(ev)
    g = np.tan(np.radians(forest.slope_deg))
    out = []
    with np.errstate(invalid="ignore", divide="ignore"):
        for a0 in range(0, len(az), 240):
            out.append(_cast(forest, S, z0, az[a0:a0 + 240], ev, tan_e, g, max_range, noise, rng))
    pts = np.vstack(out)
    return _add_bushes(pts, forest, S, rng, step_deg, max_range, bushes)


def _cast(forest, S, z0, a, ev, tan_e, g, max_range, noise, rng):
    if True:
        u = np.column_stack([np.cos(a), np.sin(a)])  # (A, 2)
        t2 = _circle_hit(S, u[:, None, :], forest.xy[None], forest.r[None] + 0.6)  # coarse
        cand = np.argsort(t2, axis=1)[:, :4]  # (A, 4)
        cvalid = np.isfinite(np.take_along_axis(t2, cand, 1))
        # per (A, E, 4): iterate the leaning, tapering section at the hit height
        zg = forest.ground(forest.xy)[cand]  # ground at the stem
        t = np.full((len(a), len(ev), 4), np.inf)
        hgt = np.zeros_like(t)
        for _ in range(3):
            zhit = z0 + np.where(np.isfinite(t), t, np.take_along_axis(t2, cand, 1)[:, None, :]) * tan_e[None, :, None]
            hgt = np.clip(zhit - zg[:, None, :], 0, None)
            c = forest.xy[cand][:, None, :, :] + forest.lean[cand][:, None, :, :] * hgt[..., None]
            rad = forest.r[cand][:, None, :] * (1 - 0.012 * hgt)
            t = _circle_hit(S, u[:, None, None, :], c, rad)
        zhit = z0 + t * tan_e[None, :, None]
        ok = cvalid[:, None, :] & np.isfinite(t) & (zhit >= zg[:, None, :]) & \
            (zhit <= zg[:, None, :] + forest.height[cand][:, None, :])
        t_tr = np.where(ok, t, np.inf).min(axis=2)  # (A, E)
        slope_u = g * u[:, 1]  # ground rise per metre along the azimuth
        with np.errstate(divide="ignore", invalid="ignore"):
            t_g = (forest.ground(S) - z0) / (tan_e[None, :] - slope_u[:, None])
        t_g = np.where(t_g > 0, t_g, np.inf)
        th = np.minimum(t_tr, t_g)
        hit = th <= max_range
        A, E = np.nonzero(hit)
        tt = th[A, E]
        rng_ = tt / np.cos(ev[E]) + rng.normal(0, noise, len(tt))  # range noise along the beam
        tt = rng_ * np.cos(ev[E])
        x = S[0] + tt * u[A, 0]
        y = S[1] + tt * u[A, 1]
        z = z0 + tt * tan_e[E]
        return np.column_stack([x, y, z])


def _add_bushes(pts, forest, S, rng, step_deg, max_range, bushes):
    # bushes: scattered returns of undergrowth (no occlusion), and a little foliage noise
    bxy = rng.uniform(S - max_range * 0.6, S + max_range * 0.6, (bushes, 2))
    dens = (1 / np.radians(step_deg)) ** 2
    parts = [pts]
    for b in bxy:
        d = np.hypot(*(b - S))
        rad = rng.uniform(0.3, 0.7)
        k = int(min(dens * np.pi * rad ** 2 / max(d, 1.0) ** 2 * 0.5, 4000))
        p = rng.normal(size=(k, 3))
        p = p / np.linalg.norm(p, axis=1)[:, None] * rad * rng.uniform(0.3, 1.0, (k, 1))
        p[:, :2] += b
        p[:, 2] += forest.ground(b) + rad * 0.8
        parts.append(p)
    return np.vstack(parts)


def to_station(world: np.ndarray, forest: Forest, scanner_xy, heading: float, h_inst=1.4):
    """World points into the station's levelled frame; returns (points, 4x4 station→world)."""
    S = np.array([*scanner_xy, forest.ground(np.asarray(scanner_xy, float)) + h_inst])
    c, s = np.cos(heading), np.sin(heading)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = S
    return (world - S) @ R, M


def make_stations(seed=0, positions=((0, 0), (5, 2), (1, 6)), step_deg=0.3, n_trees=60,
                  slope_deg=30.0, offsets=None):
    """Clouds of several stations of one forest and the true poses (station → station 1)."""
    rng = np.random.default_rng(seed)
    forest = make_forest(rng, n=n_trees, slope_deg=slope_deg)
    clouds, truth = [], []
    M0 = None
    for k, p in enumerate(positions):
        w = scan(forest, p, rng, step_deg=step_deg)
        local, M = to_station(w, forest, p, rng.uniform(-np.pi, np.pi))
        M0 = M if M0 is None else M0
        off = np.zeros(3) if offsets is None else np.asarray(offsets[k], float)
        # a file whose coordinates are the station frame, stored relative to an offset
        clouds.append(Cloud(local - off, off, source=f"station_{k + 1:02d}.laz"))
        truth.append(np.linalg.solve(M0, M))
    return forest, clouds, truth


def _stems_in_view(forest, scanner_xy, max_range=12.0, r_min=0.07):
    d = np.hypot(*(forest.centre_at(1.75) - np.asarray(scanner_xy)).T)
    return (d < max_range) & (forest.r > r_min)


def test_station_map_finds_visible_trunks():
    rng = np.random.default_rng(3)
    forest = make_forest(rng, n=50)
    w = scan(forest, (0, 0), rng, step_deg=0.25)
    local, _ = to_station(w, forest, (0, 0), 0.0)
    g = fit_ground(local)
    sm = station_map(local, g.height_above(local), Config())
    truth_c_st = forest.centre_at(1.3)  # scanner at the world origin, heading 0
    d = np.hypot(*(sm.centres[:, None, :] - truth_c_st[None]).transpose(2, 0, 1))
    nearest = d.argmin(axis=1)
    dist = d.min(axis=1)
    # every mapped stem is a real trunk, its centre within 3 cm and radius within 1.5 cm
    assert len(sm) >= 10
    assert np.all(dist < 0.03), dist.max()
    assert np.median(dist) < 0.008
    r_true = forest.r[nearest] * (1 - 0.012 * 1.3)
    err_r = np.abs(sm.radii - r_true)
    assert np.all(err_r < 0.025) and np.mean(err_r < 0.01) > 0.9
    # most trunks that are near and thick enough are found
    found = set(nearest.tolist())
    want = np.flatnonzero(_stems_in_view(forest, (0, 0), 8.0, 0.09))
    assert len(found & set(want.tolist())) >= 0.75 * len(want)


def test_undergrowth_filter_keeps_concentrated_columns():
    cfg = Config()
    rng = np.random.default_rng(0)
    # a trunk surface at 6 m over 10 degrees, and a diffuse column set spread over 2..15 m
    th = np.radians(rng.uniform(10, 20, 3000))
    R = 6 + rng.normal(0, 0.003, 3000)
    trunk = np.column_stack([R * np.cos(th), R * np.sin(th)])
    th2 = np.radians(rng.uniform(40, 50, 3000))
    R2 = rng.uniform(2, 15, 3000)
    bush = np.column_stack([R2 * np.cos(th2), R2 * np.sin(th2)])
    grid = polar_histogram(np.vstack([trunk, bush]), cfg)
    keep = suppress_diffuse_density(grid)
    lab = keep[np.clip(grid.ir, 0, None), grid.it]
    assert lab[:3000].mean() > 0.95
    assert lab[3000:].mean() < 0.05


def test_station_map_of_empty_scene_is_empty():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-10, 10, (20000, 2))
    xyz = np.column_stack([xy, rng.normal(0, 0.01, len(xy))])
    g = fit_ground(xyz)
    assert len(station_map(xyz, g.height_above(xyz))) == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_scene_truth_is_consistent(seed):
    _, clouds, truth = make_stations(seed, step_deg=0.6)
    assert np.allclose(truth[0], np.eye(4))
    assert all(len(c) > 10000 for c in clouds)
