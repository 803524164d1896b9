"""The same stand scanned again years later: growth, mortality and ingrowth between two TLS
campaigns (``stemmap simulate tls-slope --grow YEARS``).

:func:`run_tls_growth` writes ``OUT/campaign_1/`` (exactly what :func:`.scenarios.run_tls` writes
for the seed and options, stations dated ``date``), ``OUT/campaign_2/`` (the grown stand scanned
from the same number of stations placed afresh, new headings, its own output frame, dated
``date + years``), ``OUT/truth_growth.csv`` (tree by tree: survivor / dead / ingrowth, positions
in both output frames, DBH, height and volume at both dates) and ``OUT/truth_growth.json``
(counts, dates and ``T_2_to_1``: campaign-2 output-frame xy → campaign-1 output-frame xy).

The growth model (:func:`grow_stand`), per year over ``years`` (constant rates):

1. mortality: a share ``mortality`` of all trees (plot and surround) dies, drawn without
   replacement with weights ∝ (d_max / d)^1.5 (suppressed small trees die first); about half of
   the dead lie on the ground as a log (radius 0.9 r_bh, length min(h, 10 m), from the base);
2. survivors: ΔDBH = 0.3 cm/yr × (d / mean d)^0.8 × LN(0, 0.35); Δh = 0.3 m/yr × (h / h_dom)
   × LN(0, 0.3) (h_dom: mean height of the 100 thickest trees per ha); the crown base rises
   0.1–0.2 m/yr (kept ≥ 2 m below the top); ≈ 3 % (≥ 1 of ≥ 30) lose 3–6 m of their top
   (the stem cut there, ``broken_top``). Position, lean, cross-section, bark and taper shape
   (``taper_p``, ``swell``) stay; the taper and the branches are rebuilt (:func:`regrow`);
3. ingrowth: round(ingrowth × n) new trees of DBH 8–11 cm, height from the stand's Näslund
   curve + noise, first where saplings stood (they leave the sapling list), then at new
   positions ≥ 1 m from every stem; ids continue after the largest id;
4. undergrowth: the remaining saplings grow (≤ 6.9 cm, ≤ 6 m), shrubs are redrawn (same rules),
   the dead wood stays and the new logs join it. The terrain is the same.
"""
from __future__ import annotations

import datetime
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import StemmapError
from ..io.atomic import write_text
from ..progress import no_step
from .raycast import build_scene
from .scenarios import (_csv, build_tls_world, clear_stations, parse_date, place_stations,
                        station_poses, tls_options, tls_sensor, write_tls)
from .stand import (PLOT_RADIUS, Stand, Stem, axis_base, draw_shrubs, fit_height_curve, grow_branches,
                    hardcore_positions, make_stem, naslund, stem_taper)
from .terrain import Terrain

DEFAULT_DATE = "2020-06-15"
GROWTH_COLUMNS = ["tree_id", "status", "x_1", "y_1", "x_2", "y_2", "dbh_1_cm", "dbh_2_cm", "height_1_m",
                  "height_2_m", "volume_1_m3", "volume_2_m3", "in_plot", "in_belt", "broken_top"]


@dataclass
class Growth:
    """What happened to the trees: ids of the survivors, the dead, the ingrowth, the broken tops
    and of the dead left as logs."""
    survivors: list[int] = field(default_factory=list)
    dead: list[int] = field(default_factory=list)
    ingrowth: list[int] = field(default_factory=list)
    broken_top: list[int] = field(default_factory=list)
    logs: list[int] = field(default_factory=list)
    from_saplings: list[int] = field(default_factory=list)  # ingrowth ids that stand where a sapling was


def later_date(date: datetime.date, years: float) -> datetime.date:
    """``date`` + ``years``: whole years keep the month and day (29 Feb → 28 Feb), a fractional
    part adds round(fraction × 365.25) days."""
    whole = int(np.floor(years))
    y = date.year + whole
    try:
        d = date.replace(year=y)
    except ValueError:  # 29 February in a common year
        d = date.replace(year=y, day=28)
    return d + datetime.timedelta(days=int(round((years - whole) * 365.25)))


