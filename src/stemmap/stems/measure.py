"""Stem measurement: axis, DBH, height, crown base, taper and volume of every detected stem.

The steps for each stem candidate (heights are above the LOCAL ground at the stem centre):

1. ``track_stem`` — thin horizontal slices every ``track_step_m`` up and down from the
   detection circle; in each a RANSAC circle near the predicted centre, refined by the robust
   fit, accepted when its radius, centre, arc and residual are consistent with the stem.
2. ``fit_axis`` (:mod:`.axis`) — a robust 3D line through the slice centres (the lean).
3. ``measure_dbh`` — the slab of half-thickness ``dbh_slice_m`` PERPENDICULAR to the axis at
   ``breast_height_m``, projected onto the plane normal to the axis; RANSAC (which drops
   branches and shrubs), then the robust circle fit (algebraic start, geometric least squares,
   rejection beyond ``outlier_sigma`` σ, which drops mixed pixels and footprint blooming);
   ``dbh_along_stem`` fits five such slabs around breast height (a Theil–Sen line), and
   ``section_dbh`` refines the radius from the section above it (:mod:`.section`: many slabs
   carried down along the taper, weak silhouette returns left out, a common ovality where
   the arcs allow it).
4. ``assign_crowns`` (:mod:`.crown`) — every point above breast height goes to the nearest
   stem axis within a reach that grows with height; a canopy-height raster with isolated spikes removed gives
   each tree's height and whether its top was seen; cells whose canopy climbs to a top nearer
   another stem (a neighbour's crown over the axis) and canopy above a vertical gap are not
   the tree's.
5. ``crown_base`` (:mod:`.crown`) — scanning upward, the lowest height where the points beyond
   r + ``crown_gap_m`` from the axis persistently make up ``crown_fraction`` of the slice and
   surround the stem (not one-sided: a neighbour's crown).
6. ``stem_volume`` — Smalian sections through the measured diameters, extrapolated to the
   top with a fitted taper exponent.
7. ``remove_duplicates`` — two candidates with overlapping circles at breast height are one
   stem; the better one is kept. Last, a "stem" less than ``MIN_SLENDERNESS`` times as tall as
   thick is dropped (a stump, a boulder, a ring of foliage).
8. ``reference_of_stem`` (:mod:`.reference`) — beside the DBH of step 3, the handheld-MLS
   reference's: pass-through slices, RANSAC circles, credibility, the most credible slice,
   footprint-corrected with the trajectory (:mod:`.footprint`); reported, never used above.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from statistics import median
from typing import Callable

import numpy as np

from ..config import Config
from ..errors import NoTreesError
from ..geometry.circle import Circle, fit_algebraic
from ..inventory import Tree
from ..parallel import Background, map_items
from ..sampling import spatial_seed
from .axis import StemAxis, StemSlice, axis_frame, fit_axis
from .crown import assign_crowns, axis_candidates, crown_base, _axis_distance
from .section import (AROUND_M, OVAL_MIN_ARC_DEG, SECTION_M, SLICE_STEP_M, dbh_around_breast_height,
                      strong_returns)
from .detect import StemCandidate, opaque_ransac, refine_circle
from .reference import ReferenceDBH, auto_threshold, reference_dbh

LOWEST_SLICE_M = 0.3  # the stem is followed down to this height above ground
MIN_ARC_DEG = 60.0
MISSES_TO_STOP = 3  # consecutive failed slices that end the tracking
MIN_TRACK_M = 1.0  # a trunk is followed over at least this height; a shrub's arc is not, m
ROUGH_FACTOR = 3.0  # a DBH fit residual beyond this × the plot's median residual is spoilt
MIN_SLENDERNESS = 8.0  # height / DBH (m/m) of the stumpiest tree: below are stumps, boulders, rings of foliage
COLUMN_REACH_M = 1.0  # points within r + this of the stem centre are the stem's column
DBH_K_OUT = 2.0  # DBH fit: outward residuals beyond this many σ are rejected (mixed pixels)
EDGE_TRIM = 0.1  # the final DBH fits leave out the outer 10 % of each visible arc (tangent edges)
DBH_OFFSETS_M = np.array([-0.2, 0.0, 0.2, 0.4, 0.6])  # slabs for the DBH line, m from breast height


@dataclass
class StemMeasurement:
    """Everything measured on one stem before it becomes a Tree row."""
    axis: StemAxis
    dbh: Circle  # in the plane normal to the axis; cx, cy are the x, y at breast height
    slices: list[StemSlice]
    agreement_cm: float  # spread of the diameters of the slices around breast height
    height_m: float | None = None
    top_visible: bool | None = None
    crown_base_m: float | None = None
    volume_m3: float | None = None
    quality: float = 0.0
    band: float = 0.02  # inlier band of the stem's circle fits (from the point spacing), m
    column: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    found_at: tuple[float, float] = (float("nan"), float("nan"))  # the candidate's x, y (which tile owns it)


@dataclass
class StandFigures:
    """The plot-level figures every stem's measurement uses: the taper (step 3c; None when
    unknown), the bark's noise level (median breast-height fit residual, m: a fit far rougher
    is spoilt), the candidates' point spacing (m: the crown voxels) and the butt swell at
    breast height (step 3c'', relative)."""
    taper: float | None
    noise_m: float
    spacing_m: float
    swell: float = 0.0


def stand_contributions(measured: list["StemMeasurement"], candidates: list[StemCandidate], cfg: Config,
                        keep=None) -> dict:
    """What the stems give to the ``StandFigures``: each one's taper slope, its fit residual
    and each candidate's spacing; ``keep(x, y)`` chooses the stems by where they were found
    (a tile's own, so that the survey's figures are those of all its stems once)."""
    ms = [sm for sm in measured if keep is None or keep(*sm.found_at)]
    cs = [c for c in candidates if keep is None or keep(c.x, c.y)]
    return {"slopes": taper_slopes(ms, cfg), "rmse": [float(sm.dbh.rmse) for sm in ms],
            "spacing": [float(c.spacing_m) for c in cs],
            "swell": [v for v in (breast_height_swell(sm, cfg) for sm in ms) if v is not None]}


def stand_figures(contributions: list[dict]) -> StandFigures:
    """``StandFigures`` from the contributions of all the stems (of one cloud, or of every tile)."""
    slopes = [v for c in contributions for v in c["slopes"]]
    rmse = [v for c in contributions for v in c["rmse"]]
    spacing = [v for c in contributions for v in c["spacing"]]
    swell = [v for c in contributions for v in c.get("swell", [])]
    taper = float(np.clip(np.median(slopes), -0.03, 0.0)) if len(slopes) >= 3 else None
    return StandFigures(taper, float(np.median(rmse)) if rmse else np.inf,
                        float(np.median(spacing)) if spacing else 0.0,
                        float(np.clip(np.median(swell), 0.0, MAX_SWELL)) if len(swell) >= MIN_SWELL_STEMS else 0.0)


class ColumnIndex:
    """Points binned on a planimetric grid: the points of a vertical column in O(column)."""

    def __init__(self, xy: np.ndarray, cell: float = 0.5):
        self.cell = cell
        x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
        self.lo = np.array([x.min(), y.min()]) if len(xy) else np.zeros(2)
        i = ((x - self.lo[0]) / cell).astype(np.int64)  # ≥ 0: floor
        j = ((y - self.lo[1]) / cell).astype(np.int64)
        self.ny = int(j.max()) + 1 if len(xy) else 1
        key = i * self.ny + j
        if len(xy) and (int(i.max()) + 1) * self.ny < 2 ** 31:
            key = key.astype(np.int32)  # sorts twice as fast
        self.order = np.argsort(key)
        counts = np.bincount(key, minlength=1) if len(xy) else np.zeros(0, np.int64)
        self.keys = np.flatnonzero(counts)  # occupied cells, sorted; their runs in ``order``
        self.end = np.cumsum(counts)[self.keys]
        self.start = self.end - counts[self.keys]
        self.xy = xy

    def query(self, x: float, y: float, radius: float) -> np.ndarray:
        """Indices of the points within ``radius`` of (x, y), in increasing order."""
        i0, j0 = np.floor((np.array([x, y]) - radius - self.lo) / self.cell).astype(int)
        i1, j1 = np.floor((np.array([x, y]) + radius - self.lo) / self.cell).astype(int)
        ii, jj = np.meshgrid(np.arange(max(i0, 0), i1 + 1), np.arange(max(j0, 0), min(j1, self.ny - 1) + 1), indexing="ij")
        want = (ii * self.ny + jj).ravel()
        pos = np.searchsorted(self.keys, want)
        valid = pos < len(self.keys)
        pos = pos[valid][self.keys[pos[valid]] == want[valid]]
        if not len(pos):
            return np.zeros(0, np.int64)
        idx = np.concatenate([self.order[self.start[p]:self.end[p]] for p in pos])
        d = np.hypot(self.xy[idx, 0] - x, self.xy[idx, 1] - y)
        return np.sort(idx[d <= radius])  # in the cloud's order (a tile's is the whole cloud's)


def _fit_stem_circle(xy: np.ndarray, r_lo: float, r_hi: float, band: float, k: float,
                     rng: np.random.Generator, start: tuple[float, float, float] | None = None) -> Circle | None:
    """Circle of a stem slice: refined from the predicted ``start`` circle when given and
    plausible, else opaque RANSAC (drops branches, shrubs, neighbours) and the refinement.
    (Edge trimming and the tighter outward bound here lost stems in the thin tracking
    slices without reducing the bias of their radii; only the final DBH fits use them.)"""
    if len(xy) < 6:
        return None
    if start is not None:
        c = refine_circle(xy, start, band, k)
        if c is not None and r_lo <= c.r <= r_hi:
            return c
    c0, _ = opaque_ransac(xy, band, r_lo, r_hi, rng, iterations=100)
    if c0 is None:
        return None
    c = refine_circle(xy, (c0.cx, c0.cy, c0.r), band, k)
    return c if c is not None and r_lo <= c.r <= r_hi else None


def track_stem(p: np.ndarray, h: np.ndarray, cand: StemCandidate, cfg: Config, band: float,
               rng: np.random.Generator, h_max: float) -> list[StemSlice]:
    """Step 1: circles of thin slices following the stem up and down from the detection slice.

    ``p``, ``h``: the column's points and their heights above the local ground at the stem.
    """
    m = cfg.measure
    order = np.argsort(h)
    hs, ps = h[order], p[order]
    half = max(0.05, 0.5 * min(m.track_step_m, 2 * m.dbh_slice_m))
    h_start = cand.h_m
    start = StemSlice(h_start, cand.x, cand.y, cand.radius_m, cand.rmse_m, cand.arc_deg, cand.n_points)
    out = [start]
    for direction in (+1, -1):
        track = [start]
        misses = 0
        hk = h_start
        while misses < MISSES_TO_STOP:
            hk += direction * m.track_step_m
            if hk < LOWEST_SLICE_M or hk > h_max:
                break
            last = track[-1]
            if len(track) >= 3:  # predict along the recent centres (lean, sweep)
                H = np.array([s.h for s in track[-4:]])
                H = H - H.mean()
                bx = float(H @ [s.x for s in track[-4:]]) / float(H @ H)
                by = float(H @ [s.y for s in track[-4:]]) / float(H @ H)
            else:
                bx = by = 0.0
            px, py = last.x + bx * (hk - last.h), last.y + by * (hk - last.h)
            margin = max(0.05, 0.3 * last.r) + 0.1 * abs(hk - last.h)
            q = ps[np.searchsorted(hs, hk - half):np.searchsorted(hs, hk + half), :2]
            q = q[np.hypot(q[:, 0] - px, q[:, 1] - py) <= 1.3 * last.r + margin]
            # the stem narrows upward (a whorl must not pass for a thicker stem) and may widen
            # downward (butt swell)
            recent = float(median([s.r for s in track[-3:]]))  # (statistics: tiny lists)
            r_hi = 1.1 * recent + 0.005 if direction > 0 else 1.5 * last.r + 0.01
            c = _fit_stem_circle(q, 0.6 * last.r, r_hi, band, m.outlier_sigma, rng, (px, py, recent))
            ok = (c is not None and c.n >= 6 and c.arc_deg >= MIN_ARC_DEG and c.rmse <= 0.2 * c.r
                  and np.hypot(c.cx - px, c.cy - py) <= margin)
            if ok:
                track.append(StemSlice(hk, c.cx, c.cy, c.r, c.rmse, c.arc_deg, c.n))
                misses = 0
            else:
                misses += 1
        out += track[1:]
    return sorted(out, key=lambda s: s.h)


def perpendicular_slab(p: np.ndarray, axis: StemAxis, h: float, half: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points within ``half`` of the plane normal to the axis at height h, in that plane's 2D
    coordinates; returns (uv, centre3d, basis (2, 3))."""
    s, uv, c3, basis = axis_frame(p, axis, h)
    return uv[np.abs(s) <= half], c3, basis


