"""report.html: one self-contained, offline page for a forester.

Sections: key figures, stem map (plotly; trees as circles sized by DBH and coloured by
quality, stations overlaid), plot figures (per hectare), diameter distribution (5 cm classes),
the tree table (sortable), an optional 3D view of a decimated cloud, the optional evaluation
against a reference tally, and how the run was made. plotly.js is embedded once, inline; the
page loads nothing from the network. Figures are stored as JSON in
``<script type="application/json" class="plotly-fig">`` blocks and drawn by a few lines of JS.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import platform
from pathlib import Path

import numpy as np

from ..inventory import Tree, diameter_classes, plot_figures
from ..io.atomic import write_text

MAX_CLOUD_POINTS = 200_000
LABEL_MAX_TREES = 150
QUALITY_COLORS = [[0.0, "#d73027"], [0.5, "#fee08b"], [1.0, "#1a9850"]]  # red (poor) → green (good)  # above this many trees the map shows ids on hover only

PLOT_FIGURE_ROWS = [  # summary["plot"] key, label with unit, decimals
    ("n_trees", "Trees measured", 0),
    ("area_m2", "Plot area (m²)", 0),
    ("stems_per_ha", "Stem density (stems/ha)", 0),
    ("basal_area_m2_per_ha", "Basal area (m²/ha)", 1),
    ("volume_m3_per_ha", "Stem volume (m³/ha)", 1),
    ("mean_dbh_cm", "Mean DBH (cm)", 1),
    ("quadratic_mean_dbh_cm", "Quadratic mean DBH (cm)", 1),
    ("loreys_height_m", "Lorey's mean height (m)", 1),
    ("dominant_height_m", "Dominant height (m)", 1),
]

AREA_FREE = ("n_trees", "mean_dbh_cm", "quadratic_mean_dbh_cm", "loreys_height_m")

TREE_TABLE = [  # Tree attribute, header with unit, decimals
    ("tree_id", "Tree", 0), ("x", "x (m)", 2), ("y", "y (m)", 2), ("z_ground", "Ground z (m)", 2),
    ("dbh_cm", "DBH (cm)", 1), ("height_m", "Height (m)", 1), ("crown_base_m", "Crown base (m)", 1),
    ("volume_m3", "Volume (m³)", 3), ("lean_deg", "Lean (°)", 1), ("arc_deg", "Arc coverage (°)", 0),
    ("n_points", "Points", 0), ("fit_rmse_cm", "Fit RMSE (cm)", 2), ("quality", "Quality (0–1)", 2),
    ("top_visible", "Top visible", None),
]

EVAL_TABLE = [
    ("status", "Status", None), ("ref_id", "Reference id", None), ("tree_id", "Tree", None),
    ("dbh_ref_cm", "Reference DBH (cm)", 1), ("dbh_cm", "Measured DBH (cm)", 1),
    ("error_cm", "Error (cm)", 1), ("error_pct", "Error (%)", 1), ("fit_rmse_cm", "Fit RMSE (cm)", 2),
    ("n_points", "Points", 0), ("distance_m", "Distance (m)", 2), ("height_ref_m", "Reference height (m)", 1),
    ("height_m", "Measured height (m)", 1), ("crown_base_ref_m", "Reference crown base (m)", 1),
    ("crown_base_m", "Measured crown base (m)", 1),
]

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d2a1f;background:#f6f7f4}
header{background:#2f4f2f;color:#fff;padding:18px 28px}header h1{margin:0;font-size:1.5em}
header p{margin:4px 0 0;opacity:.85;font-size:.9em}
main{max-width:1200px;margin:0 auto;padding:8px 24px 40px}
section{background:#fff;border:1px solid #dde3da;border-radius:6px;margin:18px 0;padding:14px 20px}
h2{font-size:1.2em;margin:4px 0 12px;color:#2f4f2f}h3{font-size:1em;margin:14px 0 6px}
table{border-collapse:collapse;font-size:.88em}th,td{padding:3px 9px;border-bottom:1px solid #e6eae3;text-align:right}
th{background:#eef2eb;position:sticky;top:0}td.t,th.t{text-align:left}
table.sortable th{cursor:pointer;user-select:none}table.sortable th:after{content:" ⇅";opacity:.35}
.scroll{max-height:520px;overflow:auto;border:1px solid #e6eae3}
.cards{display:flex;flex-wrap:wrap;gap:12px}.card{background:#eef2eb;border-radius:6px;padding:10px 16px;min-width:140px}
.card b{display:block;font-size:1.45em}.card span{font-size:.82em;color:#4a5a4c}
.warn{background:#fff6e0;border-color:#f0d48a}.note{color:#5a665c;font-size:.85em}
.row{display:flex;flex-wrap:wrap;gap:16px}.row>div{flex:1 1 480px}
tr.omission td{background:#fdecea}tr.commission td{background:#fff4e0}tr.excluded td{color:#888}
"""