# ---------------------------------------------------------------- one stem

def regrow(stem: Stem, terrain: Terrain, dbh_cm: float, height_m: float, crown_base_m: float | None = None,
           top_m: float | None = None, crown_radius_m: float | None = None) -> Stem:
    """The same stem at a new DBH and height (step 2): axis, position (the axis through (x, y) at
    1.3 m above the smooth ground), cross-section, bark and taper shape (``taper_p``, ``swell``) are
    kept, the breakpoints and radii rebuilt (:func:`.stand.stem_taper`). ``top_m`` < ``height_m``:
    a broken top, the stem is cut at ``top_m`` above the ground (a flat top of the radius there).
    Branches are dropped (regrow them with :func:`.stand.grow_branches`)."""
    u = stem.axis
    zg, base, s_bh = axis_base(terrain, stem.x, stem.y, u)
    length = (zg + height_m - base[2]) / u[2]
    s, r = stem_taper(length, s_bh, dbh_cm / 200.0, stem.taper_p, stem.swell, fine=stem.kind == "tree",
                      swell_m=stem.swell_m)
    if top_m is not None and top_m < height_m:
        cut = (zg + top_m - base[2]) / u[2]
        r_cut = float(np.interp(cut, s, r))
        keep = (s < cut - 0.1) | (s == s_bh)
        s, r = np.append(s[keep], cut), np.append(r[keep], r_cut)
        height_m = top_m
    cb = stem.crown_base_m if crown_base_m is None else crown_base_m
    cr = stem.crown_radius_m if crown_radius_m is None else crown_radius_m
    return replace(stem, z_ground=zg, dbh_cm=float(dbh_cm), height_m=float(height_m), crown_base_m=float(cb),
                   crown_radius_m=float(cr), base=base, s=s, r=r, s_bh=float(s_bh),
                   branches=np.zeros((0, 7)), stubs=0)


# ---------------------------------------------------------------- the stand