def robust_start(xy: np.ndarray, k: float, min_sigma: float = 0.003) -> Circle:
    """Step 3, start of the final DBH fit: the algebraic (Kåsa) circle of all points, then
    geometric least squares with k·σ (MAD) rejection (``refine_circle`` from it; the
    algebraic circle when that fails)."""
    c0 = fit_algebraic(xy)
    return refine_circle(xy, (c0.cx, c0.cy, c0.r), np.inf, k, iterations=5, min_sigma=min_sigma) or c0


def measure_dbh(p: np.ndarray, axis: StemAxis, r_guess: float, cfg: Config, band: float,
                rng: np.random.Generator, h: float | None = None) -> Circle | None:
    """Step 3: the circle in the slab perpendicular to the axis at breast height (or ``h``).

    The returned circle's cx, cy are the planimetric stem centre at that height.
    """
    m = cfg.measure
    h = m.breast_height_m if h is None else h
    uv, c3, E = perpendicular_slab(p, axis, h, m.dbh_slice_m)
    uv = uv[np.hypot(uv[:, 0], uv[:, 1]) <= 1.4 * r_guess + 0.05]
    # the radius stays near the tracked one: a shrub touching the bark must not widen it
    c = _fit_stem_circle(uv, 0.75 * r_guess, 1.2 * r_guess + 0.005, band, m.outlier_sigma, rng,
                         (0.0, 0.0, r_guess))
    if c is None:
        return None
    # the final fit: algebraic start, geometric least squares, k·σ rejection
    near = uv[np.abs(np.hypot(uv[:, 0] - c.cx, uv[:, 1] - c.cy) - c.r) <= max(2 * band, 3 * c.rmse)]
    if len(near) >= 6:
        c2 = robust_start(near, m.outlier_sigma)
        c2 = refine_circle(near, (c2.cx, c2.cy, c2.r), 2 * band, m.outlier_sigma, k_out=DBH_K_OUT,
                           trim=EDGE_TRIM) or c2
        if abs(c2.r - c.r) <= max(0.1 * c.r, 0.01) and np.hypot(c2.cx - c.cx, c2.cy - c.cy) <= 0.1 * c.r + 0.01:
            c = c2
    if c.arc_deg < MIN_ARC_DEG * 0.75:
        return None
    # opaque: a trunk hides its inside (a sapling inside its foliage, a shrub do not)
    inside = int((np.hypot(uv[:, 0] - c.cx, uv[:, 1] - c.cy) < 0.6 * c.r).sum())
    if inside > max(2, 0.05 * c.n):
        return None
    centre = c3 + c.cx * E[0] + c.cy * E[1]
    u = axis.direction
    centre = centre + u * ((c3[2] - centre[2]) / u[2])  # back onto the horizontal plane at h
    return Circle(float(centre[0]), float(centre[1]), c.r, c.rmse, c.n, c.arc_deg)


