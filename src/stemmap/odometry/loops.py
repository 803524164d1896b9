"""Loop closure of the odometry: stems as landmarks and a pose graph.

1. Submaps: the walk is cut every ``loop_submap_m`` walked; the sweeps of a submap (de-skewed)
   are merged with the odometry's poses into the levelled frame of its anchor (the sweep half-way:
   its position and heading, z up); a grid of cell minima gives the heights above ground and
   :func:`~stemmap.stems.station_map.station_map` the stem centres at breast height. Only the
   submaps of loop candidates are built.
2. Loop candidates: submaps walked far apart (not neighbours along the walk) that the odometry
   puts within ``loop_search_m``. Their stem maps are matched by constellations
   (:func:`~stemmap.register.constellation.match_constellations`); a match is kept with at least
   ``loop_min_pairs`` paired stems and when it agrees with the odometry within the drift the
   odometry can have (``loop_max_drift`` of the distance walked between). The height offset
   comes from the two ground grids; a point-to-plane ICP of the two clouds (x, y, z, heading)
   then refines the match, its normal matrix gives the constraint's weights.
3. Pose graph (4 degrees of freedom: x, y, z, heading; roll and pitch are gravity's): the anchors
   are the nodes, the odometry's relative motions between consecutive anchors and the loop
   matches the edges; robust (soft L1) sparse least squares with the first anchor fixed, solved
   again without the loop edges it rejects.
4. Every sweep's pose is moved by the corrections of its two anchors, blended by the distance
   walked (heading and position); the poses before the first anchor stay where they are.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

from ..config import Config, OdometryConfig
from ..errors import RegistrationError
from ..register.constellation import match_constellations
from ..stems.detect import voxel_downsample
from ..stems.station_map import StemMap, station_map

RANGE_M = 12.0  # returns farther from the sensor are left out of the submaps (few hit a trunk), m
GROUND_CELL_M = 1.0  # cell of the ground minima grid, m
BAND_M = (0.3, 3.5)  # heights above ground kept in a submap for the stem map, m
MAX_SWEEPS = 16  # sweeps merged per submap at most (evenly chosen: standing still adds nothing)
CANDIDATES = 2  # loop candidates per submap: the nearest earlier submaps
SEQ_SIGMA_M = (0.005, 0.01)  # odometry edge: σ of x, y, z = a + b · distance walked, m
SEQ_SIGMA_YAW = (np.radians(0.05), np.radians(0.1))  # odometry edge: σ of the heading = a + b · distance
ROBUST_SCALE = 3.0  # soft-L1 scale of the whitened residuals (σ units)
ICP_POINTS = 4000  # points of the moving submap used by the ICP
ICP_INFLATION = 100.0  # the ICP's covariance × this (neighbouring returns are not independent)
ICP_FLOOR = np.array([0.005, 0.005, 0.005, np.radians(0.02)])  # smallest σ of a loop edge (x, y, z m; heading rad)


@dataclass
class Ground:
    """Cell minima of a submap (3×3 minimum filtered): z of the ground at x, y."""
    origin: np.ndarray  # (2,) lower corner
    cell: float
    z: np.ndarray  # (nx, ny), NaN where no return

    def z_at(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((xy - self.origin) / self.cell).astype(np.int64)
        nx, ny = self.z.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        out = np.full(len(xy), np.nan)
        out[ok] = self.z[ij[ok, 0], ij[ok, 1]]
        return out

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (M, 2) and heights (M,) of the cells with ground."""
        i, j = np.nonzero(np.isfinite(self.z))
        return self.origin + (np.column_stack([i, j]) + 0.5) * self.cell, self.z[i, j]


@dataclass
class Submap:
    anchor: int  # sweep index of the anchor
    sweeps: np.ndarray  # sweep indices merged
    frame: np.ndarray  # (4,) x, y, z, heading of the anchor's levelled frame in the MAP frame
    walked: float  # distance walked to the anchor, m
    stems: StemMap | None = None
    ground: Ground | None = None
    cloud: np.ndarray | None = None  # (M, 3) the returns thinned to one per voxel, for the ICP
    _surface: tuple | None = None  # (KD-tree, normals, planarity) of the cloud, on first use

    def surface(self) -> tuple:
        if self._surface is None:
            tree = cKDTree(self.cloud)
            self._surface = (tree, *normals(self.cloud, tree))
        return self._surface


