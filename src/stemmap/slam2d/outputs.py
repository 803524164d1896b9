"""What a slam2d run leaves (issue 5): trajectory.csv, trees.csv (local and UTM), trees.gpkg and
trees.geojson (in UTM when GNSS gave the frame), report.html and summary.json.

trees.csv carries the contract's columns (``tree_id, x, y, z_ground, dbh_cm, height_m,
crown_base_m, volume_m3, n_points, fit_rmse_cm, quality``: a 2D laser measures no heights, so
those are empty) and then ``x_utm, y_utm`` (empty without GNSS), ``n_scans`` (scans with an
echo of the tree), ``beam_hits``, ``beam_misses`` (ray casting), ``nearest_range_m``,
``first_seen_s``, ``last_seen_s``.
"""
from __future__ import annotations

import csv
import io
import json

import numpy as np

from ..inventory import Tree, tree_records
from ..io.atomic import write_text

TRAJECTORY_COLUMNS = ["t", "x", "y", "yaw_deg", "x_online", "y_online", "yaw_online_deg", "x_utm", "y_utm", "heading_deg"]
EXTRA_TREE_COLUMNS = ["x_utm", "y_utm", "n_scans", "beam_hits", "beam_misses", "nearest_range_m",
                      "position_scatter_m", "first_seen_s", "last_seen_s"]


def _csv(cols: list[str], rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if v is None or (isinstance(v, float) and not np.isfinite(v)) else
                    (f"{v:.4f}" if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


def write_trajectory(path, t, poses, online, grid=None) -> None:
    """trajectory.csv: every scan's laser pose (relaxed), the real-time estimate, and in UTM."""
    rows = []
    for k in range(len(t)):
        g = (grid["E"][k], grid["N"][k], grid["heading_deg"][k]) if grid is not None else (None, None, None)
        rows.append([float(t[k]), float(poses[k, 0]), float(poses[k, 1]), float(np.degrees(poses[k, 2])),
                     float(online[k, 0]), float(online[k, 1]), float(np.degrees(online[k, 2])), *g])
    write_text(path, _csv(TRAJECTORY_COLUMNS, rows))


def tree_table(slam, mapped: np.ndarray, diameters: np.ndarray, utm: np.ndarray | None) -> tuple[list[Tree], list[dict]]:
    """The mapped trees (``slam.mapped()``) as Tree records (local frame) and their extra columns."""
    T = slam.trees
    scatter = T.scatter()
    trees, extra = [], []
    for k, i in enumerate(mapped):
        sd = 1 / np.sqrt(T.w_d[i])
        q = float(np.clip(1 - sd / 0.05, 0, 1) * min(1.0, T.n_seen[i] / 20))
        trees.append(Tree(tree_id=k + 1, x=float(T.xy[i, 0]), y=float(T.xy[i, 1]), z_ground=float("nan"),
                          dbh_cm=float(100 * diameters[i]), n_points=int(T.n_seen[i]), quality=round(q, 3)))
        extra.append({"x_utm": None if utm is None else float(utm[i, 0]),
                      "y_utm": None if utm is None else float(utm[i, 1]),
                      "n_scans": int(T.n_seen[i]), "beam_hits": int(T.hits[i]), "beam_misses": int(T.misses[i]),
                      "nearest_range_m": float(T.nearest_m[i]), "position_scatter_m": float(scatter[i]), "first_seen_s": float(T.t_first[i]),
                      "last_seen_s": float(T.t_last[i])})
    return trees, extra


def write_trees(path, trees: list[Tree], extra: list[dict]) -> None:
    cols, rows = tree_records(trees)
    cols = cols + EXTRA_TREE_COLUMNS
    out = []
    for r, e in zip(rows, extra):
        r["z_ground"] = None
        r.update(e)
        out.append([r.get(c) for c in cols])
    write_text(path, _csv(cols, out))


def write_summary(path, summary: dict) -> None:
    write_text(path, json.dumps(summary, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
