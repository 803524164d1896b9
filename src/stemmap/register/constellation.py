"""Correspondence between two stations' stem maps (registration step 2, "constellations").

Triangles of stem centres are rotation- and translation-invariant: a triangle of the current
map whose sorted side lengths agree with a reference triangle's (the congruence test, a
KD-tree over the reference's sorted side triples) proposes the rigid 2D transform that maps
one on the other (Kabsch). Every proposal pairs all centres within the pairing tolerance; the
score is the number of pairs, ties broken by the sum of squared distances; the best is then
re-estimated by least squares over all its pairs. A match is accepted only when it has enough
pairs and is clearly better than what chance alignments of so many triangles would give.
"""
from __future__ import annotations

from dataclasses import dataclass
from math import comb, exp, factorial

import numpy as np
from scipy.spatial import cKDTree

from ..config import RegisterConfig
from ..errors import RegistrationError
from ..geometry.rigid import kabsch
from ..stems.station_map import StemMap

MIN_SIDE_M = 1.0  # triangles with a shorter side fix the heading poorly, m
NEIGHBOURS = 8  # current triangles are drawn among each stem's nearest neighbours
MAX_REF_TRIANGLES = 300_000


@dataclass
class Match:
    """A consistent correspondence: ``T`` (3x3) maps current centres onto reference centres."""
    T: np.ndarray
    pairs: np.ndarray  # (M, 2) indices (reference, current)
    rmse: float  # RMS distance of the paired centres after the least-squares fit, m
    hypotheses: int  # congruent triangle pairs tried
    false_alarms: float  # expected number of chance alignments at least this good

    @property
    def n_pairs(self) -> int:
        return len(self.pairs)


