"""report.html of ``stemmap remeasure``: one offline page on the change of a plot between two
campaigns — key figures, the matched stem maps (survivors with an arrow from their old to
their new position and both DBHs, dead trees, ingrowth; in the old campaign's frame), the
stand figures of both campaigns with their change per year, the components of change and
the per-tree table. Drawn like the inventory report (``html``: plotly.js inline, no network).
"""
from __future__ import annotations

import datetime as _dt

import numpy as np

from ..io.atomic import write_text
from .html import CSS, JS, _card, _e, _f, _figure_block, _kv, _table, map_geometry, map_layout, marker_sizes

STATUS_STYLE = {  # status → (legend, marker symbol, colour)
    "survivor": ("survivor (old → new, arrow)", "circle", "#2e7d32"),
    "dead": ("dead or removed", "x", "#c62828"),
    "ingrowth": ("ingrowth (new above the threshold)", "star", "#1565c0"),
    "missed": ("new, too large for ingrowth (missed before)", "diamond", "#ef6c00"),
    "outside": ("outside the common area", "circle-open", "#9e9e9e"),
}
TREE_TABLE = [("status", "Status", None), ("old_id", "Old id", None), ("new_id", "New id", None),
              ("x_m", "x (m)", 2), ("y_m", "y (m)", 2), ("dbh_old_cm", "DBH old (cm)", 1),
              ("dbh_new_cm", "DBH new (cm)", 1), ("dbh_increment_cm_per_year", "ΔDBH (cm/yr)", 2),
              ("dbh_change_method", "ΔDBH from", None),
              ("height_old_m", "Height old (m)", 1), ("height_new_m", "Height new (m)", 1),
              ("height_increment_m_per_year", "ΔHeight (m/yr)", 2), ("volume_old_m3", "Volume old (m³)", 3),
              ("volume_new_m3", "Volume new (m³)", 3), ("distance_m", "Match distance (m)", 2),
              ("flags", "Flags", None)]
FIGURES = [("stems_per_ha", "Stems (stems/ha)", 0), ("basal_area_m2_per_ha", "Basal area (m²/ha)", 2),
           ("volume_m3_per_ha", "Volume (m³/ha)", 1), ("mean_dbh_cm", "Mean DBH (cm)", 1),
           ("quadratic_mean_dbh_cm", "Quadratic mean DBH (cm)", 1)]
COMPONENTS = [("survivor_growth", "Survivor growth"), ("ingrowth", "Ingrowth"), ("mortality", "Mortality"),
              ("net_change", "Net change (new − old)"), ("gross_growth", "Gross growth (survivors + ingrowth)")]


