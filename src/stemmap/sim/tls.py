"""The sensor: a 2D laser scanner (270° field of view) whose scan plane is swayed by a
precession (crank) mechanism, on a pole above the ground.

Scan pattern (sensor frame: levelled, z up): the scan plane's normal
``n(φ) = (sin γ cos φ, sin γ sin φ, cos γ)`` precesses around the vertical as the crank angle
``φ`` turns (``γ = 90° − tilt``); in the plane a beam at angle ``θ`` from the plane's
uppermost direction ``u`` points along ``cos θ u + sin θ (n × u)``, ``|θ| ≤ 135°`` (the 90°
blind sector looks down the pole). With ``tilt = 0`` (default) the plane is vertical and half a
turn in crank steps of one beam step covers the whole dome, zenith included; a tilted plane
(``tilt > 0``) sways on a precession cone, needs a full turn (crank steps of two beam steps,
the halves interleave) and leaves a hole of radius ``tilt`` around the zenith.

Measurement model per beam:

1. the central ray is cast (nearest hit, :mod:`.raycast`),
2. beams next to a depth jump that involves a hard surface (stem, branch, sapling, dead wood)
   are re-cast as ``sub_rays`` rays spread over the Gaussian footprint (its 1/e² radius grows
   with range: ``range * divergence / 2``); their returns within ``mix_span_m`` of each other
   merge into one energy-weighted range, so a beam half on a stem and half on the background
   returns a point between the two (a *mixed pixel*); of returns farther apart the strongest
   group wins; a group with less than ``min_fraction`` of the footprint gives no return,
3. Gaussian range noise ``noise_m``, range gate ``[min_range_m, max_range_m]``,
4. intensity from the material reflectance, incidence angle and range (uint16).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import StemmapError
from .raycast import NONE, SOLID, Hits, Scene, cast

#: reflectance by kind (none, ground, stem, branch, foliage, shrub, sapling, sapling foliage, dead wood)
REFLECTANCE = np.array([0.0, 0.25, 0.45, 0.40, 0.35, 0.35, 0.40, 0.35, 0.50])


@dataclass
class TLSSensor:
    """Scanner settings; every field has a default and a unit."""
    angular_step_deg: float = 0.25   # beam step in the scan plane, degrees
    fov_deg: float = 270.0           # field of view of the 2D scanner, degrees
    tilt_deg: float = 0.0            # scan-plane tilt from the vertical (precession cone), degrees
    line_rate_hz: float = 40.0       # scan lines per second
    max_range_m: float = 30.0        # farthest return, m
    min_range_m: float = 0.3         # nearest return, m
    noise_m: float = 0.01            # σ of the range noise, m
    divergence_mrad: float = 3.0     # full beam divergence (1/e²), mrad
    sub_rays: int = 8                # rays per footprint for beams at depth edges
    mix_span_m: float = 3.0          # returns closer than this merge into one range, m
    min_fraction: float = 0.2        # weakest footprint share that still gives a return
    pole_height_m: float = 1.2       # scanner centre above the local ground, m

    def __post_init__(self):
        if not 0.05 <= self.angular_step_deg <= 5:
            raise StemmapError("angular_step_deg must be within 0.05–5 degrees")
        if self.max_range_m <= self.min_range_m:
            raise StemmapError("max_range_m must exceed min_range_m")
        if self.noise_m < 0 or self.divergence_mrad < 0:
            raise StemmapError("noise_m and divergence_mrad must be >= 0")


@dataclass
class Scan:
    """One station's returns, in the station frame (origin at the scanner, levelled)."""
    xyz: np.ndarray          # (N,3)
    intensity: np.ndarray    # uint16
    gps_time: np.ndarray     # s from the scan start
    range_m: np.ndarray      # measured range
    range_true: np.ndarray   # noise-free range (after footprint mixing)
    kind: np.ndarray         # raycast kind of the (dominant) surface
    obj: np.ndarray          # its object id
    mixed: np.ndarray        # bool: the footprint merged surfaces > 5 cm apart
    n_beams: int


