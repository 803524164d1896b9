"""A SICK-LMS-like 2D laser scanner cast into a world of vertical objects (issue 5, scenario atv-2d).

The sensor (:class:`LaserSensor`): 180° field of view at 0.5° (361 beams), 25 Hz, 40 m, range
noise σ 1 cm, a beam of finite width (10 mrad full divergence, from an exit aperture ``beam_exit_mm``
wide: the footprint at range ρ is exit + ρ · divergence wide) and ~1.5 % dropouts.

The world (:class:`Obstacles`): every object the scan plane can cut is a stack of horizontal
cross-sections — an (elliptic) circle whose centre, radius and height range are given per object:

- ``shape 0`` (stems, saplings, stumps): a leaning, tapering cylinder; at height ``h`` above
  its ground the centre is ``c_ref + lean · (h − h_ref)`` and the radius ``r_ref − taper · (h − h_ref)``;
- ``shape 1`` (shrub parts, boulder parts): a dome, radius ``r_ref · sqrt(1 − (h / top)²)``;
- each section an ellipse of axis ratio ``q`` (same area as the circle), ``porosity`` the chance a
  sub-ray passes through (shrubs).

One scan (:func:`cast_scan`), step by step:

1. the sub-rays: ``sub_rays`` directions spread over the beam's divergence around every beam, in
   the laser's (tilted) plane, rotated into the world by the laser's attitude; their origins spread
   likewise across the exit aperture (perpendicular to the beam, in the scan plane), the leftmost
   origin with the leftmost direction, so the footprint widens linearly from the exit width;
2. culling: objects within range (KD-tree on their centres), their bearing in the scan plane and
   angular half-width give the interval of beams that can touch them (pairs beam × object);
3. the cut: the height at which a sub-ray meets an object (the plane rises or falls with range
   when the vehicle rolls or pitches), the cross-section there, the ray–ellipse intersection;
4. the ground: each beam marched over the height field (1 m steps, linear interpolation of the
   crossing) — a beam pitched down, or a slope ahead, hits the ground;
5. the echo: per beam the nearest group of sub-ray returns with at least ``min_sub_hits`` members
   (so a trunk is seen over a wider angle than it covers: trunks look wider by about the
   footprint), averaged over the returns within ``mix_span_m`` of it (mixed pixels at trunk edges
   where the background is close), plus noise, in whole millimetres, dropouts and the range
   limit (``inf``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..errors import StemmapError

# object kinds (per beam truth)
NONE, TRUNK, SAPLING, SHRUB, STUMP, BOULDER, GROUND = 0, 1, 2, 3, 4, 5, 6
KIND_NAMES = {NONE: "none", TRUNK: "trunk", SAPLING: "sapling", SHRUB: "shrub", STUMP: "stump",
              BOULDER: "boulder", GROUND: "ground"}


@dataclass
class LaserSensor:
    """A SICK LMS1xx/5xx-like 2D scanner (units in the names)."""
    fov_deg: float = 180.0             # field of view, centred on the laser's x axis
    resolution_deg: float = 0.5        # beam step
    rate_hz: float = 25.0              # scans per second
    max_range_m: float = 40.0          # no return beyond (inf)
    min_range_m: float = 0.05
    noise_m: float = 0.01              # range noise σ
    beam_width_mrad: float = 10.0      # full divergence of the footprint, mrad
    beam_exit_mm: float = 0.0          # width of the beam where it leaves the window (0: a point origin), mm
    sub_rays: int = 7                  # rays across the footprint (1: an ideal thin beam)
    min_sub_hits: int = 2              # sub-rays an echo needs (energy threshold)
    mix_span_m: float = 1.0            # returns this close behind the first one mix into it (mixed pixels)
    dropout: float = 0.015             # chance of a beam giving no return

    def __post_init__(self):
        if not 1 <= self.fov_deg <= 360 or self.resolution_deg <= 0:
            raise StemmapError("fov_deg must be within 1–360 and resolution_deg > 0")
        if self.max_range_m <= self.min_range_m or self.noise_m < 0 or self.beam_width_mrad < 0 or self.beam_exit_mm < 0:
            raise StemmapError("max_range_m must exceed min_range_m; noise_m, beam_width_mrad and beam_exit_mm must be >= 0")
        if self.sub_rays < 1 or not 1 <= self.min_sub_hits <= self.sub_rays:
            raise StemmapError("sub_rays must be >= 1 and min_sub_hits within 1..sub_rays")
        if not 0 <= self.dropout < 1 or self.rate_hz <= 0:
            raise StemmapError("dropout must be within [0, 1) and rate_hz > 0")

    @property
    def n_beams(self) -> int:
        return int(round(self.fov_deg / self.resolution_deg)) + 1

    @property
    def angle_min(self) -> float:
        return -np.radians(self.fov_deg) / 2

    @property
    def angle_increment(self) -> float:
        return float(np.radians(self.resolution_deg))

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.n_beams)

    def sub_offsets(self) -> np.ndarray:
        """Angular offsets of the sub-rays across the footprint, rad."""
        w = self.beam_width_mrad * 1e-3
        if self.sub_rays == 1 or w == 0:
            return np.zeros(1)
        return (np.arange(self.sub_rays) + 0.5) / self.sub_rays * w - w / 2

    def sub_origins(self) -> np.ndarray:
        """Lateral offsets of the sub-rays' origins across the exit aperture (left positive;
        the i-th goes with the i-th of :meth:`sub_offsets`), m."""
        e = self.beam_exit_mm * 1e-3
        if self.sub_rays == 1 or e == 0:
            return np.zeros(1)
        return (np.arange(self.sub_rays) + 0.5) / self.sub_rays * e - e / 2


@dataclass
class Obstacles:
    """Vertical objects as stacks of horizontal (elliptic) cross-sections (see the module docstring)."""
    x: np.ndarray              # centre at h_ref, world m
    y: np.ndarray
    z_ground: np.ndarray       # ground under the object, m
    h_ref: np.ndarray          # reference height above the ground (stems: 1.3 m), m
    r_ref: np.ndarray          # radius at h_ref (shape 0) or the dome's base radius (shape 1), m
    top: np.ndarray            # the object ends at this height above its ground, m
    taper: np.ndarray          # radius decrease per m of height (shape 0)
    lean_x: np.ndarray         # centre shift per m of height
    lean_y: np.ndarray
    shape: np.ndarray          # 0 tapered cylinder, 1 dome
    q: np.ndarray              # axis ratio of the section (b/a), 0 < q <= 1
    orient: np.ndarray         # direction of the major axis, rad
    porosity: np.ndarray       # chance a sub-ray passes through
    kind: np.ndarray           # TRUNK, SAPLING, ...
    obj: np.ndarray            # id of the object within its kind (tree_id, distractor id)
    _tree: cKDTree | None = field(default=None, repr=False)
    _r_bound: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.x)

    @classmethod
    def concat(cls, parts: list["Obstacles"]) -> "Obstacles":
        names = [f for f in cls.__dataclass_fields__ if not f.startswith("_")]
        return cls(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})

    @classmethod
    def make(cls, n: int, **cols) -> "Obstacles":
        """``n`` objects; columns not given take neutral defaults."""
        defaults = dict(z_ground=0.0, h_ref=0.0, taper=0.0, lean_x=0.0, lean_y=0.0, shape=0, q=1.0, orient=0.0,
                        porosity=0.0, kind=TRUNK, obj=0)
        dtypes = dict(shape=np.int8, kind=np.int8, obj=np.int64)
        out = {}
        for name in [f for f in cls.__dataclass_fields__ if not f.startswith("_")]:
            v = cols.get(name, defaults.get(name))
            if v is None and n == 0:
                v = 0.0
            if v is None:
                raise StemmapError(f"Obstacles.make: column {name} missing")
            out[name] = np.broadcast_to(np.asarray(v, dtypes.get(name, float)), (n,)).copy()
        return cls(**out)

    @property
    def r_bound(self) -> np.ndarray:
        """A radius bounding every section (incl. the lean over the height), m."""
        if self._r_bound is None:
            self._r_bound = self._bound()
        return self._r_bound

    def _bound(self) -> np.ndarray:
        r_low = np.where(self.shape == 0, self.r_ref + self.taper * self.h_ref, self.r_ref)
        # the plane cuts objects below ~12 m (a 10° tilt at 40 m reaches 8 m)
        lean = np.hypot(self.lean_x, self.lean_y) * np.maximum(self.h_ref, np.minimum(self.top, 12.0) - self.h_ref)
        return r_low / np.sqrt(self.q) + lean

    def kdtree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(np.column_stack([self.x, self.y]))
        return self._tree


@dataclass
class LaserReturn:
    """One simulated scan: what the sensor reports and, per beam, what it hit (truth)."""
    ranges: np.ndarray         # (n,) float32, m; inf = no return
    kind: np.ndarray           # (n,) int8 kind of the nearest sub-ray hit (NONE, TRUNK, …, GROUND)
    obj: np.ndarray            # (n,) int64 id of that object (-1: none / ground)
    range_true: np.ndarray     # (n,) float32 noise-free range of the central sub-ray, m (inf: nothing)
    mixed: np.ndarray          # (n,) bool: the echo averaged returns of different objects


def sub_ray_directions(sensor: LaserSensor) -> np.ndarray:
    """Step 1: sub-ray unit directions (n_beams, K, 3) in the laser frame (x ahead, y left)."""
    a = sensor.angles()[:, None] + sensor.sub_offsets()[None, :]
    return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=-1)


def _beam_intervals(obst: Obstacles, idx: np.ndarray, origin: np.ndarray, R: np.ndarray, sensor: LaserSensor,
                    dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step 2: the beams [i0, i1] that can touch each candidate object: its bearing in the scan
    plane (exact for a tilted plane: the plane point above/below the object's centre) ± its
    angular half-width and the beam's; returns i0, i1, the bearing and the half-width (rad)."""
    v = np.column_stack([obst.x[idx] - origin[0], obst.y[idx] - origin[1]])
    loc = v @ np.linalg.inv(R[:2, :2]).T  # in-plane direction (cos θ, sin θ) ∝ R₂⁻¹ · (dx, dy)
    bearing = np.arctan2(loc[:, 1], loc[:, 0])
    half = np.arcsin(np.clip(obst.r_bound[idx] / np.maximum(dist, 1e-6), 0, 1)) + np.radians(0.05)
    reach = half + sensor.beam_width_mrad * 1e-3 / 2 + sensor.beam_exit_mm * 1e-3 / 2 / np.maximum(dist, 1e-3)
    i0 = np.ceil((bearing - reach - sensor.angle_min) / sensor.angle_increment).astype(np.int64)
    i1 = np.floor((bearing + reach - sensor.angle_min) / sensor.angle_increment).astype(np.int64)
    return np.clip(i0, 0, sensor.n_beams), np.clip(i1, -1, sensor.n_beams - 1), bearing, half