def matched_map_figure(rows: list[dict], summary: dict) -> tuple[dict, int]:
    """The two stem maps in the old frame: markers by status (size ∝ DBH), an arrow from each
    survivor's old to its new position (labelled old → new id), the common area's outline."""
    xy = np.array([[r["x_m"], r["y_m"]] for r in rows], float).reshape(-1, 2)
    polys = [np.asarray(p, float) for p in summary["area"]["polygons_old_frame"]]
    xr, yr, height = map_geometry(np.vstack([xy] + polys))
    dbh = np.array([r["dbh_new_cm"] if r["dbh_new_cm"] is not None else r["dbh_old_cm"] for r in rows], float)
    size = marker_sizes(xy, dbh) if len(xy) else np.zeros(0)
    data = [{"type": "scatter", "mode": "lines", "name": "area (old, new" + (", plot" if len(polys) > 2 else "") + ")",
             "x": np.vstack([p, p[:1]])[:, 0].tolist(), "y": np.vstack([p, p[:1]])[:, 1].tolist(),
             "line": {"color": c, "width": 1, "dash": "dot"}, "hoverinfo": "skip", "showlegend": k == 0,
             "legendgroup": "area"} for k, (p, c) in enumerate(zip(polys, ["#795548", "#1565c0", "#000"]))]
    for status, (label, symbol, colour) in STATUS_STYLE.items():
        k = [i for i, r in enumerate(rows) if r["status"] == status]
        if not k:
            continue
        hover = [f"<b>{_e(status)}</b> · old {_e(rows[i]['old_id'] or '—')} → new {_e(rows[i]['new_id'] or '—')}<br>"
                 f"DBH {_f(rows[i]['dbh_old_cm'])} → {_f(rows[i]['dbh_new_cm'])} cm · height "
                 f"{_f(rows[i]['height_old_m'])} → {_f(rows[i]['height_new_m'])} m"
                 + (f"<br>flags: {_e(rows[i]['flags'])}" if rows[i]["flags"] else "") for i in k]
        text = [str(rows[i]["new_id"] if status in ("ingrowth", "missed") else rows[i]["old_id"] or rows[i]["new_id"])
                for i in k]
        data.append({"type": "scatter", "mode": "markers+text", "name": label, "x": xy[k, 0].tolist(),
                     "y": xy[k, 1].tolist(), "text": text, "textposition": "top center",
                     "textfont": {"size": 9, "color": colour}, "hovertext": hover, "hoverinfo": "text",
                     "marker": {"symbol": symbol, "size": size[k].tolist(), "color": colour, "opacity": 0.8,
                                "line": {"color": colour, "width": 1.5}}})
    arrows = []
    for r in rows:
        if r["status"] != "survivor" or r.get("x_new_m") is None:
            continue
        arrows.append({"x": r["x_new_m"], "y": r["y_new_m"], "ax": r["x_m"], "ay": r["y_m"], "xref": "x", "yref": "y",
                       "axref": "x", "ayref": "y", "showarrow": True, "arrowhead": 2, "arrowsize": 0.8,
                       "arrowwidth": 1, "arrowcolor": "#2e7d32", "text": ""})
    return {"data": data, "layout": map_layout(xr, yr, "old frame", annotations=arrows)}, height


def _figures_table(stand: dict) -> str:
    rows = []
    for key, label, nd in FIGURES:
        a, b = stand["old"].get(key), stand["new"].get(key)
        ch = None if a is None or b is None else (b - a) / stand["years"]
        rows.append({"what": label, "old": a, "new": b, "change": ch})
    cols = [("what", "Figure", None), ("old", "Old", 2), ("new", "New", 2), ("change", "Change per year", 2)]
    return _table(cols, rows, sortable=False)


def _components_table(stand: dict) -> str:
    vol = stand.get("volume_m3_per_ha_per_year") or {}
    ba = stand["basal_area_m2_per_ha_per_year"]
    rows = [{"what": label, "ba": ba.get(k), "vol": vol.get(k)} for k, label in COMPONENTS]
    cols = [("what", "Component (per hectare and year)", None), ("ba", "Basal area (m²/ha/yr)", 3),
            ("vol", "Volume (m³/ha/yr)", 2)]
    return _table(cols, rows, sortable=False)