JS = """
document.querySelectorAll('script.plotly-fig').forEach(function(s){
  var f=JSON.parse(s.textContent);
  Plotly.newPlot(s.dataset.target,f.data,f.layout,{responsive:true,displaylogo:false});
});
document.querySelectorAll('table.sortable').forEach(function(t){
  t.querySelectorAll('th').forEach(function(th,i){
    th.addEventListener('click',function(){
      var b=t.tBodies[0],rows=Array.from(b.rows),asc=th.dataset.asc!=='1';
      t.querySelectorAll('th').forEach(function(h){delete h.dataset.asc});th.dataset.asc=asc?'1':'0';
      function key(r){var c=r.cells[i],v=c.dataset.v;return v===undefined?c.textContent:(v===''?NaN:+v)}
      rows.sort(function(a,b){var x=key(a),y=key(b);
        if(typeof x==='number'&&typeof y==='number'){if(isNaN(x))return 1;if(isNaN(y))return -1;return asc?x-y:y-x}
        return asc?String(x).localeCompare(String(y),undefined,{numeric:true}):String(y).localeCompare(String(x),undefined,{numeric:true})});
      rows.forEach(function(r){b.appendChild(r)});
    });
  });
});
"""


# ------------------------------------------------------------------------------------ helpers
def _ok(v) -> bool:
    return v is not None and not (isinstance(v, float) and not math.isfinite(v))


def _f(v, nd: int | None = 1) -> str:
    """Display text of a value: fixed decimals, '—' when missing."""
    if not _ok(v):
        return "—"
    if isinstance(v, bool) or isinstance(v, np.bool_):
        return "yes" if v else "no"
    if nd is None or isinstance(v, str):
        return _e(v)
    try:
        return f"{float(v):,.{nd}f}".replace(",", "\u2009")
    except (TypeError, ValueError):
        return _e(v)


def _e(s) -> str:
    """Escape text content (quotes may stay: never used inside an attribute)."""
    return html.escape(str(s), quote=False)


def _trees(trees) -> list[Tree]:
    from ..evaluate import read_trees, trees_from_rows
    if trees is None:
        return []
    if isinstance(trees, (str, Path)):
        return read_trees(trees)
    return [t if isinstance(t, Tree) else trees_from_rows([t])[0] for t in trees]


