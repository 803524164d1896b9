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
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..config import StemsConfig
from ..errors import NoTreesError
from ..geometry.circle import fit_ransac, fit_robust, residuals

MIN_ARC_DEG = 60.0  # a trunk seen from one side still shows ≥ 60° of its circumference
SUB_SLICES = 3  # vertical continuity: the circle must be found in most of these sub-slices
MAX_REL_RMSE = 0.2  # a fit residual beyond 20 % of the radius is a blob, not a trunk
MAX_INSIDE_FRACTION = 0.15  # points well inside the circle, relative to the inliers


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


def breast_height_slice(hag: np.ndarray, cfg: StemsConfig) -> np.ndarray:
    """Step 1: indices of the points in the detection slice above the local ground."""
    return np.flatnonzero((hag >= cfg.slice_low_m) & (hag < cfg.slice_high_m))


def slice_spacing(xyz: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Step 2: median nearest-neighbour distance of (a sample of) the slice points, m."""
    n = len(xyz)
    if n < 2:
        return float("nan")
    idx = np.random.default_rng(seed).choice(n, sample, replace=False) if n > sample else slice(None)
    d, _ = cKDTree(xyz).query(xyz[idx], k=2)
    return float(np.median(d[:, 1]))


def voxel_downsample(xyz: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: one point per occupied voxel (the first one); returns (points, counts)."""
    ijk = np.floor((xyz - xyz.min(axis=0)) / voxel).astype(np.int64)
    span = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    return xyz[first], counts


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


def vertical_surface_mask(xyz: np.ndarray, k: int = 10, max_nz: float = 0.5) -> np.ndarray:
    """Step 3: points whose local surface (PCA of k neighbours) is near-vertical.

    The normal is the eigenvector of the smallest eigenvalue of the neighbourhood covariance;
    on a trunk it is horizontal (|n_z| small). Points with too few neighbours are kept (the
    later circle checks judge them).
    """
    n = len(xyz)
    if n <= k:
        return np.ones(n, bool)
    _, nb = cKDTree(xyz).query(xyz, k=k)
    p = xyz[nb] - xyz[nb].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", p, p) / k
    _, vec = np.linalg.eigh(cov)
    nz = np.abs(vec[:, 2, 0])
    return nz <= max_nz


def euclidean_clusters(xyz: np.ndarray, distance: float) -> tuple[int, np.ndarray]:
    """Step 4: connected components of the graph of point pairs closer than ``distance``."""
    n = len(xyz)
    if n == 0:
        return 0, np.zeros(0, np.int64)
    pairs = cKDTree(xyz).query_pairs(distance, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)


def _sub_slice_circles(pts: np.ndarray, z_edges: np.ndarray, r_lo: float, r_hi: float,
                       k: float) -> list:
    """Robust circle per sub-slice of ``pts`` (None where it fails the shape checks)."""
    out = []
    for z0, z1 in zip(z_edges[:-1], z_edges[1:]):
        p = pts[(pts[:, 2] >= z0) & (pts[:, 2] < z1), :2]
        if len(p) < 6:
            out.append(None)
            continue
        c, inl = fit_robust(p, k=k)
        ok = (r_lo <= c.r <= r_hi and c.n >= 5 and c.rmse <= MAX_REL_RMSE * c.r
              and c.arc_deg >= 0.75 * MIN_ARC_DEG)
        out.append(c if ok else None)
    return out


def stem_circles(pts: np.ndarray, hag: np.ndarray, cfg: StemsConfig, spacing: float,
                 min_points: int, rng: np.random.Generator, max_stems: int = 8) -> list[StemCandidate]:
    """Step 5: stem-shaped circles of one cluster, extracted one after another by RANSAC."""
    r_lo = 0.7 * cfg.min_dbh_cm / 200.0  # 30 % slack: the slice is rough; measure decides
    r_hi = 1.2 * cfg.max_dbh_cm / 200.0
    band = float(np.clip(1.5 * spacing, 0.015, 0.04))  # RANSAC inlier band, m
    lean_slack = 0.5 * (cfg.slice_high_m - cfg.slice_low_m) * np.tan(np.radians(10.0))
    edges = np.linspace(cfg.slice_low_m, cfg.slice_high_m, SUB_SLICES + 1)
    h_pts = np.column_stack([pts[:, :2], hag])
    left = np.ones(len(pts), bool)
    found: list[StemCandidate] = []
    misses = 0
    while left.sum() >= min_points and len(found) < max_stems and misses < 3:
        idx = np.flatnonzero(left)
        c0, inl0 = fit_ransac(pts[idx, :2], band, r_lo, r_hi, iterations=300, rng=rng)
        if c0 is None or inl0.sum() < min_points:
            break
        # points near the RANSAC circle, with room for a leaning stem across the slice
        e = np.abs(residuals(pts[idx, :2], c0.cx, c0.cy, c0.r))
        near = idx[e <= 2 * band + lean_slack]
        left[idx[inl0]] = False
        subs = _sub_slice_circles(h_pts[near], edges, r_lo, r_hi, k=2.5)
        good = [c for c in subs if c is not None]
        if len(good) < max(2, SUB_SLICES - 1):
            misses += 1
            continue
        radii = np.array([c.r for c in good])
        if radii.max() - radii.min() > 0.25 * np.median(radii) + 0.01:
            misses += 1
            continue
        cx = float(np.median([c.cx for c in good]))
        cy = float(np.median([c.cy for c in good]))
        r = float(np.median(radii))
        n_inl = int(sum(c.n for c in good))
        rmse = float(np.sqrt(np.mean([c.rmse ** 2 for c in good])))
        # empty inside: points of the cluster well within the circle (per sub-slice centre)
        inside = 0
        for c, (z0, z1) in zip(subs, zip(edges[:-1], edges[1:])):
            if c is None:
                continue
            m = (h_pts[:, 2] >= z0) & (h_pts[:, 2] < z1)
            d = np.hypot(pts[m, 0] - c.cx, pts[m, 1] - c.cy)
            inside += int((d < c.r - max(3 * c.rmse, 0.3 * c.r)).sum())
        if n_inl < min_points or inside > MAX_INSIDE_FRACTION * n_inl:
            misses += 1
            continue
        arc = max(c.arc_deg for c in good)
        if arc < MIN_ARC_DEG:
            misses += 1
            continue
        found.append(StemCandidate(cx, cy, r, n_inl, rmse, float(arc), spacing,
                                   [c.r if c is not None else float("nan") for c in subs]))
        # the whole trunk ring is used up, not only the RANSAC inliers
        d_all = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)
        left &= d_all > r + 2 * band + lean_slack
        misses = 0
    return found


