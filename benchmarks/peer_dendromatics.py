"""Peer: 3DFin's default processing pipeline, run with dendromatics' functions.

This reproduces ``FinProcessing.process`` of 3DFin (``three_d_fin/processing/
abstract_processing.py``) for a cloud that is *not* height-normalised and *not* flagged as
noisy (3DFin's defaults), with the defaults of 3DFin's ``FinConfiguration``
(``configuration.py``). The steps, in 3DFin's order:

0. cloud size analysis (``voxelate`` at 1 m × 2000 m, i.e. the occupied area),
1. DTM: ``generate_dtm`` (cloth simulation filter, cloth resolution 0.7 m), ``clean_cloth``,
   ``complete_dtm``; ``normalize_heights``; ``check_normalization_discrepancy``,
2. stem stripe 0.7-3.5 m above ground: ``verticality_clustering`` (2 peeling iterations,
   verticality 0.7 in a 0.1 m vicinity, voxels 2 cm, clusters of more than 1000 points),
3. ``individualize_trees`` (voxels 3.5 cm, axes from the stripe, points within 15 m of an axis
   assigned, heights from points within 1.5 m of the axis, 0.3 m voxels, max deviation 25°),
4. stem points within 1 m of the axis, 0.3-25 m: ``verticality_clustering`` again,
5. ``compute_sections`` every 0.2 m from 0.3 m (sections 5 cm thick, diameters 6-100 cm,
   16 sectors of which 9 occupied, circle width 2 cm), ``tilt_detection`` (w_1=3, w_2=1),
6. drawing circles and axes (``generate_circles_cloud``, ``generate_axis_cloud``; output-only
   work 3DFin always does, kept so the timing is 3DFin's), ``tree_locator`` → DBH and position.

Tree height = the normalised height (z0) of the tree's highest point (``tree_heights[:, 3]``),
as 3DFin exports it. A DBH of 0 (3DFin's "not computed": tree located from its axis) is
reported as ``None``.

Adaptations to the installed dendromatics 0.7 (3DFin's code targets a slightly different
signature): ``voxelate(..., verbose=)`` instead of ``silent=``; ``tree_locator`` no longer takes
``n_points_in``/``point_threshold``. Parameter values are 3DFin's. One deliberate deviation, in
dendromatics' favour: 3DFin pairs the k-th row of the section results with the k-th
individualised axis (and its height), which shifts every later tree by one when the second
stem clustering drops a tree; here rows are paired by tree id.
"""
from __future__ import annotations

import contextlib
import io
import traceback

import numpy as np

# 3DFin's FinConfiguration defaults (basic / advanced / expert sections).
DEFAULTS: dict[str, float | int] = {
    # basic
    "upper_limit": 3.5, "lower_limit": 0.7, "number_of_iterations": 2, "res_cloth": 0.7,
    # advanced
    "maximum_diameter": 1.0, "stem_search_diameter": 2.0, "minimum_height": 0.3,
    "maximum_height": 25.0, "section_len": 0.2, "section_wid": 0.05,
    # expert: stem identification within the stripe
    "res_xy_stripe": 0.02, "res_z_stripe": 0.02, "number_of_points": 1000,
    "verticality_scale_stripe": 0.1, "verticality_thresh_stripe": 0.7, "height_range": 0.7,
    # expert: individualisation
    "res_xy": 0.035, "res_z": 0.035, "minimum_points": 20, "maximum_d": 15.0,
    "distance_to_axis": 1.5, "res_heights": 0.3, "maximum_dev": 25.0,
    # expert: sections
    "number_points_section": 80, "diameter_proportion": 0.5, "minimum_diameter": 0.06,
    "point_threshold": 5, "point_distance": 0.02, "number_sectors": 16, "m_number_sectors": 9,
    "circle_width": 0.02,
    # expert: drawing
    "circa": 200, "p_interval": 0.01, "axis_downstep": 0.5, "axis_upstep": 10.0,
    # expert: ground (res_ground / min_points_ground are used only when is_noisy)
    "res_ground": 0.15, "min_points_ground": 2,
}
N_DIGITS = 5  # 3DFin's voxel code digits (non-modifiable there)