def dbh_along_stem(p: np.ndarray, axis: StemAxis, r_guess: float, cfg: Config, band: float,
                   rng: np.random.Generator) -> tuple[Circle | None, float]:
    """Step 3b: DBH from perpendicular slabs at breast height and 0.2–0.6 m around it: a
    Theil–Sen line r(h) through their radii, evaluated at breast height. A branch, a shrub
    or a patch of mixed pixels spoils one or two slabs, not the line; the line's spread is the
    diameter agreement (cm). Returns the breast-height circle with that radius."""
    hb = cfg.measure.breast_height_m
    hs = hb + DBH_OFFSETS_M
    half = cfg.measure.dbh_slice_m
    if hs.max() <= axis.h_top:  # the slabs' points (all slabs share the axis frame): fewer to cut
        s, uv, _, _ = axis_frame(p, axis, hb)
        norm = float(np.linalg.norm([axis.bx, axis.by, 1.0]))
        near = ((s >= (hs.min() - hb) * norm - half - 1e-6) & (s <= (hs.max() - hb) * norm + half + 1e-6)
                & (np.hypot(uv[:, 0], uv[:, 1]) <= 1.4 * r_guess + 0.05 + 1e-6))
        p = p[near]
    cs = [measure_dbh(p, axis, r_guess, cfg, band, rng, h) for h in hs]
    ok = [i for i, c in enumerate(cs) if c is not None]
    if not ok:
        return None, float("nan")
    H = hs[ok] - hb
    R = np.array([cs[i].r for i in ok])
    if len(ok) >= 3:
        i, j = np.triu_indices(len(ok), 1)
        slope = float(np.clip(np.median((R[j] - R[i]) / (H[j] - H[i])), -0.1, 0.02))
    else:
        slope = 0.0
    r_bh = float(np.median(R - slope * H))
    agreement = float(200 * np.sqrt(np.mean((R - r_bh - slope * H) ** 2))) if len(ok) >= 2 else float("nan")
    ref = cs[int(np.argmin(np.abs(hs - hb)))]
    if ref is None:  # centre from the nearest slab, moved along the axis
        k = ok[int(np.argmin(np.abs(H)))]
        ref = cs[k]
        ref = Circle(ref.cx + axis.bx * (hb - hs[k]), ref.cy + axis.by * (hb - hs[k]), ref.r, ref.rmse, ref.n, ref.arc_deg)
    return Circle(ref.cx, ref.cy, r_bh, ref.rmse, ref.n, ref.arc_deg), agreement


