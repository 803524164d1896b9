"""The handheld scanner: a Velodyne VLP-16 (Puck) that moves while it spins.

Scan pattern (sensor frame: x forward, y left, z up): 16 lasers at elevations −15° … +15°, 2°
apart, fired one after the other every 2.304 µs in the order of their ids (elevations −15, 1,
−13, 3, …, −1, 15°); a firing of all 16 repeats every azimuth step (0.2° at 10 Hz: 1800
firings per turn); the head turns clockwise (seen from above) from ``start_azimuth_deg``
(180°: the seam behind the operator). Ring = the laser's rank by elevation (ring 0 = −15°).

Measurement model per beam — the TLS model of :mod:`.tls` (footprint, mixed returns, noise),
from a sensor that moves:

1. every firing has its own pose (the walking trajectory at the firing's time); the rays of an
   azimuth block (``block_deg``, 10°: the sensor moves ≤ 2 mm within it) are cast against the
   stand from the block's middle pose, the ground is cast once per sweep and its hits are then
   refined onto the exact ray of each firing (a few secant steps on the height field), so every
   return lies exactly on the surface its beam meets,
2. beams at depth edges that involve a hard surface are re-cast as ``sub_rays`` rays over the
   3 mrad Gaussian footprint; returns within ``mix_span_m`` merge (energy-weighted range), of
   returns farther apart the strongest group wins (the VLP-16's *strongest return* mode): a
   footprint that partly covers a stem edge returns the stem's range along the beam's centre
   line, so stems look wider the farther they are,
3. Gaussian range noise ``noise_m`` (1.5 cm), the 2 mm range resolution, the range gate
   ``[min_range_m, max_range_m]``,
4. calibrated reflectivity 0–100 (the VLP-16's diffuse scale) from the material reflectance,
   the incidence angle and the footprint share (no range fall-off: the sensor calibrates it).

Points come out in the SENSOR frame at their own firing time (not de-skewed), in firing order.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..errors import StemmapError
from .raycast import GROUND, NONE, Hits, Scene, cast, hit_ground
from .terrain import Terrain
from .tls import REFLECTANCE, edge_beams, footprint_rays, mix_returns

#: elevation of each laser by id (firing order), degrees
ELEVATION_DEG = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], float)
RING_OF_LASER = ((ELEVATION_DEG + 15) / 2).astype(np.intp)
LASER_OF_RING = np.argsort(RING_OF_LASER)
FIRING_DT_S = 2.304e-6  # between two lasers of one firing


class Spinning:
    """What every spinning lidar of the simulator shares: its options validated, the firings
    (columns) per revolution and the revolution's period."""

    def __post_init__(self):
        if not 0.05 <= self.azimuth_step_deg <= 5:
            raise StemmapError("azimuth_step_deg must be within 0.05–5 degrees")
        if not 1 <= self.rate_hz <= 30:
            raise StemmapError("rate_hz must be within 1–30 Hz")
        if self.max_range_m <= self.min_range_m:
            raise StemmapError("max_range_m must exceed min_range_m")
        if self.noise_m < 0 or self.divergence_mrad < 0:
            raise StemmapError("noise_m and divergence_mrad must be >= 0")

    @property
    def n_firings(self) -> int:
        """Firings (columns) per revolution."""
        return int(round(360.0 / self.azimuth_step_deg))

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass
class VLP16(Spinning):
    """Settings of the VLP-16 model; every field has a default and a unit. The scan pattern is
    the sensor's (``pattern``, ``emission_order``): :func:`sweep` casts any sensor that has them
    (:mod:`.lidar`'s Ouster too)."""
    model: ClassVar[str] = "vlp16"
    n_beams: ClassVar[int] = 16
    azimuth_step_deg: float = 0.2    # between firings, degrees (0.2 at 10 Hz = the real sensor)
    rate_hz: float = 10.0            # turns per second
    max_range_m: float = 100.0       # farthest return, m
    min_range_m: float = 0.5         # nearest return, m
    noise_m: float = 0.015           # σ of the range noise, m
    resolution_m: float = 0.002      # range resolution of the packets, m
    divergence_mrad: float = 3.0     # full beam divergence (1/e²), mrad
    sub_rays: int = 8                # rays per footprint for beams at depth edges (1: none)
    mix_span_m: float = 1.0          # echoes closer than this merge (pulse length), m
    min_fraction: float = 0.2        # weakest footprint share that still gives a return
    block_deg: float = 10.0          # azimuth block cast from one pose, degrees
    start_azimuth_deg: float = 180.0  # azimuth of a sweep's first firing (sensor frame), degrees

    def pattern(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sweep: beam directions (n_firings, 16, 3) in the sensor frame and their times (s
        from the sweep's first firing), columns by ring; and the firings' start times."""
        return _vlp16_pattern(self)

    def emission_order(self) -> np.ndarray:
        return emission_order(self.n_firings)


def firing_pattern(sensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sweep of ``sensor``: beam directions (n_firings, n_beams, 3) in the sensor frame and
    their times (s from the sweep's first firing), columns by ring; the firings' start times."""
    return sensor.pattern()


def _vlp16_pattern(sensor: VLP16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = sensor.n_firings
    t_fire = np.arange(n) * (sensor.period_s / n)
    tau = t_fire[:, None] + LASER_OF_RING[None, :] * FIRING_DT_S
    az = np.radians(sensor.start_azimuth_deg) - 2 * np.pi * sensor.rate_hz * tau   # clockwise
    el = np.radians(np.sort(ELEVATION_DEG))[None, :]
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), az.shape)], -1)
    return dirs, tau, t_fire


