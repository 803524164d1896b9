"""GNSS fusion (issue 5): the SLAM path matched to the DGPS path for the absolute frame.

The tree-landmark SLAM gives a locally accurate path in its own frame (the first pose, unknown
heading relative to north). A DGPS under canopy gives absolute fixes with a slow bias (~1 m,
τ of minutes), white noise (~0.3 m), multipath jumps of a few metres that last seconds (not in
the reported covariance) and outages. One rigid SE(2) transform local → grid is fitted:

1. :func:`utm_crs` — the grid: the UTM zone of the first fix (pyproj's UTM query), or ``--crs``;
2. :func:`fixes_to_grid` — fixes to grid metres (one vectorised pyproj transform) + usability;
3. :func:`align_path` — the local antenna path at the fix times, a heading-free initial guess
   (weighted Kabsch on all fixes), then a jump detector (residuals minus their running median,
   which removes the slow bias, far beyond the reported σ) and IRLS with a Cauchy loss
   (weighted Kabsch per iteration); the transform's covariance from the fit, inflated for the
   residuals' autocorrelation (the bias is not white);
   with ``latency_s=None`` the fixes' latency τ (a receiver stamps a fix 60–80 ms after its
   epoch: 14 cm along the track at 2 m/s) is estimated too (:func:`_latency_step`): the path is
   read at t_fix − τ, and τ refined by Gauss–Newton on the residuals against the antenna's
   velocity, both high-passed (the slow bias would otherwise leak into τ);
4. :class:`GnssFusion` — the same incrementally, for the live map in UTM while driving.

Poses are SE(2), world = R(θ) p + t (``stemmap.geometry.rigid``); grid = (E, N) metres.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Sequence

import numpy as np
from pyproj import CRS, Transformer
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from pyproj.exceptions import CRSError
from scipy.ndimage import median_filter

from ..errors import StemmapError
from ..geometry.rigid import apply, kabsch, se2
from ..io.log2d import Fix
from .timing import correlation_time

RAYLEIGH_MEDIAN = float(np.sqrt(2 * np.log(2)))  # median |z| of a standard 2D normal


# ----------------------------------------------------------------------------- 1. the grid
def parse_crs(text: str | int | CRS) -> CRS:
    """The ``--crs`` override (e.g. ``EPSG:32635``): a projected CRS in metres, else StemmapError."""
    try:
        crs = CRS.from_user_input(text)
    except (CRSError, TypeError, ValueError) as e:
        raise StemmapError(f"--crs {text}: not a known coordinate reference system ({e})") from None
    if not crs.is_projected:
        raise StemmapError(f"--crs {text}: {crs.name} is not a projected CRS; "
                           "give a metric grid such as EPSG:326zz (UTM north) or EPSG:327zz (south)")
    units = {a.unit_name for a in crs.axis_info[:2]}
    if not units <= {"metre", "meter"}:
        raise StemmapError(f"--crs {text}: {crs.name} is in {', '.join(sorted(units))}, not metres")
    return crs


@lru_cache(maxsize=64)
def _utm_code(lat: float, lon: float) -> str:
    infos = query_utm_crs_info(datum_name="WGS 84",
                               area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    cands = [i for i in infos if i.auth_name == "EPSG" and i.code[:3] in ("326", "327")]
    if not cands:
        raise StemmapError(f"no UTM zone covers lat {lat:.5f} lon {lon:.5f} (polar?): "
                           "give a projected CRS with --crs EPSG:…")

    def key(i):  # on a zone or equator boundary: the standard rule (zone = ⌊(lon+180)/6⌋+1, N if lat ≥ 0)
        zone, south = int(i.code[3:]), i.code[:3] == "327"
        cm = -183.0 + 6.0 * zone
        return (south != (lat < 0), abs((lon - cm + 180.0) % 360.0 - 180.0), -zone)
    return "EPSG:" + min(cands, key=key).code


def utm_crs(lat: float, lon: float, crs: str | int | CRS | None = None) -> CRS:
    """Step 1: the grid — the WGS84 UTM zone (north/south) at (lat, lon) degrees, or the override."""
    if crs is not None:
        return parse_crs(crs)
    if not (np.isfinite(lat) and np.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
        raise StemmapError(f"no UTM zone for lat {lat} lon {lon}: not a valid WGS84 position")
    return CRS.from_user_input(_utm_code(float(lat), float(lon)))


@lru_cache(maxsize=16)
def _transformer(srs: str) -> Transformer:
    return Transformer.from_crs("EPSG:4326", srs, always_xy=True)


def _srs(crs: str | int | CRS) -> str:
    crs = CRS.from_user_input(crs)
    code = crs.to_epsg()
    return f"EPSG:{code}" if code else crs.to_wkt()


# ----------------------------------------------------------------------------- 2. fixes to grid
def fixes_to_grid(fixes: Sequence[Fix], crs: str | int | CRS
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step 2: fixes → (E, N, sd_m, usable): grid metres, the reported horizontal σ per axis
    (√((var_e + var_n)/2), m) and a mask of fixes with a fix (status ≥ 0), a valid lat/lon and σ."""
    n = len(fixes)
    lat = np.fromiter((f.lat for f in fixes), float, n)
    lon = np.fromiter((f.lon for f in fixes), float, n)
    status = np.fromiter((f.status for f in fixes), float, n)
    var = np.array([[np.asarray(f.cov_enu, float).reshape(-1)[k] for k in (0, 4)] for f in fixes]
                   ).reshape(n, 2)
    sd = np.sqrt(var.mean(axis=1))
    ok = (status >= 0) & np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180)
    ok &= np.isfinite(sd) & (sd > 0)
    E, N = np.full(n, np.nan), np.full(n, np.nan)
    if ok.any():
        E[ok], N[ok] = _transformer(_srs(crs)).transform(lon[ok], lat[ok])
    ok &= np.isfinite(E) & np.isfinite(N)
    return E, N, sd, ok