def scan_pattern(sensor: TLSSensor) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Beam directions of one full crank turn (sensor frame): dirs (L*C,3), line, col, time."""
    step = np.radians(sensor.angular_step_deg)
    n_col = int(round(sensor.fov_deg / sensor.angular_step_deg)) + 1
    # a vertical plane (tilt 0) sees the whole dome in half a turn; a tilted one needs a full
    # turn, its two halves interleaved (crank step = twice the beam step)
    turn = np.pi if sensor.tilt_deg == 0 else 2 * np.pi
    n_line = int(round(np.degrees(turn) / (sensor.angular_step_deg * (1 if sensor.tilt_deg == 0 else 2))))
    phi = np.arange(n_line) * (turn / n_line)
    theta = -np.radians(sensor.fov_deg) / 2 + step * np.arange(n_col)
    g = np.radians(90.0 - sensor.tilt_deg)
    n = np.column_stack([np.sin(g) * np.cos(phi), np.sin(g) * np.sin(phi), np.full(n_line, np.cos(g))])
    u = np.array([0.0, 0.0, 1.0]) - np.cos(g) * n
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(n, u)
    dirs = np.cos(theta)[None, :, None] * u[:, None, :] + np.sin(theta)[None, :, None] * v[:, None, :]
    line, col = np.meshgrid(np.arange(n_line), np.arange(n_col), indexing="ij")
    time = line / sensor.line_rate_hz + col / (n_col - 1) * (sensor.fov_deg / 360.0) / sensor.line_rate_hz
    return dirs.reshape(-1, 3), line.ravel(), col.ravel(), time.ravel()


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def edge_beams(h: Hits, n_line: int, n_col: int, jump_m: float) -> np.ndarray:
    """Step 2a: beams beside a depth jump of more than ``jump_m`` where a hard surface is
    involved (neighbours along the line and across lines; the crank turn wraps around)."""
    t = np.where(np.isfinite(h.t), h.t, 1e4).reshape(n_line, n_col)
    solid = SOLID[h.kind].reshape(n_line, n_col)
    cand = np.zeros((n_line, n_col), bool)
    dj = np.abs(np.diff(t, axis=1)) > jump_m
    sj = solid[:, 1:] | solid[:, :-1]
    e = dj & sj
    cand[:, 1:] |= e
    cand[:, :-1] |= e
    di = np.abs(t - np.roll(t, 1, axis=0)) > jump_m
    si = solid | np.roll(solid, 1, axis=0)
    e = di & si
    cand |= e
    cand |= np.roll(e, -1, axis=0)
    return np.nonzero(cand.ravel())[0]


def footprint_rays(d: np.ndarray, k: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Step 2b: ``k`` rays per beam spread over a Gaussian footprint of angular σ ``sigma``."""
    a = np.cross(d, np.array([0.0, 0.0, 1.0]))
    bad = np.linalg.norm(a, axis=1) < 1e-6
    a[bad] = np.cross(d[bad], np.array([1.0, 0.0, 0.0]))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(d, a)
    g = rng.standard_normal((len(d), k, 2)) * sigma
    sub = d[:, None, :] + g[..., :1] * a[:, None, :] + g[..., 1:] * b[:, None, :]
    return (sub / np.linalg.norm(sub, axis=2, keepdims=True)).reshape(-1, 3)


