"""DBH from the stem section just above breast height (step 3h of :mod:`.measure`).

One slab at 1.3 m holds few points on a stem far from every station, and its circle is the
local curvature of whatever arc the stations saw. The section above it holds many more:

1. ``section_circles`` — thin slabs every ``SLICE_STEP_M`` PERPENDICULAR to the axis from
   ``SECTION_M[0]`` to ``SECTION_M[1]`` above breast height; in each the robust circle from the
   radius the DBH and the taper predict (branches, mixed pixels and blooming at the silhouette
   rejected by the asymmetric k·σ bounds); a slab whose radius strays more than
   ``MAX_STRAY`` from the prediction (a whorl, a shrub) is dropped.
2. ``fit_common_ovality`` — real stems are oval (axis ratios 0.9–1.0 are common), so a circle
   fitted to a partial arc measures the curvature of the side that was seen, not the stem.
   Where the stations saw most of the circumference (``OVAL_MIN_ARC_DEG``), every slab's
   centre and mean radius and ONE second harmonic of the cross-section shared by all slabs,
   ``ρ(φ) = r_j + a cos 2φ + b sin 2φ``, are fitted together by Gauss–Newton (the slabs'
   3×3 blocks eliminated by their Schur complement), with a ridge prior of
   ``OVALITY_PRIOR`` · r on (a, b). The mean radius r_j is the area-equivalent radius to first
   order. Once ``strong_returns`` has removed the blooming at the silhouette edges the fit is
   made on any arc (on a narrow one the prior keeps the section near a circle, whose curvature
   is all a one-sided view can tell); without intensities only where the arcs reach
   ``OVAL_MIN_ARC_DEG``, since the blooming would otherwise pass for ovality.
3. ``dbh_from_section`` — the radii carried down to breast height along the stem's taper; the
   median is the DBH radius.
4. ``dbh_around_breast_height`` — the same section taken ``AROUND_M`` breast height, where the
   taper's errors cancel and a basal swell is measured, not extrapolated (the section above
   alone ran 0.3–0.6 cm low on the simulated handheld maps); it is used where the stem was seen
   all round there (``AROUND_MIN_ARC_DEG``: a walk round the tree; partial arcs from a few
   stations are better served by the longer section above) and it is not more than ``SPOILT``
   wider than the section above, a sign of the undergrowth or a shrub at breast height (which
   only ever widens a circle). "Wider" allows for the stand's butt swell at breast height
   (``measure.breast_height_swell``: stems flare towards the foot by as much as their species
   and site make them), and the section above, where it is used, is widened by it.

``strong_returns`` leaves out beforehand the returns of beams that were only partly on the
bark or grazed it — at the silhouette edges, where the beam footprint makes a stem look wider
(blooming) and mixed pixels lie between the stem and the background: they return markedly
less energy than the same station's returns from the face of the stem.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .axis import StemAxis, axis_frame
from .detect import fast_median, refine_circle

SECTION_M = (0.3, 2.5)  # the slabs' span above breast height, m
AROUND_M = (-0.5, 0.5)  # the slabs' span around breast height, m
AROUND_MIN_ARC_DEG = 270.0  # the section around breast height needs the stem seen this far round, degrees
SPOILT = 0.05  # the section around breast height is spoilt when it is this much (relative) wider than the one above
SLICE_STEP_M = 0.1  # spacing (and thickness) of the slabs along the axis, m
MAX_STRAY = 0.2  # a slab radius farther than this (relative) from the prediction is dropped
MIN_SLABS = 3
OVAL_MIN_ARC_DEG = 200.0  # without intensities the slabs' arcs cover this much for the ovality fit, degrees
OVALITY_PRIOR = 0.01  # prior σ of the second harmonic's amplitude relative to the radius
K_OUT = 2.0  # outward residuals beyond this many σ are rejected (mixed pixels, blooming)
WEAK_RETURN = 0.5  # returns below this fraction of the station's median intensity on the stem are left out


def strong_returns(intensity: np.ndarray | None, source: np.ndarray | None,
                   fraction: float = WEAK_RETURN) -> np.ndarray | None:
    """Mask of the returns with an intensity of at least ``fraction`` of the median of the
    same station's (``source``) returns (so never more than half of them go, whatever the
    sensor's scaling); None without intensities (or when they are all equal: a cloud that
    carries none)."""
    if intensity is None or len(intensity) == 0 or np.ptp(intensity) == 0:
        return None
    inten = np.asarray(intensity, float)
    if source is None:
        return inten >= fraction * np.median(inten)
    keep = np.zeros(len(inten), bool)
    for k in np.unique(source):
        m = source == k
        keep[m] = inten[m] >= fraction * np.median(inten[m])
    return keep


@dataclass
class Slabs:
    """The circles of the section's slabs (step 1), in the axis frame at breast height."""
    uv: np.ndarray  # (N, 2) the points
    sid: np.ndarray  # (N,) the slab of each point (-1: none)
    circles: np.ndarray  # (m, 3) cx, cy, r
    offsets: np.ndarray  # (m,) the slabs' heights above breast height, m
    arcs: np.ndarray  # (m,) the circles' arcs, degrees
    n: np.ndarray  # (m,) their inliers
    rmse: np.ndarray  # (m,) their residuals, m

    def within(self, span: tuple[float, float]) -> "Slabs":
        """The slabs ``span`` m from breast height (their points' slab numbers renumbered)."""
        keep = (self.offsets >= span[0] - 1e-9) & (self.offsets <= span[1] + 1e-9)
        renumber = np.full(len(keep) + 1, -1)  # (its last entry serves the points of no slab, sid −1)
        renumber[np.flatnonzero(keep)] = np.arange(np.count_nonzero(keep))
        return Slabs(self.uv, renumber[self.sid], self.circles[keep], self.offsets[keep], self.arcs[keep],
                     self.n[keep], self.rmse[keep])