# ----------------------------------------------------------------------------- 3. alignment
@dataclass(frozen=True)
class GnssParams:
    """Tunables of the path-to-DGPS alignment, with units."""
    min_fixes: int = 50             # fewer usable fixes than this → no alignment, count
    max_pose_gap_s: float = 1.0     # a fix in a gap of the path longer than this is skipped, s
    min_spread_m: float = 10.0      # RMS distance of the used fixes from their centroid, m
    max_heading_sd_deg: float = 2.0  # a heading less certain than this → no alignment, deg
    jump_sigma: float = 4.0         # |residual − running median| beyond this × σ → a jump
    bias_window_s: float = 30.0     # running median window that follows the slow bias, s
    cauchy_c: float = 2.385         # Cauchy loss scale, × robust σ of the residuals (95 % eff.)
    gross_m: float = 50.0           # fixes this far beyond the path's reach are gross errors, m
    max_iter: int = 30              # IRLS iterations at most
    tol_m: float = 1e-4             # IRLS stops when no point moves more than this, m
    max_latency_s: float = 0.25     # a latency estimated beyond ±this is not believed, s
    max_latency_sd_s: float = 0.05  # … nor one less certain than this (then 0 is used), s
    latency_window_s: float = 20.0  # the high-pass that removes the slow bias before τ is fitted, s

    def __post_init__(self):
        for name in ("max_pose_gap_s", "min_spread_m", "max_heading_sd_deg", "jump_sigma",
                     "bias_window_s", "cauchy_c", "gross_m", "tol_m", "max_latency_s",
                     "max_latency_sd_s", "latency_window_s"):
            if not getattr(self, name) > 0:
                raise StemmapError(f"gnss.{name} must be > 0, got {getattr(self, name)}")
        if self.min_fixes < 3 or self.max_iter < 1:
            raise StemmapError("gnss.min_fixes must be ≥ 3 and gnss.max_iter ≥ 1")


