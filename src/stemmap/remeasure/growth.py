"""Remeasurement step 3: growth of the trees and of the stand between the two campaigns.

3a. **Trees**: one row per tree (survivors once, with both measurements): ΔDBH, Δheight,
    Δvolume and their annual increments; flags for changes no tree makes (a DBH shrinking
    beyond the measurement error, a height loss of more than ``height_loss_m`` — a broken top —,
    a DBH growth faster than ``max_growth_cm_per_year``).
3b. **Stand** (per hectare, on the area both campaigns cover): stems, basal area and volume of
    each campaign and their change per year; the components of change (Beers 1962): survivor
    growth, ingrowth, mortality, net change = V₂ − V₁, gross growth = survivor growth +
    ingrowth, the periodic annual increment PAI = gross growth / years (a survivor's two sizes
    spread by its best ΔDBH, :func:`survivor_sizes`, its two volumes with one taper,
    :func:`same_taper`); annual mortality and
    ingrowth rates (compound: 1 − (1 − dead/N₁)^(1/years), (1 + ingrowth/N₁)^(1/years) − 1).
"""
from __future__ import annotations

import math

import numpy as np

from ..evaluate import TreeSet
from ..geometry.rigid import apply
from .match import Correspondence, Settings
from .sections import BREAST_HEIGHT_M

TREE_COLUMNS = ["status", "old_id", "new_id", "x_m", "y_m", "x_new_m", "y_new_m", "distance_m",
                "dbh_old_cm", "dbh_new_cm", "dbh_change_cm", "dbh_change_method", "dbh_increment_cm_per_year",
                "height_old_m", "height_new_m", "height_change_m", "height_increment_m_per_year",
                "volume_old_m3", "volume_new_m3", "volume_change_m3", "in_area", "flags"]


def _ba(d_cm):
    return np.pi * (np.asarray(d_cm, float) / 200.0) ** 2


def dbh_changes(old: TreeSet, new: TreeSet, pairs: np.ndarray, paired: np.ndarray | None) -> tuple[np.ndarray, list[str]]:
    """Each survivor's ΔDBH: the paired fit of both campaigns' stem points where it applies
    (:mod:`.sections`), else the difference of the two DBHs; and which it is."""
    diff = new.dbh_cm[pairs[:, 1]] - old.dbh_cm[pairs[:, 0]]
    if paired is None:
        return diff, ["DBH difference"] * len(diff)
    use = np.isfinite(paired)
    return np.where(use, paired, diff), ["paired sections" if u else "DBH difference" for u in use]


def tree_rows(old: TreeSet, new: TreeSet, corr: Correspondence, s_old, s_new, in_old, in_new,
              years: float, settings: Settings, ddbh: np.ndarray, how: list[str]) -> list[dict]:
    """Step 3a: the per-tree table (x, y in the old frame; new trees mapped into it; ``ddbh``,
    ``how``: each survivor's ΔDBH and its source, :func:`dbh_changes`; the
    volumes as measured, their change with one taper and the survivor's ΔDBH, :func:`same_taper`)."""
    p_new = apply(corr.T, new.xy)
    err = 2.5 * math.sqrt(2.0) * settings.dbh_error_cm
    rows = []
    dist = dict(zip(map(int, corr.pairs[:, 0]), corr.distance_m))
    sv_old, sv_new = same_taper(old, new, corr.pairs, old.volume_m3, new.volume_m3,
                                *survivor_sizes(old, new, corr.pairs, ddbh))
    for k, (io, jn) in enumerate(corr.pairs):
        dd = float(ddbh[k])
        dh = new.height_m[jn] - old.height_m[io]
        flags = []
        if dd < -err:
            flags.append("dbh_shrank")
        if dd > settings.max_growth_cm_per_year * years + err:
            flags.append("dbh_growth_too_fast")
        if np.isfinite(dh) and dh < -settings.height_loss_m:
            flags.append("height_loss")
        rows.append({"status": "survivor", "old_id": old.ids[io], "new_id": new.ids[jn],
                     "x_m": old.xy[io, 0], "y_m": old.xy[io, 1], "x_new_m": p_new[jn, 0], "y_new_m": p_new[jn, 1],
                     "distance_m": float(dist[int(io)]),
                     "dbh_old_cm": old.dbh_cm[io], "dbh_new_cm": new.dbh_cm[jn], "dbh_change_cm": dd,
                     "dbh_change_method": how[k],
                     "dbh_increment_cm_per_year": dd / years, "height_old_m": old.height_m[io],
                     "height_new_m": new.height_m[jn], "height_change_m": dh,
                     "height_increment_m_per_year": dh / years, "volume_old_m3": old.volume_m3[io],
                     "volume_new_m3": new.volume_m3[jn], "volume_change_m3": sv_new[jn] - sv_old[io],
                     "in_area": bool(in_old[io]), "flags": " ".join(flags)})
    for io in np.flatnonzero(s_old != "survivor"):
        rows.append({"status": s_old[io], "old_id": old.ids[io], "new_id": None, "x_m": old.xy[io, 0],
                     "y_m": old.xy[io, 1], "dbh_old_cm": old.dbh_cm[io], "height_old_m": old.height_m[io],
                     "volume_old_m3": old.volume_m3[io], "in_area": bool(in_old[io]), "flags": ""})
    for jn in np.flatnonzero(s_new != "survivor"):
        rows.append({"status": s_new[jn], "old_id": None, "new_id": new.ids[jn], "x_m": p_new[jn, 0],
                     "y_m": p_new[jn, 1], "dbh_new_cm": new.dbh_cm[jn], "height_new_m": new.height_m[jn],
                     "volume_new_m3": new.volume_m3[jn], "in_area": bool(in_new[jn]), "flags": ""})
    for r in rows:
        for c in TREE_COLUMNS:
            r.setdefault(c, None)
            v = r[c]
            if isinstance(v, (float, np.floating)) and not math.isfinite(v):
                r[c] = None
            elif isinstance(v, np.generic):
                r[c] = v.item()
    return rows


