"""Vectorised ray casting against the simulated world; the nearest hit wins (real occlusion).

Surfaces and how a ray meets them:

- ground: the rasterised height field, by marching inside the slab ``|z - plane| <= bound``
  and bisection once the ray passes below the surface,
- stems and sapling stems: stacks of elliptic conical frusta along the leaning axis (closed
  form: a quadratic per frustum); bark furrows are cut into the envelope at the hit,
- branches, stubs and dead wood: finite cylinders (closed form),
- crowns and shrubs: porous spheroids; a ray that crosses one returns at an exponential free
  path ``t_in + Exp(1)/μ`` when that falls inside it (Beer–Lambert foliage).

Culling: rays are sorted by azimuth once per station; every object group (a 2 m stem chunk, a
height band of a tree's branches, a crown) gets the azimuth/elevation bounds of its bounding
box as seen from the station, and only the rays inside are intersected.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .stand import Stand
from .terrain import Terrain

NONE, GROUND, STEM, BRANCH, FOLIAGE, SHRUB, SAPLING, SAPLING_FOLIAGE, DEADWOOD = range(9)
KIND_NAMES = {NONE: "none", GROUND: "ground", STEM: "stem", BRANCH: "branch", FOLIAGE: "foliage",
              SHRUB: "shrub", SAPLING: "sapling", SAPLING_FOLIAGE: "sapling_foliage",
              DEADWOOD: "deadwood"}
#: kinds with a hard surface (their silhouette edges make mixed pixels)
SOLID = np.array([False, False, True, True, False, False, True, False, True])


@dataclass
class Hits:
    """Per-ray nearest hit: range ``t`` (inf = none), object kind and id, |cos incidence|."""
    t: np.ndarray
    kind: np.ndarray
    obj: np.ndarray
    cosi: np.ndarray


@dataclass
class FrustumGroup:
    """Axis segments of one stem chunk: p0 (m,3), u (m,3), length, r0, k (dr/ds), e1s, e2s
    (cross-section axes scaled to a circle), bark depth and pattern of the owner."""
    p0: np.ndarray
    s0: np.ndarray    # axis position of p0 along the stem (for the bark pattern)
    u: np.ndarray
    length: np.ndarray
    r0: np.ndarray
    k: np.ndarray
    e1s: np.ndarray
    e2s: np.ndarray
    box: np.ndarray   # xmin xmax ymin ymax zmin zmax
    kind: int
    owner: int
    bark_m: float
    bark_n: int
    bark_phase: tuple[float, float]


@dataclass
class CylinderGroup:
    a: np.ndarray     # (m,3)
    b: np.ndarray     # (m,3)
    r: np.ndarray     # (m,)
    box: np.ndarray
    kind: int
    owner: np.ndarray  # (m,)


@dataclass
class Porous:
    c: np.ndarray     # (3,)
    rh: float
    rv: float
    mu: float
    box: np.ndarray
    kind: int
    owner: int


@dataclass
class Scene:
    terrain: Terrain
    frusta: list[FrustumGroup]
    cylinders: list[CylinderGroup]
    porous: list[Porous]


# ------------------------------------------------------------------ scene assembly

def _box(pts: np.ndarray, pad) -> np.ndarray:
    pts = pts.reshape(-1, 3)
    pad = np.broadcast_to(np.asarray(pad, float), (len(pts),))
    lo = (pts - pad[:, None]).min(axis=0)
    hi = (pts + pad[:, None]).max(axis=0)
    return np.array([lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]])


def build_scene(stand: Stand, terrain: Terrain, chunk_m: float = 2.0, band_m: float = 1.5) -> Scene:
    """Turn the stand into groups of primitives the caster intersects in one go."""
    frusta, cyls, porous = [], [], []
    for kind, stems in ((STEM, stand.trees), (SAPLING, stand.saplings)):
        for st in stems:
            sq = np.sqrt(st.axis_ratio)
            s, r = st.s, st.r
            edges = np.arange(s[0], s[-1] + chunk_m, chunk_m)
            ci = np.clip(np.searchsorted(edges, s[:-1], side="right") - 1, 0, None)
            phase = tuple(float(v) for v in np.random.default_rng(st.tree_id * 7 + kind).uniform(0, 2 * np.pi, 2))
            n_plates = max(6, int(round(2 * np.pi * st.dbh_cm / 200 / 0.05)))
            for c in np.unique(ci):
                j = np.nonzero(ci == c)[0]
                p0 = st.point(s[j])
                p1 = st.point(s[j + 1])
                ln = s[j + 1] - s[j]
                m = len(j)
                frusta.append(FrustumGroup(
                    p0, s[j], np.tile(st.axis, (m, 1)), ln, r[j], (r[j + 1] - r[j]) / ln,
                    np.tile(st.e1 * sq, (m, 1)), np.tile(st.e2 / sq, (m, 1)),
                    _box(np.vstack([p0, p1]), np.concatenate([r[j], r[j + 1]]) / sq + 0.01),
                    kind, st.tree_id, st.bark_m, n_plates, phase))
            if len(st.branches):
                br = st.branches
                z = np.minimum(br[:, 2], br[:, 5])
                band = np.floor((z - z.min()) / band_m).astype(int)
                for bnd in np.unique(band):
                    g = br[band == bnd]
                    cyls.append(CylinderGroup(g[:, :3], g[:, 3:6], g[:, 6],
                                              _box(np.vstack([g[:, :3], g[:, 3:6]]), np.tile(g[:, 6], 2)),
                                              BRANCH, np.full(len(g), st.tree_id)))
            # the crown: a spheroid from the crown base to the top around the axis
            rv = (st.height_m - st.crown_base_m) / 2
            zc = st.z_ground + st.crown_base_m + rv
            sc = (zc - st.base[2]) / st.axis[2]
            c = st.point(sc)
            porous.append(Porous(c, st.crown_radius_m, rv, st.crown_density,
                                 _box(c, 0) + np.array([-1, 1, -1, 1, -1, 1]) * np.repeat([st.crown_radius_m, st.crown_radius_m, rv], 2),
                                 FOLIAGE if kind == STEM else SAPLING_FOLIAGE, st.tree_id))
    for i, sh in enumerate(stand.shrubs):
        rv = sh.height_m / 2
        c = np.array([sh.x, sh.y, sh.z_ground + rv - 0.05])
        porous.append(Porous(c, sh.radius_m, rv, sh.density,
                             _box(c, 0) + np.array([-1, 1, -1, 1, -1, 1]) * np.repeat([sh.radius_m, sh.radius_m, rv], 2),
                             SHRUB, i + 1))
    dw = stand.deadwood
    for i in range(len(dw)):
        cyls.append(CylinderGroup(dw[i:i + 1, :3], dw[i:i + 1, 3:6], dw[i:i + 1, 6],
                                  _box(np.vstack([dw[i, :3], dw[i, 3:6]]), dw[i, 6]), DEADWOOD, np.array([i + 1])))
    return Scene(terrain, frusta, cyls, porous)


# ------------------------------------------------------------------ culling

class RayIndex:
    """Rays of one station sorted by azimuth, for box queries in azimuth and elevation."""

    def __init__(self, origin: np.ndarray, dirs: np.ndarray):
        self.o = origin
        az = np.arctan2(dirs[:, 1], dirs[:, 0])
        el = np.arcsin(np.clip(dirs[:, 2], -1, 1))
        self.order = np.argsort(az, kind="stable")
        self.az = az[self.order]
        self.el = el[self.order]

    def query(self, box: np.ndarray) -> np.ndarray:
        """Indices of the rays whose direction can meet the axis-aligned ``box``."""
        o = self.o
        xmin, xmax, ymin, ymax, zmin, zmax = box
        cx = np.array([xmin, xmax, xmax, xmin]) - o[0]
        cy = np.array([ymin, ymin, ymax, ymax]) - o[1]
        inside_xy = (xmin <= o[0] <= xmax) and (ymin <= o[1] <= ymax)
        dh_min = 0.0 if inside_xy else np.hypot(max(xmin - o[0], 0, o[0] - xmax), max(ymin - o[1], 0, o[1] - ymax))
        dh_max = np.hypot(cx, cy).max()
        dz_hi, dz_lo = zmax - o[2], zmin - o[2]
        el_hi = np.arctan2(dz_hi, dh_min) if dz_hi > 0 else np.arctan2(dz_hi, dh_max)
        el_lo = np.arctan2(dz_lo, dh_min) if dz_lo < 0 else np.arctan2(dz_lo, dh_max)
        if inside_xy:
            ranges = [(0, len(self.az))]
        else:
            a = np.arctan2(cy, cx)
            ac = np.arctan2((ymin + ymax) / 2 - o[1], (xmin + xmax) / 2 - o[0])
            rel = (a - ac + np.pi) % (2 * np.pi) - np.pi
            lo, hi = ac + rel.min() - 1e-9, ac + rel.max() + 1e-9
            ranges = []
            for l, h in ((lo, hi), (lo + 2 * np.pi, hi + 2 * np.pi), (lo - 2 * np.pi, hi - 2 * np.pi)):
                l, h = max(l, -np.pi), min(h, np.pi)
                if h > l:
                    ranges.append(tuple(np.searchsorted(self.az, [l, h])))
        out = []
        for i0, i1 in ranges:
            e = self.el[i0:i1]
            m = (e >= el_lo - 1e-9) & (e <= el_hi + 1e-9)
            out.append(self.order[i0:i1][m])
        return np.concatenate(out) if out else np.zeros(0, np.intp)


# ------------------------------------------------------------------ intersections

def hit_ground(terrain: Terrain, o: np.ndarray, d: np.ndarray, t_max: float,
               step_h: float = 0.1, step_v: float = 0.04) -> np.ndarray:
    """Ground: march each descending ray through the slab around the plane, then bisect the
    first sign change of ``z_ray - g(xy_ray)``. Returns t (inf where none)."""
    n = len(d)
    t_hit = np.full(n, np.inf)
    tan = terrain.tan_slope
    h0 = o[2] - tan * o[0]
    s = d[:, 2] - tan * d[:, 0]
    A = terrain.bound_m
    idx = np.nonzero(s < -1e-6)[0]
    ta = np.maximum((h0 - A) / -s[idx], 0.0)
    tb = np.minimum((h0 + A) / -s[idx], t_max)
    ok = ta < tb
    idx, ta, tb = idx[ok], ta[ok], tb[ok]
    dh = np.hypot(d[idx, 0], d[idx, 1])
    step = np.minimum(step_h / np.maximum(dh, 1e-6), step_v / np.abs(s[idx]))

    def f(ii, t):
        p = o + t[:, None] * d[ii]
        return p[:, 2] - terrain.z_at(p[:, :2])

    t_prev = ta
    while len(idx):
        t_cur = np.minimum(t_prev + step, tb)
        fc = f(idx, t_cur)
        crossed = fc <= 0
        if crossed.any():
            ii = idx[crossed]
            lo, hi = t_prev[crossed], t_cur[crossed]
            for _ in range(14):
                mid = 0.5 * (lo + hi)
                below = f(ii, mid) <= 0
                hi = np.where(below, mid, hi)
                lo = np.where(below, lo, mid)
            t_hit[ii] = 0.5 * (lo + hi)
        cont = ~crossed & (t_cur < tb)
        idx, t_prev, tb, step = idx[cont], t_cur[cont], tb[cont], step[cont]
    return t_hit


def _entry_root(A, B, C):
    """The root of At²+Bt+C where the quadratic goes from + to − (the ray enters); nan if none."""
    D = B * B - 4 * A * C
    sq = np.sqrt(np.maximum(D, 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(B >= 0, -0.5 * (B + sq), 0.5 * (sq - B))
        t = np.where(B >= 0, q / A, C / q)
    return np.where(D >= 0, t, np.nan)


def hit_frusta(g: FrustumGroup, o: np.ndarray, d: np.ndarray):
    """Stem chunk: elliptic cone frusta; returns (t, cos incidence) per ray (t inf = miss)."""
    w = o - g.p0                              # (m,3)
    a1 = np.einsum("ij,ij->i", w, g.e1s)
    a2 = np.einsum("ij,ij->i", w, g.e2s)
    gm = np.einsum("ij,ij->i", w, g.u)
    b1 = d @ g.e1s.T                          # (n,m)
    b2 = d @ g.e2s.T
    dl = d @ g.u.T
    R0 = g.r0 + g.k * gm
    R1 = g.k * dl
    A = b1 * b1 + b2 * b2 - R1 * R1
    B = 2 * (a1 * b1 + a2 * b2 - R0 * R1)
    C = a1 * a1 + a2 * a2 - R0 * R0
    t = _entry_root(A, B, C)
    z = gm + t * dl
    ok = (t > 1e-3) & (z >= 0) & (z <= g.length) & (R0 + R1 * t >= 0)
    t = np.where(ok, t, np.inf)
    j = np.argmin(t, axis=1)
    rows = np.arange(len(d))
    tb = t[rows, j]
    hit = np.isfinite(tb)
    cosi = np.ones(len(d))
    if hit.any():
        r_, j_ = rows[hit], j[hit]
        tt = tb[hit]
        x1 = a1[j_] + tt * b1[r_, j_]
        x2 = a2[j_] + tt * b2[r_, j_]
        zz = gm[j_] + tt * dl[r_, j_]
        # outward normal ≈ radial in the scaled section, tilted by the taper
        n = (x1[:, None] * g.e1s[j_] + x2[:, None] * g.e2s[j_]) / np.maximum(np.hypot(x1, x2), 1e-9)[:, None]
        n -= g.k[j_][:, None] * g.u[j_]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        c = np.abs(np.einsum("ij,ij->i", n, d[r_]))
        cosi[hit] = c
        if g.bark_m > 0:
            # bark furrows: narrow vertical-ish fissures between plates, depth up to bark_m
            th = np.arctan2(x2, x1)
            zabs = zz + g.s0[j_]
            f = (0.5 + 0.5 * np.sin(g.bark_n * th + g.bark_phase[0]
                                    + 1.5 * np.sin(2 * np.pi * zabs / 0.35 + g.bark_phase[1]))) ** 3
            tb[hit] = tt + g.bark_m * f / np.maximum(c, 0.25)
    return tb, cosi


def hit_cylinders(g: CylinderGroup, o: np.ndarray, d: np.ndarray):
    """Finite cylinders (side surface); returns (t, cos incidence, index of the cylinder)."""
    ax = g.b - g.a
    L = np.linalg.norm(ax, axis=1)
    u = ax / L[:, None]
    m = o - g.a                                # (m,3)
    mu = np.einsum("ij,ij->i", m, u)
    mp = m - mu[:, None] * u
    du = d @ u.T                               # (n,m)
    A = 1 - du * du
    B = 2 * (d @ mp.T)
    C = np.einsum("ij,ij->i", mp, mp) - g.r ** 2
    t = _entry_root(A, B, C)
    z = mu + t * du
    ok = (t > 1e-3) & (z >= 0) & (z <= L)
    t = np.where(ok, t, np.inf)
    j = np.argmin(t, axis=1)
    rows = np.arange(len(d))
    tb = t[rows, j]
    cosi = np.ones(len(d))
    hit = np.isfinite(tb)
    if hit.any():
        jj = j[hit]
        p = o + tb[hit, None] * d[hit] - g.a[jj]
        rad = p - np.einsum("ij,ij->i", p, u[jj])[:, None] * u[jj]
        rad /= np.maximum(np.linalg.norm(rad, axis=1, keepdims=True), 1e-12)
        cosi[hit] = np.abs(np.einsum("ij,ij->i", rad, d[hit]))
    return tb, cosi, j


def hit_porous(v: Porous, o: np.ndarray, d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Porous spheroid: exponential free path from the entry; inf where the ray passes through."""
    sc = np.array([v.rh, v.rh, v.rv])
    op = (o - v.c) / sc
    dp = d / sc
    A = np.einsum("ij,ij->i", dp, dp)
    B = 2 * dp @ op
    C = op @ op - 1
    D = B * B - 4 * A * C
    sq = np.sqrt(np.maximum(D, 0))
    t1 = (-B - sq) / (2 * A)
    t2 = (-B + sq) / (2 * A)
    t_in = np.maximum(t1, 0.0)
    t = t_in + rng.exponential(1.0 / v.mu, len(d))
    return np.where((D > 0) & (t2 > 0) & (t < t2), t, np.inf)


