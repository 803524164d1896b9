"""``stemmap remeasure OLD NEW -o OUT``: the pipeline of the remeasurement steps.

1. read both campaigns (:mod:`.campaign`), the period in years from their dates;
2. find the new campaign's trees in the old frame and match them (:mod:`.match`);
3. the common area (both campaigns' covered areas, and the permanent plot's circle when given);
4. status, the survivors' DBH change from both clouds' stem points (:mod:`.sections`), per-tree
   growth and the stand's change (:mod:`.growth`);
5. write remeasure_trees.csv, remeasure.json and report.html.
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import StemmapError
from ..geometry.rigid import apply
from ..io.atomic import OutputDir, write_text
from ..progress import Steps, no_step
from .campaign import Campaign, read_campaign
from .growth import TREE_COLUMNS, dbh_changes, stand_change, tree_rows
from .sections import paired_dbh_change
from .match import Settings, circle, classify, covered_region, find_correspondence, in_region, region_area_m2


@dataclass
class Remeasurement:
    old: Campaign
    new: Campaign
    years: float
    rows: list[dict]
    summary: dict
    written: list


def georef_start(old: Campaign, new: Campaign) -> np.ndarray | None:
    """The new → old transform through the CRS when both campaigns are placed in the same one."""
    a, b = old.georef, new.georef
    if a is None or b is None:
        return None
    from pyproj import CRS

    if not CRS.from_user_input(a.crs).equals(CRS.from_user_input(b.crs)):
        return None
    return np.linalg.inv(np.asarray(a.T, float)) @ np.asarray(b.T, float)


def remeasure(old: Campaign, new: Campaign, settings: Settings | None = None, plot_centre=None,
              plot_radius: float | None = None, steps: Steps | None = None) -> tuple[float, list[dict], dict]:
    """Steps 2–4 on two read campaigns: (years, per-tree rows, summary dict)."""
    settings = settings or Settings()
    years = (new.date - old.date).days / 365.25
    if years <= 0:
        raise StemmapError(f"the new campaign ({new.date}, {new.date_source}) is not later than the old one "
                           f"({old.date}, {old.date_source}): check the order of OLD and NEW and their dates")
    threshold = max(old.min_dbh_cm, new.min_dbh_cm)
    o = old.trees.subset(np.flatnonzero(np.nan_to_num(old.trees.dbh_cm, nan=0.0) >= threshold))
    n = new.trees.subset(np.flatnonzero(np.nan_to_num(new.trees.dbh_cm, nan=0.0) >= threshold))
    start = georef_start(old, new)
    step = steps.step if steps is not None else no_step
    with step("Finding the trees again"):
        corr = find_correspondence(o, n, settings, start=start, years=years)
    if len(corr.pairs) < 3:
        raise StemmapError("the two campaigns share fewer than 3 trees: not the same plot, or no overlap")
    region = [covered_region(o.xy), covered_region(apply(corr.T, n.xy))]
    if plot_radius is not None:
        centre = (0.0, 0.0) if plot_centre is None else plot_centre
        region.append(circle(centre, plot_radius))
    area = region_area_m2(region)
    if area <= 0:
        raise StemmapError("the campaigns' areas do not overlap (or the plot circle lies outside them)")
    in_old, in_new = in_region(o.xy, region), in_region(apply(corr.T, n.xy), region)
    s_old, s_new = classify(n, corr, in_old, in_new, years, threshold, settings)
    paired = None
    if old.kind == "inventory" and new.kind == "inventory":
        with step("Fitting the survivors' stems in both clouds"):
            i, j = corr.pairs[:, 0], corr.pairs[:, 1]
            paired = paired_dbh_change(old.source, new.source, [o.ids[k] for k in i], [n.ids[k] for k in j],
                                       corr.T, o.dbh_cm[i], n.dbh_cm[j], o.xy[i])
    volumes = old.has_volume and new.has_volume
    ddbh, how = dbh_changes(o, n, corr.pairs, paired)
    stand = stand_change(o, n, corr, s_old, s_new, in_old, in_new, area, years, volumes, ddbh)
    rows = tree_rows(o, n, corr, s_old, s_new, in_old, in_new, years, settings, ddbh, how)
    summary = {
        "old": _campaign_info(old), "new": _campaign_info(new), "years": years,
        "min_dbh_cm": threshold, "transform": corr.to_dict(),
        "area": {"area_m2": area, "method": "intersection of both campaigns' covered areas (convex hull of the "
                 "trees widened by half the stem spacing)" + (f" and the plot circle of radius {plot_radius} m"
                                                              if plot_radius is not None else ""),
                 "polygons_old_frame": [p.tolist() for p in region]},
        "counts": {k: int(np.sum(v == k)) for v, k in ((s_old, "dead"), (s_new, "ingrowth"), (s_new, "missed"))}
        | {"survivors": int(len(corr.pairs)), "old_outside": int(np.sum(s_old == "outside")),
           "new_outside": int(np.sum(s_new == "outside"))},
        "dbh_change": {"paired_sections": int(np.isfinite(paired).sum()) if paired is not None else 0,
                       "dbh_difference": int(len(corr.pairs) - (np.isfinite(paired).sum() if paired is not None else 0))},
        "flags": {f: sum(f in (r["flags"] or "") for r in rows) for f in ("dbh_shrank", "dbh_growth_too_fast", "height_loss")},
        "stand": stand, "settings": asdict(settings),
        "warnings": _warnings(old, new, volumes, stand),
    }
    return years, rows, summary


def _campaign_info(c: Campaign) -> dict:
    return {"source": c.source, "kind": c.kind, "date": c.date.isoformat(), "date_source": c.date_source,
            "n_trees": len(c.trees), "min_dbh_cm": c.min_dbh_cm,
            "crs": None if c.georef is None else c.georef.crs}


def _warnings(old: Campaign, new: Campaign, volumes: bool, stand: dict) -> list[str]:
    w = []
    if not volumes:
        which = " and ".join(c.label for c in (old, new) if not c.has_volume)
        w.append(f"no volume figures: the {which} campaign has no tree volumes (a tally without heights?)")
    filled = stand.get("volumes_filled") or {}
    for k, v in filled.items():
        if v:
            w.append(f"{v} {k} tree volume(s) were missing and taken from that campaign's volume–diameter curve")
    if stand["n_missed"]:
        w.append(f"{stand['n_missed']} new tree(s) are too large to be ingrowth and were not in the old campaign "
                 "(missed then, or outside its view): status 'missed', counted in the new figures only")
    return w


def trees_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TREE_COLUMNS)
    for r in rows:
        w.writerow(["" if r[c] is None else (f"{r[c]:.4f}" if isinstance(r[c], float) else
                                             (int(r[c]) if isinstance(r[c], bool) else r[c])) for c in TREE_COLUMNS])
    return buf.getvalue()


def _json_safe(v):
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.generic):
        return v.item()
    return v


def run_remeasure(old_path, new_path, out, *, old_date=None, new_date=None, old_plot=None, new_plot=None,
                  plot_centre=None, plot_radius=None, settings: Settings | None = None, force: bool = False,
                  quiet: bool = False) -> Remeasurement:
    """The whole command: read, match, grow, write into ``out`` (atomically)."""
    od = OutputDir(Path(out), force)
    try:
        with Steps(quiet) as steps:
            with steps.step("Reading the campaigns"):
                old = read_campaign(old_path, "old", old_date, old_plot)
                new = read_campaign(new_path, "new", new_date, new_plot)
            years, rows, summary = remeasure(old, new, settings, plot_centre, plot_radius, steps)
            with steps.step("Writing the tables and the report"):
                write_text(od.path("remeasure_trees.csv"), trees_csv(rows))
                write_text(od.path("remeasure.json"), json.dumps(_json_safe(summary), indent=2))
                from ..report.remeasure import write_remeasure_report
                write_remeasure_report(od.path("report.html"), rows, summary)
        written = od.commit()
    except BaseException:
        od.abort()
        raise
    return Remeasurement(old, new, years, rows, summary, written)