def grow_stand(rng: np.random.Generator, terrain: Terrain, stand: Stand, years: float, mortality: float = 0.2,
               ingrowth: float = 0.1, r_all: float = PLOT_RADIUS, *, shrubs_per_ha: float = 300.0,
               near_stem_shrub_fraction: float = 0.35, max_lean_deg: float = 5.0, bark_m: float | None = None,
               branches: bool = True) -> tuple[Stand, Growth]:
    """The stand ``years`` later (steps 1–4 of the module docstring); ``r_all``: radius of the
    vegetated disc (plot and surround). ``stand`` is not changed."""
    r_grow, r_mort, r_log, r_in, r_br, r_sap, r_shrub = rng.spawn(7)
    trees = stand.trees
    n = len(trees)
    rec = Growth()
    if n == 0:
        return replace(stand), rec
    d = np.array([t.dbh_cm for t in trees])
    h = np.array([t.height_m for t in trees])
    cb = np.array([t.crown_base_m for t in trees])

    # 1. mortality, favouring small trees
    n_dead = int(np.floor(mortality * n + 0.5))
    w = (d.max() / d) ** 1.5
    dead = np.zeros(n, bool)
    dead[r_mort.choice(n, n_dead, replace=False, p=w / w.sum())] = True

    # 2. growth of every tree (drawn for all; applied to the survivors)
    inc_d = 0.3 * (d / d.mean()) ** 0.8 * r_grow.lognormal(0.0, 0.35, n)
    n_dom = int(np.clip(round(100 * np.pi * r_all ** 2 / 1e4), 1, n))
    h_dom = float(np.mean(h[np.argsort(-d)[:n_dom]]))
    inc_h = 0.3 * (h / h_dom) * r_grow.lognormal(0.0, 0.3, n)
    rise = r_grow.uniform(0.1, 0.2, n)
    d2 = d + inc_d * years
    h2 = h + inc_h * years
    drop = np.zeros(n)
    alive = np.flatnonzero(~dead)
    n_broken = int(np.floor(0.03 * len(alive) + 0.5))
    if len(alive) >= 30:
        n_broken = max(n_broken, 1)
    cand = alive[h2[alive] >= 12.0]  # tall enough to lose 3–6 m and keep a crown
    broken = r_grow.choice(cand, min(n_broken, len(cand)), replace=False) if len(cand) else np.zeros(0, int)
    drop[broken] = r_grow.uniform(3.0, 6.0, len(broken))
    top = h2 - drop
    cb2 = np.maximum(np.minimum(cb + rise * years, top - 2.0), 0.5)

    new_trees, xy_alive = [], []
    for i in alive:  # loop over survivors
        t = trees[i]
        # the crown widens with the DBH as in make_stem (0.5 + 0.045 d, at most 3.5 m)
        cr = max(t.crown_radius_m, min(t.crown_radius_m * (0.5 + 0.045 * d2[i]) / (0.5 + 0.045 * d[i]), 3.5))
        st = regrow(t, terrain, float(d2[i]), float(h2[i]), crown_base_m=float(cb2[i]),
                    top_m=float(top[i]) if drop[i] > 0 else None, crown_radius_m=float(cr))
        if branches:
            grow_branches(r_br, st)
        new_trees.append(st)
        xy_alive.append((t.x, t.y))
        rec.survivors.append(t.tree_id)
    rec.dead = [trees[i].tree_id for i in np.flatnonzero(dead)]
    rec.broken_top = sorted(trees[i].tree_id for i in broken)

    # fallen logs: about half of the dead, from the base in a random direction clear of the survivors
    logs = []
    sxy = np.asarray(xy_alive, float).reshape(-1, 2)
    srad = np.array([t.dbh_cm / 200 for t in new_trees])
    for i in np.flatnonzero(dead):
        if r_log.random() >= 0.5:
            continue
        t = trees[i]
        rad = 0.9 * t.dbh_cm / 200
        length = min(t.height_m, 10.0)
        a_xy = t.base[:2].astype(float)
        best, best_gap = None, -np.inf
        for ang in r_log.uniform(0, 2 * np.pi, 12):
            b_xy = a_xy + length * np.array([np.cos(ang), np.sin(ang)])
            gap = _segment_gap(a_xy, b_xy, sxy, srad + rad + 0.05)
            if gap > best_gap:
                best, best_gap = b_xy, gap
            if gap > 0:
                break
        a_z = float(terrain.z_at(a_xy[None])[0]) + rad * 0.8
        b_z = float(terrain.z_at(best[None])[0]) + rad * 0.8
        logs.append([a_xy[0], a_xy[1], a_z, best[0], best[1], b_z, rad])
        rec.logs.append(t.tree_id)

    # 3. ingrowth: where saplings stood, then at new positions ≥ 1 m from every stem
    n_in = int(np.floor(ingrowth * n + 0.5))
    a, b, sd = fit_height_curve(d, h)
    saplings = list(stand.saplings)
    k = min(n_in, len(saplings))
    take = set(int(j) for j in r_in.choice(len(saplings), k, replace=False)) if k else set()
    pos = [(saplings[j].x, saplings[j].y) for j in sorted(take)]
    saplings = [s for j, s in enumerate(saplings) if j not in take]
    if n_in > k:
        existing = np.array(xy_alive + pos + [(s.x, s.y) for s in saplings], float).reshape(-1, 2)
        more = hardcore_positions(r_in, n_in - k, lambda p: np.hypot(*p.T) <= r_all,
                                  (-r_all, r_all, -r_all, r_all), 1.0, existing=existing)
        pos += [tuple(p) for p in more]
    next_id = max(t.tree_id for t in trees) + 1
    for j, (x, y) in enumerate(pos):
        dd = round(float(r_in.uniform(8.0, 11.0)), 1)
        hh = float(max(naslund(dd, a, b) + r_in.normal(0, sd), 4.0))
        st = make_stem(r_in, terrain, next_id + j, "tree", x, y, dd, hh, max_lean_deg=max_lean_deg, bark_m=bark_m)
        st.field_tree, st.in_plot, st.height_measured = None, bool(np.hypot(x, y) <= PLOT_RADIUS), False
        if branches:
            grow_branches(r_br, st)
        new_trees.append(st)
        rec.ingrowth.append(st.tree_id)
        if j < k:
            rec.from_saplings.append(st.tree_id)

    # 4. undergrowth: saplings grow a little, shrubs anew, dead wood stays (plus the logs)
    grown = []
    for s in saplings:
        d_s = float(min(s.dbh_cm + r_sap.uniform(0.1, 0.3) * years, 6.9))
        h_s = float(min(s.height_m + r_sap.uniform(0.1, 0.3) * years, max(6.0, s.height_m)))
        grown.append(regrow(s, terrain, round(d_s, 1), h_s, crown_base_m=h_s * s.crown_base_m / s.height_m))
    shrubs = draw_shrubs(r_shrub, terrain, new_trees, r_all, shrubs_per_ha, near_stem_shrub_fraction)
    dead_wood = np.vstack([stand.deadwood.reshape(-1, 7), np.asarray(logs, float).reshape(-1, 7)])
    return Stand(new_trees, grown, shrubs, dead_wood, stand.plot, stand.radius_m), rec