@dataclass
class GnssAlignment:
    """The rigid transform local → grid and how well the fixes support it."""
    crs: str                 # e.g. "EPSG:32635"
    T: np.ndarray            # 3×3, grid = T · local (homogeneous)
    n_used: int              # fixes in the fit (usable, on the path, not jumps)
    n_outliers: int          # fixes flagged as multipath jumps
    rms_m: float             # RMS horizontal residual of the inliers, m
    sd_pos_m: float          # σ of the transform's position (per axis, at the path centroid), m;
                             # the part of the DGPS bias common to the whole drive is not in it
    sd_heading_deg: float    # σ of its rotation, deg
    cov: np.ndarray          # 3×3 covariance of (θ rad, E m, N m) at the path centroid
    centroid_local: np.ndarray  # (2,) the local point the covariance refers to
    t_fix: np.ndarray        # (n_fix,) time of every input fix, s
    residual: np.ndarray     # (n_fix, 2) fix − aligned path, E/N m; NaN where not on the path
    inlier: np.ndarray       # (n_fix,) bool, used in the fit
    outlier: np.ndarray      # (n_fix,) bool, flagged as a jump
    latency_s: float = 0.0   # the fixes' latency used: the path is read at t_fix − latency, s
    latency_estimate_s: float | None = None  # the latency estimated from the data, s (None: not)
    latency_sd_s: float | None = None        # its standard error, s
    latency_note: str = "given"              # "estimated", "given" or why 0 was used

    def latency_summary(self) -> dict:
        """The latency block of summary.json."""
        r = (lambda v: None if v is None else round(float(v), 4))
        return {"used_s": r(self.latency_s), "estimate_s": r(self.latency_estimate_s),
                "sd_s": r(self.latency_sd_s), "source": self.latency_note}

    @property
    def theta(self) -> float:
        """Rotation of the local x axis from grid east, counter-clockwise, rad."""
        return float(np.arctan2(self.T[1, 0], self.T[0, 0]))

    @property
    def origin(self) -> tuple[float, float]:
        """(E0, N0): the grid position of the local origin (the first pose), m."""
        return float(self.T[0, 2]), float(self.T[1, 2])

    @property
    def epsg(self) -> int | None:
        return CRS.from_user_input(self.crs).to_epsg()

    def to_grid(self, xy: np.ndarray) -> np.ndarray:
        """Local (n, 2) → grid (n, 2) E, N metres."""
        return apply(self.T, np.asarray(xy, float).reshape(-1, 2))

    def to_local(self, en: np.ndarray) -> np.ndarray:
        return apply(np.linalg.inv(self.T), np.asarray(en, float).reshape(-1, 2))