def headings(poses: np.ndarray) -> np.ndarray:
    """Heading of every pose: the sensor's x axis projected on the horizontal plane, rad."""
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def frames(poses: np.ndarray) -> np.ndarray:
    """(N, 4) levelled frames x, y, z, heading of the poses."""
    return np.column_stack([poses[:, :3, 3], headings(poses)])


def rot2(th: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def relative4(fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
    """Frame j in frame i (rows of x, y, z, heading): R(-θi)(pj − pi), zj − zi, θj − θi."""
    fi, fj = np.atleast_2d(fi), np.atleast_2d(fj)
    d = fj[:, :2] - fi[:, :2]
    c, s = np.cos(fi[:, 3]), np.sin(fi[:, 3])
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                            fj[:, 2] - fi[:, 2], wrap(fj[:, 3] - fi[:, 3])])


def walked_distance(poses: np.ndarray, window: int = 5) -> np.ndarray:
    """(N,) cumulative distance walked along the poses (their positions averaged over ``window``
    poses first: the sweep-to-sweep jitter of the odometry is not distance walked), m."""
    p = poses[:, :3, 3]
    if len(p) > window:
        k = np.ones(window) / window
        pad = np.pad(p, ((window // 2, window - 1 - window // 2), (0, 0)), mode="edge")
        p = np.column_stack([np.convolve(pad[:, i], k, "valid") for i in range(3)])
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


def cut_submaps(walked: np.ndarray, length: float) -> list[np.ndarray]:
    """Sweep indices of each submap: consecutive runs of ``length`` walked (the last one kept
    when at least half as long)."""
    k = np.floor(walked / length).astype(np.int64)
    bounds = np.flatnonzero(np.diff(k)) + 1
    parts = np.split(np.arange(len(walked)), bounds)
    if len(parts) > 1 and np.ptp(walked[parts[-1]]) < length / 2:
        parts[-2] = np.concatenate([parts[-2], parts.pop()])
    return parts


def ground_grid(xyz: np.ndarray, cell: float = GROUND_CELL_M) -> Ground:
    """Lowest return of every cell, then the lowest of its 3×3 neighbourhood (a cell under a
    trunk or shrub whose own lowest return is not the ground)."""
    lo = np.floor(xyz[:, :2].min(0) / cell) * cell
    ij = np.floor((xyz[:, :2] - lo) / cell).astype(np.int64)
    shape = tuple(ij.max(0) + 1)
    z = np.full(shape, np.inf)
    np.minimum.at(z, (ij[:, 0], ij[:, 1]), xyz[:, 2])
    z = ndimage.minimum_filter(z, size=3, mode="constant", cval=np.inf)
    z[~np.isfinite(z)] = np.nan
    return Ground(lo, cell, z)


def submap_points(tracked, idx: np.ndarray, frame: np.ndarray, max_sweeps: int = MAX_SWEEPS) -> np.ndarray:
    """The returns within ``RANGE_M`` of the sensor of (at most ``max_sweeps`` of) the sweeps
    ``idx``, de-skewed with the motion to the next pose, in the levelled frame ``frame``."""
    from .deskew import deskewed_sweep

    if len(idx) > max_sweeps:
        idx = idx[np.unique(np.round(np.linspace(0, len(idx) - 1, max_sweeps)).astype(int))]
    c, s = np.cos(frame[3]), np.sin(frame[3])
    Rf = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])  # MAP → frame
    poses, stamps = tracked.poses, tracked.stamps
    parts = []
    for k in idx:
        sw = tracked.sweeps[k]
        near = np.einsum("ij,ij->i", sw.xyz, sw.xyz) <= RANGE_M ** 2
        p = deskewed_sweep(sw, k, stamps, poses, tracked.deskewed, near)
        P = poses[k]
        parts.append(p @ (Rf @ P[:3, :3]).T + Rf @ (P[:3, 3] - frame[:3]))
    return np.vstack(parts) if parts else np.zeros((0, 3))


def plan_submaps(poses: np.ndarray, walked: np.ndarray, length: float) -> list[Submap]:
    """Step 1a: the submaps' sweeps, anchors (the sweep at the median distance walked) and frames."""
    out = []
    F = frames(poses)
    for idx in cut_submaps(walked, length):
        anchor = int(idx[np.argmin(np.abs(walked[idx] - np.median(walked[idx])))])
        out.append(Submap(anchor, idx, F[anchor], float(walked[anchor])))
    return out


def fill_submap(sub: Submap, tracked, stem_cfg: Config, voxel: float) -> Submap:
    """Step 1b: the submap's points, ground grid, stem map and thinned cloud."""
    if sub.stems is not None:
        return sub
    xyz = submap_points(tracked, sub.sweeps, sub.frame)
    if len(xyz) < 100:
        sub.stems, sub.ground, sub.cloud = StemMap.empty(), None, np.zeros((0, 3))
        return sub
    sub.ground = ground_grid(xyz)
    hag = xyz[:, 2] - sub.ground.z_at(xyz[:, :2])
    keep = np.isfinite(hag) & (hag >= BAND_M[0]) & (hag <= BAND_M[1])
    sub.stems = station_map(xyz[keep], hag[keep], stem_cfg)
    sub.cloud = voxel_downsample(xyz, voxel)[0]
    return sub


def normals(P: np.ndarray, tree: cKDTree, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (smallest principal axis of the k nearest points) and their planarity
    (1 − smallest / middle eigenvalue)."""
    _, nb = tree.query(P, k=min(k, len(P)))
    Q = P[nb] - P[nb].mean(1, keepdims=True)
    C = np.einsum("nki,nkj->nij", Q, Q)
    w, v = np.linalg.eigh(C)
    return v[:, :, 0], 1 - w[:, 0] / np.maximum(w[:, 1], 1e-12)


def icp4(ref: Submap, cur: np.ndarray, x0: np.ndarray, max_dist: float, iterations: int = 12,
         max_points: int = ICP_POINTS) -> tuple[np.ndarray, float, float, np.ndarray] | None:
    """Point-to-plane ICP of the points ``cur`` onto the submap ``ref`` over x, y, z and heading
    (roll and pitch are gravity's), from ``x0`` = (x, y, z, heading) of cur's frame in ref's.
    Returns the motion, the RMS plane distance and the inlier fraction at the end and the (4, 4)
    normal matrix, or None."""
    if len(ref.cloud) < 50 or len(cur) < 50:
        return None
    if len(cur) > max_points:
        cur = cur[np.linspace(0, len(cur) - 1, max_points).astype(int)]
    tree, nrm, planar = ref.surface()
    ref = ref.cloud
    x = x0.astype(float).copy()
    H = np.eye(4)
    for it in range(iterations):
        R = rot2(x[3])
        q = np.column_stack([cur[:, :2] @ R.T + x[:2], cur[:, 2] + x[2]])
        d_max = max_dist if it < iterations // 2 else max_dist / 2
        d, j = tree.query(q, distance_upper_bound=d_max)
        ok = np.isfinite(d)
        ok[ok] &= planar[j[ok]] > 0.5
        if ok.sum() < 50:
            return None
        n, p, qq = nrm[j[ok]], ref[j[ok]], q[ok]
        r = np.einsum("ij,ij->i", n, qq - p)
        lever = x[:2]  # rotation about cur's origin, moved by x: d(q)/dθ = (−(qy−ty), qx−tx, 0)
        dq = np.column_stack([-(qq[:, 1] - lever[1]), qq[:, 0] - lever[0]])
        J = np.column_stack([n, n[:, 0] * dq[:, 0] + n[:, 1] * dq[:, 1]])
        s = max(1.4826 * np.median(np.abs(r)), 0.005)
        w = 1.0 / (1.0 + (r / (2 * s)) ** 2)  # Cauchy weights
        H = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        try:
            dx = -np.linalg.solve(H + 1e-9 * np.eye(4), g)
        except np.linalg.LinAlgError:
            return None
        x += dx
        if np.all(np.abs(dx[:3]) < 1e-4) and abs(dx[3]) < 1e-5 and it >= iterations // 2:
            break
    rms = float(np.sqrt(np.mean(r ** 2)))
    return x, rms, float(ok.mean()), H


def height_offset(a: Submap, b: Submap, T: np.ndarray) -> float | None:
    """z of b's frame in a's frame: the median difference of the two ground grids where they
    overlap (b's cells moved by the planar match T)."""
    xy, zb = b.ground.cells()
    za = a.ground.z_at(xy @ T[:2, :2].T + T[:2, 2])
    ok = np.isfinite(za)
    if ok.sum() < 10:
        return None
    return float(np.median(za[ok] - zb[ok]))


@dataclass
class LoopEdge:
    i: int
    j: int
    meas: np.ndarray  # (4,) frame j in frame i: x, y, z, heading
    sigma: np.ndarray  # (4,)
    n_pairs: int  # stems paired by the constellation match
    rmse: float  # RMS plane distance of the ICP at the end, m


def match_submaps(a: Submap, b: Submap, ia: int, ib: int, cfg: OdometryConfig, reg_cfg,
                  voxel: float) -> LoopEdge | None:
    """Step 2: the constellation match of two submaps, checked against the odometry, refined by
    a point-to-plane ICP of their clouds."""
    if len(a.stems) < cfg.loop_min_pairs or len(b.stems) < cfg.loop_min_pairs or a.ground is None:
        return None
    try:
        m = match_constellations(a.stems, b.stems, reg_cfg)
    except (RegistrationError, ValueError, np.linalg.LinAlgError):
        return None
    if m.n_pairs < cfg.loop_min_pairs:
        return None
    T = m.T
    dz = height_offset(a, b, T)
    if dz is None:
        return None
    meas = np.array([T[0, 2], T[1, 2], dz, np.arctan2(T[1, 0], T[0, 0])])
    prior = relative4(a.frame, b.frame)[0]
    allowed = cfg.loop_max_drift * (abs(b.walked - a.walked) + cfg.loop_submap_m)
    d = meas - prior
    d[3] = wrap(d[3])
    too_far = np.hypot(d[0], d[1]) > allowed or abs(d[2]) > allowed
    if too_far or abs(d[3]) > allowed / max(cfg.loop_search_m, 1.0):  # heading: the drift at the search radius
        return None
    fit = icp4(a, b.cloud, meas, max_dist=max(4 * voxel, 2 * reg_cfg.pair_tolerance_m))
    if fit is None:
        return None
    x, rms, inliers, H = fit
    step = x - meas
    if np.hypot(step[0], step[1]) > 2 * reg_cfg.pair_tolerance_m or inliers < 0.3:
        return None
    x[3] = wrap(x[3])
    # σ from the normal matrix, inflated for the correlation of neighbouring returns, floored
    cov = np.linalg.inv(H + 1e-9 * np.eye(4)) * rms ** 2 * ICP_INFLATION
    sigma = np.maximum(np.sqrt(np.diag(cov)), ICP_FLOOR)
    return LoopEdge(ia, ib, x, sigma, m.n_pairs, rms)


def loop_candidates(subs: list[Submap], cfg: OdometryConfig) -> list[tuple[int, int]]:
    """Submap pairs walked far apart (more than twice the search radius and a few submaps)
    that the odometry puts within ``loop_search_m``; for each later submap its ``CANDIDATES`` nearest."""
    if len(subs) < 3:
        return []
    F = np.array([s.frame for s in subs])
    w = np.array([s.walked for s in subs])
    D = np.hypot(F[:, None, 0] - F[None, :, 0], F[:, None, 1] - F[None, :, 1])
    apart = (w[None, :] - w[:, None]) >= 2 * cfg.loop_search_m + 2 * cfg.loop_submap_m  # [i, j]: j after i
    cand = apart & (D <= cfg.loop_search_m)
    out = []
    for j in range(len(subs)):
        i = np.flatnonzero(cand[:, j])
        for k in i[np.argsort(D[i, j])][:CANDIDATES]:
            out.append((int(k), j))
    return out


def solve_graph(F0: np.ndarray, seq_w: np.ndarray, loops: list[LoopEdge]) -> tuple[np.ndarray, np.ndarray]:
    """Step 3: the 4-DOF pose graph; returns the new frames and each loop edge's whitened
    residual norm after the solve. Node 0 is fixed."""
    n = len(F0)
    ii = np.concatenate([np.arange(n - 1), [e.i for e in loops]]).astype(int)
    jj = np.concatenate([np.arange(1, n), [e.j for e in loops]]).astype(int)
    seq_meas = relative4(F0[:-1], F0[1:])
    d = np.diff(seq_w)
    s_t = SEQ_SIGMA_M[0] + SEQ_SIGMA_M[1] * d
    s_r = SEQ_SIGMA_YAW[0] + SEQ_SIGMA_YAW[1] * d
    meas = np.vstack([seq_meas] + [e.meas[None] for e in loops])
    sigma = np.vstack([np.column_stack([s_t, s_t, s_t, s_r])] + [e.sigma[None] for e in loops])

    def residuals(x):
        F = np.vstack([F0[:1], x.reshape(-1, 4)])
        r = relative4(F[ii], F[jj]) - meas
        r[:, 3] = wrap(r[:, 3])
        return (r / sigma).ravel()

    m = len(ii)
    rows, cols = [], []
    for nodes in (ii, jj):  # every residual of an edge depends on the 4 unknowns of both its nodes
        e = np.flatnonzero(nodes > 0)
        r = (4 * e[:, None, None] + np.arange(4)[None, :, None]).repeat(4, 2)
        c = (4 * (nodes[e] - 1))[:, None, None] + np.arange(4)[None, None, :].repeat(4, 1)
        rows.append(r.ravel())
        cols.append(c.ravel())
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    sp = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(4 * m, 4 * (n - 1))).tocsr()
    sp.data[:] = 1
    sol = least_squares(residuals, F0[1:].ravel(), jac_sparsity=sp, loss="soft_l1",
                        f_scale=ROBUST_SCALE, method="trf", x_scale="jac", max_nfev=200)
    F = np.vstack([F0[:1], sol.x.reshape(-1, 4)])
    r = (residuals(sol.x)).reshape(m, 4)[n - 1:]
    return F, np.linalg.norm(r, axis=1)


def distribute(poses: np.ndarray, walked: np.ndarray, anchors: np.ndarray, F0: np.ndarray,
               F1: np.ndarray) -> np.ndarray:
    """Step 4: every pose moved by the corrections of its two anchors (frame F0 → F1), blended
    by the distance walked; before the first anchor its correction, after the last the last's."""
    dth = wrap(F1[:, 3] - F0[:, 3])
    wa = walked[anchors]
    k = np.clip(np.searchsorted(wa, walked, side="right") - 1, 0, len(anchors) - 1)
    k1 = np.minimum(k + 1, len(anchors) - 1)
    span = wa[k1] - wa[k]
    w = np.where(span > 0, np.clip((walked - wa[k]) / np.where(span > 0, span, 1.0), 0.0, 1.0), 0.0)
    p = poses[:, :3, 3]

    def moved(a):  # the pose positions under anchor a's correction
        R = rot2(dth[a])
        q = p[:, :2] - F0[a, :2]
        xy = np.einsum("nij,nj->ni", R, q) + F1[a, :2]
        return np.column_stack([xy, p[:, 2] - F0[a, 2] + F1[a, 2]])

    pos = (1 - w)[:, None] * moved(k) + w[:, None] * moved(k1)
    th = (1 - w) * dth[k] + w * dth[k1]
    out = poses.copy()
    Rz = np.zeros((len(poses), 3, 3))
    Rz[:, :2, :2] = rot2(th)
    Rz[:, 2, 2] = 1.0
    out[:, :3, :3] = Rz @ poses[:, :3, :3]
    out[:, :3, 3] = pos
    return out


def close_loops(tracked, cfg: OdometryConfig, warn: Callable[[str], None]) -> tuple[np.ndarray, int]:
    """The odometry's poses (levelled, MAP frame) with the loops closed, and the number of loop
    constraints accepted; the poses unchanged and 0 when no loop is found."""
    poses = tracked.poses
    try:
        return _close_loops(tracked, cfg, warn)
    except Exception as exc:  # a failed loop closure must not lose the odometry: warn, keep the poses
        warn(f"loop closure skipped ({type(exc).__name__}: {exc}); the odometry's poses are kept")
        return poses, 0


def _close_loops(tracked, cfg: OdometryConfig, warn: Callable[[str], None]) -> tuple[np.ndarray, int]:
    poses = tracked.poses
    if len(poses) < 3:
        return poses, 0
    walked = walked_distance(poses)
    subs = plan_submaps(poses, walked, cfg.loop_submap_m)
    pairs = loop_candidates(subs, cfg)
    if not pairs:
        return poses, 0
    stem_cfg = Config()
    voxel = max(tracked.voxel / 2, 0.05)
    for k in sorted({k for p in pairs for k in p}):
        fill_submap(subs[k], tracked, stem_cfg, voxel)
    loops = [e for i, j in pairs
             if (e := match_submaps(subs[i], subs[j], i, j, cfg, stem_cfg.registration, voxel))]
    if not loops:
        warn(f"loop closure: {len(pairs)} candidate submap pairs, no stem match; poses unchanged")
        return poses, 0
    F0 = np.array([s.frame for s in subs])
    sw = np.array([s.walked for s in subs])
    F1, res = solve_graph(F0, sw, loops)
    inliers = res <= ROBUST_SCALE * 2
    if not inliers.all():  # solve again without the loop edges the graph disagrees with
        loops = [e for e, ok in zip(loops, inliers) if ok]
        if not loops:
            return poses, 0
        F1, res = solve_graph(F0, sw, loops)
    anchors = np.array([s.anchor for s in subs])
    return distribute(poses, walked, anchors, F0, F1), len(loops)
