"""Simulated stand: trees from a real field tally (or a synthetic stand), saplings, shrubs,
dead wood.

Each tree (world frame, x up the slope, metres):

- a straight stem axis from the ground, leaning 0–5° (on a slope, half the trees lean downhill),
- a taper curve ``r(s) = r_bh * ((L - s)/(L - s_bh))**p * swell(s)/swell(s_bh)`` along the
  axis length ``s`` (``p`` 0.6–0.8, between a paraboloid and a cone; a butt swell below
  breast height), so that the diameter at 1.3 m above the local (smooth) ground is exactly the
  tally's DBH; the stem is the piecewise-linear stack of frusta through these radii,
- an elliptic cross-section, axis ratio ``q`` 0.9–1.0, random orientation, same area as the
  circle of the DBH (the tally DBH is the area-equivalent diameter; over bark: the bark
  furrows, 2–5 mm deep, are cut *into* this envelope by the ray caster),
- living branches (whorls of short cylinders) above the crown base, dead stubs below it,
- a porous spheroidal crown from the crown base (crown ratio 0.3–0.6) to the top.

The tree's ``x, y`` is the axis at 1.3 m above the local ground; it equals the tally's
position. Heights missing in the tally are filled from a Näslund height–diameter curve
``h = 1.3 + d² / (a + b d)²`` fitted to the plot's measured trees.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, StemmapError
from .terrain import Terrain

TALLY = Path("/work/shared/data/field_plots_pinus.csv")
BREAST_HEIGHT = 1.3
PLOT_RADIUS = 20.0


@dataclass
class Stem:
    """A tree or a sapling: the stem geometry and the truth figures."""
    tree_id: int
    kind: str                 # "tree" or "sapling"
    x: float                  # axis at breast height (world)
    y: float
    z_ground: float           # smooth ground at (x, y)
    dbh_cm: float
    height_m: float           # top above z_ground
    crown_base_m: float       # crown base above z_ground
    crown_radius_m: float
    crown_density: float      # foliage extinction coefficient, 1/m
    lean_deg: float
    axis: np.ndarray          # unit axis direction
    base: np.ndarray          # axis point at s = 0 (on the smooth ground)
    e1: np.ndarray            # major axis of the cross-section (⟂ axis)
    e2: np.ndarray
    axis_ratio: float         # q = b / a
    bark_m: float             # depth of the bark furrows
    s: np.ndarray             # breakpoints along the axis (m, from the base; first < 0)
    r: np.ndarray             # mean radius at the breakpoints (m)
    s_bh: float
    field_tree: int | None = None
    in_plot: bool = True
    height_measured: bool = True
    branches: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # ax ay az bx by bz r
    stubs: int = 0            # how many of ``branches`` are dead stubs (the first rows)
    taper_p: float = 0.7      # taper exponent p of r(s) (kept when the stem grows, see stem_taper)
    swell: float = 0.2        # butt swell amplitude of r(s)
    swell_m: float = 0.4      # butt swell decay length along the axis, m

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def point(self, s) -> np.ndarray:
        return self.base + np.multiply.outer(s, self.axis)

    def volume_m3(self) -> float:
        """Stem volume over bark from the ground (s = 0) to the top: exact frustum sum."""
        s, r = self.s, self.r
        keep = s >= 0
        r0 = np.interp(0.0, s, r)
        s = np.concatenate([[0.0], s[keep]])
        r = np.concatenate([[r0], r[keep]])
        h = np.diff(s)
        return float(np.sum(np.pi / 3 * h * (r[:-1] ** 2 + r[:-1] * r[1:] + r[1:] ** 2)))


@dataclass
class Shrub:
    """A porous spheroid of foliage (undergrowth)."""
    x: float
    y: float
    z_ground: float
    height_m: float
    radius_m: float
    density: float            # extinction coefficient, 1/m
    near_tree: int | None = None


@dataclass
class Stand:
    trees: list[Stem]
    saplings: list[Stem]
    shrubs: list[Shrub]
    deadwood: np.ndarray      # (n, 7) cylinders ax ay az bx by bz r lying on the ground
    plot: int | None          # tally plot id (None: synthetic)
    radius_m: float           # plot radius (the tally's plot)


# ---------------------------------------------------------------- the tally and heights

def read_tally(path: str | Path = TALLY) -> dict[int, list[dict]]:
    """Field tally rows by plot: plot, tree, x_m, y_m, dbh_cm, height_m (None when empty)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "field tally not found")
    plots: dict[int, list[dict]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            rec = {"tree": int(row["tree"]), "x": float(row["x_m"]), "y": float(row["y_m"]),
                   "dbh_cm": float(row["dbh_cm"]),
                   "height_m": float(row["height_m"]) if row.get("height_m") not in ("", None) else None}
            plots.setdefault(int(row["plot"]), []).append(rec)
    return plots


def fit_height_curve(dbh_cm: np.ndarray, height_m: np.ndarray) -> tuple[float, float, float]:
    """Näslund curve ``h = 1.3 + d²/(a + b d)²`` by linear least squares on
    ``d / sqrt(h - 1.3) = a + b d``; returns (a, b, residual σ of h in m)."""
    d = np.asarray(dbh_cm, float)
    h = np.asarray(height_m, float)
    ok = h > BREAST_HEIGHT + 0.5
    if ok.sum() < 3:
        return 1.8, 0.23, 1.0  # a generic pine curve
    y = d[ok] / np.sqrt(h[ok] - BREAST_HEIGHT)
    A = np.column_stack([np.ones(ok.sum()), d[ok]])
    (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    pred = BREAST_HEIGHT + d[ok] ** 2 / (a + b * d[ok]) ** 2
    return float(a), float(b), float(np.std(h[ok] - pred))


def naslund(d, a, b):
    d = np.asarray(d, float)
    return BREAST_HEIGHT + d ** 2 / (a + b * d) ** 2


# ---------------------------------------------------------------- stem geometry

def _perp_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.cross(u, [0.0, 1.0, 0.0] if abs(u[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(u, a)


def _breakpoints(length: float, s_bh: float, fine: bool) -> np.ndarray:
    """Axis breakpoints: dense near the butt and breast height, coarser in the crown."""
    pts = [np.arange(-0.3, 0.6, 0.1), np.arange(0.6, 4.0, 0.25), np.arange(4.0, length, 0.5 if fine else 0.8)]
    s = np.concatenate(pts + [[s_bh, length]])
    s = np.unique(s[s <= length])
    # drop breakpoints crowding s_bh or the top (keep both exactly)
    keep = (np.abs(s - s_bh) > 0.02) | (s == s_bh)
    s = s[keep]
    keep = (length - s > 0.1) | (s == length)
    return s[keep]


def make_stem(rng: np.random.Generator, terrain: Terrain, tree_id: int, kind: str, x: float, y: float,
              dbh_cm: float, height_m: float, max_lean_deg: float = 5.0, downhill_bias: bool = True,
              bark_m: float | None = None, swell_max: float = 0.3, swell_m: float = 0.4) -> Stem:
    """Build one stem whose axis passes through (x, y) at 1.3 m above the smooth ground and whose
    diameter there is ``dbh_cm``; lean, taper, ellipticity and bark drawn from ``rng``; a tree's
    butt swell amplitude from ``swell_max`` / 3 to ``swell_max``, decaying over ``swell_m``."""
    lean = rng.uniform(0.0, max_lean_deg)
    if downhill_bias and terrain.slope_deg > 5 and rng.random() < 0.5:
        az = np.pi + rng.normal(0, 0.6)  # world: downhill is -x
    else:
        az = rng.uniform(0, 2 * np.pi)
    lr = np.radians(lean)
    u = np.array([np.sin(lr) * np.cos(az), np.sin(lr) * np.sin(az), np.cos(lr)])
    zg, base, s_bh = axis_base(terrain, x, y, u)
    top_z = zg + height_m
    length = (top_z - base[2]) / u[2]
    r_bh = dbh_cm / 200.0
    p = rng.uniform(0.6, 0.8) if kind == "tree" else rng.uniform(0.8, 1.0)
    swell = rng.uniform(swell_max / 3, swell_max) if kind == "tree" else 0.05
    swell_m = swell_m if kind == "tree" else 0.4
    s, r = stem_taper(length, s_bh, r_bh, p, swell, fine=kind == "tree", swell_m=swell_m)
    q = rng.uniform(0.9, 1.0)
    a, b = _perp_basis(u)
    w = rng.uniform(0, np.pi)
    e1 = np.cos(w) * a + np.sin(w) * b
    e2 = np.cross(u, e1)
    if bark_m is None:
        bark_m = rng.uniform(0.002, 0.005) if kind == "tree" else rng.uniform(0.0005, 0.0015)
    cr = rng.uniform(0.3, 0.6)
    crown_base = height_m * (1 - cr)
    if kind == "tree":
        crown_r = float(np.clip((0.5 + 0.045 * dbh_cm) * rng.uniform(0.8, 1.2), 0.8, 3.5))
        dens = rng.uniform(0.6, 1.2)
    else:
        crown_r = rng.uniform(0.3, 0.8)
        dens = rng.uniform(1.0, 2.0)
    return Stem(tree_id, kind, float(x), float(y), zg, float(dbh_cm), float(height_m), float(crown_base),
                crown_r, float(dens), float(lean), u, base, e1, e2, float(q), float(bark_m), s, r,
                float(s_bh), taper_p=float(p), swell=float(swell), swell_m=float(swell_m))


def axis_base(terrain: Terrain, x: float, y: float, u: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Where a stem with axis ``u`` stands so that the axis crosses (x, y) at 1.3 m above the
    smooth ground: returns (z of the smooth ground at (x, y), the base on the smooth ground,
    the axis length s_bh from the base to breast height)."""
    xy = np.array([x, y])
    zg = float(terrain.z_smooth_at(xy))
    s_bh = BREAST_HEIGHT / u[2]
    base = np.array([x, y, zg]) - s_bh * u
    for _ in range(4):
        base[2] = float(terrain.z_smooth_at(base[:2]))
        s_bh = (zg + BREAST_HEIGHT - base[2]) / u[2]
        base[:2] = xy - s_bh * u[:2]
    return zg, base, s_bh


def stem_taper(length: float, s_bh: float, r_bh: float, p: float, swell: float,
               fine: bool = True, swell_m: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """The taper ``r(s) = r_bh ((L - s)/(L - s_bh))^p (1 + swell e^{-s/swell_m}) / (… at s_bh)`` on the
    axis breakpoints (``fine``: the denser spacing of trees); returns (s, r), r = 0 at the top."""
    s = _breakpoints(length, s_bh, fine=fine)

    def shape(sv):
        sv = np.maximum(sv, 0.0)
        return np.clip((length - sv) / (length - s_bh), 0, None) ** p * (1 + swell * np.exp(-sv / swell_m))

    r = r_bh * shape(s) / shape(np.array(s_bh))
    r[-1] = 0.0
    return s, r


def grow_branches(rng: np.random.Generator, stem: Stem) -> None:
    """Living branches in whorls above the crown base and dead stubs below it (cylinders
    from the stem axis outward); stored in ``stem.branches`` (stubs first)."""
    rows = []
    u, zg = stem.axis, stem.z_ground
    # dead stubs between 0.4 m and the crown base, rate 0.3–1.5 per metre
    rate = rng.uniform(0.3, 1.5)
    n_stub = rng.poisson(rate * max(stem.crown_base_m - 0.4, 0))
    hs = rng.uniform(0.4, max(stem.crown_base_m, 0.5), n_stub)
    for h in hs:
        s = (zg + h - stem.base[2]) / u[2]
        rs = float(np.interp(s, stem.s, stem.r))
        rows.append(_branch(rng, stem, s, rs + rng.uniform(0.03, 0.3), rng.uniform(0.005, 0.015),
                            rng.uniform(-10, 30)))
    stubs = len(rows)
    # living whorls from the crown base to 0.5 m below the top
    h = stem.crown_base_m + rng.uniform(0, 0.3)
    rv = (stem.height_m - stem.crown_base_m) / 2
    zc = stem.crown_base_m + rv
    while h < stem.height_m - 0.5:
        s = (zg + h - stem.base[2]) / u[2]
        rs = float(np.interp(s, stem.s, stem.r))
        reach = stem.crown_radius_m * np.sqrt(max(1 - ((h - zc) / rv) ** 2, 0.05))
        for _ in range(rng.integers(3, 7)):
            length = rs + reach * rng.uniform(0.5, 0.95)
            rad = float(np.clip(0.008 + 0.006 * length, 0.006, 0.03))
            rows.append(_branch(rng, stem, s, length, rad, rng.uniform(-15, 40)))
        h += rng.uniform(0.4, 0.8)
    stem.branches = np.array(rows).reshape(-1, 7)
    stem.stubs = stubs


def _branch(rng, stem: Stem, s: float, length: float, radius: float, elev_deg: float) -> list[float]:
    a = stem.point(s)
    az = rng.uniform(0, 2 * np.pi)
    el = np.radians(elev_deg)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    b = a + length * d
    return [*a, *b, radius]


# ---------------------------------------------------------------- positions

def hardcore_positions(rng: np.random.Generator, n: int, inside, bounds, min_dist: float,
                       existing: np.ndarray | None = None, tries: int = 50) -> np.ndarray:
    """Sequential inhibition: up to ``n`` points in ``bounds`` accepted by ``inside(xy)``, no two
    closer than ``min_dist`` (nor closer to ``existing``)."""
    xmin, xmax, ymin, ymax = bounds
    pts = [] if existing is None else [p for p in np.asarray(existing).reshape(-1, 2)]
    n0 = len(pts)
    cand = np.column_stack([rng.uniform(xmin, xmax, n * tries), rng.uniform(ymin, ymax, n * tries)])
    cand = cand[inside(cand)]
    for c in cand:  # loop over candidates (a few thousand at most)
        if len(pts) - n0 >= n:
            break
        if not pts or np.min(np.hypot(*(np.asarray(pts) - c).T)) >= min_dist:
            pts.append(c)
    return np.asarray(pts[n0:]).reshape(-1, 2)


# ---------------------------------------------------------------- the stand

def build_stand(rng: np.random.Generator, terrain: Terrain, plot: int | str | None = None,
                surround_m: float = 0.0, tally_path: str | Path = TALLY, density_per_ha: float = 400.0,
                shrubs_per_ha: float = 300.0, saplings_per_ha: float = 150.0,
                near_stem_shrub_fraction: float = 0.35, max_lean_deg: float = 5.0,
                bark_m: float | None = None, branches: bool = True, deadwood_per_ha: float = 120.0,
                swell_max: float = 0.3, swell_m: float = 0.4) -> Stand:
    """The world's vegetation.

    ``plot``: a tally plot id, ``None`` (a plot chosen by the seed) or ``"synthetic"``.
    ``surround_m``: outer radius of a ring of extra trees (drawn from the plot's trees, same
    density) around the 20 m plot, so the scans do not end at a clearing (0 = none).
    """
    area = np.pi * PLOT_RADIUS ** 2
    if plot == "synthetic":
        n = rng.poisson(density_per_ha * area / 1e4)
        xy = hardcore_positions(rng, n, lambda p: np.hypot(*p.T) <= PLOT_RADIUS,
                                (-PLOT_RADIUS, PLOT_RADIUS, -PLOT_RADIUS, PLOT_RADIUS), 1.5)
        dbh = np.clip(rng.normal(30, 6, len(xy)), 12, 60)
        a, b, sd = 1.8, 0.23, 1.0
        hgt = naslund(dbh, a, b) + rng.normal(0, sd, len(xy))
        measured = np.ones(len(xy), bool)
        field_ids = [None] * len(xy)
        plot_id = None
    else:
        plots = read_tally(tally_path)
        ids = sorted(plots)
        if plot is None:
            plot_id = int(ids[rng.integers(len(ids))])
        else:
            plot_id = int(plot)
            if plot_id not in plots:
                raise StemmapError(f"plot {plot} not in the field tally (plots: {', '.join(map(str, ids))})")
        rows = plots[plot_id]
        xy = np.array([[r["x"], r["y"]] for r in rows])
        dbh = np.array([r["dbh_cm"] for r in rows])
        h = np.array([np.nan if r["height_m"] is None else r["height_m"] for r in rows])
        measured = np.isfinite(h)
        a, b, sd = fit_height_curve(dbh[measured], h[measured])
        hgt = np.where(measured, h, naslund(dbh, a, b) + rng.normal(0, sd, len(h)))
        field_ids = [r["tree"] for r in rows]
    in_plot = np.ones(len(xy), bool)

    if surround_m > PLOT_RADIUS and len(xy):
        ring_area = np.pi * (surround_m ** 2 - PLOT_RADIUS ** 2)
        n = rng.poisson(len(xy) / area * ring_area)
        nn = _nearest_neighbour(xy)
        pts = hardcore_positions(rng, n, lambda p: (np.hypot(*p.T) > PLOT_RADIUS + 0.5) & (np.hypot(*p.T) <= surround_m),
                                 (-surround_m, surround_m, -surround_m, surround_m),
                                 max(0.8 * np.percentile(nn, 10), 1.0), existing=xy)
        pick = rng.integers(len(xy), size=len(pts))
        xy = np.vstack([xy, pts])
        dbh = np.concatenate([dbh, dbh[pick] * rng.uniform(0.92, 1.08, len(pts))])
        hgt = np.concatenate([hgt, naslund(dbh[-len(pts):], a, b) + rng.normal(0, sd, len(pts))])
        measured = np.concatenate([measured, np.zeros(len(pts), bool)])
        field_ids = list(field_ids) + [None] * len(pts)
        in_plot = np.concatenate([in_plot, np.zeros(len(pts), bool)])

    trees = []
    for i, (p, d, hh) in enumerate(zip(xy, dbh, hgt)):  # loop over trees
        st = make_stem(rng, terrain, i + 1, "tree", p[0], p[1], round(float(d), 1), float(max(hh, 4.0)),
                       max_lean_deg=max_lean_deg, bark_m=bark_m, swell_max=swell_max, swell_m=swell_m)
        st.field_tree, st.in_plot, st.height_measured = field_ids[i], bool(in_plot[i]), bool(measured[i])
        if branches:
            grow_branches(rng, st)
        trees.append(st)

    r_all = max(surround_m, PLOT_RADIUS)
    bounds = (-r_all, r_all, -r_all, r_all)
    inside = lambda p: np.hypot(*p.T) <= r_all  # noqa: E731
    world_area = np.pi * r_all ** 2
    # saplings (below the inventory threshold), kept 0.8 m clear of the trees
    n_sap = rng.poisson(saplings_per_ha * world_area / 1e4)
    sxy = hardcore_positions(rng, n_sap, inside, bounds, 0.8, existing=xy)
    saplings = []
    for j, p in enumerate(sxy):
        hh = rng.uniform(1.5, 4.0)
        d = float(np.clip(rng.uniform(1.0, 6.9) * (0.5 + hh / 8), 1.0, 6.9))
        st = make_stem(rng, terrain, j + 1, "sapling", p[0], p[1], round(d, 1), hh, max_lean_deg=8.0,
                       downhill_bias=False)
        st.in_plot = bool(np.hypot(*p) <= PLOT_RADIUS)
        saplings.append(st)

    shrubs = draw_shrubs(rng, terrain, trees, r_all, shrubs_per_ha, near_stem_shrub_fraction)

    # dead wood: fallen branches and small logs lying on the ground
    n_dw = rng.poisson(deadwood_per_ha * world_area / 1e4)
    c = np.column_stack([rng.uniform(-r_all, r_all, n_dw), rng.uniform(-r_all, r_all, n_dw)])
    ang = rng.uniform(0, np.pi, n_dw)
    half = rng.uniform(0.5, 2.0, n_dw)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    rad = rng.uniform(0.02, 0.06, n_dw)
    a_xy, b_xy = c - half, c + half
    dead = np.column_stack([a_xy, terrain.z_at(a_xy) + rad * 0.8, b_xy, terrain.z_at(b_xy) + rad * 0.8, rad])
    return Stand(trees, saplings, shrubs, dead.reshape(-1, 7), plot_id, PLOT_RADIUS)


def draw_shrubs(rng: np.random.Generator, terrain: Terrain, trees: list[Stem], r_all: float,
                shrubs_per_ha: float, near_stem_shrub_fraction: float) -> list[Shrub]:
    """Shrubs: some within 0.3–1 m of stems (a share ``near_stem_shrub_fraction`` of the
    trees), the rest (``shrubs_per_ha``) scattered over the disc of radius ``r_all``."""
    shrubs = []
    for t in trees:
        if rng.random() < near_stem_shrub_fraction:
            ang = rng.uniform(0, 2 * np.pi)
            dist = t.dbh_cm / 200 + rng.uniform(0.3, 1.0)
            shrubs.append(_shrub(rng, terrain, t.x + dist * np.cos(ang), t.y + dist * np.sin(ang), t.tree_id))
    world_area = np.pi * r_all ** 2
    n_sh = rng.poisson(shrubs_per_ha * world_area / 1e4)
    for p in np.column_stack([rng.uniform(-r_all, r_all, 4 * n_sh), rng.uniform(-r_all, r_all, 4 * n_sh)]):
        if len(shrubs) >= n_sh + sum(s.near_tree is not None for s in shrubs):
            break
        if np.hypot(*p) <= r_all:
            shrubs.append(_shrub(rng, terrain, p[0], p[1], None))
    return shrubs


def _shrub(rng, terrain: Terrain, x, y, near) -> Shrub:
    return Shrub(float(x), float(y), float(terrain.z_smooth_at(np.array([x, y]))), rng.uniform(0.3, 2.0),
                 rng.uniform(0.3, 1.0), rng.uniform(1.5, 4.0), near)


def _nearest_neighbour(xy: np.ndarray) -> np.ndarray:
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)
