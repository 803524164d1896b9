"""Trunk echoes of a 2D laser scan (slam2d/echoes.py) on scans cast analytically at circles."""
import numpy as np
import pytest

from stemmap.slam2d.echoes import EchoConfig, trunk_echoes

INC = np.radians(0.5)
DIV = 0.0087  # a SICK LMS5xx's beam, rad


def cast(trunks, noise=0.01, divergence=DIV, sub=9, seed=0, wall=None):
    """A 180° scan at 0.5°: each beam's footprint (``sub`` rays across ``divergence``) returns the
    nearest trunk any of its rays meets, at that ray's range (so trunks look wider)."""
    rng = np.random.default_rng(seed)
    ang = np.radians(-90) + INC * np.arange(361)
    offs = np.linspace(-divergence / 2, divergence / 2, sub) if divergence > 0 else np.zeros(1)
    th = ang[:, None] + offs[None, :]
    u = np.stack([np.cos(th), np.sin(th)], -1)  # (beams, sub, 2)
    best = np.full(th.shape, np.inf)
    for x, y, d in trunks:
        c = np.array([x, y])
        b = u @ c
        disc = b ** 2 - (c @ c - (d / 2) ** 2)
        t = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        best = np.minimum(best, np.where(t > 0, t, np.inf))
    if wall is not None:  # a straight wall x = wall
        t = np.where(u[..., 0] > 1e-6, wall / np.maximum(u[..., 0], 1e-6), np.inf)
        best = np.minimum(best, t)
    r = best.min(axis=1)
    r = r + rng.normal(0, noise, len(r))
    r[~np.isfinite(best.min(axis=1))] = np.inf
    return r, float(ang[0])


def nearest(echoes, x, y):
    d = [np.hypot(e.x - x, e.y - y) for e in echoes]
    return echoes[int(np.argmin(d))], min(d)


def test_trunks_found_with_their_diameter_and_position():
    trunks = [(3.0, 1.0, 0.30), (6.0, -2.0, 0.25), (9.0, 4.0, 0.40), (12.0, -6.0, 0.35), (5.0, 6.0, 0.20)]
    errs, pos = [], []
    for seed in range(40):  # the layout turned by a fraction of a beam spacing: every phase
        q = np.random.default_rng(100 + seed).uniform(-2, 2) * INC
        cq, sq = np.cos(q), np.sin(q)
        here = [(cq * x - sq * y, sq * x + cq * y, d) for x, y, d in trunks]
        r, a0 = cast(here, seed=seed)
        ech = trunk_echoes(r, a0, INC, EchoConfig(divergence_rad=DIV))
        assert len(ech) == len(trunks)
        for x, y, d in here:
            e, dist = nearest(ech, x, y)
            errs.append(e.diameter_m - d)
            pos.append(dist)
    errs = np.array(errs)
    assert abs(errs.mean()) < 0.01  # unbiased: the beam width and the near arc are corrected for
    assert np.sqrt((errs ** 2).mean()) < 0.03
    assert np.median(pos) < 0.02 and np.max(pos) < 0.08


def test_without_the_beam_width_correction_diameters_run_high():
    trunks = [(8.0, 0.0, 0.30), (10.0, 3.0, 0.25)]
    r, a0 = cast(trunks, noise=0.002)
    d_cor = np.mean([e.diameter_m for e in trunk_echoes(r, a0, INC, EchoConfig(divergence_rad=DIV))])
    d_raw = np.mean([e.diameter_m for e in trunk_echoes(r, a0, INC, EchoConfig(divergence_rad=0.0))])
    assert d_raw - d_cor > 0.04  # one beam width at 8-10 m is 7-9 cm of apparent diameter


def test_a_trunk_partly_hidden_behind_a_nearer_one_is_not_measured():
    r, a0 = cast([(4.0, 0.0, 0.30), (8.0, 0.25, 0.40)], noise=0.002)
    ech = trunk_echoes(r, a0, INC, EchoConfig(divergence_rad=DIV))
    assert len(ech) == 1 and abs(ech[0].x - 4.0) < 0.05


def test_a_wall_and_bad_ranges_give_no_trunk():
    r, a0 = cast([], wall=6.0)
    assert trunk_echoes(r, a0, INC) == []
    bad = np.full(361, np.nan)
    bad[::3] = np.inf
    assert trunk_echoes(bad, a0, INC) == []
    assert trunk_echoes(np.array([]), a0, INC) == []


@pytest.mark.parametrize("d", [0.02, 2.0])
def test_diameters_outside_the_limits_are_not_trunks(d):
    r, a0 = cast([(3.0, 0.0, d)], noise=0.002)
    assert trunk_echoes(r, a0, INC, EchoConfig(divergence_rad=DIV)) == []
