"""Remeasurement step 2: the same trees found again — transform, one-to-one matching, status.

2a. **Transform** new → old frame from the trees themselves: the stem constellations of the
    station registration (``register.constellation``: congruent triangles, pairing score, least
    squares, the chance false-alarm test), tried with widening tolerances (scans agree to a few
    cm, taped tallies to decimetres) until a match is clearly better than chance. When both
    campaigns are georeferenced in one CRS, that transform is the start and the trees refine
    it (an ICP on stem centres); the global search is the fallback.
2b. **Gate** from the fit: first a few times the constellation pairs' RMS distance, then
    3.7 σ of the matched trees' position differences (σ from their median), until it settles.
2c. **One-to-one matching** within the gate (``evaluate.match_trees``: optimal assignment), the
    cost penalising a DBH change far from the stand's median growth; a pair whose DBH shrank or
    grew beyond anything a tree does is not the same tree.
2d. **Status**: matched → survivor; an old tree unmatched inside the area the new campaign
    covers → dead/removed; a new tree unmatched inside the old campaign's area → ingrowth when
    it is small enough to have crossed the threshold in the period, else ``missed`` (a tree the
    old campaign did not record); trees outside the common area → ``outside``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from ..config import RegisterConfig
from ..errors import RegistrationError, StemmapError
from ..evaluate import TreeSet, align_rigid, match_trees
from ..geometry.rigid import apply
from ..register.constellation import match_constellations
from ..stems.station_map import StemMap

TOLERANCES_M = (0.15, 0.35, 0.7)  # constellation tolerances tried in turn, m (wider: chance wins)
MAX_HYPOTHESES = 150_000  # transforms scored per tolerance (a random choice of the congruent ones)
GATE_FACTOR = 4.0  # first matching gate = this × the RMS distance of the constellation's pairs
GATE_SIGMAS = 3.7  # the final gate: this many σ of the matched trees' position differences
GATE_RANGE_M = (0.25, 1.5)


@dataclass
class Settings:
    """Matching and plausibility settings (units in the names)."""
    gate_m: float | None = None            # matching gate (None: from the fit)
    dbh_error_cm: float = 1.0              # σ of one DBH measurement, cm
    max_growth_cm_per_year: float = 1.5    # fastest plausible DBH growth, cm/yr
    height_loss_m: float = 3.0             # a height loss above this is flagged (a broken top), m
    dbh_weight_m_per_cm: float = 0.03      # matching cost of 1 cm off the median growth, m


@dataclass
class Correspondence:
    """The frame link and the matched pairs: ``T`` maps new-frame xy onto the old frame."""
    T: np.ndarray
    pairs: np.ndarray          # (M, 2) indices (old, new)
    distance_m: np.ndarray     # (M,) centre distance after the transform
    gate_m: float
    method: str
    anchor_pairs: int          # pairs of the constellation (or georeference) fit
    anchor_rmse_m: float
    false_alarms: float | None

    def to_dict(self) -> dict:
        return {"method": self.method, "yaw_deg": float(np.degrees(np.arctan2(self.T[1, 0], self.T[0, 0]))),
                "tx_m": float(self.T[0, 2]), "ty_m": float(self.T[1, 2]), "matrix_new_to_old": self.T.tolist(),
                "gate_m": self.gate_m, "n_pairs": int(len(self.pairs)),
                "rmse_m": float(np.sqrt(np.mean(self.distance_m ** 2))) if len(self.distance_m) else None,
                "anchor_pairs": self.anchor_pairs, "anchor_rmse_m": self.anchor_rmse_m,
                "false_alarms": self.false_alarms}


def _stem_map(t: TreeSet) -> StemMap:
    return StemMap(t.xy.astype(float), np.nan_to_num(t.dbh_cm, nan=0.0) / 200.0, np.zeros(len(t), int),
                   np.zeros(len(t)))


def constellation_transform(old: TreeSet, new: TreeSet, seed: int = 0):
    """Step 2a: the global search, widening the tolerance until a match beats chance."""
    ref, cur = _stem_map(old), _stem_map(new)
    last = None
    for tol in TOLERANCES_M:
        cfg = RegisterConfig(pair_tolerance_m=tol, congruence_tolerance_m=1.5 * tol, triangles=6000, min_pairs=5)
        try:
            m = match_constellations(ref, cur, cfg, rng=np.random.default_rng(seed), max_hypotheses=MAX_HYPOTHESES)
        except RegistrationError as exc:
            last = exc
            continue
        return m.T, len(m.pairs), m.rmse, m.false_alarms
    raise StemmapError("the two campaigns share no recognisable group of trees (no match of stem "
                       f"constellations better than chance: {last}); are they the same plot?")


def find_correspondence(old: TreeSet, new: TreeSet, settings: Settings, start: np.ndarray | None = None,
                        years: float | None = None, seed: int = 0) -> Correspondence:
    """Steps 2a–2c (``years``: the period, which bounds the DBH growth a pair may show)."""
    if len(old) < 3 or len(new) < 3:
        raise StemmapError(f"too few trees to find the plot again ({len(old)} old, {len(new)} new; need 3)")
    T, method, fa = None, "constellations", None
    if start is not None:  # georeferenced: refine the CRS link from the trees
        try:
            al = align_rigid(new, old, gate_m=0.5, search_m=3.0, start=start)
            if al.n_pairs >= max(5, 0.3 * min(len(old), len(new))):
                T, n_anchor, rmse, method = al.T, al.n_pairs, al.rmse_m, "georeference + trees"
        except StemmapError:
            T = None
    if T is None:
        T, n_anchor, rmse, fa = constellation_transform(old, new, seed)
    gate = settings.gate_m or float(np.clip(GATE_FACTOR * rmse, *GATE_RANGE_M))
    for _ in range(4 if settings.gate_m is None else 1):
        # the ICP on stem centres at the gate (all trees, not only the anchors), then the gate
        # from the matched distances (Rayleigh: σ = median / 1.1774; 99.9 % within 3.7 σ)
        T = align_rigid(new, old, gate_m=gate, search_m=gate, start=T).T
        pairs, dist = match_one_to_one(old, new, T, gate, settings, years=None)
        if settings.gate_m is not None or len(dist) < 5:
            break
        g = float(np.clip(GATE_SIGMAS * np.median(dist) / 1.1774, *GATE_RANGE_M))
        if abs(g - gate) < 0.02:
            break
        gate = g
    if len(pairs) >= 3:
        from ..geometry.rigid import kabsch
        T = kabsch(new.xy[pairs[:, 1]], old.xy[pairs[:, 0]])
    pairs, dist = match_one_to_one(old, new, T, gate, settings, years)
    return Correspondence(T, pairs, dist, gate, method, int(n_anchor), float(rmse), fa)


def match_one_to_one(old: TreeSet, new: TreeSet, T: np.ndarray, gate: float, settings: Settings,
                     years: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Step 2c: optimal one-to-one pairs (old, new) within the gate; DBH changes beyond what a
    tree does are not admitted, those far from the stand's median growth cost more."""
    p = apply(T, new.xy)
    d_old = np.nan_to_num(old.dbh_cm, nan=0.0)
    d_new = np.nan_to_num(new.dbh_cm, nan=0.0)
    cap = settings.max_growth_cm_per_year * (years if years else 30.0)
    err = 3.0 * np.sqrt(2.0) * settings.dbh_error_cm

    def admissible(i, j):  # i: new, j: old
        g = d_new[i] - d_old[j]
        return (g >= -np.maximum(err + 2.0, 0.25 * d_old[j])) & (g <= cap + err)

    # first pass for the stand's median growth, second with the cost centred on it
    i, j, _ = match_trees(p, old.xy, d_new, d_old, gate, 0.0, admissible)
    shift = float(np.median(d_new[i] - d_old[j])) if len(i) else 0.0
    i, j, dist = match_trees(p, old.xy, d_new - shift, d_old, gate, settings.dbh_weight_m_per_cm, admissible)
    return np.column_stack([j, i]).astype(int).reshape(-1, 2), dist


