"""Constellation matching of stem maps: triangle congruence, transform, pairing, chance test."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stemmap.config import RegisterConfig
from stemmap.errors import RegistrationError
from stemmap.geometry.rigid import se2
from stemmap.register.constellation import (batch_kabsch_2d, local_triangles, match_constellations,
                                            triangle_sides, triangles_within)
from stemmap.stems.station_map import StemMap


def stand(rng, n, size=30.0, min_gap=1.5):
    pts = []
    while len(pts) < n:
        p = rng.uniform(0, size, 2)
        if all(np.hypot(*(p - q)) > min_gap for q in pts):
            pts.append(p)
    return np.array(pts), rng.uniform(0.06, 0.25, n)


def smap(c, r, rng=None, noise=0.0):
    rng = rng or np.random.default_rng(0)
    c = c + rng.normal(0, noise, c.shape)
    r = r + rng.normal(0, noise / 2, r.shape)
    return StemMap(c, r, np.full(len(c), 100), np.full(len(c), 0.003))


def transform(T, P):
    return P @ T[:2, :2].T + T[:2, 2]


@settings(max_examples=50, deadline=None)
@given(theta=st.floats(-np.pi, np.pi), tx=st.floats(-50, 50), ty=st.floats(-50, 50),
       seed=st.integers(0, 10_000))
def test_triangle_transform_recovers_any_rigid_motion(theta, tx, ty, seed):
    rng = np.random.default_rng(seed)
    A = rng.uniform(-10, 10, (1, 3, 2))
    T = se2(theta, tx, ty)
    B = transform(T, A[0])[None]
    h = batch_kabsch_2d(A, B, tol=1e-6)
    assert len(h) == 1
    d = (h[0, 0] - theta + np.pi) % (2 * np.pi) - np.pi
    assert abs(d) < 1e-9 and np.allclose(h[0, 1:], [tx, ty], atol=1e-8)


@settings(max_examples=30, deadline=None)
@given(theta=st.floats(-np.pi, np.pi), seed=st.integers(0, 10_000))
def test_sorted_sides_are_invariant_and_order_vertices(theta, seed):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-10, 10, (3, 2))
    Q = transform(se2(theta, 3.0, -7.0), P)
    tri = np.array([[0, 1, 2]])
    sp, vp = triangle_sides(P, tri)
    sq, vq = triangle_sides(Q, np.array([[2, 0, 1]]))
    assert np.allclose(sp, sq)
    assert np.array_equal(vp, vq)  # same vertices in the same (congruence) order


def test_triangle_enumerations():
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 20, (40, 2))
    t = triangles_within(P, 6.0)
    s, _ = triangle_sides(P, t)
    assert len(t) > 0 and s[:, 2].max() <= 6.0
    # every triangle of sides <= 6 m is present: brute force check
    from itertools import combinations
    brute = {c for c in combinations(range(40), 3)
             if max(np.hypot(*(P[a] - P[b])) for a, b in combinations(c, 2)) <= 6.0}
    assert {tuple(sorted(x)) for x in t.tolist()} == brute
    lt = local_triangles(P, 5)
    assert len(lt) == len(np.unique(lt, axis=0)) and np.all(lt[:, 0] < lt[:, 1])


@pytest.mark.parametrize("seed", range(6))
def test_match_full_overlap_any_heading(seed):
    rng = np.random.default_rng(seed)
    c, r = stand(rng, 40)
    T = se2(rng.uniform(-np.pi, np.pi), *rng.uniform(-20, 20, 2))
    ref = smap(c, r, rng, 0.01)
    cur = smap(transform(np.linalg.inv(T), c), r, rng, 0.01)
    m = match_constellations(ref, cur, RegisterConfig(), rng)
    assert m.n_pairs >= 36
    E = np.linalg.inv(T) @ m.T
    assert abs(np.degrees(np.arctan2(E[1, 0], E[0, 0]))) < 0.1
    assert np.hypot(*E[:2, 2]) < 0.02
    assert m.rmse < 0.03


@pytest.mark.parametrize("seed", range(6))
def test_match_with_only_five_shared_trees(seed):
    """Two stations that share 5 trees, each with many trees of its own."""
    rng = np.random.default_rng(100 + seed)
    c, r = stand(rng, 65, size=40)
    # 5 shared trees near the middle, 30 own trees for each station on either side
    mid = np.argsort(np.hypot(*(c - [20, 20]).T))
    shared = mid[:5]
    rest = mid[5:]
    left = rest[c[rest, 0] < 20][:30]
    right = rest[c[rest, 0] >= 20][:30]
    ia = np.concatenate([shared, left])
    ib = np.concatenate([shared, right])
    T = se2(rng.uniform(-np.pi, np.pi), *rng.uniform(-20, 20, 2))
    ref = smap(c[ia], r[ia], rng, 0.008)
    cur = smap(transform(np.linalg.inv(T), c[ib]), r[ib], rng, 0.008)
    m = match_constellations(ref, cur, RegisterConfig(), rng)
    assert m.n_pairs == 5
    assert set(m.pairs[:, 0].tolist()) == set(range(5))
    # the overlap (5 trees within a few metres) is mapped within the noise of the centres
    err = transform(m.T, transform(np.linalg.inv(T), c[shared])) - c[shared]
    assert np.hypot(*err.T).max() < 0.025


@pytest.mark.parametrize("seed", range(4))
def test_no_overlap_raises(seed):
    rng = np.random.default_rng(200 + seed)
    c, r = stand(rng, 50, size=40)
    a, b = c[:, 0] < 20, c[:, 0] >= 20
    ref = smap(c[a], r[a], rng, 0.008)
    T = se2(rng.uniform(-np.pi, np.pi), 3.0, 4.0)
    cur = smap(transform(T, c[b]), r[b], rng, 0.008)
    with pytest.raises(RegistrationError, match="pair|chance|congruent|consistent"):
        match_constellations(ref, cur, RegisterConfig(), rng)


def test_too_few_stems_raises():
    m = StemMap(np.zeros((2, 2)), np.ones(2) * 0.1, np.ones(2, int), np.zeros(2))
    with pytest.raises(RegistrationError, match="too few stems"):
        match_constellations(m, m)