def emission_order(n_firings: int) -> np.ndarray:
    """Flat (firing, ring) indices in the order the sensor sends them: firing by firing, the
    lasers in id order."""
    return (np.arange(n_firings)[:, None] * 16 + RING_OF_LASER[None, :]).ravel()


@dataclass
class Sweep:
    """One sweep's returns (firing order)."""
    xyz: np.ndarray        # (N,3) float32, sensor frame at the point's own time
    intensity: np.ndarray  # float32, calibrated reflectivity 0–100
    ring: np.ndarray       # uint16
    time: np.ndarray       # float64, s from the sweep's first firing
    range_m: np.ndarray    # float64, the measured range (noise, resolution), m
    firing: np.ndarray     # index of the firing (pose) of each point
    world: np.ndarray      # (N,3) float64, the point in the world frame
    kind: np.ndarray       # raycast kind of the (dominant) surface
    obj: np.ndarray        # its object id
    mixed: np.ndarray      # bool: the footprint merged different surfaces
    n_beams: int


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


class SceneIndex:
    """The stand's object groups with their boxes, for culling per sweep (range, elevation)
    and per azimuth block; the ground separately (cast once per sweep)."""

    def __init__(self, scene: Scene):
        self.terrain = scene.terrain
        self.ground = Scene(scene.terrain, [], [], [])
        # a ground no ray meets (zero-thickness slab): scenes of the stand's objects only
        self.no_ground = Terrain(0.0, 0.0, 0.0, 1.0, np.zeros((2, 2)), np.zeros((2, 2)), 0.0, np.zeros((0, 4)))
        self.groups = list(scene.frusta) + list(scene.cylinders) + list(scene.porous)
        self.family = np.repeat([0, 1, 2], [len(scene.frusta), len(scene.cylinders), len(scene.porous)])
        self.box = np.array([g.box for g in self.groups]).reshape(-1, 6)
        # the objects (kind << 32 | id) of each group, for the footprint pass
        self.by_object: dict[int, list[int]] = {}
        for i, g in enumerate(self.groups):
            for o in np.unique(np.atleast_1d(g.owner)):
                self.by_object.setdefault(int(g.kind) << 32 | int(o), []).append(i)

    def visible(self, o: np.ndarray, el_range: tuple[float, float], t_max: float, margin: float):
        """Groups within ``t_max`` of ``o`` whose elevation span meets ``el_range``, as (index,
        azimuth centre, half width, full circle), conservative for origins within ``margin``."""
        b = self.box
        ox, oy, oz = o
        inside = ((b[:, 0] - margin <= ox) & (ox <= b[:, 1] + margin)
                  & (b[:, 2] - margin <= oy) & (oy <= b[:, 3] + margin))
        dh_min = np.hypot(np.maximum.reduce([b[:, 0] - ox, np.zeros(len(b)), ox - b[:, 1]]),
                          np.maximum.reduce([b[:, 2] - oy, np.zeros(len(b)), oy - b[:, 3]]))
        cx = np.stack([b[:, 0], b[:, 1], b[:, 1], b[:, 0]], 1) - ox
        cy = np.stack([b[:, 2], b[:, 2], b[:, 3], b[:, 3]], 1) - oy
        dh_max = np.hypot(cx, cy).max(axis=1) + margin
        near = np.maximum(dh_min - margin, 0.0)
        dz_hi, dz_lo = b[:, 5] - oz + margin, b[:, 4] - oz - margin
        el_hi = np.where(dz_hi > 0, np.arctan2(dz_hi, near), np.arctan2(dz_hi, dh_max))
        el_lo = np.where(dz_lo < 0, np.arctan2(dz_lo, near), np.arctan2(dz_lo, dh_max))
        keep = (near <= t_max) & (el_hi >= el_range[0]) & (el_lo <= el_range[1])
        idx = np.nonzero(keep)[0]
        ac = np.arctan2((b[idx, 2] + b[idx, 3]) / 2 - oy, (b[idx, 0] + b[idx, 1]) / 2 - ox)
        rel = _wrap(np.arctan2(cy[idx], cx[idx]) - ac[:, None])
        mid = ac + (rel.max(axis=1) + rel.min(axis=1)) / 2
        half = (rel.max(axis=1) - rel.min(axis=1)) / 2 + margin / np.maximum(dh_min[idx], margin)
        return idx, mid, half, inside[idx]

    def scene_for(self, vis, dirs: np.ndarray, objects: np.ndarray | None = None) -> Scene:
        """The stand's groups (of ``visible``) that rays ``dirs`` of one block may meet; only
        those of ``objects`` (kind << 32 | id) when given."""
        if objects is not None:
            sel = np.unique(np.array([i for o in np.unique(objects) for i in self.by_object.get(int(o), ())], np.intp))
        else:
            idx, mid, half, full = vis
            az = np.arctan2(dirs[:, 1], dirs[:, 0])
            a0 = az[len(az) // 2]
            rel = _wrap(az - a0)
            bmid, bhalf = a0 + (rel.max() + rel.min()) / 2, (rel.max() - rel.min()) / 2
            sel = idx[full | (np.abs(_wrap(mid - bmid)) <= half + bhalf + 1e-6)]
        fam = self.family[sel]
        g = self.groups
        return Scene(self.no_ground, [g[i] for i in sel[fam == 0]], [g[i] for i in sel[fam == 1]],
                     [g[i] for i in sel[fam == 2]])


def _refine_ground(terrain: Terrain, p: np.ndarray, d: np.ndarray, t0: np.ndarray, iters: int = 6) -> np.ndarray:
    """Step 1: the ground hit of the ray ``p + t d`` near ``t0`` (secant steps on
    ``z_ray - z_surface``); nan where it does not settle within 1 mm."""
    def f(t):
        q = p + t[:, None] * d
        return q[:, 2] - terrain.z_at(q[:, :2])

    ta, tb = t0, t0 + 0.01
    fa, fb = f(ta), f(tb)
    for _ in range(iters):
        den = fb - fa
        ok = np.abs(den) > 1e-12
        tn = np.where(ok, tb - fb * (tb - ta) / np.where(ok, den, 1.0), tb)
        tn = np.clip(tn, t0 - 0.5, t0 + 0.5)
        ta, fa, tb = tb, fb, tn
        fb = f(tb)
    return np.where(np.abs(fb) < 1e-3, tb, np.nan)


class MovingCaster:
    """Cast rays fired from the poses of one sweep (see step 1)."""

    def __init__(self, index: SceneIndex, p_fire: np.ndarray, block_of_firing: np.ndarray, t_max: float,
                 ground_steps: tuple[float, float] = (0.25, 0.08)):
        self.index, self.p, self.blk, self.t_max = index, p_fire, block_of_firing, t_max
        self.ground_steps = ground_steps  # marching steps of the ground (horizontal, vertical), m
        n_blk = int(block_of_firing.max()) + 1
        first = np.searchsorted(block_of_firing, np.arange(n_blk))
        last = np.searchsorted(block_of_firing, np.arange(n_blk), side="right") - 1
        self.o_blk = p_fire[(first + last) // 2]
        self.o_c = p_fire[len(p_fire) // 2]
        self.margin = float(np.linalg.norm(p_fire - self.o_c, axis=1).max()) + 0.01
        self.vis = None

    def cull(self, el_range: tuple[float, float]) -> None:
        self.vis = self.index.visible(self.o_c, el_range, self.t_max, self.margin)

    def cast(self, dirs: np.ndarray, firing: np.ndarray, rng: np.random.Generator,
             ground_t0: np.ndarray | None = None, objects: np.ndarray | None = None):
        """Range from each ray's own firing position, the hit's kind, object, |cos incidence|,
        the unit direction from the firing position to the hit and the range of the ground
        along the ray (nan: none). ``ground_t0``: a first guess of the latter (footprint rays
        near a beam whose ground range is known), else the ground is cast; ``objects`` (per
        ray, kind << 32 | id, 0 = none): only these objects are cast in a ray's block (the
        footprint rays meet what their beam and its neighbours met)."""
        n = len(dirs)
        p = self.p[firing]
        t = np.full(n, np.inf)
        kind = np.full(n, NONE, np.uint8)
        obj = np.zeros(n, np.int32)
        cosi = np.ones(n, np.float32)
        hit = np.full((n, 3), np.nan)
        t_ground = np.full(n, np.nan)
        ter = self.index.terrain
        if ground_t0 is None:
            # the ground: once from the sweep's middle, then refined onto each ray
            tg = hit_ground(ter, self.o_c, dirs, self.t_max, *self.ground_steps)
            g = np.nonzero(np.isfinite(tg))[0]
            q = self.o_c + tg[g, None] * dirs[g]
            t0 = np.einsum("ij,ij->i", q - p[g], dirs[g])
        else:
            g = np.nonzero(np.isfinite(ground_t0))[0]
            q = None
            t0 = ground_t0[g]
        if len(g):
            tr = _refine_ground(ter, p[g], dirs[g], t0)
            fine = np.isfinite(tr) & (tr > 0)
            if q is None:  # no fallback point: the footprint ray misses the ground near the guess
                g, tr, fine = g[fine], tr[fine], fine[fine]
                q = np.zeros((len(g), 3))
            hit[g] = np.where(fine[:, None], p[g] + np.where(fine, tr, 0.0)[:, None] * dirs[g], q)
            t[g] = np.linalg.norm(hit[g] - p[g], axis=1)
            t_ground[g] = t[g]
            kind[g] = GROUND
            nrm = ter.normal_at(hit[g, :2])
            cosi[g] = np.abs(np.einsum("ij,ij->i", nrm, dirs[g]))
        # the stand: block by block from the block's middle pose
        blk = self.blk[firing]
        order = np.argsort(blk, kind="stable")
        cuts = np.nonzero(np.diff(blk[order]))[0] + 1
        for ii in np.split(order, cuts):
            if not len(ii):
                continue
            sc = self.index.scene_for(self.vis, dirs[ii], None if objects is None else objects[ii])
            if not (sc.frusta or sc.cylinders or sc.porous):
                continue
            o = self.o_blk[blk[ii[0]]]
            h = cast(sc, o, dirs[ii], self.t_max, rng)
            m = np.isfinite(h.t)
            if not m.any():
                continue
            jj = ii[m]
            q = o + h.t[m, None] * dirs[jj]
            r = np.linalg.norm(q - p[jj], axis=1)
            better = r < t[jj]
            jj = jj[better]
            t[jj], hit[jj] = r[better], q[better]
            kind[jj], obj[jj], cosi[jj] = h.kind[m][better], h.obj[m][better], h.cosi[m][better]
        far = ~(t <= self.t_max)
        t[far], kind[far], obj[far] = np.inf, NONE, 0
        u = np.where(far[:, None], dirs, (hit - p) / np.where(far, 1.0, t)[:, None])
        return t, kind, obj, cosi, u, t_ground


def sweep(index: SceneIndex, p_fire: np.ndarray, R_fire: np.ndarray, sensor,
          rng: np.random.Generator) -> Sweep:
    """Scan one sweep fired from the poses ``p_fire`` (n_firings, 3) and ``R_fire`` (n_firings,
    3, 3) (sensor → world, at each firing's time)."""
    r_cast, r_sub, r_noise, r_int = rng.spawn(4)
    dirs_s, tau, _ = firing_pattern(sensor)
    n_az, nb = dirs_s.shape[:2]
    dirs_w = np.einsum("jab,jrb->jra", R_fire, dirs_s).reshape(-1, 3)
    firing = np.repeat(np.arange(n_az), nb)
    per_block = max(1, int(round(sensor.block_deg / sensor.azimuth_step_deg)))
    mc = MovingCaster(index, p_fire, np.arange(n_az) // per_block, sensor.max_range_m)
    el = np.arcsin(np.clip(dirs_w[:, 2], -1, 1))
    pad = sensor.divergence_mrad * 1e-3 * 2
    mc.cull((float(el.min()) - pad, float(el.max()) + pad))

    rng_t, kind, obj, cosi, u, t_ground = mc.cast(dirs_w, firing, r_cast)
    share = np.ones(len(dirs_w))
    mixed = np.zeros(len(dirs_w), bool)

    # step 2: footprints of the beams at depth edges (neighbours along the sweep and across rings)
    k = sensor.sub_rays
    if k > 1 and sensor.divergence_mrad > 0:
        jump = max(0.05, 6 * sensor.noise_m)
        e = edge_beams(Hits(rng_t, kind, obj, cosi), n_az, nb, jump)
        if len(e):
            sigma = sensor.divergence_mrad * 1e-3 / 4  # 1/e² radius = div/2 = 2σ
            sub = footprint_rays(dirs_w[e], k, sigma, r_sub)
            # objects met by each edge beam and its neighbours along the sweep and across rings
            ident = np.where(kind == NONE, 0, kind.astype(np.int64) << 32 | obj.astype(np.int64)).reshape(n_az, nb)
            near = np.stack([ident, np.roll(ident, 1, 0), np.roll(ident, -1, 0),
                             np.pad(ident[:, 1:], ((0, 0), (0, 1))), np.pad(ident[:, :-1], ((0, 0), (1, 0)))], -1)
            near = near.reshape(-1, 5)[e]
            # a footprint ray's block casts the objects met near any edge beam of that block
            ts, ks, os_, cs, _, _ = mc.cast(sub, np.repeat(firing[e], k), r_cast, np.repeat(t_ground[e], k),
                                            np.repeat(near, k, axis=0))
            ts = ts.reshape(-1, k)
            w = (REFLECTANCE[ks] * (0.3 + 0.7 * cs)).reshape(-1, k) / np.maximum(ts, 1.0) ** 2
            rr, sh, mem, mx = mix_returns(ts, w, sensor.mix_span_m, sensor.min_fraction)
            dom = np.argmax(np.where(mem, w, -1.0), axis=1)
            ident = (ks.astype(np.int64) << 32 | os_.astype(np.int64)).reshape(-1, k)
            ref = np.take_along_axis(ident, dom[:, None], axis=1)
            mx &= np.any(mem & (ident != ref), axis=1)
            pick = np.arange(len(e)) * k + dom
            hit = np.isfinite(rr)
            rng_t[e] = rr
            kind[e] = np.where(hit, ks[pick], NONE)
            obj[e] = np.where(hit, os_[pick], 0)
            cosi[e] = cs[pick]
            share[e] = sh
            mixed[e] = mx
            u[e] = dirs_w[e]  # a merged echo lies on the beam's centre line

    # step 3: noise, resolution, range gate
    rm = rng_t + r_noise.normal(0.0, sensor.noise_m, len(rng_t))
    if sensor.resolution_m > 0:
        rm = np.round(rm / sensor.resolution_m) * sensor.resolution_m
    keep = np.isfinite(rng_t) & (rm >= sensor.min_range_m) & (rm <= sensor.max_range_m)
    keep_idx = sensor.emission_order()
    keep_idx = keep_idx[keep[keep_idx]]
    fj = firing[keep_idx]
    v = rm[keep_idx, None] * u[keep_idx]
    xyz = np.einsum("iba,ib->ia", R_fire[fj], v)  # R^T v: into the sensor frame at the firing

    # step 4: calibrated reflectivity
    kk = kind[keep_idx]
    refl = 100 * REFLECTANCE[kk] * (0.3 + 0.7 * cosi[keep_idx]) * share[keep_idx]
    refl = np.clip(np.round(refl * r_int.lognormal(0.0, 0.1, len(kk))), 0, 255)
    ring = (keep_idx % nb).astype(np.uint16)
    return Sweep(xyz.astype(np.float32), refl.astype(np.float32), ring, tau.ravel()[keep_idx], rm[keep_idx], fj,
                 p_fire[fj] + v, kk, obj[keep_idx], mixed[keep_idx], len(dirs_w))


__all__ = ["VLP16", "Sweep", "SceneIndex", "sweep", "firing_pattern", "emission_order", "ELEVATION_DEG",
           "RING_OF_LASER"]
