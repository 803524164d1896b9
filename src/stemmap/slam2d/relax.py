"""Map relaxation when a loop closes (issue 5): the map-graph least squares over every keyframe
pose and every tree at once, so the error accumulated around the loop is spread along it
instead of left as a jump where the loop closed.

Residuals, each divided by its σ:

- odometry: the pose of keyframe k in keyframe k−1's frame, minus what the laser odometry /
  localisation measured between them;
- sightings: a tree's position in the frame of the keyframe that saw it, minus the echo;
- the first keyframe held where it is (the map frame).

Gauss–Newton on the sparse normal equations (scipy.sparse), the sightings under a Huber loss
(IRLS), so an echo associated wrongly pulls with bounded force.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from .graph import Keyframes, TreeMap, wrap

HUBER_K = 2.0  # sightings beyond this many σ are down-weighted (Huber)


def _jacobian(poses, trees_xy, kf, tr, z, sd, odom, osd):
    """Residuals and their sparse Jacobian; variables: 3 per keyframe, then 2 per tree."""
    K = len(poses)
    nt = len(trees_xy)
    rows, cols, vals, res = [], [], [], []
    r0 = 0
    # --- the first keyframe held
    w0 = 1e4
    res.append(w0 * (poses[0] - poses[0]))
    rows.append(np.arange(3)); cols.append(np.arange(3)); vals.append(np.full(3, w0))
    r0 += 3
    # --- odometry between consecutive keyframes
    if K > 1:
        a, b = poses[:-1], poses[1:]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        zx, zy = c * dx + s * dy, -s * dx + c * dy
        o = odom[1:]
        wxy, wth = 1 / osd[1:, 0], 1 / osd[1:, 1]
        rx, ry, rt = (zx - o[:, 0]) * wxy, (zy - o[:, 1]) * wxy, wrap(b[:, 2] - a[:, 2] - o[:, 2]) * wth
        m = K - 1
        ia = 3 * np.arange(m)
        ib = ia + 3
        rr = r0 + 3 * np.arange(m)
        res.append(np.column_stack([rx, ry, rt]).ravel())
        # d(zx)/d(ax, ay, aθ, bx, by) and d(zy)/…
        for rrow, coef in ((rr, [(ia, -c), (ia + 1, -s), (ia + 2, zy), (ib, c), (ib + 1, s)]),
                           (rr + 1, [(ia, s), (ia + 1, -c), (ia + 2, -zx), (ib, -s), (ib + 1, c)])):
            for col, v in coef:
                rows.append(rrow); cols.append(col); vals.append(v * wxy)
        rows += [rr + 2, rr + 2]; cols += [ia + 2, ib + 2]; vals += [-wth, wth]
        r0 += 3 * m
    # --- sightings
    n = len(kf)
    if n:
        p = poses[kf]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        dx, dy = trees_xy[tr, 0] - p[:, 0], trees_xy[tr, 1] - p[:, 1]
        zx, zy = c * dx + s * dy, -s * dx + c * dy
        ex, ey = zx - z[:, 0], zy - z[:, 1]
        w = 1 / sd
        e = np.hypot(ex, ey) * w
        w = w * np.where(e > HUBER_K, np.sqrt(HUBER_K / np.maximum(e, 1e-12)), 1.0)  # IRLS Huber
        ip = 3 * kf
        it = 3 * K + 2 * tr
        rr = r0 + 2 * np.arange(n)
        res.append(np.column_stack([ex * w, ey * w]).ravel())
        for rrow, coef in ((rr, [(ip, -c), (ip + 1, -s), (ip + 2, zy), (it, c), (it + 1, s)]),
                           (rr + 1, [(ip, s), (ip + 1, -c), (ip + 2, -zx), (it, -s), (it + 1, c)])):
            for col, v in coef:
                rows.append(rrow); cols.append(col); vals.append(v * w)
        r0 += 2 * n
    J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(r0, 3 * K + 2 * nt))
    return np.concatenate(res), J


def relax(kfs: Keyframes, trees: TreeMap, iterations: int = 6) -> dict:
    """Move every keyframe pose and every sighted tree to the least-squares optimum of the
    map graph (in place); returns the cost before and after and the largest pose shift."""
    K = len(kfs)
    if K < 2 or not kfs.obs_kf:
        return {"keyframes": K, "moved_m": 0.0}
    poses = np.array(kfs.poses, float)
    kf = np.asarray(kfs.obs_kf, int)
    tr_all = np.asarray(kfs.obs_tree, int)
    keep = trees.status[tr_all] != 2
    kf, tr_all = kf[keep], tr_all[keep]
    z = np.asarray(kfs.obs_xy, float)[keep]
    sd = np.asarray(kfs.obs_sd, float)[keep]
    used, tr = np.unique(tr_all, return_inverse=True)
    txy = trees.xy[used].copy()
    odom = np.asarray(kfs.odom, float)
    osd = np.maximum(np.asarray(kfs.odom_sd, float), [1e-3, 1e-4])
    start = poses.copy()
    cost0 = None
    for _ in range(iterations):
        r, J = _jacobian(poses, txy, kf, tr, z, sd, odom, osd)
        cost = float(r @ r)
        cost0 = cost if cost0 is None else cost0
        H = (J.T @ J).tocsc() + sp.identity(J.shape[1], format="csc") * 1e-9
        dx = spsolve(H, -(J.T @ r))
        poses[:, :2] += dx[:3 * K].reshape(K, 3)[:, :2]
        poses[:, 2] = wrap(poses[:, 2] + dx[:3 * K].reshape(K, 3)[:, 2])
        txy += dx[3 * K:].reshape(-1, 2)
        if np.abs(dx).max() < 1e-5:
            break
    r, _ = _jacobian(poses, txy, kf, tr, z, sd, odom, osd)
    kfs.poses = [p for p in poses]
    trees.xy[used] = txy
    return {"keyframes": K, "trees": len(used), "sightings": len(kf), "cost_before": cost0,
            "cost_after": float(r @ r), "moved_m": float(np.hypot(*(poses - start)[:, :2].T).max())}
