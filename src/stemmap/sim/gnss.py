"""A DGPS receiver under canopy (issue 5, scenario atv-2d): errors, reported covariance, WGS84 fixes.

The error of each fix (east, north) is the sum of

1. a slowly varying bias: an Ornstein–Uhlenbeck process per axis (σ ``bias_m``, correlation time
   ``bias_tau_s``), what the differential correction leaves under the canopy;
2. white noise (σ ``white_m``, scaled by the canopy factor ``0.7 + 0.6 · canopy``);
3. multipath jumps: episodes (Poisson, ``jumps_per_min``) of ``jump_s`` seconds with a constant
   offset of ``jump_m`` metres in a random direction (the receiver keeps reporting a fix);
4. outages (Poisson, ``outages_per_min``, at least one per 3 minutes) of ``outage_s`` seconds: no
   fix at all, or (half of them) messages with status −1 and no position.

The REPORTED covariance (what NavSatFix carries) is plausible — σ from ``sigma_reported_m``, worse
under dense canopy — but knows nothing about the bias or the jumps. Positions are converted from
the projected world (UTM, ``epsg``) to WGS84 latitude/longitude with pyproj.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import StemmapError
from ..io.log2d import Fix


@dataclass
class DGPSModel:
    """Error model of the DGPS (units in the names)."""
    rate_hz: float = 5.0
    bias_m: float = 0.8                           # σ of the slowly varying bias per axis
    bias_tau_s: tuple[float, float] = (60.0, 120.0)  # its correlation time, drawn per run
    white_m: float = 0.3                          # σ of the white noise per axis (open sky ×0.7, dense ×1.3)
    jumps_per_min: float = 2.0                    # multipath episodes per minute
    jump_s: tuple[float, float] = (2.0, 8.0)      # their duration
    jump_m: tuple[float, float] = (2.0, 6.0)      # their offset
    outages_per_min: float = 0.3                  # outages per minute
    outage_s: tuple[float, float] = (10.0, 30.0)  # their duration
    sigma_reported_m: tuple[float, float] = (0.5, 1.5)  # reported σ (horizontal, per axis): open → dense canopy
    altitude_m: float = 150.0                     # ground level above the ellipsoid at the world origin
    antenna_height_m: float = 2.5                 # antenna above the ground

    def __post_init__(self):
        if self.rate_hz <= 0 or self.bias_m < 0 or self.white_m < 0:
            raise StemmapError("DGPS rate_hz must be > 0, bias_m and white_m >= 0")
        for name in ("bias_tau_s", "jump_s", "jump_m", "outage_s", "sigma_reported_m"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise StemmapError(f"DGPS {name} must be a (low, high) pair with 0 <= low <= high")
        if self.jumps_per_min < 0 or self.outages_per_min < 0:
            raise StemmapError("DGPS jumps_per_min and outages_per_min must be >= 0")


@dataclass
class DGPSTrack:
    """The receiver's behaviour at every epoch (truth)."""
    t: np.ndarray              # (n,) s
    error_en: np.ndarray       # (n, 2) fix − truth, m (east, north)
    bias_en: np.ndarray        # (n, 2) the bias part, m
    jump: np.ndarray           # (n,) bool: in a multipath episode
    outage: np.ndarray         # (n,) bool: no position (no message or status −1)
    emitted: np.ndarray        # (n,) bool: a message is sent
    sigma_m: np.ndarray        # (n,) reported σ per horizontal axis, m
    tau_s: float               # correlation time of the bias, s


