"""report.html: one self-contained, offline page for a forester.

Sections: key figures, stem map (plotly; trees as circles sized by DBH, labelled, coloured by
quality; stations or a trajectory overlaid), plot figures (per hectare), diameter distribution
(5 cm classes), the tree table (every tree, sortable), a 3D view of a decimated cloud with the
fitted stem circles (``viewer``), the optional evaluation against a reference tally, and how
the run was made. plotly.js is embedded once, inline; the page loads nothing from the network.
Figures are stored as JSON in ``<script type="application/json" class="plotly-fig">`` blocks and
drawn by a few lines of JS; when everything is drawn ``<html data-drawn="1">`` is set.
"""
from __future__ import annotations

import datetime as _dt
import html
import json
import math
import platform
from pathlib import Path

import numpy as np

from ..inventory import Tree, diameter_classes, plot_figures
from ..io.atomic import write_text
from .viewer import VIEWER_JS, cloud_view

LABEL_MAX_TREES = 400  # above this many trees the map shows ids on hover only
QUALITY_COLORS = [[0.0, "#c0392b"], [0.5, "#f4d03f"], [1.0, "#1e8449"]]  # red (poor) → green (good)
STATION_COLOR = "#1f4e99"

PLOT_FIGURE_ROWS = [  # summary["plot"] key, label with unit, decimals (the page's rounding)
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
    ("top_visible", "Top visible", None), ("slice_dbh_cm", "Reference-slice DBH (cm)", 1),
    ("credibility", "Credibility (0–1)", 2),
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
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d2a1f;background:#f4f5f1}
header{background:#2f4f2f;color:#fff;padding:16px 28px}header h1{margin:0;font-size:1.5em}
header p{margin:4px 0 0;opacity:.9;font-size:.9em}header a{color:#fff;margin-right:14px}
main{max-width:1200px;margin:0 auto;padding:6px 24px 40px}
section{background:#fff;border:1px solid #dde3da;border-radius:6px;margin:16px 0;padding:12px 20px}
h2{font-size:1.2em;margin:4px 0 10px;color:#2f4f2f}h3{font-size:1em;margin:16px 0 6px;color:#2f4f2f}
table{border-collapse:collapse;font-size:.88em;font-variant-numeric:tabular-nums}
th,td{padding:3px 9px;border-bottom:1px solid #e6eae3;text-align:right;white-space:nowrap}
thead th{background:#e8eee4;position:sticky;top:0;z-index:1;white-space:normal;vertical-align:bottom}
tbody tr:nth-child(even) td{background:#f8faf6}tbody tr:hover td{background:#eef5e9}
td.t,th.t{text-align:left}tfoot td{font-weight:600;border-top:2px solid #cfd8ca}
table.sortable thead th{cursor:pointer;user-select:none}table.sortable thead th:after{content:" \\2195";opacity:.3}
table.sortable thead th[data-asc="1"]:after{content:" \\25B2";opacity:.8}
table.sortable thead th[data-asc="0"]:after{content:" \\25BC";opacity:.8}
.scroll{max-height:70vh;overflow:auto;border:1px solid #e6eae3}
.cards{display:flex;flex-wrap:wrap;gap:10px}.card{background:#eef2eb;border-radius:6px;padding:8px 14px;min-width:130px}
.card b{display:block;font-size:1.4em;font-variant-numeric:tabular-nums}.card span{font-size:.82em;color:#4a5a4c}
.warn{background:#fff6e0;border-color:#f0d48a}.note{color:#5a665c;font-size:.85em;margin:6px 0}
.row{display:flex;flex-wrap:wrap;gap:16px;align-items:flex-start}.row>div{flex:1 1 460px;min-width:0}
table.kv th{text-align:left;vertical-align:top;background:none;font-weight:600;color:#3c4d3e;position:static}
table.kv td{text-align:left;white-space:normal}table.figs td{text-align:right;min-width:70px}
.settings{columns:3 300px;font-size:.84em}.settings div{break-inside:avoid;padding:1px 0}
.settings code{color:#3c4d3e}details summary{cursor:pointer;color:#2f4f2f;margin:6px 0}
tr.omission td{background:#fdecea}tr.commission td{background:#fff4e0}tr.excluded td{color:#888}
.cloud{position:relative;height:640px;background:#1c1f24;border-radius:4px;overflow:hidden}
.cloud canvas{position:absolute;left:0;top:0;width:100%;height:100%}.cloud canvas.ov{pointer-events:none}
.cloud .nogl{color:#ddd;padding:20px}
.ramp{display:inline-block;width:160px;height:10px;vertical-align:middle;border-radius:2px;
background:linear-gradient(90deg,#440154,#3b528b,#21918c,#5ec962,#fde725)}
.ring{display:inline-block;width:12px;height:12px;border:2px solid #ff3b30;border-radius:50%;vertical-align:middle}
@media print{.scroll{max-height:none;overflow:visible}header a{display:none}}
"""

JS = """
(function(){
var done=[];
document.querySelectorAll('script.plotly-fig').forEach(function(s){
  var f=JSON.parse(s.textContent);
  done.push(Plotly.newPlot(s.dataset.target,f.data,f.layout,{responsive:true,displaylogo:false,
    modeBarButtonsToRemove:['select2d','lasso2d','autoScale2d']}));
});
document.querySelectorAll('script.cloud-data').forEach(function(s){
  stemmapCloud(document.getElementById(s.dataset.target),JSON.parse(s.textContent));
});
Promise.all(done).then(function(){var h=document.documentElement;h.dataset.drawnMs=Math.round(performance.now());h.dataset.drawn='1';});
document.querySelectorAll('table.sortable').forEach(function(t){
  t.querySelectorAll('thead th').forEach(function(th,i){
    th.title='click to sort';
    th.addEventListener('click',function(){
      var b=t.tBodies[0],rows=Array.from(b.rows),asc=th.dataset.asc!=='1';
      t.querySelectorAll('thead th').forEach(function(h){delete h.dataset.asc});th.dataset.asc=asc?'1':'0';
      function key(r){var c=r.cells[i],v=c.dataset.v;return v===undefined?c.textContent:(v===''?NaN:+v)}
      rows.sort(function(a,b){var x=key(a),y=key(b);
        if(typeof x==='number'&&typeof y==='number'){if(isNaN(x))return 1;if(isNaN(y))return -1;return asc?x-y:y-x}
        return asc?String(x).localeCompare(String(y),undefined,{numeric:true}):String(y).localeCompare(String(x),undefined,{numeric:true})});
      rows.forEach(function(r){b.appendChild(r)});
    });
  });
});
})();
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
        x = float(v)
        x = 0.0 if round(x, nd) == 0 else x  # no "-0.0"
        return f"{x:,.{nd}f}".replace(",", "\u2009")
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


def _figure_block(div_id: str, fig: dict, height_px: int = 480) -> str:
    return (f'<div id="{div_id}" style="height:{height_px}px"></div>\n'
            f'<script type="application/json" class="plotly-fig" data-target="{div_id}">{_fig_json(fig)}</script>')


def _table(columns, rows: list[dict], sortable: bool = True, row_class=None, foot: dict | None = None,
           table_id: str | None = None) -> str:
    """An HTML table; numeric cells carry data-v for the sorter; ``foot``: a totals row."""
    def cell(r, key, nd, tag="td"):
        v = r.get(key) if isinstance(r, dict) else getattr(r, key, None)
        if v is None and nd is not None:  # a missing number: right-aligned, sorted last
            return f'<{tag} data-v="">—</{tag}>'
        if nd is None or isinstance(v, (str, bool, np.bool_)):
            return f'<{tag} class="t">{_f(v, None)}</{tag}>'
        return f'<{tag} data-v="{float(v) if _ok(v) else ""}">{_f(v, nd)}</{tag}>'
    head = "".join(f'<th class="{"t" if nd is None else ""}">{_e(h)}</th>' for _, h, nd in columns)
    body = []
    for r in rows:
        cls = f' class="{html.escape(str(row_class(r)))}"' if row_class else ""
        body.append(f"<tr{cls}>{''.join(cell(r, k, nd) for k, _, nd in columns)}</tr>")
    tfoot = (f"<tfoot><tr>{''.join(cell(foot, k, nd) if k in foot else '<td></td>' for k, _, nd in columns)}</tr></tfoot>"
             if foot else "")
    tid = f' id="{table_id}"' if table_id else ""
    return (f'<div class="scroll"><table{tid} class="{"sortable" if sortable else ""}"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody>{tfoot}</table></div>')


def _kv(rows) -> str:
    """A two-column table of (label, HTML value) rows."""
    return "<table class=\"kv\">" + "".join(f'<tr><th>{_e(k)}</th><td>{v}</td></tr>' for k, v in rows) + "</table>"


def _short(v) -> str:
    """A setting's display text."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else "—"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    return "—" if v is None else str(v)


def _flat(d: dict, prefix: str = "") -> dict:
    """Nested settings as dotted keys."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _card(value: str, label: str, key: str | None = None) -> str:
    k = f' data-key="{key}"' if key else ""
    return f'<div class="card"{k}><b>{value}</b><span>{_e(label)}</span></div>'


_LAYOUT = {"template": "plotly_white", "margin": {"l": 60, "r": 20, "t": 16, "b": 50},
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


def _trajectory(trajectory) -> np.ndarray | None:
    """A trajectory as (N, 2) x, y: an array-like of rows, or a dict with x and y lists."""
    if trajectory is None:
        return None
    if isinstance(trajectory, dict):
        trajectory = np.column_stack([trajectory["x"], trajectory["y"]])
    a = np.asarray(trajectory, float)
    if a.ndim != 2 or a.shape[1] < 2 or len(a) < 2:
        return None
    a = a[:, :2][np.isfinite(a[:, :2]).all(1)]
    if len(a) > 5000:  # a line on a map: a few thousand vertices are plenty
        a = a[np.linspace(0, len(a) - 1, 5000).astype(int)]
    return a


MAP_WIDTH_PX = 900  # the map's plotting area in a 1200 px page, without the colour bar


def map_geometry(xy: np.ndarray) -> tuple[list, list, int]:
    """x and y ranges with a margin and the figure height (px) for an equal-aspect map."""
    if len(xy) == 0:
        return [-10, 10], [-10, 10], 560
    lo, hi = xy.min(0), xy.max(0)
    pad = max(2.0, 0.04 * float(max(hi - lo)))
    lo, hi = lo - pad, hi + pad
    w, h = hi - lo
    height = int(np.clip(MAP_WIDTH_PX * h / w, 420, 860)) + 90
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])], height


def stem_map_figure(trees: list[Tree], stations: list[dict], evaluation=None, trajectory=None) -> tuple[dict, int]:
    """Stem map: one marker per tree (size ∝ DBH, colour = quality, labelled with its id),
    stations or a trajectory, and with an evaluation the omitted reference trees (in the stem
    map's frame). Returns the figure and its height (px): equal aspect over the data's extent."""
    dbh = np.array([t.dbh_cm for t in trees], float)
    xy_trees = np.array([[t.x, t.y] for t in trees], float).reshape(-1, 2)
    hover = [f"<b>tree {t.tree_id}</b><br>DBH {_f(t.dbh_cm)} cm · height {_f(t.height_m)} m<br>"
             f"crown base {_f(t.crown_base_m)} m · volume {_f(t.volume_m3, 3)} m³<br>"
             f"lean {_f(t.lean_deg)}° · arc {_f(t.arc_deg, 0)}° · top visible {_f(t.top_visible, None)}<br>"
             f"quality {_f(t.quality, 2)} · {t.n_points} points · fit RMSE {_f(t.fit_rmse_cm, 2)} cm<br>"
             f"x {_f(t.x, 2)} m, y {_f(t.y, 2)} m, ground z {_f(t.z_ground, 2)} m"
             for t in trees]
    extra_xy = [xy_trees]
    traj = _trajectory(trajectory)
    om_xy, om = None, []
    if evaluation is not None:
        om = [r for r in evaluation.rows if r["status"] == "omission"]
        if om:
            inv = np.linalg.inv(evaluation.alignment.T) if evaluation.alignment is not None else np.eye(3)
            om_xy = np.array([[r["x_ref"], r["y_ref"]] for r in om], float) @ inv[:2, :2].T + inv[:2, 2]
            extra_xy.append(om_xy)
    if stations:
        extra_xy.append(np.array([[s["x"], s["y"]] for s in stations], float))
    if traj is not None:
        extra_xy.append(traj)
    allxy = np.vstack(extra_xy)
    xr, yr, height = map_geometry(allxy[np.isfinite(allxy).all(1)])
    px_per_m = min(MAP_WIDTH_PX / (xr[1] - xr[0]), (height - 90) / (yr[1] - yr[0]))
    extent = max(float(np.ptp(xy_trees[:, 0])), float(np.ptp(xy_trees[:, 1])), 1.0) if len(trees) else 1.0
    size = marker_sizes(xy_trees, dbh, map_px=px_per_m * extent)
    labels = len(trees) <= LABEL_MAX_TREES
    data = [{
        "type": "scatter", "name": "tree (size ∝ DBH)", "mode": "markers+text" if labels else "markers",
        "x": xy_trees[:, 0].tolist(), "y": xy_trees[:, 1].tolist(),
        "text": [str(t.tree_id) for t in trees] if labels else None,
        "textposition": "top center", "textfont": {"size": 9, "color": "#333"},
        "hovertext": hover, "hoverinfo": "text",
        "marker": {"size": size.tolist(), "color": [_clean(t.quality) for t in trees],
                   "colorscale": QUALITY_COLORS, "cmin": 0, "cmax": 1, "opacity": 0.9,
                   "line": {"color": "#333", "width": 0.8},
                   "colorbar": {"title": {"text": "quality", "side": "right"}, "thickness": 12, "len": 0.6,
                                "tickvals": [0, 0.5, 1], "ticktext": ["0 poor", "0.5", "1 good"]}},
    }]
    if traj is not None:
        data.append({"type": "scatter", "name": "trajectory", "mode": "lines", "x": traj[:, 0].tolist(),
                     "y": traj[:, 1].tolist(), "hoverinfo": "skip",
                     "line": {"color": STATION_COLOR, "width": 1.5}})
    if stations:
        data.append({
            "type": "scatter", "name": "scan station", "mode": "markers+text",
            "x": [float(s["x"]) for s in stations], "y": [float(s["y"]) for s in stations],
            "text": [_station_label(s.get("station", k + 1)) for k, s in enumerate(stations)],
            "textposition": "bottom center", "textfont": {"color": STATION_COLOR, "size": 11},
            "hovertemplate": "station %{text}<br>x %{x:.2f} m, y %{y:.2f} m<extra></extra>",
            "marker": {"symbol": "triangle-up", "size": 13, "color": STATION_COLOR, "line": {"color": "#fff", "width": 1}}})
    if om_xy is not None:
        data.append({
            "type": "scatter", "name": "reference tree not found", "mode": "markers",
            "x": om_xy[:, 0].tolist(), "y": om_xy[:, 1].tolist(), "hoverinfo": "text",
            "hovertext": [f"reference {r['ref_id']}<br>DBH {_f(r['dbh_ref_cm'])} cm (not found)" for r in om],
            "marker": {"symbol": "x-thin-open", "size": 12, "color": "#c62828", "line": {"width": 2}}})
    return {"data": data, "layout": map_layout(xr, yr)}, height


def map_layout(xr, yr, frame: str = "", **extra) -> dict:
    """The layout of a map: equal aspect over the ranges, the legend below (``frame``: a name
    for the axis titles, e.g. "old frame")."""
    f = f", {frame}" if frame else ""
    return dict(_LAYOUT, margin={"l": 60, "r": 10, "t": 10, "b": 80},
                xaxis={"title": {"text": f"x{f} (m)"}, "range": xr, "zeroline": False, "constrain": "domain"},
                yaxis={"title": {"text": f"y{f} (m)"}, "range": yr, "scaleanchor": "x", "scaleratio": 1,
                       "zeroline": False, "constrain": "domain"},
                legend={"orientation": "h", "y": -0.08, "yanchor": "top", "x": 0, "itemsizing": "constant"},
                hoverlabel={"align": "left"}, **extra)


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
    layout = dict(_LAYOUT, barmode="group", bargap=0.08, showlegend=bool(reference_classes),
                  legend={"x": 1, "xanchor": "right", "y": 1},
                  xaxis={"title": {"text": f"DBH (cm), {width:g} cm classes"}, "dtick": width, "tick0": 0},
                  yaxis={"title": {"text": "stems"}, "rangemode": "tozero"})
    return {"data": data, "layout": layout}


def dbh_scatter_figure(evaluation) -> dict:
    """Measured against reference DBH with the 1:1 line."""
    m = evaluation.matched
    ref = [r["dbh_ref_cm"] for r in m]
    mea = [r["dbh_cm"] for r in m]
    vals = [v for v in ref + mea if _ok(v)] or [10.0]
    lo, hi = max(0.0, 5 * math.floor(min(vals) / 5 - 0.5)), 5 * math.ceil(max(vals) / 5 + 0.5)
    data = [{"type": "scatter", "mode": "lines", "name": "1:1", "x": [lo, hi], "y": [lo, hi],
             "line": {"color": "#777", "dash": "dash"}, "hoverinfo": "skip"},
            {"type": "scatter", "mode": "markers", "name": "matched trees", "x": ref, "y": mea,
             "hovertext": [f"tree {r['tree_id']} / ref {r['ref_id']}<br>ref {_f(r['dbh_ref_cm'])} cm, "
                           f"measured {_f(r['dbh_cm'])} cm<br>error {_f(r['error_cm'])} cm" for r in m],
             "hoverinfo": "text", "marker": {"size": 8, "color": "#4c8c4a", "line": {"color": "#222", "width": 1}}}]
    layout = dict(_LAYOUT, xaxis={"title": {"text": "reference DBH (cm)"}, "range": [lo, hi], "constrain": "domain"},
                  yaxis={"title": {"text": "measured DBH (cm)"}, "range": [lo, hi], "scaleanchor": "x",
                         "constrain": "domain"}, showlegend=False)
    return {"data": data, "layout": layout}


def dbh_error_figure(evaluation) -> dict:
    """Histogram of DBH errors (measured − reference, cm), symmetric about 0."""
    err = [r["error_cm"] for r in evaluation.matched if _ok(r["error_cm"])]
    a = max([abs(e) for e in err] + [0.5]) * 1.1
    data = [{"type": "histogram", "x": err, "name": "trees", "marker": {"color": "#4c8c4a"},
             "hovertemplate": "%{x} cm: %{y} trees<extra></extra>"}]
    layout = dict(_LAYOUT, xaxis={"title": {"text": "DBH error, measured − reference (cm)"}, "range": [-a, a]},
                  yaxis={"title": {"text": "trees"}}, bargap=0.05,
                  shapes=[{"type": "line", "x0": 0, "x1": 0, "y0": 0, "y1": 1, "yref": "paper",
                           "line": {"color": "#777", "dash": "dash"}}])
    return {"data": data, "layout": layout}


# ------------------------------------------------------------------------------------ sections
def _plot_section(trees: list[Tree], summary: dict) -> tuple[str, dict]:
    fig = summary.get("plot")
    if not fig:  # area unknown: only the figures that need no area
        fig = {k: v for k, v in plot_figures(trees, 10_000.0).items() if k in AREA_FREE}
    rows = "".join(f'<tr data-key="{key}"><th class="t">{_e(label)}</th><td>{_f(fig.get(key), nd)}</td></tr>'
                   for key, label, nd in PLOT_FIGURE_ROWS if key in fig)
    extra = "".join(f'<tr data-key="{_e(k)}"><th class="t">{_e(k)}</th><td>{_f(v, 3)}</td></tr>' for k, v in fig.items()
                    if k not in {r[0] for r in PLOT_FIGURE_ROWS} and isinstance(v, (int, float)))
    notes = []
    if not summary.get("plot"):
        notes.append("The plot area is unknown, so per-hectare figures are not given.")
    elif _ok(fig.get("area_m2")):
        how = f" ({summary['area_method']})" if summary.get("area_method") else ""
        notes.append(f"Plot area {_f(fig['area_m2'] / 10_000, 3)} ha{how}.")
    notes.append("Lorey's height: basal-area-weighted mean height. Dominant height: mean height of "
                 "the 100 thickest stems per hectare.")
    return (f'<section id="plot"><h2>Plot figures</h2><table id="plot-figures" class="kv figs">{rows}{extra}</table>'
            + "".join(f'<p class="note">{_e(n)}</p>' for n in notes) + "</section>"), fig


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
        cols.append(("stems_per_ha", "Stems/ha", 0))
    if area_m2:  # basal area per class: where the stand's basal area (and volume) lies
        dbh = np.array([t.dbh_cm for t in trees], float)
        ba = np.pi * (dbh / 200) ** 2 / (area_m2 / 10_000)
        for c in classes:
            c["basal_area_m2_per_ha"] = float(ba[(dbh >= c["class_from_cm"]) & (dbh < c["class_to_cm"])].sum())
        cols.append(("basal_area_m2_per_ha", "Basal area (m²/ha)", 1))
    rows = [dict(c, label=f"{c['class_from_cm']:g} – {c['class_to_cm']:g}") for c in classes]
    foot = {"label": "total", **{k: sum(c.get(k) or 0 for c in classes) for k, _, nd in cols[1:]}}
    note = ('<p class="note">Reference bars: the evaluated reference trees (matched and not found).</p>'
            if ref_cl else "")
    return (f'<section id="dbh"><h2>Diameter distribution</h2><div class="row"><div>'
            f'{_figure_block("fig-dbh", dbh_histogram_figure(classes, ref_cl), 360)}{note}</div>'
            f'<div style="flex:0 1 340px">{_table(cols, rows, sortable=False, foot=foot, table_id="dbh-classes")}'
            f'</div></div></section>')


def _trees_section(trees: list[Tree]) -> str:
    if not trees:
        return '<section id="trees"><h2>Trees</h2><p>No trees.</p></section>'
    low = sum(t.quality < 0.5 for t in trees)
    return (f'<section id="trees"><h2>Trees</h2><p class="note">All {len(trees)} trees ({low} of quality below 0.5); '
            'click a column header to sort, scroll the table for more rows. x, y: stem centre at breast height; '
            'height and crown base above the ground.</p>'
            f'{_table(TREE_TABLE, trees, table_id="tree-table")}</section>')


def _cloud_section(cloud_sample, trees: list[Tree], hag) -> str:
    d = cloud_view(cloud_sample, trees, hag)
    if not d["n"]:
        return ""
    s = d["span"]
    return (f'<section id="cloud"><h2>3D view</h2><div class="cloud" id="fig-cloud"></div>'
            f'<script type="application/json" class="cloud-data" data-target="fig-cloud">{_fig_json(d)}</script>'
            f'<p class="note"><span class="ramp"></span> {_e(d["colour"])}, 0 – {d["h_top"]:g} m · '
            f'<span class="ring"></span> fitted stem circles (DBH at 1.3 m above the ground), labelled with the tree id · '
            f'{d["n"]:,} points, randomly decimated; box {s[0]:.0f} × {s[1]:.0f} × {s[2]:.0f} m. '
            'Drag to rotate, shift-drag or right-drag to pan, scroll to zoom, double-click to reset.</p></section>')


def _slices_table(ev) -> str:
    """The reference method's DBH errors per slice interval (evaluate's step 5), if any."""
    rows = [q.to_dict() for q in getattr(ev, "slices", []) if q.n]
    if not rows:
        return ""
    for r in rows:
        r["slice"] = "chosen (highest credibility)" if r["from_m"] is None else f"{r['from_m']:g}–{r['to_m']:g} m"
    cols = [("slice", "Slice", None), ("n", "Pairs", 0), ("abs_error_mean_cm", "Mean |error| (cm)", 2),
            ("abs_error_var_cm2", "Variance |error| (cm²)", 2), ("rel_error_mean_pct", "Mean relative error (%)", 1),
            ("rel_error_var_pct2", "Variance relative error (%²)", 1), ("rmse_cm", "RMSE (cm)", 2),
            ("bias_cm", "Bias (cm)", 2), ("credibility_abs_error_r", "r(credibility, |error|)", 2)]
    return ("<h3>Reference method (pass-through slices, RANSAC circles) per slice</h3>"
            + _table(cols, rows, sortable=False)
            + '<p class="note">The handheld-MLS reference DBH beside the default one (which the figures above '
              'use); relative error = |error| / reference DBH.</p>')


def _evaluation_section(ev) -> str:
    d = ev.to_dict()
    pct = lambda v: "—" if v is None else f"{100 * v:.1f} %"  # noqa: E731
    cards = "".join([
        _card(f"{ev.n_matched} / {ev.n_reference}", "reference trees found", "n_matched"),
        _card(pct(d["detection_rate"]), "detection rate", "detection_rate"),
        _card(pct(d["commission_rate"]), f"commission ({d['n_commission']} of {ev.n_detected} detections)",
              "commission_rate"),
        _card(_f(d["dbh_bias_cm"], 2) + " cm", "DBH bias", "dbh_bias_cm"),
        _card(_f(d["dbh_rmse_cm"], 2) + " cm", "DBH RMSE", "dbh_rmse_cm"),
        _card(_f(d["dbh_rel_rmse_pct"], 1) + " %", "DBH relative RMSE", "dbh_rel_rmse_pct"),
        _card(_f(d["position_rmse_m"], 2) + " m", "position RMSE", "position_rmse_m"),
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
        figs = (f'<div class="row"><div><h3>Measured vs reference DBH</h3>'
                f'{_figure_block("fig-eval-scatter", dbh_scatter_figure(ev), 420)}</div>'
                f'<div><h3>DBH errors</h3>{_figure_block("fig-eval-errors", dbh_error_figure(ev), 420)}</div></div>')
    warn = "".join(f"<li>{_e(w)}</li>" for w in ev.warnings)
    return (f'<section id="evaluation"><h2>Evaluation against the reference</h2>'
            f'<p>Reference: <code>{_e(ev.reference_source or "—")}</code>. Evaluated trees: {_e(region)}; '
            f'one-to-one optimal matching within {s["gate_m"]:g} m.{_e(align)}</p>'
            f'<div class="cards">{cards}</div>{"<ul>" + warn + "</ul>" if warn else ""}'
            f'<h3>Errors of the matched trees</h3>{stable}{_slices_table(ev)}{figs}'
            f'<h3>Per-tree comparison</h3>{_table(EVAL_TABLE, ev.rows, row_class=lambda r: r["status"], table_id="eval-table")}'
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


STATION_COLUMNS = [("station", "Station", 0), ("file", "File", None), ("x", "x (m)", 3), ("y", "y (m)", 3),
                   ("z", "z (m)", 3), ("yaw_deg", "Heading (°)", 2), ("roll_deg", "Roll (°)", 2),
                   ("pitch_deg", "Pitch (°)", 2)]
VERSION_KEYS = ("python", "numpy", "scipy", "laspy", "plotly")
TIME_NAMES = {"total": "total"}


def _settings_html(settings: dict) -> str:
    """Settings that differ from the defaults, and all of them folded away."""
    flat = _flat(settings)
    try:
        from ..config import Config
        defaults = _flat(Config().model_dump(mode="json"))
    except Exception:  # noqa: BLE001 — the page must not fail on a settings dump
        defaults = {}
    grid = lambda items: '<div class="settings">' + "".join(  # noqa: E731
        f"<div><code>{_e(k)}</code> = {_e(_short(v))}</div>" for k, v in items) + "</div>"
    if not defaults or not set(flat) & set(defaults):
        return grid(flat.items())
    changed = [(k, v) for k, v in flat.items() if k not in defaults or defaults[k] != v]
    head = (grid(changed) if changed else "<p>All settings at their defaults.</p>")
    if changed:
        head = f"<p>Changed from the defaults:</p>{head}"
    return f"{head}<details><summary>All {len(flat)} settings</summary>{grid(flat.items())}</details>"


def _run_section(summary: dict, run_info: dict | None, stations: list[dict]) -> str:
    info = dict(run_info or {})
    for key in ("inputs", "version", "settings", "timings_s"):
        if key in summary and key not in info:
            info[key] = summary[key]
    versions = dict(_versions())
    versions.update({k: info.pop(k) for k in VERSION_KEYS if k in info})
    versions.update(info.pop("versions", {}) or {})
    if info.get("version"):
        versions["stemmap"] = info.pop("version")
    rows = []
    if info.get("command"):
        rows.append(("Command", f"<code>{_e(info.pop('command'))}</code>"))
    inputs = info.pop("inputs", None)
    if inputs:
        inputs = [inputs] if isinstance(inputs, str) else list(inputs)
        rows.append((f"Inputs ({len(inputs)})", "<br>".join(f"<code>{_e(p)}</code>" for p in inputs)))
    for k, label in (("trees", "Trees"), ("reference", "Reference")):
        if info.get(k):
            rows.append((label, f"<code>{_e(info.pop(k))}</code>"))
    if stations:
        rows.append(("Stations (output frame)", _table(STATION_COLUMNS, [
            {k: (v + 0.0 if isinstance(v, float) else v) for k, v in s.items()} for s in stations], sortable=False)))
    made = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M:%S %Z")
    when = [f"started {_e(info.pop('started'))}"] if info.get("started") else []
    when += [f"finished {_e(info.pop('finished'))}"] if info.get("finished") else []
    rows.append(("When", " · ".join(when + [f"report written {_e(made)}"])))
    times = info.pop("timings_s", None)
    if isinstance(times, dict) and times:
        trows = [{"step": k, "s": v} for k, v in times.items() if k != "total" and _ok(v)]
        foot = {"step": "total", "s": times["total"]} if _ok(times.get("total")) else None
        rows.append(("Times", _table([("step", "Step", None), ("s", "Seconds", 2)], trows, sortable=False, foot=foot)))
    settings = info.pop("settings", None)
    if isinstance(settings, dict) and settings:
        rows.append(("Settings", _settings_html(settings)))
    for k, v in info.items():  # anything else the caller gave
        if isinstance(v, dict):
            v = ", ".join(f"{a} = {_short(b)}" for a, b in _flat(v).items())
        rows.append((k, _e(_short(v))))
    rows.append(("Software", " · ".join(f"{_e(k)} {_e(v)}" for k, v in versions.items())))
    return f'<section id="run"><h2>How this run was made</h2>{_kv(rows)}</section>'


# --------------------------------------------------------------------------------------- write
def render_report(trees, summary: dict | None = None, stations=None, evaluation=None,
                  cloud_sample=None, run_info: dict | None = None, title: str | None = None,
                  offset=None, trajectory=None, cloud_hag=None) -> str:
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
    if trajectory is None:
        trajectory = summary.get("trajectory")
    plot_html, fig = _plot_section(trees, summary)
    area = fig.get("area_m2") if summary.get("plot") else None
    title = title or summary.get("title") or "Stem map report"
    when = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    pct_q = np.mean([t.quality >= 0.5 for t in trees]) if trees else math.nan
    cards = "".join([
        _card(str(len(trees)), "trees measured", "n_trees"),
        _card(_f(fig.get("stems_per_ha"), 0), "stems/ha", "stems_per_ha"),
        _card(_f(fig.get("basal_area_m2_per_ha"), 1), "basal area (m²/ha)", "basal_area_m2_per_ha"),
        _card(_f(fig.get("volume_m3_per_ha"), 1), "stem volume (m³/ha)", "volume_m3_per_ha"),
        _card(_f(fig.get("quadratic_mean_dbh_cm"), 1), "quadratic mean DBH (cm)", "quadratic_mean_dbh_cm"),
        _card(_f(fig.get("dominant_height_m"), 1), "dominant height (m)", "dominant_height_m"),
        _card(_f(100 * pct_q, 0) + " %" if _ok(pct_q) else "—", "trees of quality ≥ 0.5"),
    ])
    if evaluation is not None:
        cards += _card(f"{100 * evaluation.detection_rate:.0f} %" if _ok(evaluation.detection_rate) else "—",
                       "detection rate (evaluation)")
    warnings = summary.get("warnings") or []
    warn = (f'<section class="warn" id="warnings"><h2>Warnings</h2><ul>'
            f'{"".join(f"<li>{_e(w)}</li>" for w in warnings)}</ul></section>') if warnings else ""
    cloud = _cloud_section(cloud_sample, trees, cloud_hag) if cloud_sample is not None and len(cloud_sample) else ""
    map_fig, map_h = stem_map_figure(trees, st, evaluation, trajectory)
    overlay = "scan stations (triangles)" if st else ""
    if _trajectory(trajectory) is not None:
        overlay = "the scanner's trajectory (line)"
    nav = ["map:Stem map", "plot:Plot figures", "dbh:Diameters", "trees:Trees"]
    nav += ["cloud:3D view"] * bool(cloud) + ["evaluation:Evaluation"] * (evaluation is not None) + ["run:Run"]
    nav_html = "".join(f'<a href="#{n.split(":")[0]}">{_e(n.split(":")[1])}</a>' for n in nav)
    version = summary.get("version") or _versions().get("stemmap", "")
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{CSS}</style>",
        f'<script type="text/javascript">{get_plotlyjs()}</script>',
        f"<script>{VIEWER_JS}</script></head><body>",
        f'<header><h1>{_e(title)}</h1><p>{len(trees)} trees · made {_e(when)} by stemmap '
        f'{_e(version)}</p><p>{nav_html}</p></header><main>',
        f'<section id="key"><h2>Key figures</h2><div class="cards">{cards}</div></section>', warn,
        f'<section id="map"><h2>Stem map</h2>{_figure_block("fig-stemmap", map_fig, map_h)}'
        '<p class="note">Each circle is a tree at its stem centre at breast height (1.3 m above the ground), '
        'labelled with its id, sized by DBH (not to scale) and coloured by measurement quality'
        f'{"; " + overlay + " overlaid" if overlay else ""}. Hover a tree for its attributes; drag to zoom, '
        'double-click to reset.</p></section>',
        plot_html, _classes_section(trees, area, evaluation), _trees_section(trees),
        cloud, _evaluation_section(evaluation) if evaluation is not None else "",
        _run_section(summary, run_info, st), f"</main><script>{JS}</script></body></html>", ""]
    return "\n".join(p for p in parts if p is not None)


def write_report(path, trees, summary: dict | None = None, stations=None, evaluation=None,
                 cloud_sample=None, run_info: dict | None = None, title: str | None = None,
                 offset=None, trajectory=None, cloud_hag=None) -> Path:
    """Write report.html atomically: one offline page (plotly.js inline once, no network).

    ``trees``: Tree records, trees.csv rows or a trees.csv path. ``summary``: the summary.json
    dict (``plot``, ``inputs``, ``stations``, ``trajectory``, ``timings_s``, ``version``,
    ``settings``, ``warnings``, ``area_method``; any may be missing). ``stations``: stations.csv
    rows/path or (K, 2+) positions. ``trajectory``: (N, 2+) scanner positions (MLS), drawn as a
    line instead of / beside the stations. ``evaluation``: a ``stemmap.evaluate.Evaluation``.
    ``cloud_sample``: (N, 3) points for the 3D view (decimated to 200 000); ``cloud_hag``: their
    heights above the ground (colour; else from a plane through the tree bases). ``run_info``:
    inputs, settings, versions, times. ``offset``: the cloud origin, added to Tree x, y, z_ground
    and to ``cloud_sample`` so the page shows the coordinates of trees.csv (stations and the
    trajectory are taken as given, in that frame).
    """
    path = Path(path)
    write_text(path, render_report(trees, summary, stations, evaluation, cloud_sample, run_info, title, offset,
                                   trajectory, cloud_hag))
    return path
