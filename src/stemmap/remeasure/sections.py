"""Remeasurement step 3a′: a survivor's DBH change from both campaigns' stem points at once.

A tree's pith does not move and its axis does not tilt in a few years; only the radius grows.
So the stem points 1.0–1.6 m above the ground of both campaigns (the classified clouds of the
two inventories, the new one brought into the old frame) are fitted together: one axis (the
centre at breast height and the lean, shared), one taper slope (shared), and a radius per
campaign, by robust (Huber) Gauss–Newton least squares. Two partial arcs seen from different
stations fix the centre that one partial arc leaves free, and a shared centre takes the same
error out of both radii, so the difference of the two radii is much less noisy than the
difference of two separately measured DBHs.

The paired value is used when each cloud holds ``MIN_POINTS`` stem points of the tree in the
band, the fit converged near the inventories' DBHs (within ``MAX_OFF``), and the σ of its
ΔDBH (from the fit's covariance and residuals: it grows as the arcs shrink or the points thin
out) is at most ``max_sd_cm``; otherwise the survivor keeps the difference of its two DBHs.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.rigid import apply
from ..inventory import read_trees_csv
from ..pipeline import CLASS_STEM

BAND_M = (1.0, 1.6)  # heights above the ground of the points fitted, m
BREAST_HEIGHT_M = 1.3
MIN_POINTS = 20
HUBER_K = 2.0  # Huber weights beyond this many robust σ
TRIM_K = 3.0  # points beyond this many robust σ of the first fit are dropped
MAX_OFF = 0.15  # a joint radius this far (relative) from its inventory's DBH has gone astray


def cloud_files(folder: Path) -> list[Path]:
    """An inventory folder's classified cloud: cloud.laz, or the tiles' cloud/*.laz."""
    one = folder / "cloud.laz"
    if one.is_file():
        return [one]
    return sorted((folder / "cloud").glob("*.laz")) if (folder / "cloud").is_dir() else []


def stem_bands(folder: Path, ids: list[str]) -> dict[str, np.ndarray]:
    """Stem points (x, y, height above the tree's ground − 1.3 m) of the trees ``ids`` in the
    band, read chunk by chunk from the folder's classified cloud (only stem-classified points
    with those tree ids are kept); {} when the folder has no such cloud."""
    import laspy

    files = cloud_files(folder)
    if not files or not (folder / "trees.csv").is_file():
        return {}
    zg = {str(int(r["tree_id"])): r.get("z_ground") for r in read_trees_csv(folder / "trees.csv")}
    want = {int(i) for i in ids if str(i).isdigit() and zg.get(str(i)) is not None}
    if not want:
        return {}
    keys = np.array(sorted(want), np.int64)
    parts: list[np.ndarray] = []
    for f in files:
        with laspy.open(str(f)) as r:
            if "tree_id" not in r.header.point_format.extra_dimension_names:
                return {}
            for pts in r.chunk_iterator(2_000_000):
                tid = np.asarray(pts["tree_id"]).astype(np.int64)
                m = (np.asarray(pts.classification) == CLASS_STEM) & np.isin(tid, keys)
                if m.any():
                    parts.append(np.column_stack([np.asarray(pts.x)[m], np.asarray(pts.y)[m],
                                                  np.asarray(pts.z)[m], tid[m]]))
    if not parts:
        return {}
    P = np.vstack(parts)
    ground = np.array([zg[str(int(t))] for t in P[:, 3]], float)
    h = P[:, 2] - ground
    keep = (h >= BAND_M[0]) & (h <= BAND_M[1])
    P, h = P[keep], h[keep]
    out = {}
    for t in np.unique(P[:, 3]).astype(np.int64):
        m = P[:, 3] == t
        out[str(t)] = np.column_stack([P[m, 0], P[m, 1], h[m] - BREAST_HEIGHT_M])
    return out


def fit_pair(P: np.ndarray, Q: np.ndarray, c0, r0: tuple[float, float], trim: float = TRIM_K):
    """The joint fit: parameters (cx, cy, lean x, lean y, r_old, r_new, taper) of
    ``|xy − (c + lean·z)| = r_k + taper·z`` and their covariance, or None when it does not
    converge; points beyond ``trim`` robust σ of the first fit (stubs, twigs, undergrowth
    labelled with the stem) are dropped and the fit repeated."""
    fit = _fit_pair(P, Q, np.array([c0[0], c0[1], 0.0, 0.0, r0[0], r0[1], 0.0]))
    if fit is None or trim is None:
        return fit
    x, _, (eP, eQ) = fit
    s = 1.4826 * float(np.median(np.abs(np.concatenate([eP, eQ])))) + 1e-4
    kP, kQ = np.abs(eP) <= trim * s, np.abs(eQ) <= trim * s
    if kP.sum() < MIN_POINTS or kQ.sum() < MIN_POINTS:
        return None
    return _fit_pair(P[kP], Q[kQ], x)


def _fit_pair(P: np.ndarray, Q: np.ndarray, x: np.ndarray, iterations: int = 40):
    x = x.copy()
    for _ in range(iterations):
        J, e = [], []
        for k, X in enumerate((P, Q)):
            z = X[:, 2]
            dx, dy = X[:, 0] - (x[0] + x[2] * z), X[:, 1] - (x[1] + x[3] * z)
            n = np.maximum(np.hypot(dx, dy), 1e-9)
            Jk = np.zeros((len(X), 7))
            Jk[:, 0], Jk[:, 1] = -dx / n, -dy / n
            Jk[:, 2], Jk[:, 3] = -dx / n * z, -dy / n * z
            Jk[:, 4 + k], Jk[:, 6] = -1.0, -z
            J.append(Jk)
            e.append(n - (x[4 + k] + x[6] * z))
        J, e = np.vstack(J), np.concatenate(e)
        s = 1.4826 * float(np.median(np.abs(e))) + 1e-4
        w = 1.0 / np.maximum(1.0, np.abs(e) / (HUBER_K * s))
        Jw = J * w[:, None]
        step = np.linalg.lstsq(Jw, -e * w, rcond=None)[0]
        x += step
        if not np.all(np.isfinite(x)):
            return None
        if np.abs(step).max() < 1e-7:
            try:
                cov = np.linalg.inv(Jw.T @ Jw) * float(np.sum((w * e) ** 2) / max(len(e) - 7, 1))
            except np.linalg.LinAlgError:
                return None
            n = len(P)
            return x, cov, (e[:n], e[n:])
    return None


def paired_dbh_change(old_folder, new_folder, old_ids: list[str], new_ids: list[str], T: np.ndarray,
                      old_dbh: np.ndarray, new_dbh: np.ndarray, old_xy: np.ndarray,
                      max_sd_cm: float = 0.3) -> np.ndarray:
    """ΔDBH (cm) of each pair (old_ids[k], new_ids[k]) from the joint fit, NaN where it does not
    apply (no clouds, too few points, no convergence, a radius more than ``MAX_OFF`` off its
    inventory's DBH, or a ΔDBH whose σ from the fit exceeds ``max_sd_cm``, a fifth of what
    two DBHs of ~1 cm error each give)."""
    out = np.full(len(old_ids), np.nan)
    if old_folder is None or new_folder is None or not len(old_ids):
        return out
    A = stem_bands(Path(old_folder), old_ids)
    B = stem_bands(Path(new_folder), new_ids)
    for k, (a, b) in enumerate(zip(old_ids, new_ids)):
        P, Q = A.get(str(a)), B.get(str(b))
        if P is None or Q is None or len(P) < MIN_POINTS or len(Q) < MIN_POINTS:
            continue
        Q = Q.copy()
        Q[:, :2] = apply(T, Q[:, :2])
        r0 = (old_dbh[k] / 200.0, new_dbh[k] / 200.0)
        fit = fit_pair(P, Q, old_xy[k], r0)
        if fit is None:
            continue
        x, cov, _ = fit
        sd = 200.0 * np.sqrt(max(cov[4, 4] + cov[5, 5] - 2 * cov[4, 5], 0.0))  # σ of the ΔDBH, cm
        near = all(abs(200 * x[4 + j] - d) <= MAX_OFF * d for j, d in enumerate((old_dbh[k], new_dbh[k])))
        if near and sd <= max_sd_cm:
            out[k] = 200.0 * (x[5] - x[4])
    return out