class SectionFit(NamedTuple):
    r: float  # breast-height radius, m
    arc_deg: float  # median arc of the slabs
    n_points: int  # inliers of all slabs
    rmse: float  # residual of the slab circles, m


def section_circles(p: np.ndarray, axis: StemAxis, r_bh: float, taper: float, hb: float, band: float,
                    k: float, span: tuple[float, float] = SECTION_M) -> Slabs:
    """Step 1: circles of the perpendicular slabs ``span`` m from breast height."""
    s, uv, _, _ = axis_frame(p, axis, hb)
    offsets = np.arange(span[0], span[1] + 1e-9, SLICE_STEP_M)
    slab = np.floor((s - offsets[0]) / SLICE_STEP_M + 0.5).astype(np.int64)
    slab[(slab < 0) | (slab >= len(offsets))] = -1
    fits, used, sid = [], [], np.full(len(p), -1)
    for j in np.unique(slab[slab >= 0]):
        m = np.flatnonzero(slab == j)
        if len(m) < 8:
            continue
        r0 = r_bh + taper * offsets[j]
        c = refine_circle(uv[m], (0.0, 0.0, r0), 2 * band, k, k_out=K_OUT)
        if c is None or abs(c.r - r0) > MAX_STRAY * r0:
            continue
        sid[m] = len(fits)
        fits.append(c)
        used.append(offsets[j])
    return Slabs(uv, sid, np.array([(c.cx, c.cy, c.r) for c in fits]).reshape(-1, 3), np.array(used),
                 np.array([c.arc_deg for c in fits]), np.array([c.n for c in fits], int),
                 np.array([c.rmse for c in fits]))