def detect_stems(xyz: np.ndarray, hag: np.ndarray, cfg: StemsConfig | None = None,
                 seed: int = 0) -> list[StemCandidate]:
    """Trunks in the detection slice: slice (1), spacing and voxels (2), vertical-surface
    filter (3), Euclidean clusters (4), stem-shaped RANSAC circles per cluster (5).

    Raises NoTreesError with the reason when nothing stem-shaped is found.
    """
    cands, stats = detect_stems_with_stats(xyz, hag, cfg, seed)
    if not cands:
        raise NoTreesError(_no_trees_reason(stats, cfg or StemsConfig()))
    return cands


def detect_stems_with_stats(xyz: np.ndarray, hag: np.ndarray, cfg: StemsConfig | None = None,
                            seed: int = 0) -> tuple[list[StemCandidate], SliceStats]:
    """As ``detect_stems`` but never raises; also returns what the slice looked like."""
    cfg = cfg or StemsConfig()
    if cfg.slice_high_m <= cfg.slice_low_m:
        raise NoTreesError(f"empty detection slice: slice_high_m {cfg.slice_high_m} ≤ slice_low_m {cfg.slice_low_m}")
    sel = breast_height_slice(hag, cfg)
    if len(sel) < 3:
        return [], SliceStats(len(sel), float("nan"), float("nan"), float("nan"), 0, 0, 0)
    pts = np.column_stack([xyz[sel, :2], hag[sel]])  # z = height above ground (slope-free)
    spacing = slice_spacing(pts)
    voxel, dist, min_points = auto_sizes(spacing, cfg)
    vox, _ = voxel_downsample(pts, voxel)
    spacing_v = slice_spacing(vox)
    vert = vertical_surface_mask(vox)
    vox = vox[vert]
    n_cl, labels = euclidean_clusters(vox, dist)
    sizes = np.bincount(labels, minlength=n_cl) if n_cl else np.zeros(0, int)
    stats = SliceStats(len(sel), spacing, voxel, dist, min_points, int(n_cl),
                       int(sizes.max()) if n_cl else 0)
    rng = np.random.default_rng(seed)
    order = np.argsort(labels, kind="stable")
    starts = np.r_[0, np.cumsum(sizes)]
    found: list[StemCandidate] = []
    for lab in np.flatnonzero(sizes >= min_points):
        members = order[starts[lab]:starts[lab + 1]]
        p = vox[members]
        ext = np.ptp(p[:, :2], axis=0).max()
        if ext < 0.7 * cfg.min_dbh_cm / 200.0:  # narrower than the smallest stem's radius
            continue
        found += stem_circles(np.column_stack([p[:, :2], p[:, 2]]), p[:, 2], cfg,
                              max(spacing_v, voxel), min_points, rng)
    return found, stats


def _no_trees_reason(s: SliceStats, cfg: StemsConfig) -> str:
    lo, hi = cfg.slice_low_m, cfg.slice_high_m
    if s.n_points < 3:
        return f"no points {lo:g}–{hi:g} m above ground (is the ground right, or the cloud a crown-only scan?)"
    return (f"the slice {lo:g}–{hi:g} m above ground has {s.n_points} points in {s.n_clusters} "
            f"clusters but none is stem-shaped: largest cluster {s.largest_cluster} points, "
            f"need ≥ {s.min_points} (point spacing {100 * s.spacing_m:.1f} cm, clustering "
            f"distance {100 * s.cluster_distance_m:.1f} cm, DBH {cfg.min_dbh_cm:g}–{cfg.max_dbh_cm:g} cm)")
