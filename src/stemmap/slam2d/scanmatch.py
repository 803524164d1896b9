"""Laser odometry by scan correlation (issue 5): the forest machine's motion from its 2D scans.

A scan is matched against a **keyframe** (an earlier scan, its points in its own laser frame) to
give the pose of the new scan in the keyframe's frame, SE(2) as (x, y, θ) with
``p_ref = R(θ)·p_cur + (x, y)``:

1. ``scan_points`` — the valid beams as points in the laser frame; ``voxel_downsample`` thins
   them to one point per cell (speed, and an even weight over near and far objects).
2. ``Reference`` — a keyframe prepared once: a KD-tree, per-point information matrices
   (point-to-line where the neighbours lie on a line, point-to-point where a trunk is a lone
   echo), and coarse copies for the Sum-of-Gaussians levels.
3. ``icp`` — point-to-line ICP: nearest neighbours within a shrinking trim distance, robust
   (Geman–McClure) weights, closed-form Gauss–Newton steps on (x, y, θ).
4. ``sog`` — Sum-of-Gaussians correlation: the reference as isotropic Gaussians at its points;
   the score Σ_j Σ_i exp(−|T(cur_j) − ref_i|² / 2σ²) maximised by Levenberg–Marquardt (the
   half-quadratic / IRLS Gauss–Newton step of the score, damped, rejected if the score drops),
   coarse to fine in σ, neighbours within 3σ from a KD-tree. A wide basin, a little less
   precise than ICP (the Gaussians sit on the reference's samples, not on its surfaces).
5. ``match`` — "icp", "sog" or "both" (SoG's coarse level for the basin, ICP to refine; the
   default: as precise as ICP, the basin of SoG).
6. ``ScanOdometry`` — each scan against the keyframe from a constant-velocity guess (or the
   gyro's yaw over dt), ICP's trim adapted to how good the guesses have been; echoes that move
   with the laser (the ground when the machine pitches down) left out; a new keyframe after
   moving or turning enough, or when the match is poor, keeping only points confirmed in the
   world.

Every ``Match`` carries a covariance (s²·H⁻¹, from the Gauss–Newton Hessian and the residual)
and an ``ok`` flag so the SLAM can weigh or reject it.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.rigid import between, compose, wrap
from ..geometry.rigid import to_world as transform

METHODS = ("icp", "sog", "both")


# ---------------------------------------------------------------------------------------------
# 1. points (SE(2) poses (x, y, θ) and their compose/between: stemmap.geometry.rigid)
# ---------------------------------------------------------------------------------------------
def scan_points(scan, max_range_m: float = 40.0, min_range_m: float = 0.5) -> np.ndarray:
    """Step 1: the valid beams of a ``Scan`` (finite, within range) as (n, 2) laser-frame points."""
    r = np.asarray(scan.ranges, float)
    lo = max(min_range_m, float(getattr(scan, "range_min", 0.0) or 0.0))
    hi = min(max_range_m, float(getattr(scan, "range_max", np.inf) or np.inf))
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(r) & (r >= lo) & (r <= hi)
    a = scan.angle_min + scan.angle_increment * np.flatnonzero(ok)
    return np.column_stack([r[ok] * np.cos(a), r[ok] * np.sin(a)])


def voxel_downsample(pts: np.ndarray, voxel_m: float) -> np.ndarray:
    """Step 1: one point (the first) per ``voxel_m`` grid cell."""
    if voxel_m <= 0 or len(pts) < 2:
        return pts
    keys = np.floor(pts / voxel_m).astype(np.int64)
    _, first = np.unique(keys[:, 0] * 1_000_003 + keys[:, 1], return_index=True)
    return pts[np.sort(first)]


# ---------------------------------------------------------------------------------------------
# 2. the reference (keyframe) model
# ---------------------------------------------------------------------------------------------
class Reference:
    """Step 2: a reference scan prepared once — KD-tree, information matrices, SoG levels.

    ``info[i]`` = n nᵀ + α t tᵀ (normal n, tangent t), the metric of point i's residual:

    - on a **line** (the ``k_normal`` neighbours within ``normal_radius_m`` near-collinear, a log,
      a thick trunk's arc, the ground): n from the neighbours, α = ``line_alpha``;
    - a **lone echo** (a far trunk seen by a beam or two): the surface faces the laser, so n is
      the beam's direction and α = σ_r² / (σ_r² + (r·Δφ)²/12), the beam spacing at range r
      being where along the arc the next scan's beam may land (``noise_m`` = σ_r).
    """

    def __init__(self, points: np.ndarray, normal_radius_m: float = 0.3, k_normal: int = 5,
                 line_alpha: float = 0.05, beam_spacing_rad: float = np.radians(0.5),
                 noise_m: float = 0.02):
        self.points = np.asarray(points, float).reshape(-1, 2)
        self.tree = cKDTree(self.points) if len(self.points) else None
        self.info = self._information(normal_radius_m, k_normal, line_alpha, beam_spacing_rad,
                                      noise_m)
        self.omega = np.column_stack([self.info[:, 0, 0], self.info[:, 0, 1], self.info[:, 1, 1]])
        self._levels: dict[float, tuple[np.ndarray, cKDTree]] = {}

    def __len__(self) -> int:
        return len(self.points)

    def _information(self, radius, k, alpha, spacing, noise) -> np.ndarray:
        n = len(self.points)
        r = np.maximum(np.hypot(self.points[:, 0], self.points[:, 1]), 1e-6)
        ray = self.points / r[:, None]
        lone_alpha = noise ** 2 / (noise ** 2 + (r * spacing) ** 2 / 12)
        if n < 3:
            return _metric(ray, np.ones(n))
        k = min(k, n)
        d, idx = self.tree.query(self.points, k=k, distance_upper_bound=radius)
        have = np.isfinite(d)
        padded = np.vstack([self.points, np.zeros((1, 2))])
        nb = padded[np.minimum(idx, n)]
        cnt = have.sum(1)
        mean = (nb * have[..., None]).sum(1) / cnt[:, None]
        q = (nb - mean[:, None]) * have[..., None]
        sxx, syy = (q[..., 0] ** 2).sum(1), (q[..., 1] ** 2).sum(1)
        sxy = (q[..., 0] * q[..., 1]).sum(1)
        phi = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # direction of the line
        half = 0.5 * (sxx + syy)
        dev = np.sqrt((0.5 * (sxx - syy)) ** 2 + sxy ** 2)
        line = (cnt >= 3) & (half - dev < 0.05 ** 2 * (half + dev))  # λmin/λmax small
        nrm = np.column_stack([-np.sin(phi), np.cos(phi)])
        nrm = np.where(line[:, None], nrm, ray)
        return _metric(nrm, np.where(line, alpha, lone_alpha))

    def level(self, sigma: float) -> tuple[np.ndarray, cKDTree]:
        """The reference thinned to σ/2 voxels for a SoG level (built once, cached), with a far
        pad row last (the index a KD-tree returns for a missing neighbour)."""
        key = round(float(sigma), 6)
        if key not in self._levels:
            p = voxel_downsample(self.points, sigma / 2) if sigma > 0.05 else self.points
            self._levels[key] = (np.vstack([p, [[1e6, 1e6]]]), cKDTree(p))  # + a far pad row
        return self._levels[key]


def _metric(normal: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """n nᵀ + α t tᵀ for unit normals (n, 2) and tangential weights α (n,)."""
    t = np.column_stack([-normal[:, 1], normal[:, 0]])
    return (normal[:, :, None] * normal[:, None, :]
            + alpha[:, None, None] * t[:, :, None] * t[:, None, :])


def as_reference(ref) -> Reference:
    return ref if isinstance(ref, Reference) else Reference(ref)


# ---------------------------------------------------------------------------------------------
# the result
# ---------------------------------------------------------------------------------------------
@dataclass
class Match:
    """A scan match: the current scan's pose in the reference frame and its quality."""
    pose: np.ndarray                                  # (3,) x, y (m), θ (rad)
    cov: np.ndarray = field(default_factory=lambda: np.diag([1.0, 1.0, 0.1]))  # (3, 3) m², rad²
    rmse_m: float = float("inf")                      # residual of the inliers, m
    n_inliers: int = 0
    ok: bool = False
    inlier_fraction: float = 0.0                      # of the current scan's (matched) points
    iterations: int = 0                               # Gauss–Newton / LM steps
    method: str = ""
    converged: bool = False


def _failed(guess, method) -> Match:
    return Match(pose=np.array(guess, float), method=method)


def _normal_equations(rot, e, wa, wb, wc):
    """H = Σ JᵀΩJ, g = Σ JᵀΩe for J = [[1, 0, −y'], [0, 1, x']] (rotated points (x', y')),
    written out for per-point weighted metrics Ω = [[wa, wb], [wb, wc]]."""
    xr, yr = rot[:, 0], rot[:, 1]
    ox, oy = wa * e[:, 0] + wb * e[:, 1], wb * e[:, 0] + wc * e[:, 1]  # Ωe
    u, v = wb * xr - wa * yr, wc * xr - wb * yr                       # Ω·(−y', x')
    H = np.empty((3, 3))
    H[0, 0], H[0, 1], H[1, 1] = wa.sum(), wb.sum(), wc.sum()
    H[0, 2], H[1, 2], H[2, 2] = u.sum(), v.sum(), (xr * v - yr * u).sum()
    H[1, 0], H[2, 0], H[2, 1] = H[0, 1], H[0, 2], H[1, 2]
    g = np.array([ox.sum(), oy.sum(), (xr * oy - yr * ox).sum()])
    return H, g


def _rotate(pts, theta):
    c, s = np.cos(theta), np.sin(theta)
    return pts @ np.array([[c, s], [-s, c]])


def _covariance(H: np.ndarray, s2: float) -> np.ndarray:
    try:
        return s2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.diag([1e2, 1e2, 1.0])


def _well_posed(H: np.ndarray) -> bool:
    """H invertible with some margin (det against the scale of its trace)."""
    tr = H[0, 0] + H[1, 1] + H[2, 2]
    return bool(tr > 0 and np.linalg.det(H) > 1e-12 * tr ** 3)


def icp(ref_xy, cur_xy, guess=(0.0, 0.0, 0.0), max_iterations: int = 6, inner_steps: int = 3,
        max_corr_m: float = 0.5, min_corr_m: float = 0.15, kernel_m: float = 0.05,
        min_inliers: int = 15, tol_m: float = 1e-3, tol_rad: float = 2e-4) -> Match:
    """Step 3: point-to-line ICP of ``cur_xy`` onto the reference, starting from ``guess``.

    Each of up to ``max_iterations`` associations: the nearest reference point within the trim
    distance; then ``inner_steps`` Gauss–Newton steps on these pairs: residual e = T(c) − p in
    the point's metric Ω, Geman–McClure weight w = (κ / (κ + eᵀΩe))², κ = (trim/2)² (at least
    ``kernel_m``²), closed-form step (Σ w JᵀΩJ) δ = −Σ w JᵀΩe on (x, y, θ). The trim starts at
    ``max_corr_m`` and halves down to ``min_corr_m``, where the pairs are found again until
    the pose stops moving (below ``tol_m`` / ``tol_rad``).
    """
    ref = as_reference(ref_xy)
    cur = np.asarray(cur_xy, float).reshape(-1, 2)
    pose = np.array(guess, float)
    if len(ref) < 3 or len(cur) < 3:
        return _failed(pose, "icp")
    trim, converged, it, total, pairs = max_corr_m, False, 0, 0, None
    for it in range(1, max_iterations + 1):
        kappa = max(kernel_m, trim / 2) ** 2
        d, idx = ref.tree.query(_rotate(cur, pose[2]) + pose[:2], k=1, distance_upper_bound=trim)
        inl = np.isfinite(d)
        if inl.sum() < min_inliers:
            return _failed(guess, "icp")
        if trim <= min_corr_m and pairs is not None and np.array_equal(pairs, idx):
            converged = True  # the same pairs again: the pose is their optimum
            break
        pairs = idx
        c, p = cur[inl], ref.points[idx[inl]]
        oa, ob, oc = ref.omega[idx[inl]].T
        start = pose.copy()
        for _ in range(inner_steps):
            rot = _rotate(c, pose[2])
            e = rot + pose[:2] - p
            r2 = oa * e[:, 0] ** 2 + 2 * ob * e[:, 0] * e[:, 1] + oc * e[:, 1] ** 2
            w = (kappa / (kappa + r2)) ** 2
            H, g = _normal_equations(rot, e, w * oa, w * ob, w * oc)
            if not _well_posed(H):
                return _failed(guess, "icp")
            delta = -np.linalg.solve(H, g)
            pose += delta
            total += 1
            if np.hypot(delta[0], delta[1]) < tol_m / 4 and abs(delta[2]) < tol_rad / 4:
                break
        moved = pose - start
        moved_m, moved_rad = np.hypot(moved[0], moved[1]), abs(moved[2])
        if trim <= min_corr_m and moved_m < tol_m and moved_rad < tol_rad:
            converged = True
            break
        if moved_m < trim / 10 and moved_rad < trim / 100:  # settled at this trim: tighten it
            trim = max(min_corr_m, min(trim / 2, 4 * (moved_m + 20 * moved_rad)))
    pose[2] = wrap(pose[2])
    n_inl = int(inl.sum())
    s2 = float((w * r2).sum() / max(w.sum() - 3, 1.0))
    return Match(pose=pose, cov=_covariance(H, s2), rmse_m=float(np.sqrt((r2 * w).sum() / w.sum())),
                 n_inliers=n_inl, ok=n_inl >= min_inliers, inlier_fraction=n_inl / len(cur),
                 iterations=total, method="icp", converged=converged)


# ---------------------------------------------------------------------------------------------
# 4. Sum of Gaussians
# ---------------------------------------------------------------------------------------------
def _sog_score(cur, nbx, nby, pose, sigma):
    """Score S = Σ f, IRLS H = Σ_j W_j J_jᵀJ_j, g = Σ_j J_jᵀ Σ_i f_ji e_ji and Σ f d² at pose,
    f_ji = exp(−|e_ji|²/2σ²), e_ji = T(c_j) − p_i over the neighbours (nbx, nby), (m, k) each
    (a missing neighbour sits far away, f = 0)."""
    rot = _rotate(cur, pose[2])
    xr, yr = rot[:, 0], rot[:, 1]
    ex = (xr + pose[0])[:, None] - nbx
    ey = (yr + pose[1])[:, None] - nby
    d2 = ex * ex + ey * ey
    f = np.exp(d2 * (-0.5 / sigma ** 2))
    W, fx, fy = f.sum(1), (f * ex).sum(1), (f * ey).sum(1)
    sW = W.sum()
    H = np.empty((3, 3))
    H[0, 0] = H[1, 1] = sW
    H[0, 1] = H[1, 0] = 0.0
    H[0, 2] = H[2, 0] = -(W @ yr)
    H[1, 2] = H[2, 1] = W @ xr
    H[2, 2] = W @ (xr * xr + yr * yr)
    g = np.array([fx.sum(), fy.sum(), xr @ fy - yr @ fx])
    return float(sW), H, g, float((f * d2).sum())


def sog(ref_xy, cur_xy, guess=(0.0, 0.0, 0.0), sigmas=(0.5, 0.1, 0.03),
        iterations=(6, 4, 3), k: int = 6, damping: float = 1e-3, queries: int = 2,
        max_points: int = 150, min_inliers: int = 15, tol: float = 0.01,
        tol_rad: float = 5e-5) -> Match:
    """Step 4: Sum-of-Gaussians correlation, coarse to fine in σ (``sigmas``, m).

    At each level above 5 cm the reference is thinned to σ/2 (cached in the ``Reference``) and
    the current points likewise, strided down to ``max_points``; the ``k`` nearest reference
    points within 3σ of each current point are found (up to ``queries`` times per level) and the
    score over them maximised by Levenberg–Marquardt: the damped IRLS step
    (H + λ·diag H) δ = −g, kept only if the score rose (else λ ×10), until a step is below
    ``tol``·σ.
    """
    ref = as_reference(ref_xy)
    cur_all = np.asarray(cur_xy, float).reshape(-1, 2)
    pose = np.array(guess, float)
    if len(ref) < 3 or len(cur_all) < 3:
        return _failed(pose, "sog")
    total, n_inl = 0, 0
    S, H, r2 = 0.0, np.zeros((3, 3)), 0.0
    for sigma, n_it in zip(sigmas, iterations):
        pts, tree = ref.level(sigma)
        cur = cur_all
        if sigma > 0.05:  # a coarse level: thinned, and strided down to max_points
            cur = voxel_downsample(cur_all, sigma / 2)
            cur = cur[::-(-len(cur) // max_points)]
        kk = min(k, len(pts) - 1)
        for _ in range(queries):
            d, idx = tree.query(_rotate(cur, pose[2]) + pose[:2], k=kk,
                                distance_upper_bound=3 * sigma)
            idx = idx.reshape(len(cur), -1)
            nbx, nby = pts[idx, 0], pts[idx, 1]
            n_inl = int((idx[:, 0] < len(pts) - 1).sum())
            lam = damping
            S, H, g, r2 = _sog_score(cur, nbx, nby, pose, sigma)
            start = pose.copy()
            for _ in range(n_it):
                total += 1
                if S <= 0 or not _well_posed(H):
                    break
                delta = -np.linalg.solve(H + lam * np.diag(np.diag(H)), g)
                trial = pose + delta
                S1, H1, g1, r21 = _sog_score(cur, nbx, nby, trial, sigma)
                if S1 >= S:
                    pose, S, H, g, r2 = trial, S1, H1, g1, r21
                    lam = max(lam / 10, 1e-6)
                    small = abs(delta[2]) < tol_rad * sigma / 0.03
                    if small and np.hypot(delta[0], delta[1]) < tol * sigma:
                        break
                else:
                    lam *= 10
            moved = pose - start
            if np.hypot(moved[0], moved[1]) < 0.1 * sigma and abs(moved[2]) < 0.1 * sigma / 20:
                break  # the neighbours found at the start still hold
    pose[2] = wrap(pose[2])
    W = H[0, 0]
    converged = bool(np.hypot(moved[0], moved[1]) < 0.1 * sigma) if total else False
    ok = n_inl >= min_inliers and S > 0 and _well_posed(H)
    rmse = float(np.sqrt(r2 / W)) if W > 0 else float("inf")
    s2 = r2 / max(W - 3, 1.0) if W > 0 else 1.0
    return Match(pose=pose, cov=_covariance(H, s2) if ok else np.diag([1.0, 1.0, 0.1]),
                 rmse_m=rmse, n_inliers=n_inl, ok=bool(ok), inlier_fraction=n_inl / len(cur),
                 iterations=total, method="sog", converged=converged)


# ---------------------------------------------------------------------------------------------
# 5. one entry point
# ---------------------------------------------------------------------------------------------
def match(ref_xy, cur_xy, guess=(0.0, 0.0, 0.0), method: str = "both",
          icp_kw: dict | None = None, sog_kw: dict | None = None) -> Match:
    """Step 5: match by ``method`` — "icp", "sog", or "both": SoG's basin (its coarse σ = 0.5 m
    level, unless ``sog_kw`` says otherwise), then ICP's precision (from a 0.3 m trim)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    ref = as_reference(ref_xy)
    icp_kw, sog_kw = icp_kw or {}, sog_kw or {}
    if method == "icp":
        return icp(ref, cur_xy, guess, **icp_kw)
    if method == "sog":
        return sog(ref, cur_xy, guess, **sog_kw)
    coarse = sog(ref, cur_xy, guess, **{"sigmas": (0.5,), "iterations": (6,), **sog_kw})
    start = coarse.pose if coarse.ok else np.asarray(guess, float)
    fine = icp(ref, cur_xy, start, **{"max_corr_m": 0.3, **icp_kw})
    fine.method = "both"
    fine.iterations += coarse.iterations
    return fine


# ---------------------------------------------------------------------------------------------
# 6. odometry
# ---------------------------------------------------------------------------------------------
class ScanOdometry:
    """Step 6: laser odometry — each scan matched against a keyframe, poses in the odometry frame.

    The odometry frame is the first scan's laser pose. The guess is the last pose plus the
    constant velocity over dt (the gyro's yaw rate × dt replacing the turn when given).
    ICP's first trim adapts to how far the guesses have been off (KISS-ICP's adaptive
    threshold: 3 × the RMS deviation of the matches from the predictions, the turn counted at
    ``deviation_range_m``, clipped to ``min_trim_m`` … ``max_trim_m``); a match that fails or
    keeps fewer than ``min_inlier_fraction`` of the points is tried again from ``retry_trim_m``.
    A new keyframe after ``keyframe_dist_m`` / ``keyframe_angle_deg``, or when the match's
    inlier fraction stays low. A scan with fewer than ``min_points`` points, or a failed
    match, yields the predicted pose with ``last_match.ok = False``.

    Echoes that **move with the laser** — the ground where the vehicle pitches down, parts of
    the machine — would pin the match to "no motion": a point of the new scan that an earlier
    scan (at least ``static_motion_m`` back along the path) saw at the same place in the
    *laser* frame, within ``static_tol_m``, though the motion would have moved it by more than
    that, is left out (``static_filter``).
    """

    def __init__(self, method: str = "both", keyframe_dist_m: float = 3.0,
                 keyframe_angle_deg: float = 20.0, voxel_m: float = 0.08,
                 max_range_m: float = 40.0, min_range_m: float = 0.5, min_points: int = 20,
                 min_inlier_fraction: float = 0.5, max_dt_s: float = 0.5,
                 default_dt_s: float = 0.04, min_trim_m: float = 0.15, max_trim_m: float = 0.5,
                 retry_trim_m: float = 1.0, deviation_range_m: float = 10.0,
                 static_filter: bool = True, static_tol_m: float = 0.03,
                 static_motion_m: float = 0.15, history: int = 50,
                 icp_kw: dict | None = None, sog_kw: dict | None = None):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, not {method!r}")
        if keyframe_dist_m <= 0 or keyframe_angle_deg <= 0 or voxel_m < 0:
            raise ValueError("keyframe_dist_m, keyframe_angle_deg must be > 0 and voxel_m >= 0")
        if not 0 < min_trim_m <= max_trim_m <= retry_trim_m or static_tol_m <= 0 or history < 1:
            raise ValueError("need 0 < min_trim_m <= max_trim_m <= retry_trim_m, "
                             "static_tol_m > 0 and history >= 1")
        self.method = method
        self.keyframe_dist_m = keyframe_dist_m
        self.keyframe_angle_rad = np.radians(keyframe_angle_deg)
        self.voxel_m, self.max_range_m, self.min_range_m = voxel_m, max_range_m, min_range_m
        self.min_points, self.min_inlier_fraction = min_points, min_inlier_fraction
        self.max_dt_s, self.default_dt_s = max_dt_s, default_dt_s
        self.icp_kw, self.sog_kw = dict(icp_kw or {}), dict(sog_kw or {})
        self.min_trim_m, self.max_trim_m, self.retry_trim_m = min_trim_m, max_trim_m, retry_trim_m
        self.deviation_range_m = deviation_range_m
        self._dev2, self._n_dev = 0.0, 0    # Σ and count of squared prediction deviations
        self.pose = np.zeros(3)            # the last scan's pose, odometry frame
        self.velocity = np.zeros(3)        # body-frame twist (vx, vy, ω) per second
        self.keyframe: Reference | None = None
        self.keyframe_pose = np.zeros(3)
        self.last_match: Match | None = None
        self.last_t: float | None = None
        self.n_keyframes = 0
        self.static_filter, self.static_tol_m = static_filter, static_tol_m
        self.static_motion_m = static_motion_m
        self._recent: deque = deque(maxlen=history)  # (pose, KD-tree of the laser-frame points)
        self.n_static = 0                  # echoes of the last scan left out: moving with the laser

    def _dt(self, t: float) -> float:
        if self.last_t is None or not np.isfinite(t):
            return self.default_dt_s
        dt = t - self.last_t
        if not (0 < dt <= self.max_dt_s):  # time going backwards or a gap: the nominal period
            return self.default_dt_s
        return dt

    def trim_m(self) -> float:
        """The adaptive first ICP trim: 3 × the RMS deviation of matches from predictions."""
        if self._n_dev < 5:
            return self.max_trim_m
        rms = np.sqrt(self._dev2 / self._n_dev)
        return float(np.clip(3 * rms, self.min_trim_m, self.max_trim_m))

    def _match(self, pts: np.ndarray, guess: np.ndarray) -> Match:
        trim = self.trim_m()
        if self.method == "both":
            trim = max(trim, 0.2)  # after SoG's coarse level
        m = match(self.keyframe, pts, guess, self.method, {"max_corr_m": trim, **self.icp_kw},
                  self.sog_kw)
        if (not m.ok or m.inlier_fraction < self.min_inlier_fraction) and self.method != "sog":
            wide = match(self.keyframe, pts, guess, self.method,
                         {"max_corr_m": self.retry_trim_m, **self.icp_kw}, self.sog_kw)
            if wide.ok and (not m.ok or wide.inlier_fraction > m.inlier_fraction):
                m = wide
        if m.ok:
            d = between(guess, m.pose)
            self._dev2 += np.hypot(d[0], d[1]) ** 2 + (self.deviation_range_m * d[2]) ** 2
            self._n_dev += 1
        return m

    def _moving_with_laser(self, pts: np.ndarray, predicted: np.ndarray) -> np.ndarray:
        """Mask of the points an earlier scan saw at the same laser-frame place though the motion
        since then (≥ ``static_motion_m``) should have moved them (the ground when pitched)."""
        motion, tree = self._scan_back(predicted)
        if tree is None:
            return np.zeros(len(pts), bool)
        shift = np.hypot(*(transform(motion, pts) - pts).T)
        d, _ = tree.query(pts, k=1, distance_upper_bound=self.static_tol_m)
        return np.isfinite(d) & (shift > 3 * self.static_tol_m)

    def _scan_back(self, pose: np.ndarray):
        """The latest earlier scan at least ``static_motion_m`` away from ``pose`` (the turn
        counted at ``deviation_range_m``): the motion from it to pose, and its KD-tree."""
        for old, tree in reversed(self._recent):
            motion = between(old, pose)
            far = np.hypot(motion[0], motion[1]) + self.deviation_range_m * abs(motion[2])
            if far >= self.static_motion_m:
                return motion, tree
        return None, None

    def _set_keyframe(self, pts: np.ndarray, pose: np.ndarray) -> None:
        self.keyframe = Reference(pts)
        self.keyframe_pose = pose.copy()
        self.n_keyframes += 1

    def step(self, scan, gyro_yaw_rate: float | None = None,
             points: np.ndarray | None = None) -> np.ndarray:
        """One scan → its laser pose (x, y, θ) in the odometry frame; ``last_match`` its quality."""
        dt = self._dt(float(scan.t))
        if self.last_t is None or (np.isfinite(scan.t) and scan.t > self.last_t):
            self.last_t = float(scan.t)
        if points is None:  # (the caller may give the scan's points: levelled, without the ground)
            points = scan_points(scan, self.max_range_m, self.min_range_m)
        raw = voxel_downsample(points, self.voxel_m)
        twist = self.velocity * dt
        if gyro_yaw_rate is not None and np.isfinite(gyro_yaw_rate):
            twist[2] = gyro_yaw_rate * dt
        predicted = compose(self.pose, twist)
        pts = raw
        if self.static_filter and len(raw):
            moving = self._moving_with_laser(raw, predicted)
            self.n_static = int(moving.sum())
            pts = raw[~moving]
        pose = self._track(pts, predicted, dt)
        if len(raw) >= self.min_points:
            self._recent.append((pose.copy(), cKDTree(raw)))
        return pose

    def _track(self, pts: np.ndarray, predicted: np.ndarray, dt: float) -> np.ndarray:
        if self.keyframe is None or len(self.keyframe) < self.min_points:
            ok = len(pts) >= self.min_points
            if ok:
                self._set_keyframe(pts, predicted)
            self.pose = predicted
            self.last_match = Match(pose=np.zeros(3), cov=np.zeros((3, 3)) if ok else np.eye(3),
                                    ok=ok, n_inliers=len(pts), inlier_fraction=1.0 if ok else 0.0,
                                    method=self.method)
            return self.pose.copy()
        if len(pts) < self.min_points:
            self.last_match = _failed(between(self.keyframe_pose, predicted), self.method)
            self.pose = predicted
            return self.pose.copy()
        guess = between(self.keyframe_pose, predicted)
        m = self._match(pts, guess)
        self.last_match = m
        if m.ok:
            pose = compose(self.keyframe_pose, m.pose)
            self.velocity = between(self.pose, pose) / dt
        else:
            pose = predicted
        self.pose = pose
        moved = np.hypot(*m.pose[:2]) if m.ok else np.inf
        if (moved > self.keyframe_dist_m or abs(m.pose[2]) > self.keyframe_angle_rad
                or m.inlier_fraction < self.min_inlier_fraction):
            self._set_keyframe(self._confirmed(pts, m) if m.ok else pts, pose)
        return self.pose.copy()

    def _confirmed(self, pts: np.ndarray, m: Match) -> np.ndarray:
        """The points a new keyframe keeps: those the old keyframe explains (within the trim)
        or an earlier scan saw at the same place in the world — not a sudden ground line."""
        d, _ = self.keyframe.tree.query(transform(m.pose, pts), k=1,
                                        distance_upper_bound=self.max_trim_m)
        keep = np.isfinite(d)
        motion, tree = self._scan_back(compose(self.keyframe_pose, m.pose))
        if tree is not None:
            d, _ = tree.query(transform(motion, pts), k=1, distance_upper_bound=self.max_trim_m / 2)
            keep |= np.isfinite(d)
        return pts[keep] if keep.sum() >= self.min_points else pts