def fit_common_ovality(uv: np.ndarray, sid: np.ndarray, circles: np.ndarray, band: float, k: float,
                       k_out: float = K_OUT, prior: float = OVALITY_PRIOR,
                       iterations: int = 12) -> tuple[np.ndarray, np.ndarray] | None:
    """Step 2: the slabs' centres and mean radii with one second harmonic shared by all.

    ``uv``, ``sid``: the points and their slab (every sid ≥ 0); ``circles`` (m, 3) the start.
    Returns (circles (m, 3) with the mean radii, (a, b) the harmonic in m) or None when the
    system is singular or too few points stay."""
    m = len(circles)
    C = circles.astype(float).copy()
    ab = np.zeros(2)
    sigma = band
    e = np.hypot(uv[:, 0] - C[sid, 0], uv[:, 1] - C[sid, 1]) - C[sid, 2]
    inl = np.abs(e) <= 2 * band
    for _ in range(iterations):
        if inl.sum() < 6 * m:
            return None
        q, j = uv[inl], sid[inl]
        dx, dy = q[:, 0] - C[j, 0], q[:, 1] - C[j, 1]
        d = np.maximum(np.hypot(dx, dy), 1e-9)
        phi = np.arctan2(dy, dx)
        h = np.column_stack([np.cos(2 * phi), np.sin(2 * phi)])
        res = d - C[j, 2] - h @ ab
        Jc = -np.column_stack([dx / d, dy / d, np.ones_like(d)])  # d res / d (cx, cy, r)
        Jh = -h  # d res / d (a, b)
        # normal equations: per-slab 3×3 blocks A, couplings B (3×2), shared 2×2 D
        A = np.stack([np.stack([np.bincount(j, Jc[:, a] * Jc[:, b], minlength=m) for b in range(3)], -1)
                      for a in range(3)], 1)
        B = np.stack([np.stack([np.bincount(j, Jc[:, a] * Jh[:, b], minlength=m) for b in range(2)], -1)
                      for a in range(3)], 1)
        gc = -np.stack([np.bincount(j, Jc[:, a] * res, minlength=m) for a in range(3)], -1)
        D = Jh.T @ Jh
        gh = -Jh.T @ res
        lam = (sigma / (prior * float(np.median(C[:, 2])))) ** 2
        D = D + lam * np.eye(2)
        gh = gh - lam * ab
        A = A + 1e-12 * np.eye(3)
        try:
            AiB = np.linalg.solve(A, B)  # (m, 3, 2)
            Aig = np.linalg.solve(A, gc[..., None])[..., 0]  # (m, 3)
            S = D - np.einsum("mai,maj->ij", B, AiB)
            dab = np.linalg.solve(S, gh - np.einsum("mai,ma->i", B, Aig))
        except np.linalg.LinAlgError:
            return None
        dC = Aig - AiB @ dab
        C += dC
        ab += dab
        dx, dy = uv[:, 0] - C[sid, 0], uv[:, 1] - C[sid, 1]
        phi = np.arctan2(dy, dx)
        e = np.hypot(dx, dy) - C[sid, 2] - ab[0] * np.cos(2 * phi) - ab[1] * np.sin(2 * phi)
        med = fast_median(e[inl])
        sigma = max(1.4826 * fast_median(np.abs(e[inl] - med)), 0.002)
        new = (e >= med - k * sigma) & (e <= med + k_out * sigma)
        if np.array_equal(new, inl) and max(np.abs(dC).max(), np.abs(dab).max()) < 1e-5:
            break
        inl = new
    return C, ab


def section_radius(sl: Slabs, taper: float, band: float, k: float,
                   min_oval_arc_deg: float = OVAL_MIN_ARC_DEG) -> SectionFit | None:
    """Steps 2–3 on the slabs ``sl``: the breast-height radius; None with fewer than
    ``MIN_SLABS`` slabs."""
    if len(sl.circles) < MIN_SLABS:
        return None
    circles = sl.circles
    arc = float(np.median(sl.arcs))
    if arc >= min_oval_arc_deg:
        use = sl.sid >= 0
        fit = fit_common_ovality(sl.uv[use], sl.sid[use], circles, band, k)
        if fit is not None and np.all(np.abs(fit[0][:, 2] - circles[:, 2]) <= MAX_STRAY * circles[:, 2]):
            circles = fit[0]
    return SectionFit(float(np.median(circles[:, 2] - taper * sl.offsets)), arc, int(sl.n.sum()),
                      float(np.sqrt(np.mean(sl.rmse ** 2))))


def dbh_from_section(p: np.ndarray, axis: StemAxis, r_bh: float, taper: float, hb: float, band: float,
                     k: float, min_oval_arc_deg: float = OVAL_MIN_ARC_DEG,
                     span: tuple[float, float] = SECTION_M) -> SectionFit | None:
    """Steps 1–3: the breast-height radius from the section ``span`` m from breast height."""
    return section_radius(section_circles(p, axis, r_bh, taper, hb, band, k, span), taper, band, k,
                          min_oval_arc_deg)


def dbh_around_breast_height(p: np.ndarray, axis: StemAxis, r_bh: float, taper: float, hb: float,
                             band: float, k: float, min_oval_arc_deg: float = OVAL_MIN_ARC_DEG,
                             swell: float = 0.0) -> SectionFit | None:
    """Step 4: the section around breast height where it was seen all round and is not spoilt,
    else the section above it widened by the stand's butt swell at breast height ``swell``
    (relative; what the taper carried down from above misses); None when the section above
    gives none: nothing to tell a spoilt section by. The slabs of both are fitted once."""
    slabs = section_circles(p, axis, r_bh, taper, hb, band, k, (AROUND_M[0], SECTION_M[1]))
    above = section_radius(slabs.within(SECTION_M), taper, band, k, min_oval_arc_deg)
    around = section_radius(slabs.within(AROUND_M), taper, band, k, min_oval_arc_deg)
    if above is None:
        return None
    if around is not None and around.arc_deg >= AROUND_MIN_ARC_DEG and around.r <= (1 + swell + SPOILT) * above.r:
        return around
    return above._replace(r=above.r * (1 + swell))
