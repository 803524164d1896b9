"""The tree table (trees.csv contract) and the plot figures (summary.json).

trees.csv: the ``Tree`` fields in order, then the reference method's per-slice columns
(:mod:`.stems.reference`), named by the slice in centimetres above the ground:
``dbh_100_110_cm`` (the slice's DBH, cm) and ``credibility_100_110`` (its C, 0–1) for the
slice 1.0–1.1 m. Missing values are empty, never a sentinel number."""
from __future__ import annotations

import csv
import io
import math
import re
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
    # the handheld-MLS reference method (stems/reference.py), beside the default DBH above
    credibility: float | None = None  # 0..1: inliers / points of the chosen slice
    slice_dbh_cm: float | None = None  # the chosen slice's DBH (footprint-corrected when possible), cm
    slice_from_m: float | None = None  # the chosen slice, m above the local ground
    slice_to_m: float | None = None
    sensor_range_m: float | None = None  # median range of the slice points from the sensor (trajectory), m
    footprint_correction_cm: float | None = None  # diameter taken off the chosen slice for the beam footprint, cm

    def __post_init__(self):
        # per reference slice (from_m, to_m) → (DBH cm, credibility): not dataclass fields, since
        # their columns follow the configured slices (trees.gpkg's schema comes from the fields)
        self.slices: dict[tuple[float, float], tuple[float | None, float | None]] = {}


TREE_COLUMNS = [f.name for f in fields(Tree)]
_SLICE_COLUMN = re.compile(r"^(dbh|credibility)_(\d+)_(\d+)(_cm)?$")


def slice_columns(lo: float, hi: float) -> tuple[str, str]:
    """The trees.csv columns of a reference slice: (DBH cm, credibility), e.g.
    ``dbh_100_110_cm``, ``credibility_100_110`` for 1.0–1.1 m (valid GIS field names)."""
    key = f"{round(100 * lo):d}_{round(100 * hi):d}"
    return f"dbh_{key}_cm", f"credibility_{key}"


def parse_slice_column(name: str) -> tuple[str, float, float] | None:
    """("dbh" or "credibility", from m, to m) of a per-slice column name, else None."""
    m = _SLICE_COLUMN.match(name)
    if m is None or (m.group(1) == "dbh") != (m.group(4) is not None):
        return None
    return m.group(1), int(m.group(2)) / 100.0, int(m.group(3)) / 100.0


def tree_slices(trees: list[Tree]) -> list[tuple[float, float]]:
    """The reference slices present in any tree, in order of first appearance."""
    seen: dict[tuple[float, float], None] = {}
    for t in trees:
        for k in getattr(t, "slices", {}):
            seen.setdefault(k)
    return list(seen)


def tree_records(trees: list[Tree], offset: np.ndarray | None = None) -> tuple[list[str], list[dict]]:
    """(column names, one dict per tree) of trees.csv: the Tree fields, ``offset`` added to x,
    y, z_ground, then the per-slice columns (None where missing)."""
    off = np.zeros(3) if offset is None else offset
    sl = tree_slices(trees)
    cols = TREE_COLUMNS + [c for lo_hi in sl for c in slice_columns(*lo_hi)]
    rows = []
    for t in trees:
        d = asdict(t)
        d["x"] += off[0]
        d["y"] += off[1]
        d["z_ground"] += off[2]
        for lo_hi in sl:
            dbh, cred = getattr(t, "slices", {}).get(lo_hi, (None, None))
            c_dbh, c_cred = slice_columns(*lo_hi)
            d[c_dbh], d[c_cred] = dbh, cred
        rows.append(d)
    return cols, rows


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
    cols, rows = tree_records(trees, offset)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for d in rows:
        w.writerow([_fmt(d[c]) for c in cols])
    return buf.getvalue()


def write_trees_csv(path, trees: list[Tree], offset=None) -> None:
    write_text(path, trees_to_csv(trees, offset))


def read_trees_csv(path) -> list[dict]:
    """Rows of a trees.csv as dicts of floats (None where empty); ``trees_from_rows``
    (:mod:`.evaluate`) makes Tree records of them, per-slice columns included."""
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