def stem_volume(slices: list[StemSlice], dbh_r: float, height: float | None, cfg: Config,
                lean_deg: float) -> float | None:
    """Step 6: stem volume (m³) by Smalian sections of 0.1 m.

    Below breast height the measured radii (butt swell; constant below the lowest slice);
    above it the taper ``r(h) = r_bh·((H − h)/(H − h_bh))^p`` through the measured DBH, with
    ``p`` the Theil–Sen slope of log r on log((H − h)/(H − h_bh)) over the radii measured every
    ``taper_step_m`` from 1 m above breast height to halfway up the stem (higher up, branches
    widen the sections), less their excess over the DBH's radius at breast height (≥ 3 of them
    over ≥ 1.5 m; else the median of the exponents they imply; 0.3 ≤ p ≤ 1.5; 0.7 without any). Radii of horizontal tracking slices are
    corrected to perpendicular cuts for the lean."""
    if height is None or not np.isfinite(height) or height <= cfg.measure.breast_height_m:
        return None
    m = cfg.measure
    hb = m.breast_height_m
    k = 2.0 / (1.0 + 1.0 / np.cos(np.radians(lean_deg)))  # horizontal → perpendicular cut
    Hs = np.array([s.h for s in slices])
    Rs = np.array([s.r for s in slices]) * k
    bins = np.floor(Hs / m.taper_step_m).astype(int)
    hk = np.array([np.median(Hs[bins == b]) for b in np.unique(bins)])
    rk = np.array([np.median(Rs[bins == b]) for b in np.unique(bins)])
    p = 0.7
    use = (hk > hb + 1.0) & (hk < hb + 0.5 * (height - hb)) & (rk > 0)
    if use.sum() >= 3 and np.ptp(hk[use]) >= 1.5:
        # the exponent is the slope of log r on log((H − h)/(H − h_bh)), a robust line with
        # its own intercept: an error of the DBH (or a swell at breast height) shifts the
        # line, not its slope (ratios to the DBH just above breast height would turn a 1 %
        # DBH error into 0.1 of p, and p into ±7 % of volume)
        # the slices' radii carry an excess over the DBH's radius (the footprint's fringe,
        # bark ridges; the DBH step corrects its own): taken off before the logarithm, as it
        # is additive, not proportional
        near = np.abs(hk - hb) <= 0.35
        excess = float(np.median(rk[near]) - dbh_r) if near.any() else 0.0
        rr = rk[use] - max(excess, 0.0)
        ok = rr > 0.2 * dbh_r
        base = np.log((height - hk[use][ok]) / (height - hb))
        p = float(np.clip(_theil_sen(base, np.log(rr[ok]))[1], 0.3, 1.5)) if ok.sum() >= 3 else p
    elif use.sum() >= 1:
        base = (height - hk[use]) / (height - hb)
        p_i = np.log(np.clip(rk[use] / dbh_r, 1e-3, None)) / np.log(base)
        p = float(np.clip(np.median(p_i), 0.3, 1.5))
    zz = np.linspace(0.0, height, max(20, int(height / 0.1) + 1))
    r = dbh_r * np.clip((height - zz) / (height - hb), 0, None) ** p
    below = (hk < hb) & (rk < 1.5 * dbh_r)
    if below.any():
        hz = np.concatenate([hk[below], [hb]])
        rz = np.concatenate([rk[below], [dbh_r]])
        r = np.where(zz < hb, np.interp(zz, hz, rz), r)
    area = np.pi * r ** 2
    return float(np.sum(0.5 * (area[1:] + area[:-1]) * np.diff(zz)))


def stem_quality(c: Circle, agreement_cm: float) -> float:
    """Quality 0..1: geometric mean of arc coverage (full at 180°), residual relative to the
    radius (half at 5 %) and agreement of the neighbouring slice diameters (half at 5 %)."""
    q_arc = min(c.arc_deg / 180.0, 1.0)
    q_res = 1.0 / (1.0 + (c.rmse / (0.05 * c.r)) ** 2)
    d = 200 * c.r
    q_agr = 1.0 / (1.0 + (agreement_cm / (0.05 * d)) ** 2) if np.isfinite(agreement_cm) else 0.5
    return float((q_arc * q_res * q_agr) ** (1 / 3))


def remove_duplicates(ms: list[StemMeasurement]) -> list[StemMeasurement]:
    """Step 7: of two stems whose breast-height circles overlap, keep the better one."""
    order = sorted(range(len(ms)), key=lambda i: (-ms[i].quality, -ms[i].dbh.n))
    kept: list[int] = []
    for i in order:
        a = ms[i].dbh
        if all(np.hypot(a.cx - ms[j].dbh.cx, a.cy - ms[j].dbh.cy) >= 0.8 * (a.r + ms[j].dbh.r) for j in kept):
            kept.append(i)
    return [ms[i] for i in sorted(kept)]


def _stem_at(c: Circle, axis: StemAxis, slices: list[StemSlice], agreement: float, col: np.ndarray,
             ground, cfg: Config) -> StemMeasurement | None:
    """The measurement of a stem whose breast-height circle is ``c``: the local ground at
    the measured centre and the axis moved through it; None outside the DBH range."""
    m = cfg.measure
    if 200 * c.r < cfg.stems.min_dbh_cm or 200 * c.r > cfg.stems.max_dbh_cm:
        return None
    axis.z0 = float(ground.z_at(np.array([[c.cx, c.cy]]))[0])
    shift = np.array([c.cx, c.cy]) - axis.xy(m.breast_height_m)
    axis.x0 += shift[0]
    axis.y0 += shift[1]
    sm = StemMeasurement(axis, c, slices, agreement, column=col)
    sm.quality = stem_quality(c, agreement)
    return sm


