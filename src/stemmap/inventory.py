"""The tree table (trees.csv contract) and the plot figures (summary.json)."""
from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from .io.atomic import write_text


@dataclass
class Tree:
    """One measured stem. x, y: stem centre at breast height (output frame, m)."""
    tree_id: int
    x: float
    y: float
    z_ground: float
    dbh_cm: float
    height_m: float | None = None
    crown_base_m: float | None = None
    volume_m3: float | None = None
    n_points: int = 0
    fit_rmse_cm: float | None = None
    quality: float = 0.0  # 0..1: arc coverage, residual and slice agreement combined
    lean_deg: float | None = None
    arc_deg: float | None = None
    top_visible: bool | None = None


TREE_COLUMNS = [f.name for f in fields(Tree)]


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""  # missing values are empty, never a sentinel number
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.4f}"
    return str(v)


def trees_to_csv(trees: list[Tree], offset: np.ndarray | None = None) -> str:
    """trees.csv text; ``offset`` (the cloud's origin) is added to x, y, z_ground."""
    off = np.zeros(3) if offset is None else offset
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TREE_COLUMNS)
    for t in trees:
        d = asdict(t)
        d["x"] += off[0]
        d["y"] += off[1]
        d["z_ground"] += off[2]
        w.writerow([_fmt(d[c]) for c in TREE_COLUMNS])
    return buf.getvalue()


def write_trees_csv(path, trees: list[Tree], offset=None) -> None:
    write_text(path, trees_to_csv(trees, offset))


def read_trees_csv(path) -> list[dict]:
    """Rows of a trees.csv as dicts of floats (None where empty)."""
    out = []
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            out.append({k: (float(v) if v not in ("", None) else None) for k, v in row.items()})
    return out


def plot_figures(trees: list[Tree], area_m2: float) -> dict:
    """Per-hectare stand figures: stems/ha, basal area m²/ha, volume m³/ha, mean and quadratic
    mean DBH, Lorey's mean height (basal-area weighted) and dominant height (mean height of the
    100 largest stems per hectare)."""
    n = len(trees)
    ha = area_m2 / 10_000.0 if area_m2 > 0 else float("nan")
    dbh = np.array([t.dbh_cm for t in trees], float)
    ba = np.pi * (dbh / 200.0) ** 2  # m² per stem
    h = np.array([t.height_m if t.height_m is not None else np.nan for t in trees], float)
    vol = np.array([t.volume_m3 if t.volume_m3 is not None else np.nan for t in trees], float)
    hv = np.isfinite(h)
    n_dom = max(1, int(round(100 * ha))) if (n and math.isfinite(ha)) else n
    order = np.argsort(-dbh)
    dom = [i for i in order if hv[i]][:n_dom]
    fig = {
        "n_trees": n,
        "area_m2": area_m2,
        "stems_per_ha": n / ha if n else 0.0,
        "basal_area_m2_per_ha": float(ba.sum() / ha) if n else 0.0,
        "volume_m3_per_ha": float(np.nansum(vol) / ha) if n else 0.0,
        "mean_dbh_cm": float(dbh.mean()) if n else None,
        "quadratic_mean_dbh_cm": float(np.sqrt(np.mean(dbh ** 2))) if n else None,
        "loreys_height_m": float(np.sum(ba[hv] * h[hv]) / ba[hv].sum()) if hv.any() else None,
        "dominant_height_m": float(np.mean(h[dom])) if dom else None,
    }
    return fig


def diameter_classes(trees: list[Tree], width_cm: float = 5.0, area_m2: float | None = None) -> list[dict]:
    """Diameter-class table: class bounds, stems and stems/ha (when the area is known)."""
    if not trees:
        return []
    dbh = np.array([t.dbh_cm for t in trees])
    lo = math.floor(dbh.min() / width_cm) * width_cm
    hi = math.floor(dbh.max() / width_cm) * width_cm + width_cm
    rows = []
    for a in np.arange(lo, hi, width_cm):
        k = int(((dbh >= a) & (dbh < a + width_cm)).sum())
        row = {"class_from_cm": float(a), "class_to_cm": float(a + width_cm), "stems": k}
        if area_m2:
            row["stems_per_ha"] = k / (area_m2 / 10_000)
        rows.append(row)
    return rows