def _campaign_figures(d_cm: np.ndarray, vol: np.ndarray, ha: float) -> dict:
    n = len(d_cm)
    return {"n_trees": n, "stems_per_ha": n / ha, "basal_area_m2_per_ha": float(_ba(d_cm).sum()) / ha,
            "volume_m3_per_ha": float(np.sum(vol)) / ha if np.isfinite(vol).all() else None,
            "mean_dbh_cm": float(np.mean(d_cm)) if n else None,
            "quadratic_mean_dbh_cm": float(np.sqrt(np.mean(d_cm ** 2))) if n else None}


def fill_volumes(t: TreeSet) -> tuple[np.ndarray, int]:
    """Volumes with the missing ones (no height measured) from the campaign's own
    volume–diameter curve (log V = a + b log D, least squares); (volumes, how many filled)."""
    v = np.asarray(t.volume_m3, float).copy()
    miss = ~np.isfinite(v)
    ok = ~miss & (v > 0) & (t.dbh_cm > 0)
    if not miss.any() or ok.sum() < 5:
        return v, 0
    b, a = np.polyfit(np.log(t.dbh_cm[ok]), np.log(v[ok]), 1)
    v[miss] = np.exp(a + b * np.log(t.dbh_cm[miss]))
    return v, int(miss.sum())