def _cut_objects(obst: Obstacles, origin: np.ndarray, R: np.ndarray, D: np.ndarray, sensor: LaserSensor,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Steps 2–3: nearest object hit per sub-ray: ranges (n·K,) and the hit object's index (−1)."""
    n, K = D.shape[:2]
    rng_sub = np.full(n * K, np.inf)
    who = np.full(n * K, -1, np.int64)
    if len(obst) == 0:
        return rng_sub, who
    idx = np.asarray(obst.kdtree().query_ball_point(origin[:2], sensor.max_range_m + 1.5), np.int64)
    if len(idx) == 0:
        return rng_sub, who
    dist = np.hypot(obst.x[idx] - origin[0], obst.y[idx] - origin[1])
    i0, i1, bearing, half = _beam_intervals(obst, idx, origin, R, sensor, dist)
    cnt = np.maximum(i1 - i0 + 1, 0)
    keep = cnt > 0
    idx, i0, cnt, dist, bearing, half = idx[keep], i0[keep], cnt[keep], dist[keep], bearing[keep], half[keep]
    if len(idx) == 0:
        return rng_sub, who
    # pairs (beam, object), then × the sub-rays that pass within the object's half-width
    j = np.repeat(np.arange(len(idx)), cnt)
    start = np.repeat(np.cumsum(cnt) - cnt, cnt)
    beam = i0[j] + np.arange(len(j)) - start
    off = sensor.sub_offsets()
    ang = (sensor.angle_min + sensor.angle_increment * beam)[:, None] + off[None, :]
    lat = np.broadcast_to(sensor.sub_origins(), ang.shape)
    near = np.abs(ang - bearing[j][:, None]) <= half[j][:, None] + np.abs(lat) / np.maximum(dist[j], 1e-3)[:, None]
    sub = (beam[:, None] * K + np.arange(K)[None, :])[near]
    start = np.broadcast_to(origin, (len(sub), 3))
    if np.any(lat):  # each sub-ray leaves the aperture beside the laser's centre
        a = ang[near]
        perp = np.column_stack([-np.sin(a), np.cos(a), np.zeros_like(a)]) @ R.T
        start = origin[None, :] + lat[near][:, None] * perp
    j = np.broadcast_to(j[:, None], near.shape)[near]
    o, dist = idx[j], dist[j]
    d = D.reshape(-1, 3)[sub]
    hn = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    dhx, dhy, tan_e = d[:, 0] / hn, d[:, 1] / hn, d[:, 2] / hn
    # step 3: the height above the object's ground where the sub-ray meets it
    u0 = np.maximum(dist - obst.r_ref[o], 0.0)
    h = start[:, 2] + u0 * tan_e - obst.z_ground[o]
    top, href = obst.top[o], obst.h_ref[o]
    ok = (h >= 0) & (h <= top)
    r = np.where(obst.shape[o] == 0, obst.r_ref[o] - obst.taper[o] * (h - href),
                 obst.r_ref[o] * np.sqrt(np.clip(1 - (h / np.maximum(top, 1e-6)) ** 2, 0, None)))
    ok &= r > 1e-3
    r = np.maximum(r, 1e-3)
    cx = obst.x[o] + obst.lean_x[o] * (h - href)
    cy = obst.y[o] + obst.lean_y[o] * (h - href)
    # ray–ellipse intersection in the section's frame scaled to the unit circle
    sq = np.sqrt(obst.q[o])
    a, b = r / sq, r * sq
    cw, sw = np.cos(obst.orient[o]), np.sin(obst.orient[o])
    px, py = start[:, 0] - cx, start[:, 1] - cy
    pu, pv = (cw * px + sw * py) / a, (-sw * px + cw * py) / b
    du, dv = (cw * dhx + sw * dhy) / a, (-sw * dhx + cw * dhy) / b
    A = du * du + dv * dv
    B = 2 * (pu * du + pv * dv)
    C = pu * pu + pv * pv - 1
    disc = B * B - 4 * A * C
    ok &= (disc >= 0) & (C > 0)
    u = (-B - np.sqrt(np.clip(disc, 0, None))) / (2 * A)
    ok &= u > 0
    por = obst.porosity[o]
    if np.any(por > 0):
        ok &= rng.random(len(o)) >= por
    s = u / hn  # range along the tilted 3D ray
    ok &= s <= sensor.max_range_m + sensor.mix_span_m
    sub, s, o = sub[ok], s[ok], o[ok]
    if len(s):
        order = np.lexsort((s, sub))
        sub, s, o = sub[order], s[order], o[order]
        first = np.r_[True, sub[1:] != sub[:-1]]
        rng_sub[sub[first]] = s[first]
        who[sub[first]] = o[first]
    return rng_sub, who


def ground_ranges(ground, origin: np.ndarray, Dc: np.ndarray, max_range: float, step_m: float = 1.0) -> np.ndarray:
    """Step 4: range along each beam (n, 3 world directions) to the ground height field
    (``ground.z_at(xy)``), marched in ``step_m`` horizontal steps (inf: no hit within range)."""
    n = len(Dc)
    out = np.full(n, np.inf)
    if ground is None:
        return out
    hn = np.maximum(np.hypot(Dc[:, 0], Dc[:, 1]), 1e-9)
    tan_e = Dc[:, 2] / hn
    u = np.arange(0.0, max_range + step_m, step_m)
    X = origin[0] + u[None, :] * (Dc[:, 0] / hn)[:, None]
    Y = origin[1] + u[None, :] * (Dc[:, 1] / hn)[:, None]
    hgt = origin[2] + u[None, :] * tan_e[:, None] - ground.z_at(np.stack([X, Y], axis=-1))
    below = hgt < 0
    hit = below.any(axis=1) & ~below[:, 0]
    k = np.argmax(below, axis=1)
    rows = np.nonzero(hit)[0]
    k = k[rows]
    h0, h1 = hgt[rows, k - 1], hgt[rows, k]
    uc = u[k - 1] + h0 / (h0 - h1) * step_m
    out[rows] = uc / hn[rows]
    return out


def _echo(sub_r: np.ndarray, K: int, sensor: LaserSensor) -> tuple[np.ndarray, np.ndarray]:
    """Step 5: per beam the first group of ≥ min_sub_hits sub-ray returns, averaged over the
    returns within mix_span_m of its nearest one; returns (range, first sub-ray column)."""
    S = np.sort(sub_r.reshape(-1, K), axis=1)
    n = len(S)
    out = np.full(n, np.inf)
    col = np.full(n, -1)
    todo = np.ones(n, bool)
    for j in range(K - sensor.min_sub_hits + 1):
        near = S <= S[:, j:j + 1] + sensor.mix_span_m
        near[:, :j] = False
        cnt = near.sum(axis=1)
        take = todo & np.isfinite(S[:, j]) & (cnt >= sensor.min_sub_hits)
        if take.any():
            out[take] = np.where(near[take], S[take], 0).sum(axis=1) / cnt[take]
            col[take] = j
            todo &= ~take
    return out, col


def cast_scan(obst: Obstacles, ground, origin, R, sensor: LaserSensor, rng: np.random.Generator,
              dirs: np.ndarray | None = None) -> LaserReturn:
    """One scan from the laser at ``origin`` (3,) with attitude ``R`` (3×3, laser → world): see
    the module docstring, steps 1–5. ``ground``: anything with ``z_at(xy)`` (None: no ground).
    ``dirs``: the cached :func:`sub_ray_directions` (speed)."""
    origin = np.asarray(origin, float)
    R = np.asarray(R, float)
    local = sub_ray_directions(sensor) if dirs is None else dirs
    n, K = local.shape[:2]
    D = local @ R.T                                                # step 1
    sub_r, who = _cut_objects(obst, origin, R, D, sensor, rng)        # steps 2–3
    mid = K // 2
    Dc = D[:, mid] if K % 2 else (D[:, mid - 1] + D[:, mid]) / 2
    g = ground_ranges(ground, origin, Dc / np.linalg.norm(Dc, axis=1, keepdims=True), sensor.max_range_m + 2)
    g_sub = np.repeat(g, K)                                        # step 4
    from_ground = g_sub < sub_r
    sub_r = np.where(from_ground, g_sub, sub_r)
    who = np.where(from_ground, -2, who)
    rng_echo, _ = _echo(sub_r, K, sensor)                          # step 5
    W = who.reshape(n, K)
    Sr = sub_r.reshape(n, K)
    first = np.argmin(Sr, axis=1)
    w0 = W[np.arange(n), first]
    has = np.isfinite(Sr[np.arange(n), first])
    kind = np.where(~has, NONE, np.where(w0 == -2, GROUND, obst.kind[np.maximum(w0, 0)] if len(obst) else NONE))
    obj = np.where(has & (w0 >= 0), obst.obj[np.maximum(w0, 0)] if len(obst) else -1, -1)
    near = Sr <= rng_echo[:, None] + sensor.mix_span_m
    mixed = np.isfinite(rng_echo) & (np.where(near, W, W[np.arange(n), first][:, None]) != w0[:, None]).any(axis=1)
    ranges = np.round(rng_echo + rng.normal(0, sensor.noise_m, n), 3)  # the sensor reports whole mm
    ranges[(ranges > sensor.max_range_m) | (ranges < sensor.min_range_m)] = np.inf
    ranges[rng.random(n) < sensor.dropout] = np.inf
    return LaserReturn(ranges.astype(np.float32), kind.astype(np.int8), obj.astype(np.int64),
                       Sr[:, mid].astype(np.float32), mixed)


__all__ = ["LaserSensor", "Obstacles", "LaserReturn", "cast_scan", "ground_ranges", "sub_ray_directions", "KIND_NAMES",
           "NONE", "TRUNK", "SAPLING", "SHRUB", "STUMP", "BOULDER", "GROUND"]