def _theil_sen(H: np.ndarray, R: np.ndarray) -> tuple[float, float]:
    """Median-of-pairwise-slopes line R = a + b·H; returns (a, b)."""
    i, j = np.triu_indices(len(H), 1)
    ok = np.abs(H[j] - H[i]) > 1e-6
    b = float(np.median((R[j] - R[i])[ok] / (H[j] - H[i])[ok])) if ok.any() else 0.0
    return float(np.median(R - b * H)), b


def taper_slopes(measured: list[StemMeasurement], cfg: Config, span_m: float = 4.0) -> list[float]:
    """Step 3c: the plot's stem taper dr/dh (m of radius per m of height) just above breast
    height is the median over the measured stems (``stand_figures``; None with fewer than
    three) of their tracked radii's Theil–Sen slope over ``span_m`` above breast height: these."""
    hb = cfg.measure.breast_height_m
    slopes = []
    for sm in measured:
        s = [q for q in sm.slices if hb <= q.h <= hb + span_m]
        if len(s) >= 6 and np.ptp([q.h for q in s]) >= 0.5 * span_m:
            slopes.append(float(_theil_sen(np.array([q.h for q in s]), np.array([q.r for q in s]))[1]))
    return slopes


MAX_SWELL = 0.15  # the stand's butt swell at breast height is taken as at most this (relative)
MIN_SWELL_STEMS = 5  # stems seen at breast height and above that the stand's swell needs
SWELL_MIN_ARC_DEG = 120.0  # … over at least this arc (the same stations see the stem at both heights)


def breast_height_swell(sm: "StemMeasurement", cfg: Config, near_m: float = 0.25) -> float | None:
    """Step 3c'': how much wider (relative) a stem is at breast height than its tracked radii
    ``SECTION_M`` above carried down along its own taper predict — the butt swell that the
    section above misses. Its median over the stand (``stand_figures``) says how much wider a
    stem may be at breast height before undergrowth is the likelier cause, and what the section
    above needs for a stem not seen all round. The slices need not be seen all round: the same
    stations see a stem at both heights, so an arc's bias cancels in the ratio. None where the
    stem was seen over less than ``SWELL_MIN_ARC_DEG`` at breast height or not followed far
    enough up."""
    hb = cfg.measure.breast_height_m
    near = [q.r for q in sm.slices if abs(q.h - hb) <= near_m and q.arc_deg >= SWELL_MIN_ARC_DEG]
    up = [q for q in sm.slices if SECTION_M[0] <= q.h - hb <= SECTION_M[1]]
    own = [q for q in sm.slices if 0.0 <= q.h - hb <= 4.0]
    if len(near) < 2 or len(up) < 4 or len(own) < 8:
        return None
    taper = float(np.clip(_theil_sen(np.array([q.h for q in own]), np.array([q.r for q in own]))[1], -0.03, 0.0))
    return float(np.median(near)) / carried_down(up, taper, hb) - 1.0


def carried_down(slices: list[StemSlice], taper: float, hb: float) -> float:
    """The median radius of tracked ``slices`` carried down to breast height ``hb`` along
    ``taper`` (dr/dh)."""
    return float(np.median([q.r - taper * (q.h - hb) for q in slices]))


def dbh_from_taper(slices: list[StemSlice], axis: StemAxis, taper: float, cfg: Config,
                   min_length_m: float = 1.5, span_m: float = 2.0) -> Circle | None:
    """Step 3d: the breast-height circle of a stem hidden there (a shrub or a neighbour in
    front of it from every station): the radius of its lowest ``span_m`` of tracked slices
    carried down to breast height along ``taper``, the centre on the axis. None when the stem was followed over less than
    ``min_length_m`` (too little to tell a trunk from a branch)."""
    if len(slices) < 5 or slices[-1].h - slices[0].h < min_length_m:
        return None
    hb = cfg.measure.breast_height_m
    low = [q for q in slices if q.h <= slices[0].h + span_m]
    r_bh = carried_down(low, taper, hb)
    x, y = axis.xy(hb)
    return Circle(float(x), float(y), r_bh, float(np.median([q.rmse for q in low])),
                  int(sum(q.n for q in low)), float(max(q.arc_deg for q in low)))


def stem_taper(sm: StemMeasurement, taper: float | None, cfg: Config) -> float | None:
    """Step 3c': the stem's own taper dr/dh over 4 m above breast height (Theil–Sen through its
    tracked radii) when it was followed that far, else the plot's (None when unknown)."""
    hb = cfg.measure.breast_height_m
    own = [q for q in sm.slices if 0.0 <= q.h - hb <= 4.0]
    if len(own) >= 8:
        return float(np.clip(_theil_sen(np.array([q.h for q in own]), np.array([q.r for q in own]))[1], -0.03, 0.0))
    return taper


def blend_with_taper(sm: StemMeasurement, taper: float, cfg: Config, span: tuple[float, float] = (0.5, 2.5),
                     tolerance: float = 0.1) -> None:
    """Step 3i (when the section gives no DBH): a second DBH from the tracked radii
    ``span`` m above breast height carried down along ``taper``, averaged with the breast-height
    one when they agree within ``tolerance`` (relative); when they do not, the breast-height
    section was spoilt and the one from above is kept."""
    hb = cfg.measure.breast_height_m
    up = [q for q in sm.slices if span[0] <= q.h - hb <= span[1]]
    if len(up) < 4:
        return
    r_up = carried_down(up, taper, hb)
    r = 0.5 * (sm.dbh.r + r_up) if abs(sm.dbh.r - r_up) <= tolerance * r_up else r_up
    c = sm.dbh
    sm.dbh = Circle(c.cx, c.cy, r, c.rmse, c.n, c.arc_deg)