def _segment_gap(a: np.ndarray, b: np.ndarray, pts: np.ndarray, clear: np.ndarray) -> float:
    """Smallest (distance from ``pts`` to the segment a–b) − ``clear`` (> 0: the segment is clear)."""
    if not len(pts):
        return np.inf
    ab = b - a
    f = np.clip((pts - a) @ ab / max(ab @ ab, 1e-12), 0, 1)
    dist = np.hypot(*(pts - (a + f[:, None] * ab)).T)
    return float(np.min(dist - clear))


# ---------------------------------------------------------------- two campaigns

def run_tls_growth(scenario: str, out_dir: str | Path, seed: int = 0, plot=None, steps=None, years: float = 10.0,
                   mortality: float = 0.2, ingrowth: float = 0.1, date=DEFAULT_DATE, station_shift_m: float = 2.0,
                   **options) -> dict:
    """Two TLS campaigns of the same stand ``years`` apart (module docstring): ``campaign_1/`` as
    :func:`.scenarios.run_tls` writes it (``options``: :class:`.scenarios.ScenarioOptions`), the
    grown stand in ``campaign_2/`` (stations shifted by up to ±``station_shift_m`` along and across
    the transect, then jittered, new headings), ``truth_growth.csv`` and ``truth_growth.json``."""
    years = float(years)
    if not 0 < years <= 50:
        raise StemmapError(f"years between the campaigns must be within (0, 50], not {years:g}")
    if not 0 <= mortality <= 0.9:
        raise StemmapError(f"mortality must be a fraction within 0–0.9, not {mortality:g}")
    if not 0 <= ingrowth <= 1:
        raise StemmapError(f"ingrowth must be a fraction within 0–1, not {ingrowth:g}")
    if not 0 <= station_shift_m <= 3:
        raise StemmapError("station_shift_m must be within 0–3 m (the world reaches 3 m beyond the first campaign's)")
    d1 = parse_date(DEFAULT_DATE if date is None else date)
    d2 = later_date(d1, years)
    opt1 = tls_options(scenario, {**options, "date": d1.isoformat()})
    opt2 = replace(opt1, date=d2.isoformat())
    t_start = time.time()
    out = Path(out_dir)
    step = steps.step if steps is not None else no_step

    with step("Building the stand"):
        w1 = build_tls_world(scenario, seed, plot, opt1)
        scene = build_scene(w1.stand, w1.terrain)
    s1 = write_tls(out / "campaign_1", w1, scene, steps=steps, t_start=t_start)
    del scene

    with step(f"Growing the stand for {years:g} years"):
        # generators apart from the first campaign's five (spawn keys 0–4 of the seed)
        r_grow, r_st, r_yaw, r_scan = np.random.default_rng(np.random.SeedSequence(seed).spawn(6)[5]).spawn(4)
        stand2, rec = grow_stand(r_grow, w1.terrain, w1.stand, years, mortality, ingrowth, w1.r_all,
                                 shrubs_per_ha=opt1.shrubs_per_ha, near_stem_shrub_fraction=opt1.near_stem_shrub_fraction,
                                 max_lean_deg=opt1.max_lean_deg,
                                 bark_m=None if opt1.bark_mm is None else opt1.bark_mm / 1000, branches=opt1.branches)
        st_xy = place_stations(r_st, opt2, stand2, shift_m=station_shift_m)
        stand2 = clear_stations(stand2, st_xy, opt2.station_clearance_m)
        w2 = replace(w1, opt=opt2, stand=stand2, st_xy=st_xy, yaws=r_yaw.uniform(-np.pi, np.pi, len(st_xy)),
                     r_scan=r_scan)
    s2 = write_tls(out / "campaign_2", w2, None, steps=steps)

    with step("Writing the growth truth"):
        sensor = tls_sensor(opt1)
        T1 = station_poses(w1, sensor)[2]
        T2 = station_poses(w2, sensor)[2]
        M = T1 @ np.linalg.inv(T2)  # campaign-2 output frame → campaign-1 output frame (a rotation about z)
        T_2_to_1 = [[float(M[0, 0]), float(M[0, 1]), float(M[0, 3])],
                    [float(M[1, 0]), float(M[1, 1]), float(M[1, 3])], [0.0, 0.0, 1.0]]
        rows = growth_rows(w1.stand, stand2, rec, T1, T2, opt1)
        write_text(out / "truth_growth.csv", _csv(GROWTH_COLUMNS, rows))
        info = {"years": years, "date_1": d1.isoformat(), "date_2": d2.isoformat(), "mortality": mortality,
                "ingrowth": ingrowth, "n_trees_1": len(w1.stand.trees), "n_trees_2": len(stand2.trees),
                "n_survivors": len(rec.survivors), "n_dead": len(rec.dead), "n_ingrowth": len(rec.ingrowth),
                "n_broken_top": len(rec.broken_top), "n_fallen_logs": len(rec.logs),
                "n_ingrowth_at_saplings": len(rec.from_saplings), "station_shift_m": station_shift_m,
                "T_2_to_1": T_2_to_1, "seed": seed, "options": asdict(opt1)}
        write_text(out / "truth_growth.json", json.dumps(info, indent=2, default=str))

    return {**info, "scenario": scenario, "plot": s1["plot"], "campaign_1": s1, "campaign_2": s2,
            "seconds": round(time.time() - t_start, 2),
            "paths": {"campaign_1": str(out / "campaign_1"), "campaign_2": str(out / "campaign_2"),
                      "truth_growth": str(out / "truth_growth.csv"),
                      "truth_growth_json": str(out / "truth_growth.json")}}