def triangle_sides(P: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted side lengths of triangles (T, 3) of points P, and the vertices reordered so
    that vertex k is opposite the k-th shortest side (the correspondence congruence implies)."""
    a, b, c = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
    opp = np.column_stack([np.hypot(*(b - c).T), np.hypot(*(c - a).T), np.hypot(*(a - b).T)])
    order = np.argsort(opp, axis=1)
    return np.take_along_axis(opp, order, 1), np.take_along_axis(tri, order, 1)


def local_triangles(P: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
    """Triangles of each stem with two of its k nearest neighbours (overlaps are compact)."""
    n = len(P)
    if n < 3:
        return np.zeros((0, 3), int)
    k = min(k, n - 1)
    _, nb = cKDTree(P).query(P, k=k + 1)
    nb = nb[:, 1:]
    iu, ju = np.triu_indices(k, 1)
    tri = np.column_stack([np.repeat(np.arange(n), len(iu)), nb[:, iu].ravel(), nb[:, ju].ravel()])
    tri = np.unique(np.sort(tri, axis=1), axis=0)
    return tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2])]


def triangles_within(P: np.ndarray, max_side: float, cap: int = MAX_REF_TRIANGLES,
                     rng: np.random.Generator | None = None) -> np.ndarray:
    """All triangles of P whose sides are at most ``max_side`` (randomly thinned to ``cap``)."""
    n = len(P)
    if n < 3:
        return np.zeros((0, 3), int)
    pairs = cKDTree(P).query_pairs(max_side, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 3), int)
    adj = [[] for _ in range(n)]
    for i, j in pairs:
        adj[min(i, j)].append(max(i, j))
    tris = []
    pair_set = np.zeros((n, n), bool)
    pair_set[pairs[:, 0], pairs[:, 1]] = True
    pair_set[pairs[:, 1], pairs[:, 0]] = True
    for i in range(n):
        nb = np.array(sorted(adj[i]), int)
        if len(nb) < 2:
            continue
        a, b = np.triu_indices(len(nb), 1)
        ok = pair_set[nb[a], nb[b]]
        tris.append(np.column_stack([np.full(ok.sum(), i), nb[a][ok], nb[b][ok]]))
    tri = np.vstack(tris) if tris else np.zeros((0, 3), int)
    if len(tri) > cap:
        rng = rng or np.random.default_rng(0)
        tri = tri[rng.choice(len(tri), cap, replace=False)]
    return tri


def candidate_transforms(ref: np.ndarray, cur: np.ndarray, tri_ref: np.ndarray,
                         tri_cur: np.ndarray, tol: float) -> np.ndarray:
    """Congruence test and triangle-to-triangle transform: (H, 3) [theta, tx, ty] for every
    reference triangle congruent with a current triangle (sorted sides within ``tol``)."""
    s_ref, v_ref = triangle_sides(ref, tri_ref)
    s_cur, v_cur = triangle_sides(cur, tri_cur)
    good_r = s_ref[:, 0] >= MIN_SIDE_M
    good_c = s_cur[:, 0] >= MIN_SIDE_M
    s_ref, v_ref, s_cur, v_cur = s_ref[good_r], v_ref[good_r], s_cur[good_c], v_cur[good_c]
    if len(s_ref) == 0 or len(s_cur) == 0:
        return np.zeros((0, 3))
    hits = cKDTree(s_ref).query_ball_point(s_cur, r=tol, p=np.inf)
    lens = np.fromiter((len(h) for h in hits), int, len(hits))
    if lens.sum() == 0:
        return np.zeros((0, 3))
    ic = np.repeat(np.arange(len(hits)), lens)
    ir = np.concatenate([np.asarray(h, int) for h in hits if len(h)])
    A = cur[v_cur[ic]]  # (H, 3, 2) current triangle
    B = ref[v_ref[ir]]  # (H, 3, 2) reference triangle
    return batch_kabsch_2d(A, B, tol)


def batch_kabsch_2d(A: np.ndarray, B: np.ndarray, tol: float) -> np.ndarray:
    """Rigid 2D transforms mapping point sets A (H, m, 2) on B (H, m, 2), closed form; those
    whose residual exceeds ``tol`` (ambiguous vertex order of near-isosceles triangles) dropped."""
    ma, mb = A.mean(axis=1), B.mean(axis=1)
    a, b = A - ma[:, None], B - mb[:, None]
    sxx = (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]).sum(1)
    sxy = (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]).sum(1)
    th = np.arctan2(sxy, sxx)
    c, s = np.cos(th), np.sin(th)
    t = mb - np.column_stack([c * ma[:, 0] - s * ma[:, 1], s * ma[:, 0] + c * ma[:, 1]])
    mapped = np.stack([c[:, None] * A[..., 0] - s[:, None] * A[..., 1],
                       s[:, None] * A[..., 0] + c[:, None] * A[..., 1]], -1) + t[:, None]
    err = np.sqrt(((mapped - B) ** 2).sum(-1).max(1))
    ok = err <= tol
    return np.column_stack([th, t])[ok]


def _dedupe(H: np.ndarray, tol: float) -> np.ndarray:
    key = np.column_stack([np.round(H[:, 0] / 0.005), np.round(H[:, 1:] / (tol / 2))]).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return H[np.sort(first)]


def radii_agree(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Two fitted trunk radii that could be the same trunk (one-sided fits are noisy)."""
    return np.abs(r1 - r2) <= np.maximum(0.03, 0.3 * np.maximum(r1, r2))


def score_transforms(ref: StemMap, cur: StemMap, H: np.ndarray, tol: float,
                     chunk: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Pairing of all centres within ``tol`` under every hypothesis: (count, sum of squares)."""
    tree = cKDTree(ref.centres)
    counts = np.zeros(len(H), int)
    ssd = np.zeros(len(H))
    P = cur.centres
    for s in range(0, len(H), chunk):
        h = H[s:s + chunk]
        c, si = np.cos(h[:, 0]), np.sin(h[:, 0])
        X = c[:, None] * P[:, 0] - si[:, None] * P[:, 1] + h[:, 1, None]
        Y = si[:, None] * P[:, 0] + c[:, None] * P[:, 1] + h[:, 2, None]
        d, j = tree.query(np.column_stack([X.ravel(), Y.ravel()]), distance_upper_bound=tol)
        ok = np.isfinite(d)
        jj = np.where(ok, j, 0)
        ok &= radii_agree(ref.radii[jj], np.tile(cur.radii, len(h)))
        d = np.where(ok, d, 0.0).reshape(len(h), -1)
        counts[s:s + chunk] = ok.reshape(len(h), -1).sum(1)
        ssd[s:s + chunk] = (d ** 2).sum(1)
    return counts, ssd


def pair_centres(ref: StemMap, cur: StemMap, T: np.ndarray, tol: float) -> np.ndarray:
    """Mutual nearest pairs (reference, current) within ``tol`` under T, radii agreeing."""
    if len(ref) == 0 or len(cur) == 0:
        return np.zeros((0, 2), int)
    P = cur.centres @ T[:2, :2].T + T[:2, 2]
    d, j = cKDTree(ref.centres).query(P, distance_upper_bound=tol)
    ic = np.flatnonzero(np.isfinite(d))
    ir = j[ic]
    ok = radii_agree(ref.radii[ir], cur.radii[ic])
    ic, ir, d = ic[ok], ir[ok], d[ic][ok]
    order = np.argsort(d)  # one current centre per reference centre: the closest
    _, first = np.unique(ir[order], return_index=True)
    sel = order[first]
    return np.column_stack([ir[sel], ic[sel]])


def refine_on_pairs(ref: StemMap, cur: StemMap, T: np.ndarray, tol: float,
                    iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Least squares (Kabsch) over all pairs, re-pairing until the pairs no longer change."""
    pairs = pair_centres(ref, cur, T, tol)
    for _ in range(iterations):
        if len(pairs) < 3:
            break
        T = kabsch(cur.centres[pairs[:, 1]], ref.centres[pairs[:, 0]])
        new = pair_centres(ref, cur, T, tol)
        if np.array_equal(new, pairs):
            break
        pairs = new
    return T, pairs


def _hull_area(P: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    if len(P) < 3:
        return 0.0
    try:
        return float(ConvexHull(P).volume)
    except QhullError:
        return 0.0


def chance_false_alarms(ref: StemMap, cur: StemMap, T: np.ndarray, n_pairs: int,
                        hypotheses: int, tol: float) -> float:
    """Expected number of chance alignments, among ``hypotheses`` tried, that pair as many
    centres: every proposal pairs its 3 triangle vertices by construction, and each other
    current centre that falls in the reference map's hull pairs by chance with probability
    (reference density × π tol²); Poisson tail times the number of proposals."""
    area = max(_hull_area(ref.centres), 1.0)
    P = cur.centres @ T[:2, :2].T + T[:2, 2]
    from matplotlib.path import Path as _Path
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(ref.centres)
        inside = _Path(ref.centres[hull.vertices]).contains_points(P, radius=tol)
        m = max(int(inside.sum()) - 3, 0)
    except (QhullError, ValueError):
        m = max(len(cur) - 3, 0)
    lam = m * len(ref) * np.pi * tol ** 2 / area * 0.5  # ~half the radii agree by chance
    k = n_pairs - 3
    if k <= 0:
        return float(hypotheses)
    tail = 1.0 - sum(exp(-lam) * lam ** i / factorial(i) for i in range(k))
    return float(hypotheses * max(tail, 0.0))


def match_constellations(ref: StemMap, cur: StemMap, cfg: RegisterConfig | None = None,
                         rng: np.random.Generator | None = None, top: int = 20,
                         max_hypotheses: int | None = None) -> Match:
    """Steps 2a–2e: triangles, congruence, transform, pairing score, least squares
    (``max_hypotheses``: score at most this many distinct transforms, a random choice).

    Raises RegistrationError when no consistent match exists.
    """
    cfg = cfg or RegisterConfig()
    rng = rng or np.random.default_rng(0)
    tol_c, tol_p = cfg.congruence_tolerance_m, cfg.pair_tolerance_m
    if len(ref) < 3 or len(cur) < 3:
        raise RegistrationError(f"too few stems to match ({len(ref)} and {len(cur)}; need 3)")
    tri_cur = local_triangles(cur.centres)
    if comb(len(cur), 3) <= cfg.triangles:
        tri_cur = np.array(list(_all_triples(len(cur))), int)
    elif len(tri_cur) < cfg.triangles:  # top up with random triangles
        extra = np.sort(rng.integers(0, len(cur), (cfg.triangles - len(tri_cur), 3)), axis=1)
        tri_cur = np.unique(np.vstack([tri_cur, extra]), axis=0)
        tri_cur = tri_cur[(tri_cur[:, 0] != tri_cur[:, 1]) & (tri_cur[:, 1] != tri_cur[:, 2])]
    s_cur, _ = triangle_sides(cur.centres, tri_cur)
    max_side = float(s_cur[:, 2].max()) + tol_c if len(s_cur) else 0.0
    tri_ref = triangles_within(ref.centres, max_side, rng=rng)
    H = candidate_transforms(ref.centres, cur.centres, tri_ref, tri_cur, tol_c)
    n_hyp = len(H)
    if n_hyp == 0:
        raise RegistrationError("no congruent triangles of stems between the stations")
    H = _dedupe(H, tol_p)
    if max_hypotheses is not None and len(H) > max_hypotheses:
        H = H[np.sort(rng.choice(len(H), max_hypotheses, replace=False))]
        n_hyp = max_hypotheses
    counts, ssd = score_transforms(ref, cur, H, tol_p)
    order = np.lexsort((ssd, -counts))[:top]
    best = None
    for h in H[order]:
        c, s = np.cos(h[0]), np.sin(h[0])
        T0 = np.array([[c, -s, h[1]], [s, c, h[2]], [0, 0, 1.0]])
        T, pairs = refine_on_pairs(ref, cur, T0, tol_p)
        if len(pairs) < 3:
            continue
        e = cur.centres[pairs[:, 1]] @ T[:2, :2].T + T[:2, 2] - ref.centres[pairs[:, 0]]
        key = (len(pairs), -float((e ** 2).sum()))
        if best is None or key > best[0]:
            best = (key, T, pairs, float(np.sqrt((e ** 2).sum(1).mean())))
    if best is None:
        raise RegistrationError("no consistent match of stem constellations")
    _, T, pairs, rmse = best
    fa = chance_false_alarms(ref, cur, T, len(pairs), n_hyp, tol_p)
    if len(pairs) < cfg.min_pairs:
        raise RegistrationError(f"only {len(pairs)} stems pair between the stations "
                                f"(need registration.min_pairs = {cfg.min_pairs})")
    if fa > 0.05:
        raise RegistrationError(f"the best match ({len(pairs)} paired stems) is not clearly better "
                                f"than chance ({fa:.2g} chance matches expected as good)")
    return Match(T, pairs, rmse, n_hyp, fa)


def _all_triples(n: int):
    for i in range(n):
        for j in range(i + 1, n):
            for k in range(j + 1, n):
                yield (i, j, k)