def run_dendromatics(xyz: np.ndarray, *, draw: bool = True, verbose: bool = False, **overrides) -> dict:
    """Run 3DFin's default pipeline on ``xyz`` (N×3, m); never raises for a processing failure.

    Returns ``{"trees": [{x, y, dbh_cm, height_m, ...}], "status": "ok" | "no trees" |
    "error", "message": str, "stage": last step entered, "n_points": N, "area_m2": ...}``.
    ``overrides`` replace entries of ``DEFAULTS`` (unknown names raise ``KeyError``).
    """
    unknown = set(overrides) - set(DEFAULTS)
    if unknown:
        raise KeyError(f"unknown dendromatics parameter(s): {', '.join(sorted(unknown))}")
    p = {**DEFAULTS, **overrides}
    out = {"trees": [], "status": "ok", "message": "", "stage": "", "n_points": int(len(xyz)),
           "params": p}
    log = io.StringIO()
    try:
        # dendromatics prints its progress; keep it out of the benchmark's output unless asked
        with contextlib.redirect_stdout(log if not verbose else _Tee(log)):
            _pipeline(np.ascontiguousarray(xyz, dtype=np.float64), p, out, draw)
    except Exception as exc:  # dendromatics signals "nothing found" with ValueError & co.
        msg = f"{type(exc).__name__}: {exc}"
        # "need at least one array to concatenate": individualize_trees found no stripe cluster
        # that passes its axis checks (vertical range, minimum points), i.e. no tree either.
        no_tree_signs = ("too small", "no stems", "no vertical", "not enough", "empty",
                         "zero-size", "no trees", "need at least one array")
        out["status"] = "no trees" if any(s in msg.lower() for s in no_tree_signs) else "error"
        out["message"] = f"{out['stage']}: {msg}"
        out["traceback"] = traceback.format_exc(limit=4)
    out["log_tail"] = log.getvalue()[-2000:]
    return out


class _Tee(io.TextIOBase):
    def __init__(self, buf):
        import sys
        self.buf, self.out = buf, sys.__stdout__

    def write(self, s):
        self.buf.write(s)
        return self.out.write(s)