def render_remeasure_report(rows: list[dict], summary: dict, title: str | None = None) -> str:
    from plotly.offline import get_plotlyjs

    s, st = summary, summary["stand"]
    title = title or "Remeasurement report"
    when = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    pai = st.get("pai_volume_m3_per_ha_per_year")
    cards = "".join([
        _card(_f(s["years"], 1), f"years ({s['old']['date']} → {s['new']['date']})"),
        _card(str(st["n_survivors"]), "survivors"), _card(str(st["n_dead"]), "dead or removed"),
        _card(str(st["n_ingrowth"]), "ingrowth"),
        _card(_f(st["survivors"]["mean_dbh_increment_cm_per_year"], 2), "mean DBH increment (cm/yr)"),
        _card(_f(pai, 1), "PAI of volume (m³/ha/yr)"),
        _card(_f(st["mortality_rate_percent_per_year"], 1) + " %", "mortality per year"),
        _card(_f(st["ingrowth_rate_percent_per_year"], 1) + " %", "ingrowth per year"),
    ])
    warnings = s.get("warnings") or []
    warn = (f'<section class="warn" id="warnings"><h2>Warnings</h2><ul>'
            f'{"".join(f"<li>{_e(w)}</li>" for w in warnings)}</ul></section>') if warnings else ""
    fig, h = matched_map_figure(rows, s)
    tr = s["transform"]
    flagged = [r for r in rows if r["flags"]]
    link = _kv([("Old campaign", _e(f"{s['old']['source']} ({s['old']['kind']}, {s['old']['date']}: {s['old']['date_source']})")),
                ("New campaign", _e(f"{s['new']['source']} ({s['new']['kind']}, {s['new']['date']}: {s['new']['date_source']})")),
                ("Frames linked by", _e(tr["method"])),
                ("Rotation, translation", _e(f"{_f(tr['yaw_deg'], 2)}°, ({_f(tr['tx_m'], 2)}, {_f(tr['ty_m'], 2)}) m")),
                ("Matched pairs, RMS distance", _e(f"{tr['n_pairs']}, {_f(tr['rmse_m'], 3)} m (gate {_f(tr['gate_m'], 2)} m)")),
                ("Common area", _e(f"{_f(s['area']['area_m2'], 0)} m² — {s['area']['method']}")),
                ("DBH threshold", _e(f"{_f(s['min_dbh_cm'], 1)} cm"))])
    nav = "".join(f'<a href="#{a}">{_e(b)}</a>' for a, b in
                  (("map", "Matched maps"), ("figures", "Stand figures"), ("trees", "Trees"), ("run", "Link")))
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{CSS}</style>",
        f'<script type="text/javascript">{get_plotlyjs()}</script></head><body>',
        f'<header><h1>{_e(title)}</h1><p>{_e(s["old"]["date"])} → {_e(s["new"]["date"])} · made {_e(when)} by stemmap'
        f'</p><p>{nav}</p></header><main>',
        f'<section id="key"><h2>Key figures</h2><div class="cards">{cards}</div></section>', warn,
        f'<section id="map"><h2>Matched stem maps</h2>{_figure_block("fig-matched", fig, h)}'
        '<p class="note">Both campaigns in the old campaign\'s frame. Survivors (green) carry an arrow from their old '
        'to their new measured position and the old id; dead or removed trees are red crosses, ingrowth blue stars. '
        'Markers are sized by DBH (not to scale); hover a tree for both measurements. Dotted lines: the areas '
        'each campaign covered; the figures refer to their intersection.</p></section>',
        f'<section id="figures"><h2>Stand figures</h2><div class="row"><div><h3>Per campaign, on the common area'
        f'</h3>{_figures_table(st)}</div><div><h3>Components of change</h3>{_components_table(st)}'
        '<p class="note">Gross growth per year is the periodic annual increment (PAI); net change = new − old standing '
        'stock, per year. Mortality counts the old campaign\'s values of the trees that died.</p></div></div></section>',
        f'<section id="trees"><h2>Trees</h2><p class="note">{len(flagged)} tree(s) with an implausible change '
        '(dbh_shrank: DBH smaller beyond the measurement error; height_loss: a broken top?; dbh_growth_too_fast). '
        'ΔDBH from "paired sections": both campaigns\' stem points fitted together around one axis (far less '
        'noisy than the difference of two DBHs); "DBH difference": where that fit was not possible.</p>'
        f'{_table(TREE_TABLE, rows, row_class=lambda r: r["status"])}</section>',
        f'<section id="run"><h2>How the campaigns were linked</h2>{link}</section>',
        f"</main><script>{JS}</script></body></html>", ""]
    return "\n".join(parts)


def write_remeasure_report(path, rows: list[dict], summary: dict, title: str | None = None):
    write_text(path, render_remeasure_report(rows, summary, title))
    return path