def section_start(sm: StemMeasurement, taper: float, hb: float) -> float:
    """The breast-height radius the section's slabs start from: the stem's tracked slices in
    the section carried down along the taper (a shrub wrapping the foot spoils the
    breast-height circle, not these), else the breast-height circle's."""
    inside = [q for q in sm.slices if SECTION_M[0] <= q.h - hb <= SECTION_M[1]]
    return carried_down(inside, taper, hb) if len(inside) >= 3 else sm.dbh.r


def section_dbh(sm: StemMeasurement, xyz: np.ndarray, taper: float | None, cfg: Config,
                intensity: np.ndarray | None = None, source: np.ndarray | None = None,
                rough: bool = False, swell: float = 0.0) -> Circle | None:
    """Step 3h: the breast-height circle with the radius from the section around it, or above
    it where undergrowth spoils the one around it (:mod:`.section`: many slabs, a common
    ovality where the arcs allow it; weak returns at the silhouettes left out when the cloud
    has intensities), started from the breast-height
    radius or, for a ``rough`` breast-height fit, from ``section_start``; None when the taper
    that carries the radii down is unknown or the section gives no DBH."""
    if taper is None:
        return None
    m = cfg.measure
    hb = m.breast_height_m
    r0 = section_start(sm, taper, hb) if rough else sm.dbh.r
    h = xyz[sm.column, 2] - sm.axis.z0
    lo, hi = hb + AROUND_M[0] - SLICE_STEP_M, hb + SECTION_M[1] + SLICE_STEP_M
    col = sm.column[(h >= lo) & (h <= hi)]
    d = np.hypot(*(xyz[col, :2] - sm.axis.xy(xyz[col, 2] - sm.axis.z0)).T)
    col = col[d <= 1.4 * r0 + 0.05]  # the stem's section, not the branches around it
    strong = strong_returns(None if intensity is None else intensity[col],
                            None if source is None else source[col])
    p = xyz[col] if strong is None else xyz[col[strong]]
    fit = dbh_around_breast_height(p, sm.axis, r0, taper, hb, sm.band, m.outlier_sigma,
                                   OVAL_MIN_ARC_DEG if strong is None else 0.0, swell)
    if fit is None:
        return None
    c = sm.dbh
    return Circle(c.cx, c.cy, fit.r, fit.rmse, fit.n_points, max(c.arc_deg, fit.arc_deg))


@dataclass
class _Shared:
    """The inputs every stem's measurement reads (inherited by the worker processes)."""
    xyz: np.ndarray
    ground: object
    candidates: list[StemCandidate]
    cfg: Config
    index: ColumnIndex
    z0: np.ndarray  # the ground height at every candidate
    h_cloud: float
    seed: int
    intensity: np.ndarray | None
    source: np.ndarray | None
    measured: list[StemMeasurement] = field(default_factory=list)
    taper: float | None = None
    rough: float = np.inf  # a breast-height fit residual beyond this is spoilt, m
    swell: float = 0.0  # the stand's butt swell at breast height (relative)
    axes: list[StemAxis] = field(default_factory=list)
    radii: np.ndarray | None = None
    cand_all: np.ndarray | None = None  # the candidate axes of the columns' points
    where: np.ndarray | None = None  # cloud index → row of cand_all
    voxel: float = 0.05
    gps_time: np.ndarray | None = None
    trajectory: object | None = None  # footprint.Trajectory in the frame of xyz
    hag: np.ndarray | None = None  # heights above ground of xyz


def _stem_of_candidate(st: _Shared, i: int):
    """Steps 1–3b for candidate i: ("measured", StemMeasurement), ("hidden", (slices, axis,
    column)) for a stem without a breast-height section, or None (not a trunk)."""
    cfg, m, cand = st.cfg, st.cfg.measure, st.candidates[i]
    # per stem, keyed by where it is: the same result on any number of workers and in any tile
    rng = np.random.default_rng([st.seed, spatial_seed(cand.x, cand.y)])
    z0 = float(st.z0[i])
    # the lowest height tracking and DBH look at (the lowest tracking slice): ground points
    # below it are left out there (the crown base keeps the whole column: its voxel grid)
    h_floor = LOWEST_SLICE_M - max(0.05, 0.5 * min(m.track_step_m, 2 * m.dbh_slice_m)) - 1e-6
    col = st.index.query(cand.x, cand.y, cand.radius_m + COLUMN_REACH_M)
    p = st.xyz[col]
    p = p[p[:, 2] - z0 >= h_floor]
    h = p[:, 2] - z0
    band = float(np.clip(1.5 * cand.spacing_m, 0.015, 0.04))
    slices = track_stem(p, h, cand, cfg, band, rng, st.h_cloud)
    axis = fit_axis(slices, z0, (LOWEST_SLICE_M, m.breast_height_m + 3.0))
    if slices[-1].h - slices[0].h < MIN_TRACK_M:
        return None  # an arc of a shrub or a sapling's crown, not a trunk
    near_bh = [s.r for s in slices if abs(s.h - m.breast_height_m) <= 0.6]
    c = None
    if near_bh:
        c, agreement = dbh_along_stem(p, axis, float(np.median(near_bh)), cfg, band, rng)
    if c is None:
        return "hidden", (slices, axis, col)
    sm = _stem_at(c, axis, slices, agreement, col, st.ground, cfg)
    if sm is None:
        return None
    sm.band = band
    sm.found_at = (cand.x, cand.y)
    return "measured", sm


def _crown_and_volume_of_stem(st: _Shared, t: int) -> tuple[float | None, float | None]:
    """Steps 5–6 for measured stem t: (crown base, volume) from its own column points (those
    nearer its axis than any other's)."""
    sm = st.measured[t]
    p = st.xyz[sm.column]
    h = p[:, 2] - sm.axis.z0
    owner, _ = _axis_distance(np.column_stack([p[:, :2], h]), st.axes, st.radii,
                              cand=st.cand_all[st.where[sm.column]])
    own = owner == t
    base = crown_base(p[own], h[own], sm.axis, sm.slices, sm.height_m, st.cfg, st.voxel)
    if base is not None and sm.height_m is not None:
        base = min(base, sm.height_m)
    return base, stem_volume(sm.slices, sm.dbh.r, sm.height_m, st.cfg, sm.axis.lean_deg)