# ------------------------------------------------------------------ the caster

def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray, t_max: float,
         rng: np.random.Generator, block: int = 3_000_000) -> Hits:
    """Nearest hit of every ray from ``origin`` along unit ``dirs`` within ``t_max``."""
    o = np.asarray(origin, float)
    n = len(dirs)
    t = hit_ground(scene.terrain, o, dirs, t_max)
    kind = np.where(np.isfinite(t), GROUND, NONE).astype(np.uint8)
    obj = np.zeros(n, np.int32)
    cosi = np.ones(n, np.float32)
    idx_all = RayIndex(o, dirs)

    def update(ii, tt, cc, kd, ob):
        better = tt < t[ii]
        if better.any():
            jj = ii[better]
            t[jj] = tt[better]
            cosi[jj] = cc[better]
            kind[jj] = kd
            obj[jj] = ob[better] if np.ndim(ob) else ob

    def blocks(ii, m):
        step = max(1, block // max(m, 1))
        for s in range(0, len(ii), step):
            yield ii[s:s + step]

    for g in scene.frusta:
        for ii in blocks(idx_all.query(g.box), len(g.p0)):
            if len(ii):
                tt, cc = hit_frusta(g, o, dirs[ii])
                update(ii, tt, cc, g.kind, g.owner)
    for g in scene.cylinders:
        for ii in blocks(idx_all.query(g.box), len(g.r)):
            if len(ii):
                tt, cc, j = hit_cylinders(g, o, dirs[ii])
                update(ii, tt, cc, g.kind, g.owner[j])
    for v in scene.porous:
        ii = idx_all.query(v.box)
        if len(ii):
            tt = hit_porous(v, o, dirs[ii], rng)
            update(ii, tt, rng.uniform(0.2, 1.0, len(ii)), v.kind, v.owner)
    g_hit = kind == GROUND
    if g_hit.any():
        p = o + t[g_hit, None] * dirs[g_hit]
        nrm = scene.terrain.normal_at(p[:, :2])
        cosi[g_hit] = np.abs(np.einsum("ij,ij->i", nrm, dirs[g_hit]))
    far = t > t_max
    t[far] = np.inf
    kind[far] = NONE
    obj[far] = 0
    return Hits(t, kind, obj, cosi)
