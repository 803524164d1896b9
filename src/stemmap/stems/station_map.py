"""Timber-centre map of one TLS station (registration step 1, "trunks per station").

The station's points in a band of heights above its own ground are projected on the x–y
plane and binned on the (log R, θ) plane around the scanner. In log R a trunk spans about the
same number of bins at any range, and weighting each return by R undoes the 1/R fall of the
number of returns a vertical surface gives inside a band of fixed height. A trunk concentrates
the returns of an azimuth column in a narrow range interval (it occludes what lies behind),
over a contiguous run of θ bins; undergrowth and foliage spread the returns of a column over
many range bins. The filter keeps the concentrated bins, the surviving bins are grouped into
trunk patches (connected across θ), and a least-squares circle through each patch's points
gives a stem centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..config import Config
from ..geometry.circle import fit_algebraic, fit_robust

BAND_M = (0.5, 3.0)  # heights above ground of the trunk band, m
MIN_RANGE_M = 0.6  # returns nearer than this (pole, operator) are ignored, m


@dataclass
class StemMap:
    """Stem centres of one station (or of several merged), in that station's frame."""
    centres: np.ndarray  # (K, 2) m
    radii: np.ndarray  # (K,) m
    support: np.ndarray  # (K,) points (circle-fit inliers)
    rmse: np.ndarray  # (K,) circle-fit RMS residual, m

    def __len__(self) -> int:
        return len(self.centres)

    def transformed(self, T2: np.ndarray) -> "StemMap":
        """The map under a 3x3 planar rigid transform."""
        c = self.centres @ T2[:2, :2].T + T2[:2, 2]
        return StemMap(c, self.radii.copy(), self.support.copy(), self.rmse.copy())

    @staticmethod
    def empty() -> "StemMap":
        return StemMap(np.zeros((0, 2)), np.zeros(0), np.zeros(0, int), np.zeros(0))


@dataclass
class PolarGrid:
    """The (log R, θ) histogram of the band's returns."""
    weight: np.ndarray  # (n_r, n_theta) sum of R over the returns of each bin
    count: np.ndarray  # (n_r, n_theta) returns per bin
    ir: np.ndarray  # (N,) range bin of each point
    it: np.ndarray  # (N,) azimuth bin of each point
    r0: float  # range of the lower edge of bin 0, m
    log_bin: float  # bin width in ln R
    theta_bin: float  # bin width in θ, radians

    def bin_range(self) -> np.ndarray:
        """Range at the centre of every range bin, m."""
        return self.r0 * np.exp((np.arange(self.weight.shape[0]) + 0.5) * self.log_bin)


def trunk_band(hag: np.ndarray, low: float = BAND_M[0], high: float = BAND_M[1]) -> np.ndarray:
    """Step 1a: points between ``low`` and ``high`` metres above the station's ground."""
    return (hag >= low) & (hag <= high)


def polar_histogram(xy: np.ndarray, cfg: Config) -> PolarGrid:
    """Step 1b: R-weighted point-density histogram on the (log R, θ) plane."""
    R = np.hypot(xy[:, 0], xy[:, 1])
    lb = cfg.stems.polar_log_bin
    tb = np.radians(1.0 / cfg.stems.polar_bins_per_deg)
    n_t = int(round(2 * np.pi / tb))
    tb = 2 * np.pi / n_t
    ir = np.floor(np.log(np.maximum(R, 1e-9) / MIN_RANGE_M) / lb).astype(np.int64)
    it = (np.floor((np.arctan2(xy[:, 1], xy[:, 0]) + np.pi) / tb).astype(np.int64)) % n_t
    n_r = int(ir.max()) + 1 if len(ir) else 1
    ok = ir >= 0
    flat = ir[ok] * n_t + it[ok]
    weight = np.bincount(flat, weights=R[ok], minlength=n_r * n_t).reshape(n_r, n_t)
    count = np.bincount(flat, minlength=n_r * n_t).reshape(n_r, n_t)
    return PolarGrid(weight, count, ir, it, MIN_RANGE_M, lb, tb)


