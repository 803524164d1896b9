"""How good a slam2d run is against the simulator's truth (issue 5's figures; benchmarks and tests).

``evaluate_run(out_dir, sim_dir)`` reads trajectory.csv and trees.csv of a run and the truth of
``stemmap simulate atv-2d`` and returns:

- ``trajectory``: the relative error (RMSE after a rigid 2D alignment of the path onto the true
  laser path), the absolute error in UTM (no alignment) beside the raw DGPS fixes' RMSE, and the
  largest jump of the real-time path (a step that disagrees with the true step; loop closures
  show as jumps);
- ``trees``: the true trees within ``near_m`` of the driven path, those found (matched one to one
  within ``match_m`` after the same alignment), false trees (mapped, matched to no tree; those
  on a distractor counted apart), the position RMSE, and the diameter RMSE against the diameter at
  the laser's height for the trees seen within ``near_m``.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from ..geometry.rigid import kabsch


def _table(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    cols = rows[0].keys() if rows else []
    out = {}
    for c in cols:
        vals = [r[c] for r in rows]
        try:
            out[c] = np.array([float(v) if v not in ("", None) else np.nan for v in vals])
        except ValueError:
            out[c] = np.array(vals)
    return out


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.atleast_2d(e) ** 2, axis=-1)))) if len(e) else float("nan")


def evaluate_run(out_dir, sim_dir, near_m: float = 15.0, match_m: float = 0.5) -> dict:
    out_dir, sim_dir = Path(out_dir), Path(sim_dir)
    est = _table(out_dir / "trajectory.csv")
    tru = _table(sim_dir / "truth_trajectory.csv")
    # the truth at the scans' times
    ti = np.clip(np.searchsorted(tru["t"], est["t"]), 1, len(tru["t"]) - 1)
    ti -= np.abs(tru["t"][ti - 1] - est["t"]) <= np.abs(tru["t"][ti] - est["t"])  # the nearest
    ok = np.abs(tru["t"][ti] - est["t"]) < 1e-3
    P = np.column_stack([est["x"], est["y"]])[ok]
    Q = np.column_stack([tru["x"], tru["y"]])[ti[ok]]
    T = kabsch(P, Q)
    Pa = P @ T[:2, :2].T + T[:2, 2]
    res = {"trajectory": {"scans": int(ok.sum()), "relative_rmse_m": _rmse(Pa - Q)}}
    # the real-time path's largest jump
    on = np.column_stack([est["x_online"], est["y_online"]])[ok] @ T[:2, :2].T
    step_err = np.hypot(*(np.diff(on, axis=0) - np.diff(Q, axis=0)).T)
    res["trajectory"]["max_jump_m"] = float(step_err.max()) if len(step_err) else float("nan")
    res["trajectory"]["max_jump_t"] = float(est["t"][ok][1:][np.argmax(step_err)]) if len(step_err) else float("nan")
    Pon = on + T[:2, 2]
    res["trajectory"]["online_relative_rmse_m"] = _rmse(Pon - Q)
    if np.isfinite(est.get("x_utm", np.array([np.nan]))).all():
        E = np.column_stack([est["x_utm"], est["y_utm"]])[ok]
        res["trajectory"]["absolute_rmse_m"] = _rmse(E - np.column_stack([tru["x_utm"], tru["y_utm"]])[ti[ok]])
    g = _table(sim_dir / "truth_gnss.csv")
    if len(g.get("t", [])):
        t0, t1 = est["t"][0], est["t"][-1]
        inside = (g["t"] >= t0) & (g["t"] <= t1) & (g.get("outage", np.zeros(len(g["t"]))) == 0)
        res["trajectory"]["raw_dgps_rmse_m"] = _rmse(np.column_stack([g["error_e_m"], g["error_n_m"]])[inside])
    # trees
    tt = _table(sim_dir / "truth_trees.csv")
    txy = np.column_stack([tt["x"], tt["y"]])
    d_path, _ = cKDTree(Q).query(txy)
    near = d_path <= near_m
    trees = _table(out_dir / "trees.csv") if (out_dir / "trees.csv").stat().st_size > 0 else {}
    if not trees.get("x", np.zeros(0)).size:
        res["trees"] = {"true_near": int(near.sum()), "found": 0, "mapped": 0}
        return res
    mxy = np.column_stack([trees["x"], trees["y"]]) @ T[:2, :2].T + T[:2, 2]
    D = np.hypot(*(mxy[:, None, :] - txy[None, :, :]).transpose(2, 0, 1))
    ri, ci = linear_sum_assignment(np.where(D < match_m, D, 1e6))
    good = D[ri, ci] < match_m
    ri, ci = ri[good], ci[good]
    found = np.zeros(len(txy), bool)
    found[ci] = True
    false = np.ones(len(mxy), bool)
    false[ri] = False
    dist = _table(sim_dir / "truth_distractors.csv")
    on_distractor = 0
    if len(dist.get("x", [])) and false.any():
        dd, k = cKDTree(np.column_stack([dist["x"], dist["y"]])).query(mxy[false])
        on_distractor = int((dd < match_m + 0.5 * dist["size_m"][k]).sum())
    seen_near = trees["nearest_range_m"][ri] <= near_m
    de = trees["dbh_cm"][ri] - tt["d_scan_cm"][ci]
    res["trees"] = {
        "true_near": int(near.sum()), "found_near": int(found[near].sum()),
        "found_near_pct": 100.0 * float(found[near].mean()) if near.any() else float("nan"),
        "mapped": int(len(mxy)), "matched": int(len(ri)), "false": int(false.sum()),
        "false_pct": 100.0 * float(false.mean()), "false_on_distractors": on_distractor,
        "position_rmse_m": _rmse(mxy[ri] - txy[ci]),
        "diameter_rmse_cm": _rmse(de[seen_near][:, None]), "diameter_bias_cm": float(np.mean(de[seen_near])),
        "diameter_n": int(seen_near.sum()),
        "diameter_rmse_all_cm": _rmse(de[:, None]),
        "dbh_rmse_cm": _rmse((trees["dbh_cm"][ri] - tt["dbh_cm"][ci])[seen_near][:, None]),
    }
    return res