def _episodes(rng: np.random.Generator, t: np.ndarray, per_min: float, dur: tuple[float, float],
              at_least_every_s: float | None = None) -> list[tuple[float, float]]:
    """Poisson episodes (start, end) over the time span of ``t`` (and at least one per
    ``at_least_every_s`` when the rate is not zero)."""
    span = float(t[-1] - t[0]) if len(t) else 0.0
    n = rng.poisson(per_min * span / 60.0)
    if at_least_every_s and per_min > 0:
        n = max(n, int(span // at_least_every_s))
    starts = np.sort(rng.uniform(t[0], t[0] + span, n)) if n else np.zeros(0)
    return [(float(s), float(s + rng.uniform(*dur))) for s in starts]


def simulate_dgps(rng: np.random.Generator, t: np.ndarray, canopy: np.ndarray, model: DGPSModel) -> DGPSTrack:
    """Steps 1–4 of the module docstring at the epochs ``t`` (s); ``canopy`` (n,) in [0, 1] is the
    canopy density over the antenna (0 open sky, 1 dense)."""
    t = np.asarray(t, float)
    n = len(t)
    canopy = np.clip(np.asarray(canopy, float), 0, 1)
    # step 1: Ornstein–Uhlenbeck bias (exact discretisation)
    tau = float(rng.uniform(*model.bias_tau_s))
    bias = np.zeros((n, 2))
    if n:
        bias[0] = rng.normal(0, model.bias_m, 2)
        dt = np.diff(t)
        phi = np.exp(-dt / max(tau, 1e-6))
        kick = rng.normal(0, 1, (n - 1, 2)) * (model.bias_m * np.sqrt(1 - phi ** 2))[:, None]
        for i in range(1, n):  # a recursion over epochs (1500 for a 5-minute drive)
            bias[i] = phi[i - 1] * bias[i - 1] + kick[i - 1]
    # step 2: white noise, worse under the canopy
    white = rng.normal(0, 1, (n, 2)) * (model.white_m * (0.7 + 0.6 * canopy))[:, None]
    # step 3: multipath jumps
    jump_off = np.zeros((n, 2))
    jump = np.zeros(n, bool)
    for s, e in _episodes(rng, t, model.jumps_per_min, model.jump_s) if n else []:
        m = (t >= s) & (t < e)
        ang, mag = rng.uniform(0, 2 * np.pi), rng.uniform(*model.jump_m)
        jump_off[m] = mag * np.array([np.cos(ang), np.sin(ang)])
        jump |= m
    # step 4: outages (half silent, half status −1)
    outage = np.zeros(n, bool)
    emitted = np.ones(n, bool)
    for s, e in _episodes(rng, t, model.outages_per_min, model.outage_s, 180.0) if n else []:
        m = (t >= s) & (t < e)
        outage |= m
        if rng.random() < 0.5:
            emitted &= ~m
    lo, hi = model.sigma_reported_m
    sigma = lo + (hi - lo) * canopy
    return DGPSTrack(t, bias + white + jump_off, bias, jump, outage, emitted, sigma, tau)


def utm_to_wgs84(epsg: int, easting: np.ndarray, northing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projected (``EPSG:epsg``) → WGS84 latitude, longitude (degrees), with pyproj."""
    from pyproj import Transformer
    tr = Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(np.asarray(easting, float), np.asarray(northing, float))
    return np.asarray(lat), np.asarray(lon)


def wgs84_to_utm(epsg: int, lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 latitude, longitude (degrees) → projected (``EPSG:epsg``) easting, northing."""
    from pyproj import Transformer
    tr = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    e, n = tr.transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.asarray(e), np.asarray(n)


def make_fixes(track: DGPSTrack, true_utm: np.ndarray, alt_m: np.ndarray, epsg: int, rng: np.random.Generator,
               clock_s: float = 0.0, latency_s: float = 0.0) -> list[Fix]:
    """The NavSatFix messages: the true antenna position (UTM, (n, 2)) plus the error, as WGS84;
    status 2 (differential), −1 with no position in a status outage; the reported ENU covariance
    (vertical σ twice the horizontal). Silent outages give no message. Each message is stamped
    ``latency_s`` after its epoch (a receiver stamps a fix when it has computed it: 60–80 ms)."""
    pos = np.asarray(true_utm, float) + track.error_en
    lat, lon = utm_to_wgs84(epsg, pos[:, 0], pos[:, 1])
    alt = np.asarray(alt_m, float) + rng.normal(0, 1, len(pos)) * 2 * track.sigma_m
    fixes = []
    clock_s = clock_s + latency_s
    for i in np.nonzero(track.emitted)[0]:
        s2 = float(track.sigma_m[i]) ** 2
        cov = np.diag([s2, s2, 4 * s2])
        if track.outage[i]:
            fixes.append(Fix(clock_s + float(track.t[i]), float("nan"), float("nan"), float("nan"), -1,
                             np.diag([1e6, 1e6, 1e6])))
        else:
            fixes.append(Fix(clock_s + float(track.t[i]), float(lat[i]), float(lon[i]), float(alt[i]), 2, cov))
    return fixes


__all__ = ["DGPSModel", "DGPSTrack", "simulate_dgps", "make_fixes", "utm_to_wgs84", "wgs84_to_utm"]