def survivor_sizes(old: TreeSet, new: TreeSet, pairs: np.ndarray, ddbh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 3b: the DBH arrays with each survivor's two DBHs spread about their mean by its
    ΔDBH (the paired value where there is one), so that the stand's growth is that of the
    better ΔDBH; everything else as measured."""
    d_old, d_new = old.dbh_cm.astype(float).copy(), new.dbh_cm.astype(float).copy()
    io, jn = pairs[:, 0], pairs[:, 1]
    mid = 0.5 * (d_old[io] + d_new[jn])
    d_old[io], d_new[jn] = mid - 0.5 * ddbh, mid + 0.5 * ddbh
    return d_old, d_new


def taper_volume(d_cm, h_m, p):
    """The inventory's stem model: a cylinder to breast height, above it r ∝ ((H − h)/(H − 1.3))^p,
    V = g·(1.3 + (H − 1.3)/(2p + 1)), m³."""
    return _ba(d_cm) * (BREAST_HEIGHT_M + (np.asarray(h_m, float) - BREAST_HEIGHT_M) / (2 * np.asarray(p, float) + 1))


def taper_exponent(v, d_cm, h_m):
    """The exponent p for which :func:`taper_volume` gives the volume ``v`` (NaN where none)."""
    g = _ba(d_cm)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = 0.5 * (g * (h_m - BREAST_HEIGHT_M) / (v - BREAST_HEIGHT_M * g) - 1.0)
    return np.where((h_m > BREAST_HEIGHT_M + 1) & (v > BREAST_HEIGHT_M * g) & (p >= 0.1) & (p <= 3.0), p, np.nan)


def same_taper(old: TreeSet, new: TreeSet, pairs: np.ndarray, v_old, v_new, d_old, d_new):
    """Step 3b: one taper for both measurements of a survivor — the mean of the exponents its two
    volumes imply — applied to its two DBHs (``d_old``, ``d_new``: :func:`survivor_sizes`) and
    heights, so that the volume growth is that of the stem's size, not the scatter of two
    independent taper fits. (A constant form factor V/(g·h) would not do: a stem's form factor
    falls as it grows taller, and it would add 3–5 % to ten years' growth.)"""
    v_old, v_new = np.asarray(v_old, float).copy(), np.asarray(v_new, float).copy()
    io, jn = pairs[:, 0], pairs[:, 1]
    h1, h2 = old.height_m[io], new.height_m[jn]
    both = np.vstack([taper_exponent(v_old[io], old.dbh_cm[io], h1), taper_exponent(v_new[jn], new.dbh_cm[jn], h2)])
    n = np.isfinite(both).sum(axis=0)
    p = np.where(n > 0, np.nansum(both, axis=0) / np.maximum(n, 1), np.nan)
    ok = np.isfinite(p) & np.isfinite(h1) & np.isfinite(h2)
    v_old[io[ok]] = taper_volume(d_old[io[ok]], h1[ok], p[ok])
    v_new[jn[ok]] = taper_volume(d_new[jn[ok]], h2[ok], p[ok])
    return v_old, v_new


def stand_change(old: TreeSet, new: TreeSet, corr: Correspondence, s_old, s_new, in_old, in_new,
                 area_m2: float, years: float, volumes: bool, ddbh: np.ndarray) -> dict:
    """Step 3b: per-campaign figures on the common area and the components of change
    (``ddbh``: each survivor's ΔDBH, :func:`dbh_changes`)."""
    ha = area_m2 / 1e4
    v_old, f_old = fill_volumes(old) if volumes else (np.full(len(old), np.nan), 0)
    v_new, f_new = fill_volumes(new) if volumes else (np.full(len(new), np.nan), 0)
    d_old, d_new = survivor_sizes(old, new, corr.pairs, ddbh)
    if volumes:
        v_old, v_new = same_taper(old, new, corr.pairs, v_old, v_new, d_old, d_new)
    surv = corr.pairs[in_old[corr.pairs[:, 0]]]  # survivors standing in the area (old position)
    k_old = in_old & np.isin(s_old, ["survivor", "dead"])
    k_new = in_new & np.isin(s_new, ["survivor", "ingrowth", "missed"])
    dead = in_old & (s_old == "dead")
    ingrowth = in_new & (s_new == "ingrowth")
    n1 = int(k_old.sum())
    per = lambda x: float(x) / ha / years  # noqa: E731  (per hectare and year)

    def comp(values_old, values_new):
        sg = values_new[surv[:, 1]].sum() - values_old[surv[:, 0]].sum()
        ig = values_new[ingrowth].sum()
        mo = values_old[dead].sum()
        net = values_new[k_new].sum() - values_old[k_old].sum()
        return {"survivor_growth": per(sg), "ingrowth": per(ig), "mortality": per(mo),
                "net_change": per(net), "gross_growth": per(sg + ig)}

    ba = comp(_ba(d_old), _ba(d_new))
    out = {
        "area_m2": area_m2, "years": years,
        "old": _campaign_figures(d_old[k_old], v_old[k_old], ha),
        "new": _campaign_figures(d_new[k_new], v_new[k_new], ha),
        "n_survivors": int(len(surv)), "n_dead": int(dead.sum()), "n_ingrowth": int(ingrowth.sum()),
        "n_missed": int((in_new & (s_new == "missed")).sum()),
        "mortality_rate_percent_per_year": 100 * (1 - (1 - dead.sum() / n1) ** (1 / years)) if n1 else None,
        "ingrowth_rate_percent_per_year": 100 * ((1 + ingrowth.sum() / n1) ** (1 / years) - 1) if n1 else None,
        "basal_area_m2_per_ha_per_year": ba,
        "volume_m3_per_ha_per_year": comp(v_old, v_new) if volumes else None,
        "volumes_filled": {"old": f_old, "new": f_new},
    }
    if volumes:
        out["pai_volume_m3_per_ha_per_year"] = out["volume_m3_per_ha_per_year"]["gross_growth"]
    d = ddbh[in_old[corr.pairs[:, 0]]]
    h = new.height_m[surv[:, 1]] - old.height_m[surv[:, 0]]
    out["survivors"] = {"mean_dbh_increment_cm_per_year": float(np.mean(d)) / years if len(d) else None,
                        "median_dbh_increment_cm_per_year": float(np.median(d)) / years if len(d) else None,
                        "mean_height_increment_m_per_year": float(np.nanmean(h)) / years if np.isfinite(h).any() else None}
    out["change_per_year"] = {name: (None if out["old"][name] is None or out["new"][name] is None
                                     else (out["new"][name] - out["old"][name]) / years)
                              for name in ("stems_per_ha", "basal_area_m2_per_ha", "volume_m3_per_ha")}
    return out
