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


def deskew_between(xyz: np.ndarray, time: np.ndarray, period: float, delta: np.ndarray) -> np.ndarray:
    """The same with a known motion ``delta`` (4×4, frame at 0 → frame at ``period``): the map's
    final de-skew, once both poses around the sweep are known."""
    from scipy.spatial.transform import Rotation

    return deskew(xyz, time, period, Rotation.from_matrix(delta[:3, :3]).as_rotvec(), delta[:3, 3])


def deskewed_sweep(sweep, k: int, times: np.ndarray, poses: np.ndarray, deskewed: bool,
                   keep: np.ndarray | None = None) -> np.ndarray:
    """Sweep ``k``'s points (``keep`` of them), float64, in the sensor frame at its stamp:
    de-skewed with the motion from its pose to the next (the last sweep: from the previous one)
    when it has per-point times and ``deskewed``; the map's and the loop closure's submaps' step."""
    pts = sweep.xyz if keep is None else sweep.xyz[keep]
    pts = pts.astype(np.float64)
    if sweep.time is None or not deskewed:
        return pts
    j = min(k + 1, len(poses) - 1)
    i = j - 1
    t = (sweep.time if keep is None else sweep.time[keep]).astype(np.float64)
    return deskew_between(pts, t, times[j] - times[i], relative(poses[i], poses[j]))
