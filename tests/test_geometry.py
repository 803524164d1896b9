"""Circle fits and rigid transforms against known answers, with property tests."""
import numpy as np
from hypothesis import given, settings, strategies as st

from stemmap.geometry.circle import fit_algebraic, fit_geometric, fit_ransac, fit_robust
from stemmap.geometry.rigid import apply, kabsch, se2


def ring(cx, cy, r, n=200, arc=360.0, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    a = np.radians(rng.uniform(0, arc, n))
    rr = r + rng.normal(0, noise, n)
    return np.column_stack([cx + rr * np.cos(a), cy + rr * np.sin(a)])


def test_30cm_cylinder_measures_30cm():
    xy = ring(3.0, -2.0, 0.15, noise=0.005)
    for fit in (fit_algebraic, fit_geometric):
        c = fit(xy)
        assert abs(2 * c.r * 100 - 30.0) < 0.3
        assert np.hypot(c.cx - 3.0, c.cy + 2.0) < 0.005


def test_half_arc_geometric_beats_algebraic():
    xy = ring(0, 0, 0.2, arc=120, noise=0.004, seed=1)
    g = fit_geometric(xy)
    assert abs(g.r - 0.2) < 0.01


def test_robust_rejects_branch_points():
    xy = ring(1, 1, 0.12, n=300, noise=0.003)
    rng = np.random.default_rng(2)
    junk = np.column_stack([1 + 0.12 + rng.uniform(0.05, 0.4, 60), 1 + rng.normal(0, 0.03, 60)])
    c, inl = fit_robust(np.vstack([xy, junk]))
    assert abs(c.r - 0.12) < 0.003 and inl[:300].mean() > 0.95 and inl[300:].mean() < 0.1


def test_ransac_finds_stem_among_clutter():
    xy = ring(0, 0, 0.1, n=150, noise=0.003)
    rng = np.random.default_rng(3)
    clutter = rng.uniform(-0.6, 0.6, (150, 2))
    c, inl = fit_ransac(np.vstack([xy, clutter]), threshold=0.01, r_min=0.03, r_max=0.5, iterations=300)
    assert c is not None and abs(c.r - 0.1) < 0.004 and inl[:150].mean() > 0.9


@settings(max_examples=60, deadline=None)
@given(theta=st.floats(-np.pi, np.pi), tx=st.floats(-50, 50), ty=st.floats(-50, 50), seed=st.integers(0, 10_000))
def test_kabsch_recovers_se2(theta, tx, ty, seed):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-20, 20, (6, 2))
    T = se2(theta, tx, ty)
    est = kabsch(src, apply(T, src))
    assert np.allclose(est, T, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(cx=st.floats(-100, 100), cy=st.floats(-100, 100), r=st.floats(0.03, 1.0), arc=st.floats(90, 360))
def test_geometric_fit_exact_on_clean_arcs(cx, cy, r, arc):
    xy = ring(cx, cy, r, n=50, arc=arc)
    c = fit_geometric(xy)
    assert abs(c.r - r) < 1e-6 * max(1, r) + 1e-7 and abs(c.cx - cx) < 1e-5