def suppress_diffuse_density(grid: PolarGrid, window_m: float = 0.3, concentration: float = 0.4,
                             coverage: float = 0.15) -> np.ndarray:
    """Step 1c: the filter that lowers density persisting along R at a fixed θ.

    For every bin, the R-weighted mass within ±``window_m``/2 along the range (a trunk's
    surface at one azimuth, allowing for lean and taper) is compared with the whole column's
    mass: a trunk column holds most of its returns there (``concentration``), a diffuse column
    (undergrowth, foliage) spreads them. Bins must also hold a fair share (``coverage``) of the
    mass of a fully covered column (a high quantile of the column masses), so that a few stray
    returns in an empty direction do not count. Returns the boolean mask of trunk bins.
    """
    W = grid.weight
    n_r, _ = W.shape
    col = W.sum(axis=0)
    occupied = col[col > 0]
    if occupied.size == 0:
        return np.zeros_like(W, bool)
    full = np.quantile(occupied, 0.9)
    # half window in bins at every range: window_m / 2 / R / log_bin (at least one bin)
    hw = np.maximum(1, np.round(window_m / 2 / grid.bin_range() / grid.log_bin)).astype(np.int64)
    cs = np.vstack([np.zeros((1, W.shape[1])), np.cumsum(W, axis=0)])
    rows = np.arange(n_r)
    hi = np.minimum(rows + hw + 1, n_r)
    lo = np.maximum(rows - hw, 0)
    mass = cs[hi] - cs[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(col > 0, mass / col, 0.0)
    return (grid.count > 0) & (frac >= concentration) & (mass >= coverage * full)


def trunk_patches(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """Step 1d: connected components of trunk bins across θ (8-connected, θ wraps round)."""
    lab, n = ndimage.label(mask, structure=np.ones((3, 3), int))
    if n == 0:
        return lab, 0
    # join components that touch across θ = ±π
    parent = np.arange(n + 1)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    first, last = lab[:, 0], lab[:, -1]
    for dr in (-1, 0, 1):
        a = first
        b = np.roll(last, dr)
        if dr == 1:
            b[0] = 0
        elif dr == -1:
            b[-1] = 0
        for p, q in set(zip(a[(a > 0) & (b > 0)].tolist(), b[(a > 0) & (b > 0)].tolist())):
            rp, rq = find(p), find(q)
            if rp != rq:
                parent[max(rp, rq)] = min(rp, rq)
    roots = np.array([find(i) for i in range(n + 1)])
    uniq, new = np.unique(roots, return_inverse=True)
    return new.reshape(-1)[lab], len(uniq) - 1


def estimate_lean(xy: np.ndarray, h: np.ndarray, max_lean: float = 0.2) -> np.ndarray:
    """Horizontal drift of a trunk's centre per metre of height: the algebraic (Kåsa) circle
    fit with centre linear in height, x² + y² + (D0 + D1 h) x + (E0 + E1 h) y + F(h) = 0, which
    stays linear least squares. Returns (0, 0) when the drift is implausible (> ``max_lean``)."""
    m = xy.mean(axis=0)
    p = xy - m
    hc = h - h.mean()
    A = np.column_stack([p[:, 0], p[:, 0] * hc, p[:, 1], p[:, 1] * hc, np.ones(len(p)), hc, hc ** 2])
    b = -(p ** 2).sum(axis=1)
    if len(p) < 20 or np.ptp(h) < 0.5:
        return np.zeros(2)
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    lean = -0.5 * np.array([coef[1], coef[3]])
    return lean if np.all(np.isfinite(lean)) and np.hypot(*lean) <= max_lean else np.zeros(2)


def fit_trunk_circles(xy: np.ndarray, labels: np.ndarray, n_labels: int, cfg: Config,
                      h: np.ndarray | None = None, h_ref: float = 1.3, min_points: int = 20,
                      max_fit_points: int = 1000, rng: np.random.Generator | None = None) -> StemMap:
    """Step 1e: a least-squares circle through the points of every trunk patch.

    With heights ``h`` the patch's points are first shifted by the trunk's lean (see
    ``estimate_lean``) to the reference height ``h_ref``, so that the centre is that of the
    section at ``h_ref`` whichever part of the trunk the station sees.

    Patches are rejected for an implausible radius (``stems.min_dbh_cm``/``max_dbh_cm``), too few
    points, a centre not behind the visible surface, an arc too flat to show its curvature
    (sagitta below three RMS residuals) or a silhouette wider than the circle allows.
    """
    rng = rng or np.random.default_rng(cfg.seed)
    r_min, r_max = cfg.stems.min_dbh_cm / 200.0, cfg.stems.max_dbh_cm / 200.0
    sel = labels > 0
    idx = np.flatnonzero(sel)
    order = np.argsort(labels[idx], kind="stable")
    idx = idx[order]
    bounds = np.searchsorted(labels[idx], np.arange(1, n_labels + 2))
    out = []
    for k in range(n_labels):
        pts_i = idx[bounds[k]:bounds[k + 1]]
        if len(pts_i) < min_points:
            continue
        if len(pts_i) > max_fit_points:
            pts_i = rng.choice(pts_i, max_fit_points, replace=False)
        p = xy[pts_i]
        if h is not None:
            p = p - estimate_lean(p, h[pts_i])[None, :] * (h[pts_i] - h_ref)[:, None]
        quick = fit_algebraic(p)  # cheap screening before the robust geometric fit
        if not (np.isfinite(quick.r) and r_min / 2 <= quick.r <= 2 * r_max):
            continue
        try:
            c, inl = fit_robust(p)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if not (np.isfinite(c.r) and r_min <= c.r <= r_max) or c.n < min_points:
            continue
        q = p[inl]
        d_c = np.hypot(c.cx, c.cy)
        rq = np.hypot(q[:, 0], q[:, 1])
        if d_c <= c.r or d_c < np.median(rq):  # centre must lie behind the visible surface
            continue
        sagitta = c.r * (1 - np.cos(np.radians(min(c.arc_deg, 180.0)) / 2))
        if sagitta < 3 * c.rmse:
            continue
        ang = np.arctan2(q[:, 1], q[:, 0]) - np.arctan2(c.cy, c.cx)
        ang = (ang + np.pi) % (2 * np.pi) - np.pi
        width = np.ptp(ang)
        if width > 1.3 * 2 * np.arcsin(min(c.r / d_c, 1.0)) + 2 * np.radians(1.0 / cfg.stems.polar_bins_per_deg):
            continue
        out.append((c.cx, c.cy, c.r, c.n, c.rmse))
    if not out:
        return StemMap.empty()
    a = np.array(out)
    return reject_rough_fits(merge_duplicates(StemMap(a[:, :2], a[:, 2], a[:, 3].astype(int), a[:, 4])))


def reject_rough_fits(sm: StemMap, k: float = 2.5, max_rel: float = 0.25) -> StemMap:
    """Circle fits much rougher than the station's typical trunk fit (its range noise and bark,
    estimated as the median RMS over the stems) are branches, shrubs or mixed pixels, as are
    fits whose RMS residual exceeds ``max_rel`` of the radius."""
    if len(sm) == 0:
        return sm
    typical = float(np.median(sm.rmse))
    keep = (sm.rmse <= k * max(typical, 1e-3)) & (sm.rmse <= max_rel * sm.radii)
    return StemMap(sm.centres[keep], sm.radii[keep], sm.support[keep], sm.rmse[keep])


def merge_duplicates(sm: StemMap) -> StemMap:
    """Patches of one trunk (split by an occluding twig) give centres closer than a radius:
    keep the best-supported one."""
    if len(sm) < 2:
        return sm
    keep = np.ones(len(sm), bool)
    for i in np.argsort(-sm.support):
        if not keep[i]:
            continue
        d = np.hypot(*(sm.centres - sm.centres[i]).T)
        dup = (d < np.maximum(sm.radii, sm.radii[i])) & keep
        dup[i] = False
        keep[dup] = False
    return StemMap(sm.centres[keep], sm.radii[keep], sm.support[keep], sm.rmse[keep])


def station_map(xyz: np.ndarray, hag: np.ndarray, cfg: Config | None = None,
                band: tuple[float, float] = BAND_M) -> StemMap:
    """The station's timber-centre map (steps 1a–1e).

    ``xyz`` are the station's points in its own levelled frame with the scanner at the origin,
    ``hag`` their heights above the station's ground model.
    """
    cfg = cfg or Config()
    m = trunk_band(hag, *band)
    xy, h = xyz[m, :2], hag[m]
    near = np.hypot(xy[:, 0], xy[:, 1]) >= MIN_RANGE_M
    xy, h = xy[near], h[near]
    if len(xy) < 20:
        return StemMap.empty()
    grid = polar_histogram(xy, cfg)
    trunk_bins = suppress_diffuse_density(grid)
    lab, n = trunk_patches(trunk_bins)
    point_lab = np.where(grid.ir >= 0, lab[np.clip(grid.ir, 0, None), grid.it], 0)
    return fit_trunk_circles(xy, point_lab, n, cfg, h=h)
