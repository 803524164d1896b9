"""Rigid motions for the odometry: rotation vectors (Rodrigues, vectorised over points), the
motion between two poses, interpolation of a pose inside a sweep, TUM trajectory files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation



def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors → (N, 3, 3) matrices (exact, vectorised)."""
    rotvec = np.atleast_2d(rotvec)
    th = np.linalg.norm(rotvec, axis=1)
    small = th < 1e-12
    k = rotvec / np.where(small, 1.0, th)[:, None]
    K = np.zeros((len(rotvec), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1 - np.cos(th))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def rotate_points(rotvec: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Rotate each point by its own rotation vector (Rodrigues' formula, no (N, 3, 3) temporaries)."""
    th = np.linalg.norm(rotvec, axis=1)
    safe = np.where(th < 1e-12, 1.0, th)
    k = rotvec / safe[:, None]
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    kxp = np.cross(k, pts)
    kdp = np.einsum("ij,ij->i", k, pts)[:, None]
    return pts * c + kxp * s + k * kdp * (1 - c)


def relative(T0: np.ndarray, T1: np.ndarray) -> np.ndarray:
    """The motion from pose T0 to pose T1, in T0's frame: T0⁻¹ T1."""
    return np.linalg.inv(T0) @ T1


def motion_vectors(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 4×4 motion as (rotation vector, translation)."""
    return Rotation.from_matrix(delta[:3, :3]).as_rotvec(), delta[:3, 3].copy()


def tum_rows(times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w (the TUM order)
    return np.column_stack([times, poses[:, :3, 3], q])


def write_tum(path: str | Path, times: np.ndarray, poses: np.ndarray) -> None:
    """TUM trajectory of (N, 4, 4) poses (:mod:`stemmap.io.tum`, atomic)."""
    from ..io.tum import write_tum as write_rows

    rows = tum_rows(times, poses)
    write_rows(path, rows[:, 0], rows[:, 1:4], rows[:, 4:8])


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(times, (N, 4, 4) poses) from a TUM file (:mod:`stemmap.io.tum`)."""
    from ..io.tum import read_tum_rows

    rows = read_tum_rows(path)
    poses = np.repeat(np.eye(4)[None], len(rows), axis=0)
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses


def interpolate(times: np.ndarray, poses: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses at times ``t`` (clamped to the trajectory): linear in position, slerp in rotation."""
    from scipy.spatial.transform import Slerp

    t = np.clip(t, times[0], times[-1])
    out = np.repeat(np.eye(4)[None], len(t), axis=0)
    out[:, :3, :3] = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))(t).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(t, times, poses[:, k, 3])
    return out


def ate_rmse(times: np.ndarray, poses: np.ndarray, ref_times: np.ndarray, ref_poses: np.ndarray,
             align: str = "first") -> float:
    """Absolute trajectory error (RMSE of positions, m) against a reference interpolated at
    ``times``; ``align="first"`` puts both first poses together, ``"se3"`` fits the best rigid motion."""
    from ..geometry.rigid import kabsch

    ref = interpolate(ref_times, ref_poses, times)
    if align == "se3":
        T = kabsch(poses[:, :3, 3], ref[:, :3, 3])
    else:
        T = ref[0] @ np.linalg.inv(poses[0])
    p = poses[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(np.mean(np.sum((p - ref[:, :3, 3]) ** 2, axis=1))))