def antenna_path(t_pose: np.ndarray, xy_local: np.ndarray, theta_local: np.ndarray | None,
                 lever_arm_m: Sequence[float] | None, t_fix: np.ndarray, max_gap_s: float,
                 tilt: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Step 3a: the antenna's local position at each fix time (the path interpolated, plus the
    lever arm R(θ)·a), and a mask of fixes within the path and not in a gap of it. With a 3D
    lever arm (x ahead, y left, z up) and the poses' ``tilt`` (n, 2: roll, pitch rad, as
    :func:`.tilt.level` takes them) the arm is tilted with the machine first: an antenna 2 m
    above the laser moves 35 cm sideways at 10° of roll."""
    t_pose = np.asarray(t_pose, float)
    xy = np.asarray(xy_local, float).reshape(-1, 2)
    n = len(t_pose)
    on = np.zeros(len(t_fix), bool)
    if n < 2:
        return np.full((len(t_fix), 2), np.nan), on
    i = np.clip(np.searchsorted(t_pose, t_fix, side="right"), 1, n - 1)
    on = (t_fix >= t_pose[0]) & (t_fix <= t_pose[-1]) & (t_pose[i] - t_pose[i - 1] <= max_gap_s)
    p = np.column_stack([np.interp(t_fix, t_pose, xy[:, 0]), np.interp(t_fix, t_pose, xy[:, 1])])
    if lever_arm_m is not None and np.any(lever_arm_m):
        if theta_local is None:
            raise StemmapError("a GNSS lever arm needs the pose headings (theta_local)")
        th = np.interp(t_fix, t_pose, np.unwrap(np.asarray(theta_local, float)))
        a = np.asarray(lever_arm_m, float)
        ax, ay = np.full(len(t_fix), a[0]), np.full(len(t_fix), a[1])
        if len(a) > 2 and tilt is not None:
            tilt = np.asarray(tilt, float)
            r, q = np.interp(t_fix, t_pose, tilt[:, 0]), np.interp(t_fix, t_pose, tilt[:, 1])
            z = a[1] * np.sin(r) + a[2] * np.cos(r)
            ax, ay = a[0] * np.cos(q) + z * np.sin(q), a[1] * np.cos(r) - a[2] * np.sin(r)
        c, s = np.cos(th), np.sin(th)
        p += np.column_stack([c * ax - s * ay, s * ax + c * ay])
    return p, on


def detect_jumps(t: np.ndarray, r: np.ndarray, sd: np.ndarray, params: GnssParams,
                 jump: np.ndarray | None = None) -> np.ndarray:
    """Step 3c: multipath jumps — residuals minus their running median (which follows the slow
    bias and the path drift) far beyond the reported σ (inflated if the receiver is optimistic).

    The running median is taken over the fixes not yet flagged (``jump``), so clusters of
    jumps are peeled off over a few passes; ``t`` must increase.
    """
    keep = np.ones(len(t), bool) if jump is None else ~jump
    if keep.sum() < 3:
        return ~keep
    tk, rk = t[keep], r[keep]
    dt = float(np.median(np.diff(tk)))
    k = int(np.clip(params.bias_window_s / max(dt, 1e-3), 3, len(tk))) | 1
    med = np.column_stack([np.interp(t, tk, median_filter(rk[:, j], size=k, mode="reflect"))
                           for j in (0, 1)])
    z = np.hypot(*(r - med).T) / sd
    scale = max(1.0, float(np.median(z[keep])) / RAYLEIGH_MEDIAN)
    return z > params.jump_sigma * scale


def _irls(p: np.ndarray, q: np.ndarray, w0: np.ndarray, T: np.ndarray, params: GnssParams):
    """Step 3d: IRLS with a Cauchy loss — weighted Kabsch with w = w0 / (1 + (|r|/c)²)."""
    w = w0
    for _ in range(params.max_iter):
        rn = np.hypot(*(q - apply(T, p)).T)
        s = float(np.median(rn[w0 > 0])) / RAYLEIGH_MEDIAN + 1e-9
        w = w0 / (1.0 + (rn / (params.cauchy_c * s)) ** 2)
        T_new = kabsch(p, q, w)
        moved = np.abs(apply(T_new, p) - apply(T, p)).max()
        T = T_new
        if moved < params.tol_m:
            break
    return T, w


def _covariance(p: np.ndarray, r: np.ndarray, w: np.ndarray, t: np.ndarray, T: np.ndarray):
    """Step 3e: cov(θ, E, N) at the weighted centroid = s²·(JᵀWJ)⁻¹, × the residuals'
    correlation time in fixes (the bias is slow, so the fixes are not independent)."""
    c = (w @ p) / w.sum()
    g = (p - c) @ T[:2, :2].T                      # rotated lever from the centroid
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0], J[:, 1, 0] = -g[:, 1], g[:, 0]
    J[:, 0, 1] = J[:, 1, 2] = 1.0
    H = np.einsum("n,nij,nik->jk", w, J, J)
    dof = max(2 * len(p) - 3, 1)
    s2 = float(w @ (r ** 2).sum(axis=1)) / dof
    return s2 * np.linalg.inv(H) * correlation_time(r[np.argsort(t)]), c


def align_path(t_pose: np.ndarray, xy_local: np.ndarray, fixes: Sequence[Fix],
               crs: str | int | CRS | None = None, *, theta_local: np.ndarray | None = None,
               lever_arm_m: Sequence[float] | None = None, params: GnssParams = GnssParams(),
               latency_s: float | None = 0.0, tilt: np.ndarray | None = None
               ) -> tuple[GnssAlignment | None, str]:
    """Steps 1–3: the rigid SE(2) transform local → grid that matches the path to the fixes.

    ``t_pose`` (n,) s increasing, ``xy_local`` (n, 2) m, ``theta_local`` (n,) rad (needed only with
    ``lever_arm_m`` = antenna (forward, left[, up]) m in the vehicle frame; ``tilt`` (n, 2) the
    poses' roll and pitch, rad, for an arm with a height); ``crs`` None = the UTM zone
    of the fixes' median position; ``latency_s``: the fixes are stamped this much after the
    path's clock (None = estimate it, 0 when the data cannot tell). Returns ``(alignment, "")``
    or ``(None, reason)``.
    """
    fixes = list(fixes)
    if not fixes:
        return None, "no GNSS fixes"
    t_fix = np.fromiter((f.t for f in fixes), float, len(fixes))
    if crs is None:                                   # the zone of the fixes' median position
        good = np.array([(f.lat, f.lon) for f in fixes if f.status >= 0], float).reshape(-1, 2)
        good = good[np.isfinite(good).all(axis=1)]
        if not len(good):
            return None, f"no usable GNSS fix among {len(fixes)} (all without a fix)"
        crs = utm_crs(*np.median(good, axis=0))
    else:
        crs = parse_crs(crs)
    E, N, sd, usable = fixes_to_grid(fixes, crs)
    return _solve(t_fix, np.column_stack([E, N]), sd, usable, _srs(crs),
                  t_pose, xy_local, theta_local, lever_arm_m, params, latency_s, tilt)


def _robust_fit(p, qc, s, t, params, T=None, jump=None):
    """Steps 3b–3d on matched points: gross errors, the initial guess, then jumps and the robust
    refit until the jumps settle. Returns ``(T, w, jump, "")`` or ``(None, None, None, reason)``."""
    n = len(p)
    if T is None:
        reach = np.hypot(*(p - np.median(p, axis=0)).T).max() + params.gross_m
        jump = np.hypot(*qc.T) > reach
        if (~jump).sum() < params.min_fixes:
            return None, None, None, (f"{int(jump.sum())} of {n} GNSS fixes are more than {reach:.0f} m "
                                      f"from the others, {params.min_fixes} consistent ones needed")
        T = kabsch(p[~jump], qc[~jump], (1.0 / s ** 2)[~jump])
    w0 = 1.0 / s ** 2
    for _ in range(6):
        jump_new = detect_jumps(t, qc - apply(T, p), s, params, jump)
        if (~jump_new).sum() < params.min_fixes:
            return None, None, None, (f"{int((~jump_new).sum())} of {n} GNSS fixes are not multipath "
                                      f"jumps, {params.min_fixes} needed")
        converged = np.array_equal(jump_new, jump)
        jump = jump_new
        T, w = _irls(p, qc, w0 * ~jump, T, params)
        if converged:
            break
    return T, w, jump, ""


def _running_mean(t: np.ndarray, x: np.ndarray, w: np.ndarray, window_s: float) -> np.ndarray:
    """The w-weighted mean of x (n, k) over ±window_s/2 of each time (t increasing)."""
    cw = np.concatenate([[0.0], np.cumsum(w)])
    cx = np.vstack([np.zeros(x.shape[1]), np.cumsum(w[:, None] * x, axis=0)])
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.searchsorted(t, t + window_s / 2, side="right")
    return (cx[hi] - cx[lo]) / np.maximum(cw[hi] - cw[lo], 1e-12)[:, None]


def _latency_step(r: np.ndarray, g: np.ndarray, w: np.ndarray, t: np.ndarray, params: GnssParams
                  ) -> tuple[float, float]:
    """One Gauss–Newton step of the latency: residuals r (n, 2) ≈ δτ·g with g = −(the antenna's
    grid velocity), both high-passed (minus their running mean over ``latency_window_s``: the
    slow DGPS bias does not follow the speed's turns and changes, τ·v does), weighted by the
    robust fit's weights. Returns (δτ, σ): σ from the scatter of the per-fix scores, inflated
    for their autocorrelation (the bias left after the high-pass is not white)."""
    a = r - _running_mean(t, r, w, params.latency_window_s)
    b = g - _running_mean(t, g, w, params.latency_window_s)
    info = float(w @ (b ** 2).sum(axis=1))
    if not info > 0:
        return 0.0, np.inf
    d = float(w @ (a * b).sum(axis=1)) / info
    z = w * ((a - d * b) * b).sum(axis=1)
    sd = np.sqrt(float(z @ z) * correlation_time(z[w > 0, None])) / info
    return d, sd


def _solve(t_fix, q_all, sd, usable, srs, t_pose, xy_local, theta_local, lever_arm_m, params,
           latency_s=0.0, tilt=None):
    """The fit on fixes already in grid metres (shared by align_path and GnssFusion); with
    ``latency_s`` None the latency is estimated too (module docstring)."""
    n_fix = len(t_fix)
    tau = 0.0 if latency_s is None else float(latency_s)
    path = lambda tt: antenna_path(t_pose, xy_local, theta_local, lever_arm_m, tt, params.max_pose_gap_s, tilt)
    p_all, on = path(t_fix - tau)
    if latency_s is None:  # fixes whose path stays known over every latency tried
        on &= path(t_fix - params.max_latency_s)[1] & path(t_fix + params.max_latency_s)[1]
    use = usable & on
    idx = np.flatnonzero(use)
    idx = idx[np.argsort(t_fix[idx], kind="stable")]
    if len(idx) < params.min_fixes:
        return None, (f"{len(idx)} usable GNSS fixes on the path ({int(usable.sum())} with a fix, "
                      f"{n_fix} in all), {params.min_fixes} needed")
    p, q, s, t = p_all[idx], q_all[idx], sd[idx], t_fix[idx]
    spread = float(np.sqrt(((p - p.mean(axis=0)) ** 2).sum(axis=1).mean()))
    if spread < params.min_spread_m:
        return None, (f"the path under the {len(idx)} GNSS fixes spreads {spread:.1f} m "
                      f"(< {params.min_spread_m} m): too short to fix the heading")
    q0 = np.median(q, axis=0)                         # centre the grid for conditioning
    qc = q - q0
    T, w, jump, why = _robust_fit(p, qc, s, t, params)
    if T is None:
        return None, why
    est, est_sd, note = None, None, "given"
    if latency_s is None:                             # 3f: the latency, Gauss–Newton
        h = 0.1
        T0, w0_, jump0 = T, w, jump
        for _ in range(8):
            v = (path(t - tau + h)[0] - path(t - tau - h)[0]) / (2 * h)
            d, est_sd = _latency_step(qc - apply(T, p), -v @ T[:2, :2].T, w, t, params)
            if not np.isfinite(est_sd):
                break
            tau += d
            if abs(tau) > 2 * params.max_latency_s:
                break
            p = path(t - tau)[0]
            T, w, jump, why = _robust_fit(p, qc, s, t, params, T, jump)
            if T is None or abs(d) < 1e-4:
                break
        est = tau
        if T is None or not np.isfinite(est_sd) or abs(tau) > params.max_latency_s \
                or est_sd > params.max_latency_sd_s:
            if not np.isfinite(est_sd) or est_sd is None:
                note = "0 used: the path does not move enough under the fixes to tell their latency"
                est, est_sd = None, None
            elif abs(tau) > params.max_latency_s:
                note = f"0 used: the estimate {tau:+.3f} s is beyond ±{params.max_latency_s} s"
            else:
                note = f"0 used: the estimate's σ {est_sd:.3f} s > {params.max_latency_sd_s} s"
            tau, T, w, jump = 0.0, T0, w0_, jump0
            p = path(t)[0]
        else:
            note = "estimated"
        p_all = path(t_fix - tau)[0]
    r = qc - apply(T, p)
    cov, c = _covariance(p[~jump], r[~jump], w[~jump], t[~jump], T)
    sd_heading = float(np.degrees(np.sqrt(cov[0, 0])))
    if sd_heading > params.max_heading_sd_deg:
        return None, (f"heading σ {sd_heading:.2f}° > {params.max_heading_sd_deg}° from "
                      f"{len(idx)} GNSS fixes: path too short or fixes too noisy")
    T = se2(0.0, *q0) @ T
    residual = np.full((n_fix, 2), np.nan)
    residual[on & usable] = q_all[on & usable] - apply(T, p_all[on & usable])
    inlier, outlier = np.zeros(n_fix, bool), np.zeros(n_fix, bool)
    inlier[idx[~jump]], outlier[idx[jump]] = True, True
    return GnssAlignment(
        crs=srs, T=T, n_used=int((~jump).sum()), n_outliers=int(jump.sum()),
        rms_m=float(np.sqrt((r[~jump] ** 2).sum(axis=1).mean())),
        sd_pos_m=float(np.sqrt((cov[1, 1] + cov[2, 2]) / 2)), sd_heading_deg=sd_heading,
        cov=cov, centroid_local=c, t_fix=t_fix, residual=residual, inlier=inlier,
        outlier=outlier, latency_s=tau, latency_estimate_s=est,
        latency_sd_s=None if est_sd is None or not np.isfinite(est_sd) else float(est_sd),
        latency_note=note), ""


# ----------------------------------------------------------------------------- 4. real time
@dataclass
class GnssFusion:
    """Step 4: incremental fusion for the live map — feed fixes and poses as they come, ask for
    :meth:`alignment` every few seconds (a full re-solve on all data: a few ms for 5 min)."""
    crs: str | int | CRS | None = None       # None: the UTM zone of the first usable fix
    lever_arm_m: tuple[float, float] | None = None  # antenna (forward, left) in the vehicle, m
    params: GnssParams = field(default_factory=GnssParams)
    reason: str = field(default="no GNSS fixes yet", init=False)  # why alignment() is None
    _fixes: list = field(default_factory=list, init=False, repr=False)
    _q: list = field(default_factory=list, init=False, repr=False)      # (E, N, sd, usable)
    _poses: list = field(default_factory=list, init=False, repr=False)  # (t, x, y, θ)
    _srs: str | None = field(default=None, init=False, repr=False)
    _version: int = field(default=0, init=False, repr=False)            # bumped by new data
    _cached: tuple | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.crs is not None:
            self._srs = _srs(parse_crs(self.crs))

    def add_fix(self, fix: Fix) -> None:
        """A NavSatFix; the grid is chosen at the first usable one and kept (no zone switch)."""
        if self._srs is None and fix.status >= 0 and np.isfinite(fix.lat) and np.isfinite(fix.lon):
            self._srs = _srs(utm_crs(fix.lat, fix.lon))
        self._fixes.append(fix)
        self._version += 1

    def add_pose(self, t: float, x: float, y: float, theta: float) -> None:
        """A SLAM pose (local frame); stamps that do not increase and non-finite poses are dropped."""
        pose = (float(t), float(x), float(y), float(theta))
        if not np.all(np.isfinite(pose)) or (self._poses and pose[0] <= self._poses[-1][0]):
            return
        self._poses.append(pose)
        self._version += 1

    def set_path(self, t: np.ndarray, xy: np.ndarray, theta: np.ndarray) -> None:
        """Replace the whole path (after the map is relaxed at a loop closure)."""
        P = np.column_stack([t, np.asarray(xy, float).reshape(-1, 2), theta])
        P = P[np.isfinite(P).all(axis=1)]
        P = P[np.r_[True, np.diff(P[:, 0]) > 0]] if len(P) else P   # increasing stamps only
        self._poses = [tuple(r) for r in P]
        self._version += 1

    def alignment(self) -> GnssAlignment | None:
        """The current transform local → grid (recomputed only when data came in), or None and
        :attr:`reason` says why."""
        if self._cached is not None and self._cached[0] == self._version:
            return self._cached[1]
        if self._srs is None:
            self.reason = "no usable GNSS fix yet" if self._fixes else "no GNSS fixes yet"
            return None
        new = self._fixes[len(self._q):]                    # only the new fixes are projected
        if new:
            E, N, sd, ok = fixes_to_grid(new, self._srs)
            self._q.extend(zip(E, N, sd, ok))
        q = np.array(self._q, float).reshape(-1, 4)
        P = np.array(self._poses, float).reshape(-1, 4)
        t_fix = np.fromiter((f.t for f in self._fixes), float, len(self._fixes))
        a, self.reason = _solve(t_fix, q[:, :2], q[:, 2], q[:, 3] > 0, self._srs,
                                P[:, 0], P[:, 1:3], P[:, 3], self.lever_arm_m, self.params)
        self._cached = (self._version, a)
        return a