def mix_returns(t: np.ndarray, w: np.ndarray, span: float, min_fraction: float):
    """Step 2c: merge the sub-ray returns of each beam (rows): cluster ranges by gaps >
    ``span``, keep the strongest cluster, return its weighted range, share and member mask."""
    n, k = t.shape
    finite = np.isfinite(t)
    order = np.argsort(np.where(finite, t, np.inf), axis=1)
    ts = np.take_along_axis(t, order, axis=1)
    ws = np.take_along_axis(np.where(finite, w, 0.0), order, axis=1)
    fs = np.take_along_axis(finite, order, axis=1)
    gap = np.zeros((n, k), bool)
    with np.errstate(invalid="ignore"):
        gap[:, 1:] = ~(np.diff(np.where(fs, ts, 1e9), axis=1) <= span)
    label = np.cumsum(gap, axis=1)
    energy = np.stack([np.sum(ws * (label == c), axis=1) for c in range(k)], axis=1)
    best = np.argmax(energy, axis=1)
    member = (label == best[:, None]) & fs
    e = np.take_along_axis(energy, best[:, None], axis=1)[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        rng_ = np.sum(np.where(member, ts * ws, 0.0), axis=1) / e
    share = member.sum(axis=1) / k
    ok = (share >= min_fraction) & (e > 0)
    spread = np.where(member, ts, -np.inf).max(axis=1) - np.where(member, ts, np.inf).min(axis=1)
    # map members back to the unsorted sub-ray order
    mem = np.zeros_like(member)
    np.put_along_axis(mem, order, member, axis=1)
    return np.where(ok, rng_, np.inf), share, mem, ok & (spread > 0.05)


def scan(scene: Scene, origin: np.ndarray, yaw: float, sensor: TLSSensor,
         rng: np.random.Generator) -> Scan:
    """Scan the scene from ``origin`` (world, scanner centre) with the sensor turned by ``yaw``
    (radians); points come out in the station frame."""
    r_cast, r_sub, r_noise, r_int = rng.spawn(4)
    dirs_s, line, col, time = scan_pattern(sensor)
    n_line, n_col = line.max() + 1, col.max() + 1
    R = rot_z(yaw)
    dirs = dirs_s @ R.T
    h = cast(scene, origin, dirs, sensor.max_range_m, r_cast)
    t_true = h.t.copy()
    kind, obj, cosi = h.kind.copy(), h.obj.copy(), h.cosi.copy()
    share = np.ones(len(dirs))
    mixed = np.zeros(len(dirs), bool)

    # step 2: footprints of the beams at depth edges
    k = sensor.sub_rays
    if k > 1 and sensor.divergence_mrad > 0:
        jump = max(0.05, 6 * sensor.noise_m)
        e = edge_beams(h, n_line, n_col, jump)
        if len(e):
            sigma = sensor.divergence_mrad * 1e-3 / 4  # 1/e² radius = div/2 = 2σ
            sub = footprint_rays(dirs[e], k, sigma, r_sub)
            hs = cast(scene, origin, sub, sensor.max_range_m, r_cast)
            ts = hs.t.reshape(-1, k)
            w = (REFLECTANCE[hs.kind] * (0.3 + 0.7 * hs.cosi)).reshape(-1, k) / np.maximum(ts, 1.0) ** 2
            rr, sh, mem, mx = mix_returns(ts, w, sensor.mix_span_m, sensor.min_fraction)
            dom = np.argmax(np.where(mem, w, -1.0), axis=1)
            # mixed: the merged returns come from different surfaces (foliage blur is not)
            ident = (hs.kind.astype(np.int64) << 32 | hs.obj.astype(np.int64)).reshape(-1, k)
            ref = np.take_along_axis(ident, dom[:, None], axis=1)
            mx &= np.any(mem & (ident != ref), axis=1)
            pick = np.arange(len(e)) * k + dom
            t_true[e] = rr
            kind[e] = np.where(np.isfinite(rr), hs.kind[pick], NONE)
            obj[e] = np.where(np.isfinite(rr), hs.obj[pick], 0)
            cosi[e] = hs.cosi[pick]
            share[e] = sh
            mixed[e] = mx

    # step 3: noise and range gate
    rng_m = t_true + r_noise.normal(0.0, sensor.noise_m, len(t_true))
    keep = np.isfinite(t_true) & (rng_m >= sensor.min_range_m) & (rng_m <= sensor.max_range_m)
    xyz = rng_m[keep, None] * dirs_s[keep]

    # step 4: intensity
    rk = rng_m[keep]
    kk = kind[keep]
    inten = REFLECTANCE[kk] * (0.2 + 0.8 * cosi[keep]) * share[keep] * np.minimum(1.0, (3.0 / rk) ** 1.2)
    inten = inten * r_int.lognormal(0.0, 0.08, len(rk))
    inten = np.clip(inten / 0.5 * 60000, 1, 65535).astype(np.uint16)
    return Scan(xyz, inten, time[keep].astype(np.float64), rk, t_true[keep], kk, obj[keep],
                mixed[keep], len(dirs))