def _pipeline(coords: np.ndarray, p: dict, out: dict, draw: bool) -> None:
    import dendromatics as dm

    X, Y, Z = 0, 1, 2

    def stage(name):
        out["stage"] = name

    stage("cloud size analysis")
    _, _, vox_ground = dm.voxelate(coords, 1, 2000, N_DIGITS, with_n_points=False, verbose=False)
    cloud_shape = vox_ground.shape[0]
    out["area_m2"] = int(cloud_shape)
    del vox_ground

    stage("generate_dtm (CSF)")
    cloth_nodes = dm.generate_dtm(coords, cloth_resolution=p["res_cloth"])
    stage("clean_cloth / complete_dtm")
    dtm = dm.clean_cloth(cloth_nodes)
    dm.complete_dtm(dtm)  # 3DFin exports the completed DTM but normalises with the cleaned one
    stage("normalize_heights")
    z0 = dm.normalize_heights(coords, dtm)
    coords = np.append(coords, np.expand_dims(z0, axis=1), 1)
    warn, discrepancy = dm.check_normalization_discrepancy(coords[:, [0, 1, 3]], cloud_shape)
    out["normalization_discrepancy_pct"] = float(discrepancy)
    out["normalization_warning"] = bool(warn)

    stage("stripe verticality_clustering")
    stripe = coords[(coords[:, 3] > p["lower_limit"]) & (coords[:, 3] < p["upper_limit"]), 0:4]
    out["n_stripe_points"] = int(len(stripe))
    clust_stripe = dm.verticality_clustering(
        stripe, p["verticality_scale_stripe"], p["verticality_thresh_stripe"],
        p["number_of_points"], p["number_of_iterations"], p["res_xy_stripe"], p["res_z_stripe"],
        N_DIGITS)

    stage("individualize_trees")
    assigned_cloud, tree_vector, tree_heights = dm.individualize_trees(
        coords, clust_stripe, p["res_z"], p["res_xy"], p["lower_limit"], p["upper_limit"],
        p["height_range"], p["maximum_d"], p["minimum_points"], p["distance_to_axis"],
        p["maximum_dev"], p["res_heights"], N_DIGITS, X, Y, Z, tree_id_field=-1)
    out["n_axes"] = int(len(tree_vector))

    stage("stem verticality_clustering")
    xyz0 = assigned_cloud[(assigned_cloud[:, 5] < p["stem_search_diameter"] / 2.0)
                          & (assigned_cloud[:, 3] > p["minimum_height"])
                          & (assigned_cloud[:, 3] < p["maximum_height"] + p["section_wid"]), :]
    stems = dm.verticality_clustering(
        xyz0, p["verticality_scale_stripe"], p["verticality_thresh_stripe"], p["number_of_points"],
        p["number_of_iterations"], p["res_xy_stripe"], p["res_z_stripe"], N_DIGITS)[:, 0:6]

    stage("compute_sections")
    sections = np.arange(p["minimum_height"], p["maximum_height"], p["section_len"])
    X_c, Y_c, R, check_circle, _, sector_perct, n_points_in = dm.compute_sections(
        stems, sections, p["section_wid"], p["diameter_proportion"], p["point_threshold"],
        p["minimum_diameter"] / 2.0, p["maximum_diameter"] / 2.0, p["point_distance"],
        p["number_points_section"], p["number_sectors"], p["m_number_sectors"], p["circle_width"])

    # Row k of the section matrices is the k-th tree id present in ``stems`` (np.unique in
    # compute_sections). 3DFin pairs it with row k of tree_vector / tree_heights, which shifts
    # every later tree when the stem clustering drops one; we pair by tree id instead.
    ids = np.unique(stems[:, 4])
    row = {int(t): k for k, t in enumerate(tree_vector[:, 0])}
    keep = np.array([int(t) in row for t in ids], bool)
    idx = np.array([row[int(t)] for t in ids[keep]], int)
    X_c, Y_c, R, check_circle = X_c[keep], Y_c[keep], R[keep], check_circle[keep]
    sector_perct, n_points_in = sector_perct[keep], n_points_in[keep]
    tree_vector, tree_heights = tree_vector[idx], tree_heights[idx]

    stage("tilt_detection")
    with np.errstate(divide="ignore", invalid="ignore"):
        outliers = dm.tilt_detection(X_c, Y_c, R, sections, w_1=3, w_2=1)

    if draw:
        stage("drawing circles and axes")
        dm.generate_circles_cloud(
            X_c, Y_c, R, sections, check_circle, sector_perct, n_points_in, tree_vector, outliers,
            p["minimum_diameter"] / 2.0, p["maximum_diameter"] / 2.0, p["point_threshold"],
            p["number_sectors"], p["m_number_sectors"], p["circa"])
        dm.generate_axis_cloud(tree_vector, p["axis_downstep"], p["axis_upstep"], p["lower_limit"],
                               p["upper_limit"], p["p_interval"])

    stage("tree_locator")
    dbh_values, tree_locations = dm.tree_locator(
        sections, X_c, Y_c, tree_vector, sector_perct, R, outliers, X, Y, Z)

    out["n_sectioned"] = int(len(dbh_values))  # trees in 3DFin's table (axes with stem points)
    trees = []
    for k in range(len(dbh_values)):
        dbh_m = float(dbh_values[k, 0])
        trees.append({
            "tree_id": int(tree_vector[k, 0]), "x": float(tree_locations[k, 0]),
            "y": float(tree_locations[k, 1]), "dbh_cm": 100.0 * dbh_m if dbh_m > 0 else None,
            "height_m": float(tree_heights[k, 3]), "height_trusted": bool(tree_heights[k, 4]),
        })
    out["trees"] = trees
    stage("done")
    if not trees:
        out["status"], out["message"] = "no trees", "tree_locator: 0 trees"


if __name__ == "__main__":  # quick manual check: python benchmarks/peer_dendromatics.py FILE
    import json
    import sys

    import laspy

    las = laspy.read(sys.argv[1])
    res = run_dendromatics(np.column_stack([las.x, las.y, las.z]), verbose="-v" in sys.argv)
    res.pop("params")
    print(json.dumps({k: v for k, v in res.items() if k != "log_tail"}, indent=1, default=str)[:4000])