# ------------------------------------------------------------------------------------ areas
def covered_region(xy: np.ndarray) -> np.ndarray:
    """The area a campaign covered: the convex hull of its trees widened by half the median
    spacing of neighbouring stems (as the inventory's stand area); (K, 2) polygon vertices."""
    if len(xy) < 3:
        raise StemmapError("too few trees to outline the campaign's area (need 3)")
    d, _ = cKDTree(xy).query(xy, k=2)
    b = 0.5 * float(np.median(d[:, 1]))
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = (xy[:, None, :] + b * np.stack([np.cos(ang), np.sin(ang)], -1)[None]).reshape(-1, 2)
    try:
        h = ConvexHull(ring)
    except QhullError:
        raise StemmapError("the campaign's trees stand on a line: no area to compare") from None
    return ring[h.vertices]


def inside(poly: np.ndarray, xy: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MplPath

    if len(xy) == 0:
        return np.zeros(0, bool)
    return MplPath(poly).contains_points(np.asarray(xy, float))


def region_area_m2(polys: list[np.ndarray], cell: float = 0.1) -> float:
    """Area of the intersection of polygons (a raster of ``cell``), m²."""
    lo = np.max([p.min(0) for p in polys], axis=0)
    hi = np.min([p.max(0) for p in polys], axis=0)
    if np.any(hi <= lo):
        return 0.0
    gx = np.arange(lo[0] + cell / 2, hi[0], cell)
    gy = np.arange(lo[1] + cell / 2, hi[1], cell)
    g = np.column_stack([a.ravel() for a in np.meshgrid(gx, gy)])
    ok = np.ones(len(g), bool)
    for p in polys:
        ok &= inside(p, g)
    return float(ok.sum() * cell * cell)


def circle(centre, radius: float, n: int = 180) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])


# ----------------------------------------------------------------------------------- status
def in_region(xy: np.ndarray, region: list[np.ndarray]) -> np.ndarray:
    """Mask of the points inside every polygon of ``region`` (the common area)."""
    return np.all([inside(p, xy) for p in region], axis=0)


def classify(new: TreeSet, corr: Correspondence, in_old: np.ndarray, in_new: np.ndarray, years: float,
             min_dbh_cm: float, settings: Settings) -> tuple[np.ndarray, np.ndarray]:
    """Step 2d: status of every old tree and every new tree (arrays of strings); ``in_old``,
    ``in_new``: which trees stand in the common area."""
    s_old = np.full(len(in_old), "outside", object)
    s_new = np.full(len(new), "outside", object)
    s_old[corr.pairs[:, 0]] = "survivor"
    s_new[corr.pairs[:, 1]] = "survivor"
    s_old[(s_old == "outside") & in_old] = "dead"
    free = (s_new == "outside") & in_new
    cap = min_dbh_cm + settings.max_growth_cm_per_year * years + 2.0 * settings.dbh_error_cm
    small = np.nan_to_num(new.dbh_cm, nan=np.inf) <= cap
    s_new[free & small] = "ingrowth"
    s_new[free & ~small] = "missed"
    return s_old, s_new