def growth_rows(stand1: Stand, stand2: Stand, rec: Growth, T1: np.ndarray, T2: np.ndarray, opt) -> list[list]:
    """Rows of truth_growth.csv: the trees of the first campaign (survivors, dead), then the ingrowth;
    positions in each campaign's output frame (``T1``, ``T2``: world → output)."""
    belt = (opt.belt_length_m / 2, opt.belt_width_m / 2)
    after = {t.tree_id: t for t in stand2.trees}
    broken = set(rec.broken_top)

    def xy(T, t):
        p = T[:3, :3] @ np.array([t.x, t.y, t.z_ground]) + T[:3, 3]
        return float(p[0]), float(p[1])

    rows = []
    pairs = [(t, after.get(t.tree_id)) for t in stand1.trees] + [(None, after[i]) for i in rec.ingrowth]
    for t1, t2 in pairs:
        status = "ingrowth" if t1 is None else ("survivor" if t2 is not None else "dead")
        t = ref = t1 if t1 is not None else t2
        rows.append([t.tree_id, status, *(xy(T1, t1) if t1 else (None, None)), *(xy(T2, t2) if t2 else (None, None)),
                     t1.dbh_cm if t1 else None, t2.dbh_cm if t2 else None,
                     t1.height_m if t1 else None, t2.height_m if t2 else None,
                     t1.volume_m3() if t1 else None, t2.volume_m3() if t2 else None,
                     int(bool(ref.in_plot)), int(abs(ref.x) <= belt[0] and abs(ref.y) <= belt[1]),
                     int(t.tree_id in broken)])
    return rows
