"""Data association of a scan's trunk echoes with the tree map, and the pose it gives (issue 5).

1. ``statistical_gating`` — each echo against the trees predicted near it: the Mahalanobis
   distance under the echo's, the tree's and the predicted pose's uncertainty (the pose's heading
   error grows with range), gated at χ²₂(0.99); a one-to-one assignment (Hungarian) of the gated
   pairs. It *fails* when an echo has more than one tree in its gate (ambiguous) or too few
   echoes are explained — then:
2. ``batch_gating`` — the group geometry, in the spirit of joint compatibility: hypotheses
   echo i ↔ tree j within a wide gate and with agreeing diameters; two hypotheses are compatible
   when the distance between the two echoes equals the distance between the two trees (the
   graph's edge lengths) within χ²₁(0.99); the largest mutually compatible set (a greedy
   maximum clique from the best-connected seeds) whose joint χ² passes wins.
3. ``solve_pose`` — the pose from the matched echoes: centroid alignment and the mean angle
   (weighted Kabsch), then least squares with the odometry's prediction as a prior.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from .graph import to_world, wrap

CHI2_2 = float(chi2.ppf(0.99, 2))  # 9.21
CHI2_1 = float(chi2.ppf(0.99, 1))  # 6.63
MAX_HYPOTHESES = 1500              # batch gating's echo ↔ tree hypotheses, at most


@dataclass
class Association:
    echo: np.ndarray          # (k,) echo indices …
    tree: np.ndarray          # (k,) … and the tree indices they were matched to
    method: str               # "statistical", "batch" or "none"
    ambiguous: int = 0        # echoes with more than one tree in their gate
    near_trees: int = 0       # echoes with a tree within 2 m of where they were predicted


def statistical_gating(echo_w: np.ndarray, echo_var: np.ndarray, tree_xy: np.ndarray, tree_var: np.ndarray,
                       pose_var_xy: float, pose_var_th: float, echo_range: np.ndarray) -> Association:
    """Step 1: gated nearest neighbours, resolved one-to-one."""
    if len(echo_w) == 0 or len(tree_xy) == 0:
        return Association(np.zeros(0, int), np.zeros(0, int), "none")
    d2 = ((echo_w[:, None, :] - tree_xy[None, :, :]) ** 2).sum(-1)
    var = echo_var[:, None] + tree_var[None, :] + pose_var_xy + (echo_range ** 2 * pose_var_th)[:, None]
    m2 = d2 / var
    inside = m2 < CHI2_2
    ambiguous = int((inside.sum(1) > 1).sum())
    near = int((d2.min(1) < 4.0).sum())
    if not inside.any():
        return Association(np.zeros(0, int), np.zeros(0, int), "statistical", ambiguous, near)
    cost = np.where(inside, m2, 1e6)
    ri, ci = linear_sum_assignment(cost)
    ok = inside[ri, ci]
    return Association(ri[ok], ci[ok], "statistical", ambiguous, near)


def statistical_failed(a: Association) -> bool:
    """Statistical gating fails when an echo is ambiguous, or echoes predicted near known trees
    stay unmatched (the prediction is off by more than its uncertainty says)."""
    return bool(a.ambiguous) or len(a.echo) < min(a.near_trees, 3) or len(a.echo) < a.near_trees - 1


def batch_gating(echo_l: np.ndarray, echo_w: np.ndarray, echo_d: np.ndarray, echo_var: np.ndarray,
                 tree_xy: np.ndarray, tree_d: np.ndarray, tree_var: np.ndarray, gate_m: float,
                 min_group: int = 3) -> Association:
    """Step 2: the largest group of echo ↔ tree hypotheses whose mutual distances agree."""
    none = Association(np.zeros(0, int), np.zeros(0, int), "batch")
    if len(echo_l) < 2 or len(tree_xy) < 2:
        return none
    d = np.hypot(*(echo_w[:, None, :] - tree_xy[None, :, :]).transpose(2, 0, 1))
    sd_d = np.sqrt(echo_var[:, None] * 4 + 0.03 ** 2)  # diameters agree loosely (a distractor's differs)
    hi, hj = np.nonzero((d < gate_m) & (np.abs(echo_d[:, None] - tree_d[None, :]) < 3 * sd_d + 0.1 * tree_d[None, :]))
    if len(hi) < min_group:
        return none
    if len(hi) > MAX_HYPOTHESES:  # keep the nearest hypotheses (a very wide gate in a dense stand)
        keep = np.argsort(d[hi, hj])[:MAX_HYPOTHESES]
        hi, hj = hi[keep], hj[keep]
    le = np.hypot(*(echo_l[hi][:, None, :] - echo_l[hi][None, :, :]).transpose(2, 0, 1))
    lt = np.hypot(*(tree_xy[hj][:, None, :] - tree_xy[hj][None, :, :]).transpose(2, 0, 1))
    var = echo_var[hi][:, None] + echo_var[hi][None, :] + tree_var[hj][:, None] + tree_var[hj][None, :]
    chi = (le - lt) ** 2 / var
    comp = (chi < CHI2_1) & (hi[:, None] != hi[None, :]) & (hj[:, None] != hj[None, :])
    degree = comp.sum(1)
    best, best_chi = None, np.inf
    for seed in np.argsort(-degree)[:5]:
        if degree[seed] + 1 < min_group:
            break
        group = [seed]
        cand = np.flatnonzero(comp[seed])
        cand = cand[np.argsort(chi[seed, cand])]
        for h in cand:
            if comp[h, group].all():
                group.append(h)
        g = np.array(group)
        joint = float(chi[np.ix_(g, g)].sum() / 2)
        n_edges = len(g) * (len(g) - 1) / 2
        if len(g) < min_group or joint > chi2.ppf(0.99, max(n_edges, 1)):
            continue
        if best is None or len(g) > len(best) or (len(g) == len(best) and joint < best_chi):
            best, best_chi = g, joint
    if best is None:
        return none
    return Association(hi[best], hj[best], "batch")


def solve_pose(local: np.ndarray, world: np.ndarray, var: np.ndarray, prior: np.ndarray,
               prior_sd_xy: float, prior_sd_th: float, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Step 3: the pose (x, y, θ) that maps the echoes ``local`` onto their trees ``world``
    (weights 1/``var``), with the prediction ``prior`` as a soft constraint; returns the pose and
    its 3×3 covariance."""
    w = 1 / var
    pose = np.asarray(prior, float).copy()
    if len(local) >= 2:  # centroid alignment and the mean angle
        cl = (w[:, None] * local).sum(0) / w.sum()
        cw = (w[:, None] * world).sum(0) / w.sum()
        a, b = local - cl, world - cw
        th = np.arctan2((w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum(), (w * (a * b).sum(1)).sum())
        c, s = np.cos(th), np.sin(th)
        t = cw - np.array([c * cl[0] - s * cl[1], s * cl[0] + c * cl[1]])
        # trust it only if it is plausible given the prior (two echoes give a poor angle)
        if abs(wrap(th - prior[2])) < 6 * prior_sd_th + 0.05 and np.hypot(*(t - prior[:2])) < 6 * prior_sd_xy + 0.3:
            pose = np.array([t[0], t[1], th])
    P = np.diag([1 / prior_sd_xy ** 2, 1 / prior_sd_xy ** 2, 1 / prior_sd_th ** 2])
    H = P
    for _ in range(iterations):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pred = to_world(pose, local)
        r = (pred - world).ravel()
        J = np.zeros((2 * len(local), 3))
        J[0::2, 0] = 1
        J[1::2, 1] = 1
        J[0::2, 2] = -(s * local[:, 0] + c * local[:, 1])
        J[1::2, 2] = c * local[:, 0] - s * local[:, 1]
        W = np.repeat(w, 2)
        e = pose - prior
        e[2] = wrap(e[2])
        H = J.T @ (J * W[:, None]) + P
        g = J.T @ (W * r) + P @ e
        step = np.linalg.solve(H, -g)
        pose = pose + step
        pose[2] = wrap(pose[2])
        if np.abs(step).max() < 1e-6:
            break
    return pose, np.linalg.inv(H)