def _section_of_stem(st: _Shared, i: int) -> Circle | None:
    """Step 3h for measured stem i (``section_dbh``)."""
    sm = st.measured[i]
    return section_dbh(sm, st.xyz, stem_taper(sm, st.taper, st.cfg), st.cfg, st.intensity, st.source,
                       rough=sm.dbh.rmse > st.rough, swell=st.swell)


def reference_of_stem(st: _Shared, t: int) -> ReferenceDBH:
    """Step 8 for measured stem t: the reference method's slice circles (:mod:`.reference`)."""
    sm, cfg = st.measured[t], st.cfg
    m = cfg.measure
    threshold = m.reference_threshold_m or auto_threshold(sm.dbh.rmse, sm.band)
    rng = np.random.default_rng([st.seed, spatial_seed(sm.dbh.cx, sm.dbh.cy), 8])
    return reference_dbh(st.xyz, sm.column, sm.axis, sm.dbh.r, slices_m=m.reference_slices_m,
                         threshold_m=threshold, r_limits=(cfg.stems.min_dbh_cm / 200, cfg.stems.max_dbh_cm / 200),
                         rng=rng, gps_time=st.gps_time,
                         trajectory=st.trajectory, divergence_mrad=m.divergence_mrad,
                         divergence_k=m.divergence_k, divergence_model=m.divergence_model)


def _with_reference(tree: Tree, ref: ReferenceDBH) -> Tree:
    """The Tree row's reference columns from step 8."""
    tree.slices = {(f.lo, f.hi): (f.dbh_cm, f.credibility) for f in ref.fits}
    b = ref.best
    if b is not None:
        tree.credibility, tree.slice_dbh_cm = b.credibility, b.dbh_cm
        tree.slice_from_m, tree.slice_to_m = b.lo, b.hi
        tree.footprint_correction_cm = b.correction_cm
    tree.sensor_range_m = ref.range_m
    return tree


def measure_stems(xyz: np.ndarray, ground, candidates: list[StemCandidate], cfg: Config | None = None,
                  hag: np.ndarray | None = None, seed: int = 0,
                  progress: Callable[[int], None] | None = None, intensity: np.ndarray | None = None,
                  source: np.ndarray | None = None, index: ColumnIndex | None = None,
                  gps_time: np.ndarray | None = None, trajectory=None, stand: StandFigures | None = None) -> list[Tree]:
    """Trees from stem candidates: track (1), axis (2), DBH (3) per stem, duplicates (7),
    crowns and heights (4), crown base (5), volume (6), the reference method's DBH (8).

    ``gps_time`` (per point, s) and ``trajectory`` (``footprint.Trajectory`` on the same clock,
    in the frame of ``xyz``: ``read_tum(path).shifted(cloud.offset)``) let step 8 correct the
    reference DBH for the beam footprint when ``cfg.measure.divergence_mrad`` > 0.

    ``hag``: heights above ground of ``xyz`` when already known; ``progress(n)`` is called
    after each candidate; ``intensity`` and ``source`` (station number) per point, when the
    cloud has them, let the DBH leave out weak returns at the stems' silhouettes; ``index``:
    the cloud's ``ColumnIndex`` when already built (it is shared with ``label_points``);
    ``stand``: the survey's ``StandFigures`` when ``xyz`` is a tile of it (else those of these
    stems). Raises NoTreesError when no candidate survives the measurement.

    The two halves, ``measure_candidates`` (steps 1–3b, per stem) and ``finish_stems`` (the
    rest, with the stand's figures), let a tiled run gather the figures of every tile between."""
    st = shared_inputs(xyz, ground, candidates, cfg, hag, seed, intensity, source, index, gps_time, trajectory)
    measured, hidden = measure_candidates(st, progress)
    stand = stand or stand_figures([stand_contributions(measured, candidates, st.cfg)])
    return finish_stems(st, measured, hidden, stand)


def shared_inputs(xyz: np.ndarray, ground, candidates: list[StemCandidate], cfg: Config | None = None,
                  hag: np.ndarray | None = None, seed: int = 0, intensity: np.ndarray | None = None,
                  source: np.ndarray | None = None, index: "ColumnIndex | None" = None,
                  gps_time: np.ndarray | None = None, trajectory=None) -> "_Shared":
    """What every stem's measurement reads (``measure_stems``' arguments)."""
    cfg = cfg or Config()
    xyz = np.asarray(xyz, float)
    if hag is None:
        hag = ground.height_above(xyz)
    index = index or ColumnIndex(xyz[:, :2])
    z0 = ground.z_at(np.array([[c.x, c.y] for c in candidates]).reshape(-1, 2))
    return _Shared(xyz, ground, candidates, cfg, index, z0, float(hag.max(initial=0.0)), seed, intensity, source,
                   gps_time=gps_time, trajectory=trajectory, hag=hag)


def measure_candidates(state: "_Shared", progress: Callable[[int], None] | None = None):
    """Steps 1–3b for every candidate: (measured stems, hidden ones) — nothing here depends on
    the other stems."""
    cfg = state.cfg
    measured: list[StemMeasurement] = []
    hidden = []  # stems without a breast-height section (found in an upper slice)
    for kind, item in filter(None, map_items(_stem_of_candidate, len(state.candidates), state, cfg.workers, progress)):
        (measured if kind == "measured" else hidden).append(item)
    return measured, hidden


