"""Stem detection in a horizontal slice above the ground.

The steps, after the usual TLS trunk-detection recipe (slice, filter, cluster, fit):

1. ``breast_height_slice`` — the points between ``slice_low_m`` and ``slice_high_m`` above the
   local ground.
2. ``slice_spacing`` / ``voxel_downsample`` — the point spacing of the slice sets every size
   that the config leaves at 0 ("auto"): the voxel grid, the clustering distance and the
   fewest points of a stem. Dense multi-station clouds and thinned single scans therefore use
   the same code with no tuning.
3. ``vertical_surface_mask`` — local PCA: points on a trunk lie on a vertical surface (normal
   nearly horizontal, little scatter off the surface); leaves, twigs and shrub blobs do not.
4. ``euclidean_clusters`` — connected components of the KD-tree neighbourhood graph.
5. ``stem_circles`` — per cluster, RANSAC circles extracted one after another (a stem with a
   shrub or a second stem touching it is one cluster), each checked for being stem-shaped:
   radius in [min_dbh, max_dbh], arc coverage, vertical continuity (a consistent circle in
   the sub-slices), small residual relative to the radius and an empty inside (a bushy blob
   has points inside its best circle, a trunk cannot).
6. ``reject_rough`` — a residual far above the cloud's own noise level (the median residual of
   all candidates) marks the front of a shrub.
7. ``upper_slices`` — a stem hidden in the slice from every station (a shrub or a neighbour in
   front of it) shows higher up: steps 1–5 are repeated in slices stacked above, away from the
   stems found already (step 6 first: a shrub's rough front must not hide the stem behind it);
   measure follows such a stem down to breast height.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from statistics import median  # (faster than np.median on tiny lists)

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..config import StemsConfig
from ..errors import NoTreesError
from ..geometry.circle import Circle, offsets_arc_deg, residuals
from ..parallel import Background, map_items
from ..sampling import spacing_sample, spatial_seed

MIN_ARC_DEG = 60.0  # a trunk seen from one side still shows ≥ 60° of its circumference
SUB_SLICES = 3  # vertical continuity: the circle must be found in most of these sub-slices
MAX_REL_RMSE = 0.2  # a fit residual beyond 20 % of the radius is a blob, not a trunk
MAX_INSIDE_FRACTION = 0.01  # slice points deep inside the circle (< 0.6 r), relative to the
# inliers: a trunk is opaque, a bush's front (which can look like an arc) has depth behind it
RING_INSIDE_FRACTION = 0.03  # the same for a closed ring (arc ≥ RING_ARC_DEG, seen from all
# sides, never a bush's front): a map's few-cm ghost outlines put some points inside
RING_ARC_DEG = 270.0
_sum = np.add.reduce  # ndarray.sum without its Python wrapper (the same pairwise sum)


@dataclass
class StemCandidate:
    """A stem-shaped circle found in the detection slice (x, y in the cloud's frame)."""
    x: float
    y: float
    radius_m: float
    n_points: int  # inlier points (of the voxel-downsampled slice)
    rmse_m: float
    arc_deg: float
    spacing_m: float  # point spacing of the slice, m
    sub_radii_m: list[float] = field(default_factory=list)  # radius per sub-slice (NaN = none)
    h_m: float = 1.3  # height above ground of the slice it was found in, m

    @property
    def dbh_cm(self) -> float:
        return 200.0 * self.radius_m


@dataclass
class SliceStats:
    """What the detection saw; used for the message when nothing is stem-shaped."""
    n_points: int
    spacing_m: float
    voxel_m: float
    cluster_distance_m: float
    min_points: int
    n_clusters: int
    largest_cluster: int


def breast_height_slice(hag: np.ndarray, cfg: StemsConfig, within: np.ndarray | None = None) -> np.ndarray:
    """Step 1: indices of the points in the detection slice above the local ground (among
    the sorted indices ``within`` when given: a band holding every slice, cut once)."""
    if within is None:
        return np.flatnonzero((hag >= cfg.slice_low_m) & (hag < cfg.slice_high_m))
    h = hag[within]
    return within[(h >= cfg.slice_low_m) & (h < cfg.slice_high_m)]


def slice_spacing(xyz: np.ndarray, sample: int = 20000, seed: int = 0,
                  knn_dist: np.ndarray | None = None) -> float:
    """Step 2: median nearest-neighbour distance of (a sample of) the slice points, m.
    ``knn_dist``: the points' k-nearest-neighbour distances (self first), when known."""
    n = len(xyz)
    if n < 2:
        return float("nan")
    idx = np.random.default_rng(seed).choice(n, sample, replace=False) if n > sample else slice(None)
    if knn_dist is not None:
        return float(np.median(knn_dist[idx, 1]))
    d, _ = cKDTree(xyz).query(xyz[idx], k=2)
    return float(np.median(d[:, 1]))


def voxel_downsample(xyz: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: one point per occupied voxel (the first one); returns (points, counts). The
    voxels are those of one grid through the frame's origin, whatever part of the cloud is
    given (a tile sees the same voxels as the whole cloud)."""
    ijk = np.floor(xyz / voxel).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    return xyz[first], counts


def slice_spacings(xyz: np.ndarray, hag: np.ndarray, cfg: StemsConfig,
                   sample: np.ndarray | None = None) -> dict[tuple[float, float], tuple[float, float]]:
    """Step 2 for every slice (the detection slice and the ``upper_slices``): the point
    spacing of its points and that of its voxels, m, from the columns of
    ``sampling.spacing_sample`` (``sample``: the points of ``xyz`` that are that sample, when
    ``xyz`` is not the whole cloud). A slice with fewer than 3 sampled points is left out (its
    spacing is then measured on its own points)."""
    if sample is None:
        sample = spacing_sample(xyz, len(xyz))
    idx = np.flatnonzero(sample)
    h = hag[idx]
    out = {}
    for lo, hi in [(cfg.slice_low_m, cfg.slice_high_m)] + upper_slices(cfg):
        sel = idx[(h >= lo) & (h < hi)]
        if len(sel) < 3:
            continue
        pts = np.column_stack([xyz[sel, :2], hag[sel]])
        spacing = float(np.median(cKDTree(pts).query(pts, k=2, workers=-1)[0][:, 1]))
        vox, _ = voxel_downsample(pts, auto_sizes(spacing, cfg)[0])
        spacing_v = float(np.median(cKDTree(vox).query(vox, k=2, workers=-1)[0][:, 1])) if len(vox) > 2 else spacing
        out[_slice_key(lo, hi)] = (spacing, spacing_v)
    return out


def _slice_key(lo: float, hi: float) -> tuple[float, float]:
    return round(float(lo), 3), round(float(hi), 3)


def auto_sizes(spacing: float, cfg: StemsConfig) -> tuple[float, float, int]:
    """Step 2: voxel, clustering distance and fewest stem points from the point spacing.

    The voxel keeps about two points per spacing (never finer than 1 cm); the clustering
    distance bridges gaps of five spacings (5–30 cm); a stem of the smallest reported
    diameter seen from one side over the slice height must show ≥ 10 % of its expected voxels
    (and never fewer than 10 points, the least for a trustworthy circle).
    """
    voxel = max(0.01, 0.5 * spacing)
    s = max(spacing, voxel)
    dist = cfg.cluster_distance_m or float(np.clip(5.0 * s, 0.05, 0.30))
    if cfg.min_points:
        return voxel, dist, cfg.min_points
    r_min = max(cfg.min_dbh_cm, 2.0) / 200.0
    expected = (np.pi * r_min / s) * ((cfg.slice_high_m - cfg.slice_low_m) / s)
    return voxel, dist, int(max(10, round(0.1 * expected)))


def vertical_surface_mask(xyz: np.ndarray, k: int = 10, max_nz: float = 0.5,
                          nb: np.ndarray | None = None) -> np.ndarray:
    """Step 3: points whose local surface (PCA of k neighbours) is near-vertical.

    The normal is the eigenvector of the smallest eigenvalue of the neighbourhood covariance;
    on a trunk it is horizontal (|n_z| small). Points with too few neighbours are kept (the
    later circle checks judge them). ``nb``: the (n, k) neighbour indices, when known.
    """
    n = len(xyz)
    if n <= k:
        return np.ones(n, bool)
    if nb is None:
        _, nb = cKDTree(xyz).query(xyz, k=k, workers=-1)
    return normal_z(xyz[nb]) <= max_nz


def normal_z(q: np.ndarray) -> np.ndarray:
    """Step 3: |n_z| of the normal (the smallest-eigenvalue eigenvector of the covariance) of
    each neighbourhood ``q`` (n, k, 3), in closed form (the trigonometric eigenvalue of a
    symmetric 3×3 matrix, the eigenvector as the longest cross product of two rows of
    C − λI): twice as fast as ``np.linalg.eigh`` on the stack. Degenerate (isotropic)
    neighbourhoods give 0 (kept)."""
    p = q - q.mean(axis=1, keepdims=True)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    a00, a11, a22 = (x * x).sum(1), (y * y).sum(1), (z * z).sum(1)
    a01, a02, a12 = (x * y).sum(1), (x * z).sum(1), (y * z).sum(1)
    m = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - m, a11 - m, a22 - m
    s = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
        lam = m + 2 * s * np.cos(np.arccos(np.clip(det / (2 * s ** 3), -1, 1)) / 3 + 2 * np.pi / 3)
        c00, c11, c22 = a00 - lam, a11 - lam, a22 - lam
        cs = np.stack([np.stack([a01 * a12 - a02 * c11, a02 * a01 - c00 * a12, c00 * c11 - a01 * a01]),
                       np.stack([a01 * c22 - a02 * a12, a02 * a02 - c00 * c22, c00 * a12 - a01 * a02]),
                       np.stack([c11 * c22 - a12 * a12, a12 * a02 - a01 * c22, a01 * a12 - c11 * a02])])
        nn = (cs ** 2).sum(1)  # squared lengths of the three cross products (rows 01, 02, 12)
        best = np.argmax(nn, axis=0)
        i = np.arange(len(q))
        nz = np.abs(cs[best, 2, i]) / np.sqrt(nn[best, i])
    return np.where(np.isfinite(nz), nz, 0.0)


def euclidean_clusters(xyz: np.ndarray, distance: float) -> tuple[int, np.ndarray]:
    """Step 4: connected components of the graph of point pairs closer than ``distance``."""
    n = len(xyz)
    if n == 0:
        return 0, np.zeros(0, np.int64)
    pairs = cKDTree(xyz).query_pairs(distance, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)


def ransac_hypotheses(xy: np.ndarray, band: float, r_lo: float, r_hi: float,
                      rng: np.random.Generator, iterations: int = 300, top: int = 1) -> list:
    """Step 5a (see ``iter_ransac_hypotheses``): the list of up to ``top`` best circles."""
    return list(iter_ransac_hypotheses(xy, band, r_lo, r_hi, rng, iterations, top))


def iter_ransac_hypotheses(xy: np.ndarray, band: float, r_lo: float, r_hi: float,
                           rng: np.random.Generator, iterations: int = 300, top: int = 1):
    """Step 5a: RANSAC for an OPAQUE circle: score = the MSAC support (Σ 1 − (e/band)² over the
    points within ``band``; a tight fit beats a loose one through more points) minus
    twice the points well inside it (a trunk hides its inside; a large circle threaded
    through a cluster of twigs or a shrub does not). Half the 3-point hypotheses are drawn
    from a point's 40 nearest neighbours, so small stems beside big clutter are tried too.
    Yields up to ``top`` distinct best circles, best first, each refined by geometric least
    squares on its band (Gauss–Newton), with the band mask: (circle, mask). Lazy: a caller
    that stops at the first good one refines no more (all random draws happen up front,
    see ``_ransac_draws``)."""
    n = len(xy)
    if n < 3:
        return
    k = min(40, n)
    i0 = rng.integers(0, n, iterations)
    _, nb = cKDTree(xy).query(xy[i0], k=k)  # the neighbours of the drawn points only
    nb = nb.reshape(iterations, k)
    loc = rng.random(iterations) < 0.5
    j = np.where(loc[:, None], nb[np.arange(iterations)[:, None], rng.integers(1, k, (iterations, 2))],
                 rng.integers(0, n, (iterations, 2)))
    a, b, c = xy[i0], xy[j[:, 0]], xy[j[:, 1]]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    a2, b2, c2 = (a ** 2).sum(1), (b ** 2).sum(1), (c ** 2).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
        uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    r = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    ok = (np.abs(d) > 1e-12) & np.isfinite(r) & (r >= r_lo) & (r <= r_hi)
    if not ok.any():
        return
    ux, uy, r = ux[ok], uy[ok], r[ok]
    score = np.empty(len(r))
    px, py = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    step = max(64, 2 ** 18 // n)  # chunks of hypotheses bound the memory (≈ 2 MB per array)
    for s0 in range(0, len(r), step):
        # in place: two (hypotheses × points) arrays instead of eight temporaries
        dist = px[None, :] - ux[s0:s0 + step, None]
        e = py[None, :] - uy[s0:s0 + step, None]
        np.multiply(dist, dist, out=dist)
        np.multiply(e, e, out=e)
        dist += e
        np.sqrt(dist, out=dist)
        rr = r[s0:s0 + step, None]
        inner = np.maximum(0.7 * rr - band, 0.5 * rr)
        n_inside = np.count_nonzero(dist < inner, axis=1)
        np.subtract(dist, rr, out=e)
        e /= band
        np.multiply(e, e, out=e)
        np.subtract(1.0, e, out=e)
        np.maximum(e, 0.0, out=e)  # the MSAC support 1 − (e/band)², 0 outside the band
        score[s0:s0 + step] = np.add.reduce(e, axis=1) - 2 * n_inside
    n_out = 0
    taken: list[tuple[float, float, float]] = []
    order = np.argsort(-score)
    order = order[score[order] > 0]
    for best, bx, by, br in zip(order.tolist(), ux[order].tolist(), uy[order].tolist(), r[order].tolist()):
        if n_out >= top:
            break
        if any(math.hypot(bx - x, by - y) < 0.5 * max(br, rr) for x, y, rr in taken):
            continue  # the same circle again
        taken.append((bx, by, br))
        inl = np.abs(residuals(xy, ux[best], uy[best], r[best])) <= band
        if inl.sum() < 3:
            continue
        circ = refine_circle(xy, (ux[best], uy[best], r[best]), band, 3.0, iterations=4)
        if circ is None:
            continue
        inl = np.abs(residuals(xy, circ.cx, circ.cy, circ.r)) <= band
        circ.n = int(inl.sum())
        if r_lo <= circ.r <= r_hi:
            n_out += 1
            yield circ, inl


def opaque_ransac(xy: np.ndarray, band: float, r_lo: float, r_hi: float,
                  rng: np.random.Generator, iterations: int = 300) -> tuple[Circle | None, np.ndarray]:
    """The best opaque circle (see ``ransac_hypotheses``) and its band mask."""
    hyp = ransac_hypotheses(xy, band, r_lo, r_hi, rng, iterations, top=1)
    return hyp[0] if hyp else (None, np.zeros(len(xy), bool))


def fast_median(a: np.ndarray, overwrite: bool = False) -> float:
    """Median of a 1D array by ``np.partition`` (``np.median``'s overhead dominates the many
    small fits of the tracking); ``overwrite``: ``a`` is a temporary of the caller's and may
    be reordered (no copy)."""
    n = len(a)
    if n == 0:
        return float("nan")
    k = n // 2
    q = a if overwrite else a.copy()  # (what np.partition does, without its dispatch)
    if n % 2:
        q.partition(k)
        return float(q[k])
    q.partition((k - 1, k))
    return 0.5 * float(q[k - 1] + q[k])


def trim_arc_edges(phi: np.ndarray, fraction: float = 0.1, min_gap_deg: float = 15.0) -> np.ndarray:
    """Mask of the points NOT at the tangent edges of their visible arcs. The angles ``phi``
    (rad, about the stem centre) split into arcs at gaps wider than ``min_gap_deg``; the outer
    ``fraction`` of each arc's extent (where the beam grazes the bark: mixed pixels, a widened
    footprint) is masked out."""
    n = len(phi)
    if n < 10 or fraction <= 0:
        return np.ones(n, bool)
    order = np.argsort(phi)
    a = phi[order]
    gaps = np.empty(n)
    np.subtract(a[1:], a[:-1], out=gaps[:-1])
    gaps[-1] = (a[0] + 2 * np.pi) - a[-1]
    cut = gaps > np.radians(min_gap_deg)
    keep = np.ones(n, bool)
    if not cut.any():
        return keep  # seen all round: no silhouette edges
    # unroll so that the sequence starts after the widest gap
    start = int(np.argmax(gaps)) + 1
    roll = np.arange(start, start + n) % n
    ang = _unwrap(a[roll])
    seg = np.zeros(n, np.intp)
    np.cumsum(cut[roll][:-1], out=seg[1:])
    nseg = int(seg[-1]) + 1
    lo = np.full(nseg, np.inf)
    hi = np.full(nseg, -np.inf)
    np.minimum.at(lo, seg, ang)
    np.maximum.at(hi, seg, ang)
    w = fraction * (hi - lo)
    edge = (ang < (lo + w)[seg]) | (ang > (hi - w)[seg])
    keep[order[roll][edge]] = False
    return keep


def _unwrap(p: np.ndarray) -> np.ndarray:
    """``np.unwrap(p)`` (period 2π) with the same arithmetic, but computed only at the jumps
    of at least π: its general code dominated ``trim_arc_edges`` on the short arcs."""
    dd = p[1:] - p[:-1]
    jump = np.flatnonzero(np.abs(dd) >= np.pi)
    if not len(jump):
        return p
    d = dd[jump]
    dmod = np.mod(d - (-np.pi), 2 * np.pi) + (-np.pi)
    np.copyto(dmod, np.pi, where=(dmod == -np.pi) & (d > 0))
    correct = np.zeros(len(dd))
    correct[jump] = dmod - d
    up = p.copy()
    up[1:] = p[1:] + correct.cumsum()
    return up


def refine_circle(xy: np.ndarray, start: tuple[float, float, float], band: float, k: float,
                  iterations: int = 8, min_sigma: float = 0.002, k_out: float | None = None,
                  trim: float = 0.0, tol: float = 1e-5) -> Circle | None:
    """Geometric circle fit from a start circle: Gauss–Newton on the orthogonal distances with
    the analytic Jacobian, points beyond k·σ (MAD) rejected at every iteration, the first
    inliers those within ``band`` of the start. Cheap enough for every tracking slice.
    ``k_out`` (default k) bounds the outward residuals separately: mixed pixels and footprint
    blooming at the silhouette lie outside the bark, never inside. ``trim``: the outer
    fraction of every visible arc (its tangent edges, see ``trim_arc_edges``) is left out.
    Stops when a step moves the circle by less than ``tol`` (m) and the inliers stay."""
    cx, cy, r = start
    x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    dxa, dya = x - cx, y - cy  # offsets from the current centre (reused by the next step)
    da = np.hypot(dxa, dya)
    inl = np.abs(da - r) <= band
    full = inl  # the inliers before the edge trimming: the arc seen
    k_hi = k if k_out is None else k_out
    n_in = np.count_nonzero(inl)
    for _ in range(iterations):
        if n_in < 5:
            return None
        dx, dy = dxa[inl], dya[inl]
        d = np.maximum(da[inl], 1e-9)
        e = d - r
        ux, uy = dx / d, dy / d  # the Jacobian is −(ux, uy, 1): normal equations by sums
        step = _solve3(float(ux @ ux), float(ux @ uy), float(_sum(ux)), float(uy @ uy), float(_sum(uy)),
                       float(n_in), float(ux @ e), float(uy @ e), float(_sum(e)))
        if step is None:
            return None
        cx, cy, r = cx + step[0], cy + step[1], abs(r + step[2])
        dxa, dya = x - cx, y - cy
        da = np.hypot(dxa, dya)
        e_all = da - r
        ei = e_all[inl]  # (a fresh array: its median may reorder it)
        med = fast_median(ei, overwrite=True)
        sigma = max(1.4826 * fast_median(np.abs(ei - med), overwrite=True), min_sigma)
        new = full_new = (e_all >= med - k * sigma) & (e_all <= med + k_hi * sigma)
        if trim > 0:
            new = full_new.copy()
            new[new] &= trim_arc_edges(np.arctan2(dya[new], dxa[new]), trim)
        full = full_new
        n_new = np.count_nonzero(new)
        if (max(abs(step[0]), abs(step[1]), abs(step[2])) < tol and n_new == n_in
                and np.array_equal(new, inl)):
            break
        inl, n_in = new, n_new
    if n_in < 5:
        return None
    e = da[inl] - r
    arc = full | inl
    return Circle(float(cx), float(cy), float(r), math.sqrt(_sum(e * e) / len(e)), int(n_in),  # (= np.mean)
                  offsets_arc_deg(dxa[arc], dya[arc]))


def _solve3(a11: float, a12: float, a13: float, a22: float, a23: float, a33: float,
            b1: float, b2: float, b3: float) -> tuple[float, float, float] | None:
    """The symmetric 3×3 system of the circle's normal equations by Cramer's rule (in plain
    floats: ``np.linalg.solve``'s overhead dominates the thousands of small fits)."""
    a11 += 1e-12
    a22 += 1e-12
    a33 += 1e-12
    c11 = a22 * a33 - a23 * a23
    c12 = a13 * a23 - a12 * a33
    c13 = a12 * a23 - a13 * a22
    det = a11 * c11 + a12 * c12 + a13 * c13
    if not abs(det) > 1e-300:
        return None
    c22 = a11 * a33 - a13 * a13
    c23 = a12 * a13 - a11 * a23
    c33 = a11 * a22 - a12 * a12
    return ((c11 * b1 + c12 * b2 + c13 * b3) / det, (c12 * b1 + c22 * b2 + c23 * b3) / det,
            (c13 * b1 + c23 * b2 + c33 * b3) / det)


def _sub_slice_circles(pts: np.ndarray, z_edges: np.ndarray, r_lo: float, r_hi: float,
                       band: float, rng: np.random.Generator, start: Circle, k: float = 2.5,
                       max_fail: int | None = None) -> list:
    """Circle per sub-slice of ``pts``: refined from the cluster's circle, or by opaque RANSAC
    when that fails; None where it fails the shape checks.

    Early rejection: after ``max_fail`` failures the stem is rejected anyway (all None): the
    RANSAC of the sub-slices left is then not run, but its random draws are still taken, so
    that every later fit sees the same random stream as without the shortcut."""
    def shaped(c):
        return (c is not None and r_lo <= c.r <= r_hi and c.n >= 5 and c.rmse <= MAX_REL_RMSE * c.r
                and c.arc_deg >= 0.75 * MIN_ARC_DEG)

    subs = [pts[(pts[:, 2] >= z0) & (pts[:, 2] < z1), :2] for z0, z1 in zip(z_edges[:-1], z_edges[1:])]
    direct = [refine_circle(p, (start.cx, start.cy, start.r), 2 * band, k) if len(p) >= 6 else None
              for p in subs]
    # RANSAC where the refined circle is missing or out of range (not where it is merely rough)
    retry = [len(p) >= 6 and (c is None or not r_lo <= c.r <= r_hi) for p, c in zip(subs, direct)]
    out = [None if (r or c is None or not shaped(c)) else c for c, r in zip(direct, retry)]
    fails = 0
    for i, p in enumerate(subs):
        stop = max_fail is not None and fails >= max_fail
        if retry[i]:
            if stop:
                _ransac_draws(rng, len(p), 100)
            else:
                c0, _ = opaque_ransac(p, band, r_lo, r_hi, rng, iterations=100)
                c = refine_circle(p, (c0.cx, c0.cy, c0.r), 2 * band, k) if c0 is not None else None
                out[i] = c if shaped(c) else None
        if out[i] is None:
            fails += 1
    if max_fail is not None and fails >= max_fail:
        return [None] * len(subs)
    return out


def _ransac_draws(rng: np.random.Generator, n: int, iterations: int) -> None:
    """The random draws of ``iter_ransac_hypotheses`` on ``n`` points, without the fit."""
    if n < 3:
        return
    k = min(40, n)
    rng.integers(0, n, iterations)
    rng.random(iterations)
    rng.integers(1, k, (iterations, 2))
    rng.integers(0, n, (iterations, 2))


def stem_circles(pts: np.ndarray, hag: np.ndarray, cfg: StemsConfig, spacing: float,
                 min_points: int, rng: np.random.Generator, everything: tuple | None = None,
                 max_stems: int = 8) -> list[StemCandidate]:
    """Step 5: stem-shaped circles of one cluster, extracted one after another by RANSAC.

    ``everything``: (points, 2D KD-tree) of the whole unfiltered slice, for the empty-inside
    check (defaults to the cluster's own points).
    """
    if everything is None:
        everything = (pts, cKDTree(pts[:, :2]))
    all_pts, all_tree = everything
    r_lo = 0.7 * cfg.min_dbh_cm / 200.0  # 30 % slack: the slice is rough; measure decides
    r_hi = 1.2 * cfg.max_dbh_cm / 200.0
    band = float(np.clip(1.5 * spacing, 0.015, 0.04))  # RANSAC inlier band, m
    lean_slack = 0.5 * (cfg.slice_high_m - cfg.slice_low_m) * np.tan(np.radians(10.0))
    edges = np.linspace(cfg.slice_low_m, cfg.slice_high_m, SUB_SLICES + 1)
    h_pts = np.column_stack([pts[:, :2], hag])
    left = np.ones(len(pts), bool)
    found: list[StemCandidate] = []
    while left.sum() >= min_points and len(found) < max_stems:
        idx = np.flatnonzero(left)
        stem = None
        # the best few distinct circles: a shrub's circle may outscore the trunk beside it
        for c0, inl0 in iter_ransac_hypotheses(pts[idx, :2], band, r_lo, r_hi, rng, 300, top=8):
            if inl0.sum() < min_points:
                continue
            stem = _check_stem(h_pts, idx, c0, cfg, edges, band, lean_slack, r_lo, r_hi,
                               min_points, spacing, rng, all_pts, all_tree)
            if stem is not None:
                break
        if stem is None:
            break
        found.append(stem)
        # the whole trunk ring is used up, not only the RANSAC inliers
        d_all = np.hypot(pts[:, 0] - stem.x, pts[:, 1] - stem.y)
        left &= d_all > stem.radius_m + 2 * band + lean_slack
    return found


def _check_stem(h_pts, idx, c0, cfg, edges, band, lean_slack, r_lo, r_hi, min_points, spacing,
                rng, all_pts, all_tree) -> StemCandidate | None:
    """Step 5b: is the RANSAC circle ``c0`` a trunk? Consistent circles in the sub-slices,
    enough inliers, an empty inside and enough arc."""
    # points near the RANSAC circle, with room for a leaning stem across the slice
    e = np.abs(residuals(h_pts[idx, :2], c0.cx, c0.cy, c0.r))
    near = idx[e <= 2 * band + lean_slack]
    sub_lo, sub_hi = max(r_lo, 0.7 * c0.r), min(r_hi, 1.3 * c0.r + 0.01)
    need = max(2, SUB_SLICES - 1)
    subs = _sub_slice_circles(h_pts[near], edges, sub_lo, sub_hi, band, rng, c0,
                              max_fail=SUB_SLICES - need + 1)
    good = [c for c in subs if c is not None]
    if len(good) < need:
        return None
    radii = np.array([c.r for c in good])
    if radii.max() - radii.min() > 0.35 * median(radii) + 0.01:  # partial arcs: loose radii
        return None
    n_inl = int(sum(c.n for c in good))
    arc = max(c.arc_deg for c in good)
    if arc < MIN_ARC_DEG or n_inl < min_points:
        return None
    # empty inside: slice points well within the circle (per sub-slice centre)
    inside = 0
    for c, (z0, z1) in zip(subs, zip(edges[:-1], edges[1:])):
        if c is not None:
            q = all_pts[all_tree.query_ball_point([c.cx, c.cy], 0.6 * c.r)]
            inside += int(((q[:, 2] >= z0) & (q[:, 2] < z1)).sum())
    if inside > max(2, (RING_INSIDE_FRACTION if arc >= RING_ARC_DEG else MAX_INSIDE_FRACTION) * n_inl):
        return None
    return StemCandidate(float(median([c.cx for c in good])), float(median([c.cy for c in good])),
                         float(median(radii)), n_inl,
                         float(np.sqrt(np.mean([c.rmse ** 2 for c in good]))), float(arc), spacing,
                         [c.r if c is not None else float("nan") for c in subs])


def detect_stems(xyz: np.ndarray, hag: np.ndarray, cfg: StemsConfig | None = None,
                 seed: int = 0, workers: int = 0, spacings: dict | None = None) -> list[StemCandidate]:
    """Trunks in the detection slice: slice (1), spacing and voxels (2), vertical-surface
    filter (3), Euclidean clusters (4), stem-shaped RANSAC circles per cluster (5).

    The clusters are fitted on ``workers`` processes (0: one per core; see :mod:`..parallel`).
    ``spacings``: the ``slice_spacings`` of the whole cloud when ``xyz`` is a tile of it.
    Raises NoTreesError with the reason when nothing stem-shaped is found.
    """
    cands, stats = detect_stems_with_stats(xyz, hag, cfg, seed, workers, spacings)
    if not cands:
        raise NoTreesError(_no_trees_reason(stats, cfg or StemsConfig()))
    return cands


def detect_stems_with_stats(xyz: np.ndarray, hag: np.ndarray, cfg: StemsConfig | None = None,
                            seed: int = 0, workers: int = 0,
                            spacings: dict | None = None) -> tuple[list[StemCandidate], SliceStats]:
    """As ``detect_stems`` but never raises; also returns what the (breast-height) slice
    looked like. Stems hidden in that slice (a shrub or a neighbour in front of every
    station) are then looked for in the ``upper_slices`` (step 7)."""
    cfg = cfg or StemsConfig()
    if cfg.slice_high_m <= cfg.slice_low_m:
        raise NoTreesError(f"empty detection slice: slice_high_m {cfg.slice_high_m} ≤ slice_low_m {cfg.slice_low_m}")
    uppers = upper_slices(cfg)
    top = max([cfg.slice_high_m] + [hi for _, hi in uppers])
    band = np.flatnonzero((hag >= cfg.slice_low_m) & (hag < top))  # every slice's points, cut once
    if spacings is None:
        spacings = slice_spacings(xyz, hag, cfg)
    found, stats = slice_stems(xyz, hag, cfg, (seed, 0), workers=workers, within=band,
                               spacings=spacings.get(_slice_key(cfg.slice_low_m, cfg.slice_high_m)))
    found = reject_rough(found)  # (a shrub's front must not hide the stem behind it from the uppers)
    for k, (lo, hi) in enumerate(uppers, start=1):
        found += slice_stems(xyz, hag, cfg.model_copy(update={"slice_low_m": lo, "slice_high_m": hi}),
                             (seed, k), known=found, workers=workers, within=band,
                             spacings=spacings.get(_slice_key(lo, hi)))[0]
    return reject_rough(found), stats


def upper_slices(cfg: StemsConfig, step_m: float = 1.0) -> list[tuple[float, float]]:
    """Step 7: slices of the detection slice's thickness every ``step_m`` above it, up to
    ``upper_slices_top_m``."""
    dz = cfg.slice_high_m - cfg.slice_low_m
    lows = np.arange(cfg.slice_low_m + step_m, cfg.upper_slices_top_m - dz + 1e-9, step_m)
    return [(float(lo), float(lo + dz)) for lo in lows]


@dataclass
class _ClusterWork:
    """The inputs of step 5 for every cluster of a slice (inherited by the worker processes)."""
    vox: np.ndarray
    clusters: list[np.ndarray]  # member indices into vox
    cfg: StemsConfig
    spacing: float
    min_points: int
    everything: tuple
    seed: tuple[int, int]
    keys: list[int]  # the clusters' ``spatial_seed``s


def _cluster_stems(w: _ClusterWork, i: int) -> list[StemCandidate]:
    """Step 5 for cluster i, with its own random stream (keyed by where the cluster is, so a
    tile draws the same numbers for it as the whole cloud)."""
    p = w.vox[w.clusters[i]]
    rng = np.random.default_rng([*w.seed, w.keys[i]])
    return stem_circles(p, p[:, 2], w.cfg, w.spacing, w.min_points, rng, w.everything)


def slice_stems(xyz: np.ndarray, hag: np.ndarray, cfg: StemsConfig, seed: tuple[int, int],
                known: list[StemCandidate] | None = None, workers: int = 0,
                within: np.ndarray | None = None,
                spacings: tuple[float, float] | None = None) -> tuple[list[StemCandidate], SliceStats]:
    """Steps 1–5 in the slice ``cfg.slice_low_m``–``slice_high_m``. ``known``: stems found
    already (in a lower slice): their surroundings (radius + 0.5 m, room for a lean) are
    left out, so that only stems hidden lower down are found here. ``seed``: (run seed,
    slice number); every cluster draws from its own stream, so the result does not depend
    on the number of ``workers``. ``within``: sorted indices of a height band holding the slice.
    ``spacings``: the slice's (point, voxel) spacing from ``slice_spacings`` (else measured here)."""
    sel = breast_height_slice(hag, cfg, within)
    if known and len(sel):
        kxy = np.array([[c.x, c.y] for c in known])
        d, j = cKDTree(kxy).query(xyz[sel, :2])
        r = np.array([c.radius_m for c in known])
        sel = sel[d > r[j] + 0.5]
    if len(sel) < 3:
        return [], SliceStats(len(sel), float("nan"), float("nan"), float("nan"), 0, 0, 0)
    pts = np.column_stack([xyz[sel, :2], hag[sel]])  # z = height above ground (slope-free)
    spacing = slice_spacing(pts) if spacings is None else spacings[0]
    voxel, dist, min_points = auto_sizes(spacing, cfg)
    vox, _ = voxel_downsample(pts, voxel)
    everything_tree = Background(cKDTree, vox[:, :2])  # (for step 5: built beside steps 3–4)
    knn = cKDTree(vox).query(vox, k=10, workers=-1) if len(vox) > 10 else None
    spacing_v = slice_spacing(vox, knn_dist=None if knn is None else knn[0]) if spacings is None else spacings[1]
    all_vox = vox
    vert = vertical_surface_mask(vox, nb=None if knn is None else knn[1])
    vox = vox[vert]
    n_cl, labels = euclidean_clusters(vox, dist)
    sizes = np.bincount(labels, minlength=n_cl) if n_cl else np.zeros(0, int)
    stats = SliceStats(len(sel), spacing, voxel, dist, min_points, int(n_cl),
                       int(sizes.max()) if n_cl else 0)
    order = np.argsort(labels, kind="stable")
    starts = np.r_[0, np.cumsum(sizes)]
    clusters = []
    for lab in np.flatnonzero(sizes >= min_points):
        p = vox[order[starts[lab]:starts[lab + 1]]]
        if np.ptp(p[:, :2], axis=0).max() < 0.7 * cfg.min_dbh_cm / 200.0:  # narrower than the smallest stem's radius
            continue
        if np.ptp(p[:, 2]) < 0.5 * (cfg.slice_high_m - cfg.slice_low_m):  # a twig, not a trunk
            continue
        clusters.append(order[starts[lab]:starts[lab + 1]])
    # in the order of where they are: the same stems win the overlaps in a tile as in the whole
    keys = [spatial_seed(float(vox[c, 0].min()), float(vox[c, 1].min())) for c in clusters]
    by_key = np.argsort(keys, kind="stable")
    clusters, keys = [clusters[i] for i in by_key], [keys[i] for i in by_key]
    everything = (all_vox, everything_tree.result())  # (ready before the workers fork)
    state = _ClusterWork(vox, clusters, cfg, max(spacing_v, voxel), min_points, everything, seed, keys)
    found: list[StemCandidate] = []
    h_mid = 0.5 * (cfg.slice_low_m + cfg.slice_high_m)
    for stems in map_items(_cluster_stems, len(clusters), state, workers):
        for c in stems:
            c.h_m = h_mid
            if not any(np.hypot(c.x - q.x, c.y - q.y) < c.radius_m + q.radius_m for q in found):
                found.append(c)
    return found, stats


def reject_rough(cands: list[StemCandidate], factor: float = 2.5, min_count: int = 5) -> list[StemCandidate]:
    """Step 6: bark is as smooth as the scanner's noise; a circle whose residual exceeds
    ``factor`` times the median residual of all candidates (the cloud's own noise level, when
    there are at least ``min_count`` of them) is the front of a shrub or a crown, not a trunk."""
    if len(cands) < min_count:
        return cands
    noise = float(np.median([c.rmse_m for c in cands]))
    return [c for c in cands if c.rmse_m <= factor * noise]


def _no_trees_reason(s: SliceStats, cfg: StemsConfig) -> str:
    lo, hi = cfg.slice_low_m, cfg.slice_high_m
    if s.n_points < 3:
        return f"no points {lo:g}–{hi:g} m above ground (is the ground right, or the cloud a crown-only scan?)"
    return (f"the slice {lo:g}–{hi:g} m above ground has {s.n_points} points in {s.n_clusters} "
            f"clusters but none is stem-shaped: largest cluster {s.largest_cluster} points, "
            f"need ≥ {s.min_points} (point spacing {100 * s.spacing_m:.1f} cm, clustering "
            f"distance {100 * s.cluster_distance_m:.1f} cm, DBH {cfg.min_dbh_cm:g}–{cfg.max_dbh_cm:g} cm)")