def _stations(stations) -> list[dict]:
    """Stations as dicts with at least station, x, y."""
    if stations is None:
        return []
    if isinstance(stations, (str, Path)):
        import csv
        with open(stations, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        return [{k: _maybe_float(v) if k not in ("station", "file") else v for k, v in r.items() if v not in ("", None)}
                for r in rows if r.get("x") not in ("", None) and r.get("y") not in ("", None)]
    out = []
    for k, s in enumerate(stations):
        if isinstance(s, dict):
            if "x" in s and "y" in s:
                out.append(dict(s))
        else:
            a = np.asarray(s, float).ravel()
            out.append({"station": k + 1, "x": float(a[0]), "y": float(a[1])})
    return out


def _maybe_float(v):
    try:
        return float(v)
    except ValueError:
        return v


def _fig_json(fig: dict) -> str:
    return json.dumps(fig, allow_nan=False, default=_json_default).replace("</", "<\\/")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _clean(v):
    """JSON-safe value (NaN → None)."""
    return float(v) if _ok(v) else None


def _typed(a: np.ndarray) -> dict:
    """A plotly typed array (float32, base64): compact for large clouds."""
    return {"dtype": "f4", "bdata": base64.b64encode(np.ascontiguousarray(a, "<f4").tobytes()).decode()}


def _figure_block(div_id: str, fig: dict, height_px: int = 480) -> str:
    return (f'<div id="{div_id}" style="height:{height_px}px"></div>\n'
            f'<script type="application/json" class="plotly-fig" data-target="{div_id}">{_fig_json(fig)}</script>')


def _table(columns, rows: list[dict], sortable: bool = True, row_class=None) -> str:
    """An HTML table; numeric cells carry data-v for the sorter."""
    head = "".join(f'<th class="{"t" if nd is None else ""}">{_e(h)}</th>' for _, h, nd in columns)
    body = []
    for r in rows:
        cells = []
        for key, _, nd in columns:
            v = r.get(key) if isinstance(r, dict) else getattr(r, key, None)
            if nd is None or isinstance(v, (str, bool, np.bool_)) or v is None:
                cells.append(f'<td class="t">{_f(v, None)}</td>')
            else:
                cells.append(f'<td data-v="{float(v) if _ok(v) else ""}">{_f(v, nd)}</td>')
        cls = f' class="{html.escape(str(row_class(r)))}"' if row_class else ""
        body.append(f"<tr{cls}>{''.join(cells)}</tr>")
    return (f'<div class="scroll"><table class="{"sortable" if sortable else ""}"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>')


def _kv(d: dict) -> str:
    """A nested key → value table for run information."""
    rows = []
    for k, v in d.items():
        if isinstance(v, dict):
            val = _kv(v) if v else "—"
        elif isinstance(v, (list, tuple)) and v and all(isinstance(x, dict) for x in v):
            keys = list(dict.fromkeys(k2 for x in v for k2 in x))
            val = _table([(c, c, None) for c in keys], [{c: _short(x.get(c)) for c in keys} for x in v], sortable=False)
        elif isinstance(v, (list, tuple)):
            val = "<br>".join(_e(_short(x)) for x in v) or "—"
        else:
            val = _e(_short(v))
        rows.append(f'<tr><th class="t">{_e(k)}</th><td class="t">{val}</td></tr>')
    return f"<table>{''.join(rows)}</table>"


def _short(v):
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else "—"
    return "—" if v is None else v


def _card(value: str, label: str) -> str:
    return f'<div class="card"><b>{value}</b><span>{_e(label)}</span></div>'


_LAYOUT = {"template": "plotly_white", "margin": {"l": 60, "r": 20, "t": 40, "b": 50},
           "font": {"family": "system-ui, sans-serif", "size": 12}}


# ------------------------------------------------------------------------------------- figures
def marker_sizes(xy: np.ndarray, dbh_cm: np.ndarray, map_px: float = 900.0) -> np.ndarray:
    """Marker diameters (px) ∝ DBH, scaled to the stand: a median tree's marker spans about
    0.45 of the median distance to its nearest neighbour on a map ``map_px`` wide."""
    d = np.nan_to_num(np.asarray(dbh_cm, float), nan=7.0)
    if len(xy) < 2:
        return np.full(len(xy), 14.0)
    from scipy.spatial import cKDTree
    nn = cKDTree(xy).query(xy, k=2)[0][:, 1]
    extent = max(float(np.ptp(xy[:, 0])), float(np.ptp(xy[:, 1])), 1.0)
    px_per_m = map_px / extent
    median = max(float(np.median(d)), 1.0)
    return np.clip(d / median * 0.45 * float(np.median(nn)) * px_per_m, 4.0, 40.0)


def _station_label(v) -> str:
    try:
        return f"S{int(float(v))}"
    except (TypeError, ValueError):
        return str(v).replace("station_", "S")


def stem_map_figure(trees: list[Tree], stations: list[dict], evaluation=None) -> dict:
    """Stem map: one marker per tree (size ∝ DBH, colour = quality), stations, and with an
    evaluation the omitted reference trees (in the stem map's frame)."""
    dbh = np.array([t.dbh_cm for t in trees], float)
    hover = [f"<b>tree {t.tree_id}</b><br>DBH {_f(t.dbh_cm)} cm<br>height {_f(t.height_m)} m<br>"
             f"crown base {_f(t.crown_base_m)} m<br>volume {_f(t.volume_m3, 3)} m³<br>"
             f"quality {_f(t.quality, 2)}<br>points {t.n_points}<br>x {_f(t.x, 2)} m, y {_f(t.y, 2)} m"
             for t in trees]
    size = marker_sizes(np.array([[t.x, t.y] for t in trees], float).reshape(-1, 2), dbh)
    labels = len(trees) <= LABEL_MAX_TREES
    data = [{
        "type": "scatter", "name": "trees", "mode": "markers+text" if labels else "markers",
        "x": [float(t.x) for t in trees], "y": [float(t.y) for t in trees],
        "text": [str(t.tree_id) for t in trees] if labels else None,
        "textposition": "top center", "textfont": {"size": 9, "color": "#333"},
        "hovertext": hover, "hoverinfo": "text",
        "marker": {"size": size.tolist(), "color": [_clean(t.quality) for t in trees],
                   "colorscale": QUALITY_COLORS, "cmin": 0, "cmax": 1, "opacity": 0.85,
                   "line": {"color": "#222", "width": 1},
                   "colorbar": {"title": {"text": "quality (0–1)"}, "thickness": 14}},
    }]
    if stations:
        data.append({
            "type": "scatter", "name": "stations", "mode": "markers+text",
            "x": [float(s["x"]) for s in stations], "y": [float(s["y"]) for s in stations],
            "text": [_station_label(s.get("station", k + 1)) for k, s in enumerate(stations)],
            "textposition": "bottom center", "hoverinfo": "text+x+y",
            "marker": {"symbol": "triangle-up", "size": 13, "color": "#1f4e99", "line": {"color": "#fff", "width": 1}}})
    if evaluation is not None:
        om = [r for r in evaluation.rows if r["status"] == "omission"]
        if om:
            inv = np.linalg.inv(evaluation.alignment.T) if evaluation.alignment is not None else np.eye(3)
            xy = np.array([[r["x_ref"], r["y_ref"]] for r in om], float) @ inv[:2, :2].T + inv[:2, 2]
            data.append({
                "type": "scatter", "name": "reference tree not found", "mode": "markers",
                "x": xy[:, 0].tolist(), "y": xy[:, 1].tolist(), "hoverinfo": "text",
                "hovertext": [f"reference {r['ref_id']}<br>DBH {_f(r['dbh_ref_cm'])} cm (not found)" for r in om],
                "marker": {"symbol": "x-thin-open", "size": 12, "color": "#c62828", "line": {"width": 2}}})
    layout = dict(_LAYOUT, xaxis={"title": {"text": "x (m)"}, "zeroline": False},
                  yaxis={"title": {"text": "y (m)"}, "scaleanchor": "x", "scaleratio": 1, "zeroline": False},
                  legend={"orientation": "h", "y": -0.12}, title={"text": "Stem map (marker size ∝ DBH)"})
    return {"data": data, "layout": layout}


def dbh_histogram_figure(classes: list[dict], reference_classes: list[dict] | None = None) -> dict:
    """Diameter distribution as bars of the 5 cm classes (reference tally beside it)."""
    def bars(cl, name, color):
        return {"type": "bar", "name": name, "marker": {"color": color},
                "x": [(c["class_from_cm"] + c["class_to_cm"]) / 2 for c in cl], "y": [c["stems"] for c in cl],
                "hovertext": [f"{c['class_from_cm']:g}–{c['class_to_cm']:g} cm: {c['stems']} stems" for c in cl],
                "hoverinfo": "text"}
    data = [bars(classes, "measured", "#4c8c4a")]
    if reference_classes:
        data.append(bars(reference_classes, "reference", "#9aa5b1"))
    width = classes[0]["class_to_cm"] - classes[0]["class_from_cm"] if classes else 5
    layout = dict(_LAYOUT, barmode="group", bargap=0.08,
                  xaxis={"title": {"text": "DBH class centre (cm)"}, "dtick": width},
                  yaxis={"title": {"text": "stems"}}, title={"text": "Diameter distribution"})
    return {"data": data, "layout": layout}


def cloud_figure(xyz: np.ndarray, max_points: int = MAX_CLOUD_POINTS) -> tuple[dict, np.ndarray, int]:
    """3D view of a cloud decimated to ``max_points`` (random, seeded), coloured by z.
    Coordinates are shifted by a round origin (returned) so float32 keeps millimetres."""
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    xyz = xyz[np.isfinite(xyz).all(1)]
    if len(xyz) > max_points:
        xyz = xyz[np.sort(np.random.default_rng(0).choice(len(xyz), max_points, replace=False))]
    origin = np.round(xyz.mean(0), -1) if len(xyz) else np.zeros(3)
    p = xyz - origin
    data = [{"type": "scatter3d", "mode": "markers", "name": "points",
             "x": _typed(p[:, 0]), "y": _typed(p[:, 1]), "z": _typed(p[:, 2]), "hoverinfo": "skip",
             "marker": {"size": 1.2, "color": _typed(p[:, 2]), "colorscale": "Viridis",
                        "colorbar": {"title": {"text": "z (m)"}, "thickness": 14}}}]
    sfx = lambda a, o: f"{a} (m)" if o == 0 else f"{a} − {o:g} (m)"  # noqa: E731
    layout = dict(_LAYOUT, scene={"aspectmode": "data", "xaxis": {"title": {"text": sfx("x", origin[0])}},
                                  "yaxis": {"title": {"text": sfx("y", origin[1])}},
                                  "zaxis": {"title": {"text": sfx("z", origin[2])}}},
                  title={"text": f"Point cloud ({len(p):,} points shown)"})
    return {"data": data, "layout": layout}, origin, len(p)


def dbh_scatter_figure(evaluation) -> dict:
    """Measured against reference DBH with the 1:1 line."""
    m = evaluation.matched
    ref = [r["dbh_ref_cm"] for r in m]
    mea = [r["dbh_cm"] for r in m]
    hi = max(ref + mea + [10.0]) * 1.08
    data = [{"type": "scatter", "mode": "lines", "name": "1:1", "x": [0, hi], "y": [0, hi],
             "line": {"color": "#777", "dash": "dash"}, "hoverinfo": "skip"},
            {"type": "scatter", "mode": "markers", "name": "matched trees", "x": ref, "y": mea,
             "hovertext": [f"tree {r['tree_id']} / ref {r['ref_id']}<br>ref {_f(r['dbh_ref_cm'])} cm, "
                           f"measured {_f(r['dbh_cm'])} cm<br>error {_f(r['error_cm'])} cm" for r in m],
             "hoverinfo": "text", "marker": {"size": 8, "color": "#4c8c4a", "line": {"color": "#222", "width": 1}}}]
    layout = dict(_LAYOUT, xaxis={"title": {"text": "reference DBH (cm)"}, "range": [0, hi]},
                  yaxis={"title": {"text": "measured DBH (cm)"}, "range": [0, hi], "scaleanchor": "x"},
                  title={"text": "Measured vs reference DBH"}, showlegend=False)
    return {"data": data, "layout": layout}


def dbh_error_figure(evaluation) -> dict:
    """Histogram of DBH errors (measured − reference, cm)."""
    err = [r["error_cm"] for r in evaluation.matched]
    data = [{"type": "histogram", "x": err, "name": "trees", "marker": {"color": "#4c8c4a"}}]
    layout = dict(_LAYOUT, xaxis={"title": {"text": "DBH error, measured − reference (cm)"}},
                  yaxis={"title": {"text": "trees"}}, title={"text": "DBH errors"}, bargap=0.05,
                  shapes=[{"type": "line", "x0": 0, "x1": 0, "y0": 0, "y1": 1, "yref": "paper",
                           "line": {"color": "#777", "dash": "dash"}}])
    return {"data": data, "layout": layout}


# ------------------------------------------------------------------------------------ sections
def _plot_section(trees: list[Tree], summary: dict) -> tuple[str, dict]:
    fig = summary.get("plot")
    if not fig:  # area unknown: only the figures that need no area
        fig = {k: v for k, v in plot_figures(trees, 10_000.0).items() if k in AREA_FREE}
    rows = "".join(f'<tr><th class="t">{_e(label)}</th><td>{_f(fig.get(key), nd)}</td></tr>'
                   for key, label, nd in PLOT_FIGURE_ROWS if key in fig)
    note = "" if summary.get("plot") else '<p class="note">The plot area is unknown, so per-hectare figures are not given.</p>'
    extra = "".join(f'<tr><th class="t">{_e(k)}</th><td>{_f(v, 3)}</td></tr>' for k, v in fig.items()
                    if k not in {r[0] for r in PLOT_FIGURE_ROWS} and isinstance(v, (int, float)))
    return (f'<section id="plot"><h2>Plot figures</h2><table>{rows}{extra}</table>{note}'
            '<p class="note">Lorey\'s height: basal-area-weighted mean height. Dominant height: mean height of '
            'the 100 thickest stems per hectare.</p></section>'), fig


def _classes_section(trees: list[Tree], area_m2, evaluation) -> str:
    classes = diameter_classes(trees, 5.0, area_m2 or None)
    if not classes:
        return '<section id="dbh"><h2>Diameter distribution</h2><p>No trees.</p></section>'
    ref_cl = None
    if evaluation is not None:
        rd = [r["dbh_ref_cm"] for r in evaluation.rows if r["status"] in ("matched", "omission")]
        if rd:
            ref_trees = [Tree(0, 0.0, 0.0, 0.0, float(d)) for d in rd]
            ref_cl = diameter_classes(ref_trees, 5.0, area_m2 or None)
    cols = [("label", "DBH class (cm)", None), ("stems", "Stems", 0)]
    if area_m2:
        cols.append(("stems_per_ha", "Stems (per ha)", 0))
    rows = [dict(c, label=f"{c['class_from_cm']:g} – {c['class_to_cm']:g}") for c in classes]
    return (f'<section id="dbh"><h2>Diameter distribution</h2><div class="row"><div>'
            f'{_figure_block("fig-dbh", dbh_histogram_figure(classes, ref_cl), 380)}</div>'
            f'<div style="flex:0 1 320px">{_table(cols, rows, sortable=False)}</div></div></section>')


def _evaluation_section(ev) -> str:
    d = ev.to_dict()
    pct = lambda v: "—" if v is None else f"{100 * v:.1f} %"  # noqa: E731
    cards = "".join([
        _card(f"{ev.n_matched} / {ev.n_reference}", "reference trees found"),
        _card(pct(d["detection_rate"]), "detection rate"),
        _card(pct(d["commission_rate"]), f"commission ({d['n_commission']} of {ev.n_detected} detections)"),
        _card(_f(d["dbh_bias_cm"], 2) + " cm", "DBH bias"),
        _card(_f(d["dbh_rmse_cm"], 2) + " cm", "DBH RMSE"),
        _card(_f(d["dbh_rel_rmse_pct"], 1) + " %", "DBH relative RMSE"),
        _card(_f(d["position_rmse_m"], 2) + " m", "position RMSE"),
    ])
    stats = [("DBH (cm)", ev.dbh), ("Height (m)", ev.height), ("Crown base (m)", ev.crown_base),
             ("Volume (m³)", ev.volume)]
    if ev.height_top_visible is not None:
        stats.insert(2, ("Height, top visible (m)", ev.height_top_visible))
    srows = [{"what": w, "n": s.n, "bias": s.bias, "mae": s.mae, "rmse": s.rmse, "sd": s.sd,
              "rb": s.rel_bias_pct, "rr": s.rel_rmse_pct} for w, s in stats if s.n]
    stable = _table([("what", "Attribute (unit)", None), ("n", "Pairs", 0), ("bias", "Bias", 3),
                     ("mae", "MAE", 3), ("rmse", "RMSE", 3), ("sd", "SD of error", 3),
                     ("rb", "Relative bias (%)", 1), ("rr", "Relative RMSE (%)", 1)], srows, sortable=False)
    s = ev.settings
    region = (f"DBH ≥ {s['min_dbh_cm']:g} cm" + (f", within {s['max_distance_m']:g} m of a station"
                                                if s.get("max_distance_m") else ""))
    align = ""
    if ev.alignment is not None:
        a = ev.alignment.to_dict()
        align = (f" The stem map was aligned to the reference by a rigid transform (rotation "
                 f"{a['yaw_deg']:.2f}°, shift {a['tx_m']:.2f} m, {a['ty_m']:.2f} m; {a['n_pairs']} pairs, "
                 f"residual {_f(a['rmse_m'], 3)} m).")
    figs = ""
    if ev.n_matched:
        figs = (f'<div class="row"><div>{_figure_block("fig-eval-scatter", dbh_scatter_figure(ev), 420)}</div>'
                f'<div>{_figure_block("fig-eval-errors", dbh_error_figure(ev), 420)}</div></div>')
    warn = "".join(f"<li>{_e(w)}</li>" for w in ev.warnings)
    return (f'<section id="evaluation"><h2>Evaluation against the reference</h2>'
            f'<p>Reference: <code>{_e(ev.reference_source or "—")}</code>. Evaluated trees: {_e(region)}; '
            f'one-to-one optimal matching within {s["gate_m"]:g} m.{_e(align)}</p>'
            f'<div class="cards">{cards}</div>{"<ul>" + warn + "</ul>" if warn else ""}'
            f'<h3>Errors of the matched trees</h3>{stable}{figs}'
            f'<h3>Per-tree comparison</h3>{_table(EVAL_TABLE, ev.rows, row_class=lambda r: r["status"])}'
            '<p class="note">matched: paired with a reference tree; omission: reference tree not found; '
            'commission: detection without a reference tree; excluded: paired with a reference tree '
            'outside the evaluated set (below the DBH threshold or outside the region).</p></section>')


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    out = {"python": platform.python_version()}
    for p in ("stemmap", "numpy", "scipy", "laspy", "plotly"):
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            pass
    return out


STATION_KEYS = ("station", "file", "x", "y", "z", "yaw_deg", "roll_deg", "pitch_deg")


def _run_section(summary: dict, run_info: dict | None, stations: list[dict]) -> str:
    info = dict(run_info or {})
    if stations and "stations" not in info:
        info["stations"] = [{k: s[k] for k in STATION_KEYS if k in s} for s in stations]
    for key in ("inputs", "version", "settings", "timings_s"):
        if key in summary and key not in info:
            info[key] = summary[key]
    versions = dict(_versions())
    versions.update(info.pop("versions", {}) or {})
    order = ["inputs", "stations", "command", "started", "finished", "timings_s", "settings"]
    parts = []
    names = {"inputs": "Inputs", "timings_s": "Times (s)", "settings": "Settings", "command": "Command",
             "version": "stemmap version", "stations": "Stations (output frame, m, °)"}
    for k in order + [k for k in info if k not in order]:
        if k in info:
            v = info[k]
            parts.append((names.get(k, k), v))
    parts.append(("Software versions", versions))
    body = _kv(dict(parts))
    return f'<section id="run"><h2>How this run was made</h2>{body}</section>'


# --------------------------------------------------------------------------------------- write
def render_report(trees, summary: dict | None = None, stations=None, evaluation=None,
                  cloud_sample=None, run_info: dict | None = None, title: str | None = None,
                  offset=None) -> str:
    """The report page as one HTML string (see ``write_report``)."""
    from dataclasses import replace

    from plotly.offline import get_plotlyjs

    summary = dict(summary or {})
    trees = _trees(trees)
    if offset is not None:
        o = np.asarray(offset, float)
        trees = [replace(t, x=t.x + o[0], y=t.y + o[1], z_ground=t.z_ground + o[2]) for t in trees]
        if cloud_sample is not None:
            cloud_sample = np.asarray(cloud_sample, float) + o
    st = _stations(stations if stations is not None else summary.get("stations"))
    plot_html, fig = _plot_section(trees, summary)
    area = fig.get("area_m2") if summary.get("plot") else None
    title = title or summary.get("title") or "Stem map report"
    when = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    pct_q = np.mean([t.quality >= 0.5 for t in trees]) if trees else math.nan
    cards = "".join([
        _card(str(len(trees)), "trees measured"),
        _card(_f(fig.get("stems_per_ha"), 0), "stems per ha"),
        _card(_f(fig.get("basal_area_m2_per_ha"), 1), "basal area (m²/ha)"),
        _card(_f(fig.get("volume_m3_per_ha"), 1), "stem volume (m³/ha)"),
        _card(_f(fig.get("quadratic_mean_dbh_cm"), 1), "quadratic mean DBH (cm)"),
        _card(_f(fig.get("dominant_height_m"), 1), "dominant height (m)"),
        _card(_f(100 * pct_q, 0) + " %" if _ok(pct_q) else "—", "trees of quality ≥ 0.5"),
    ])
    if evaluation is not None:
        cards += _card(f"{100 * evaluation.detection_rate:.0f} %" if _ok(evaluation.detection_rate) else "—",
                       "detection rate")
    warnings = summary.get("warnings") or []
    warn = (f'<section class="warn" id="warnings"><h2>Warnings</h2><ul>'
            f'{"".join(f"<li>{_e(w)}</li>" for w in warnings)}</ul></section>') if warnings else ""
    cloud = ""
    if cloud_sample is not None and len(cloud_sample):
        cfig, _, n = cloud_figure(cloud_sample)
        cloud = (f'<section id="cloud"><h2>3D view</h2>{_figure_block("fig-cloud", cfig, 620)}'
                 f'<p class="note">{n:,} points, randomly decimated; drag to rotate, scroll to zoom.</p></section>')
    nav = ["plot:Plot figures", "map:Stem map", "dbh:Diameters", "trees:Trees"]
    nav += ["cloud:3D view"] * bool(cloud) + ["evaluation:Evaluation"] * (evaluation is not None) + ["run:Run"]
    nav_html = " · ".join(f'<a style="color:#fff" href="#{n.split(":")[0]}">{_e(n.split(":")[1])}</a>' for n in nav)
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{CSS}</style>",
        f'<script type="text/javascript">{get_plotlyjs()}</script></head><body>',
        f'<header><h1>{_e(title)}</h1><p>{len(trees)} trees · made {_e(when)} by stemmap '
        f'{_e(summary.get("version") or _versions().get("stemmap", ""))}</p><p>{nav_html}</p></header><main>',
        f'<section id="key"><h2>Key figures</h2><div class="cards">{cards}</div></section>', warn,
        f'<section id="map"><h2>Stem map</h2>{_figure_block("fig-stemmap", stem_map_figure(trees, st, evaluation), 640)}'
        '<p class="note">Each circle is a tree at its stem centre at breast height (1.3 m above the ground), '
        'sized by DBH and coloured by measurement quality; hover for its attributes.</p></section>',
        plot_html, _classes_section(trees, area, evaluation),
        f'<section id="trees"><h2>Trees</h2><p class="note">Click a column header to sort.</p>'
        f'{_table(TREE_TABLE, trees)}</section>',
        cloud, _evaluation_section(evaluation) if evaluation is not None else "",
        _run_section(summary, run_info, st), f"</main><script>{JS}</script></body></html>", ""]
    return "\n".join(p for p in parts if p is not None)


def write_report(path, trees, summary: dict | None = None, stations=None, evaluation=None,
                 cloud_sample=None, run_info: dict | None = None, title: str | None = None,
                 offset=None) -> Path:
    """Write report.html atomically: one offline page (plotly.js inline once, no network).

    ``trees``: Tree records, trees.csv rows or a trees.csv path. ``summary``: the summary.json
    dict (``plot``, ``inputs``, ``stations``, ``timings_s``, ``version``, ``settings``,
    ``warnings``; any may be missing). ``stations``: stations.csv rows/path or (K, 2+) positions.
    ``evaluation``: a ``stemmap.evaluate.Evaluation``. ``cloud_sample``: (N, 3) points for the 3D
    view (decimated to 200 000). ``run_info``: inputs, settings, versions, times. ``offset``: the
    cloud origin, added to Tree x, y, z_ground and to ``cloud_sample`` so the page shows the
    coordinates of trees.csv (stations are taken as given, in that frame).
    """
    path = Path(path)
    write_text(path, render_report(trees, summary, stations, evaluation, cloud_sample, run_info, title, offset))
    return path