def finish_stems(state: "_Shared", measured: list, hidden: list, stand: StandFigures) -> list[Tree]:
    """Steps 3c–8 with the stand's figures: sections, taper, duplicates, crowns, heights,
    crown bases, volumes, the reference slices; the Tree rows."""
    cfg, m, xyz, hag, ground = state.cfg, state.cfg.measure, state.xyz, state.hag, state.ground
    candidates = state.candidates
    taper = stand.taper
    # a breast-height fit far rougher than the plot's bark: a shrub or a neighbour's branch
    # across the slab
    state.measured, state.taper, state.rough = measured, taper, ROUGH_FACTOR * stand.noise_m
    state.swell = stand.swell
    above = map_items(_section_of_stem, len(measured), state, cfg.workers)
    # without a section: a rough breast-height fit is replaced by the stem above it carried
    # down along the taper; a smooth one is blended with it
    kept = []
    for sm, c in zip(measured, above):
        t = stem_taper(sm, taper, cfg)
        if c is not None:
            sm.dbh = c
        elif sm.dbh.rmse > state.rough and dbh_from_taper(sm.slices, sm.axis, t or 0.0, cfg) is not None:
            hidden.append((sm.slices, sm.axis, sm.column))
            continue
        elif t is not None:
            blend_with_taper(sm, t, cfg)
        kept.append(sm)
    measured = kept
    for slices, axis, col in hidden:
        c = dbh_from_taper(slices, axis, 0.0 if taper is None else taper, cfg)
        if c is not None:
            sm = _stem_at(c, axis, slices, float("nan"), col, ground, cfg)
            if sm is not None:
                sm.quality *= 0.5  # extrapolated, not measured
                measured.append(sm)
    measured = remove_duplicates(measured)
    candidates_spacing = stand.spacing_m
    if not measured:
        raise NoTreesError(
            f"{len(candidates)} stem candidate(s) in the detection slice, but none gives a trunk "
            f"circle at {m.breast_height_m:g} m above ground with DBH {cfg.stems.min_dbh_cm:g}–"
            f"{cfg.stems.max_dbh_cm:g} cm (shrubs or saplings only?)")
    axes = [s.axis for s in measured]
    radii = np.array([s.dbh.r for s in measured])
    # the candidate axes of every column point, once (the columns overlap), in a thread beside
    # the crown assignment (both read the axes only)
    in_col = np.zeros(len(xyz), bool)
    for sm in measured:
        in_col[sm.column] = True
    union = np.flatnonzero(in_col)
    candidates_of_columns = Background(axis_candidates, xyz[union, :2], axes, 4, 1)
    heights, visible = assign_crowns(xyz, hag, axes, radii, cfg)
    trees: list[Tree] = []
    where = np.zeros(len(xyz), np.int64)
    where[union] = np.arange(len(union))
    cand_all = candidates_of_columns.result()
    state.measured, state.axes, state.radii = measured, axes, radii
    state.cand_all, state.where = cand_all, where
    state.voxel = max(0.05, 2.0 * candidates_spacing)
    for t, sm in enumerate(measured):
        H = float(heights[t]) if np.isfinite(heights[t]) else None
        if H is not None and H < m.breast_height_m:
            H = None
        sm.height_m, sm.top_visible = H, (bool(visible[t]) if H is not None else None)
    for sm, (base, volume) in zip(measured, map_items(_crown_and_volume_of_stem, len(measured), state, cfg.workers)):
        sm.crown_base_m, sm.volume_m3 = base, volume
    # a stem is many times taller than thick; a ring of foliage, a stump or a boulder is not
    measured = [sm for sm in measured if sm.height_m is None or sm.height_m >= MIN_SLENDERNESS * 2 * sm.dbh.r]
    if not measured:
        raise NoTreesError(f"{len(candidates)} stem candidate(s), but every one is less than "
                           f"{MIN_SLENDERNESS:g} times as tall as thick (stumps, boulders or shrubs?)")
    state.measured = measured
    refs = map_items(reference_of_stem, len(measured), state, cfg.workers) if m.reference_slices_m else None
    order = sorted(range(len(measured)), key=lambda i: (measured[i].dbh.cy, measured[i].dbh.cx))
    for k, i in enumerate(order, start=1):
        sm = measured[i]
        lean_axis = fit_axis(sm.slices, sm.axis.z0)
        tree = Tree(
            tree_id=k, x=sm.dbh.cx, y=sm.dbh.cy, z_ground=sm.axis.z0, dbh_cm=200 * sm.dbh.r,
            height_m=sm.height_m, crown_base_m=sm.crown_base_m, volume_m3=sm.volume_m3,
            n_points=int(sm.dbh.n), fit_rmse_cm=100 * sm.dbh.rmse, quality=sm.quality,
            lean_deg=lean_axis.lean_deg, arc_deg=sm.dbh.arc_deg, top_visible=sm.top_visible)
        trees.append(_with_reference(tree, refs[i]) if refs is not None else tree)
    return trees


def label_points(xyz: np.ndarray, hag: np.ndarray, trees: list[Tree], tolerance_m: float = 0.05,
                 index: ColumnIndex | None = None) -> np.ndarray:
    """tree_id of every stem point (0 = none): points within the breast-height radius (1.3×
    below 1 m: butt swell) plus ``tolerance_m`` of the breast-height centre, widened by the lean (whose direction a Tree
    row does not keep), from the ground to the crown base (or the top)."""
    labels = np.zeros(len(xyz), np.uint32)
    if not trees or not len(xyz):
        return labels
    index = index or ColumnIndex(xyz[:, :2])
    for t in trees:
        r_bh = t.dbh_cm / 200.0
        top = t.crown_base_m or t.height_m or 20.0
        lean = np.tan(np.radians(t.lean_deg or 0.0))
        col = index.query(t.x, t.y, r_bh * 1.3 + tolerance_m + lean * max(top - 1.3, 1.3))
        h = hag[col]
        r = np.where(h < 1.0, 1.3 * r_bh, r_bh)  # the stem only narrows above; butt swell below
        d = np.hypot(xyz[col, 0] - t.x, xyz[col, 1] - t.y)
        stem = (h > 0) & (h <= top) & (d <= r + tolerance_m + lean * np.abs(h - 1.3))
        labels[col[stem]] = t.tree_id
    return labels
