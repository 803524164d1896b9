"""Rigid transforms: SE(2)/SE(3) matrices, Kabsch/Umeyama fits, yaw/roll/pitch."""
from __future__ import annotations

import numpy as np


def se2(theta: float, tx: float, ty: float) -> np.ndarray:
    """3x3 homogeneous matrix of a rotation by theta (radians) and translation (tx, ty)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, tx], [s, c, ty], [0, 0, 1.0]])


def se3_from_se2(T2: np.ndarray, tz: float = 0.0) -> np.ndarray:
    """Lift a planar transform (yaw + x, y) and a z shift to a 4x4 matrix."""
    T = np.eye(4)
    T[:2, :2] = T2[:2, :2]
    T[:2, 3] = T2[:2, 2]
    T[2, 3] = tz
    return T


def yaw_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def roll_pitch_deg(T: np.ndarray) -> tuple[float, float]:
    """Roll (about x) and pitch (about y) of R = Rz·Ry·Rx, in degrees."""
    R = T[:3, :3]
    pitch = np.degrees(np.arcsin(-np.clip(R[2, 0], -1, 1)))
    roll = np.degrees(np.arctan2(R[2, 1], R[2, 2]))
    return float(roll), float(pitch)


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform (no scale) mapping src onto dst, any dimension d.

    Returns a (d+1)x(d+1) homogeneous matrix (Kabsch / Umeyama without scale).
    """
    d = src.shape[1]
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    H = (src - ms).T @ ((dst - md) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(d)
    D[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    T = np.eye(d + 1)
    T[:d, :d] = R
    T[:d, d] = md - R @ ms
    return T


def apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a homogeneous transform to (N, d) points."""
    d = pts.shape[1]
    return pts @ T[:d, :d].T + T[:d, d]


# ---------------------------------------------------------------- SE(2) poses as (x, y, θ)
def wrap(a):
    """Angle(s) to (−π, π]."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def compose(a, b) -> np.ndarray:
    """SE(2) poses (x, y, θ): a ⊕ b, the pose b (given in a's frame) in a's parent frame."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])


def between(a, b) -> np.ndarray:
    """SE(2): a⁻¹ ⊕ b, the pose b in a's frame."""
    c, s = np.cos(a[2]), np.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2])])


def to_world(pose, xy: np.ndarray) -> np.ndarray:
    """Points (n, 2) in the frame of the SE(2) ``pose`` → its parent frame: R(θ)·p + (x, y)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.column_stack([pose[0] + c * xy[:, 0] - s * xy[:, 1], pose[1] + s * xy[:, 0] + c * xy[:, 1]])


def to_local(pose, xy: np.ndarray) -> np.ndarray:
    """Parent-frame points (n, 2) → the frame of the SE(2) ``pose``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = xy - np.asarray(pose[:2])
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
