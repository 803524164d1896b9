"""De-skew: every point of a sweep moved to the sensor's frame at the sweep's stamp, from its own
time and the sensor's motion during the revolution (constant velocity from the previous step, the
gyro's rotation where there is an IMU)."""
from __future__ import annotations

import numpy as np

from .poses import relative, rotate_points


def deskew(xyz: np.ndarray, time: np.ndarray, period: float, rotvec: np.ndarray, translation: np.ndarray,
           rotvecs: np.ndarray | None = None) -> np.ndarray:
    """Points (sensor frame at their own time) → the sensor frame at time 0 of the sweep.

    ``rotvec``, ``translation``: the sensor's motion over ``period`` seconds (from the previous
    step), scaled by each point's fraction of it (constant velocity); ``rotvecs`` (N, 3): the
    rotation of each point's time measured by the gyro, used instead of the constant rate.
    """
    a = (time / period)[:, None] if period > 0 else np.zeros((len(time), 1))
    rv = a * rotvec if rotvecs is None else rotvecs
    return rotate_points(rv, xyz) + a * translation


def deskew_between(xyz: np.ndarray, time: np.ndarray, period: float, delta: np.ndarray,
                   pose: np.ndarray | None = None) -> np.ndarray:
    """The same with a known motion ``delta`` (4×4, frame at 0 → frame at ``period``): the map's
    final de-skew, once both poses around the sweep are known; with ``pose`` (4×4) the result is
    carried on into that pose's frame.

    The rotation axis is the same for every point (constant velocity), so Rodrigues' formula
    needs one (N, 3) × (3, 7) product for p, n × p and n · p (the pose's rotation folded in) and a
    sine and cosine per point."""
    from scipy.spatial.transform import Rotation

    R, T = (np.eye(3), np.zeros(3)) if pose is None else (pose[:3, :3], pose[:3, 3])
    rotvec = Rotation.from_matrix(delta[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(rotvec))
    n = rotvec / theta if theta > 1e-12 else np.zeros(3)
    cross = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    M = np.hstack([R.T, (R @ cross).T, n[:, None]])  # columns: R p | R (n × p) | n · p
    q = xyz @ M
    a = time / period if period > 0 else np.zeros(len(time))
    phi = a * theta
    c, s = np.cos(phi), np.sin(phi)
    out = q[:, :3] * c[:, None]
    out += q[:, 3:6] * s[:, None]
    out += np.outer(q[:, 6] * (1 - c), R @ n)
    out += np.outer(a, R @ delta[:3, 3])
    out += T
    return out


def deskewed_sweep(sweep, k: int, times: np.ndarray, poses: np.ndarray, deskewed: bool,
                   keep: np.ndarray | None = None, into: np.ndarray | None = None) -> np.ndarray:
    """Sweep ``k``'s points (``keep`` of them), float64, in the sensor frame at its stamp (or
    carried by the 4×4 ``into``, e.g. its pose: the map frame): de-skewed with the motion from
    its pose to the next (the last sweep: from the previous one) when it has per-point times
    and ``deskewed``; the map's and the loop closure's submaps' step."""
    pts = sweep.xyz if keep is None else sweep.xyz[keep]
    pts = pts.astype(np.float64)
    if sweep.time is None or not deskewed:
        return pts if into is None else pts @ into[:3, :3].T + into[:3, 3]
    j = min(k + 1, len(poses) - 1)
    i = j - 1
    t = (sweep.time if keep is None else sweep.time[keep]).astype(np.float64)
    return deskew_between(pts, t, times[j] - times[i], relative(poses[i], poses[j]), into)
