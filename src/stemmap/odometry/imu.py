"""IMU: the gyro's rotation between two times (the ICP's initial guess and the de-skew within a
sweep), its bias tracked from the ICP's own rotations, and gravity for levelling the map.

Kept simple and honest: no IMU preintegration of velocity or position (the accelerometer's double
integral drifts within seconds on a walking operator); the samples are turned into the lidar's frame
by the mount's rotation (:func:`mount_rotation`: the bag's /tf_static or /tf, identity when it has
none; the lever arm between the two is ignored: its centripetal acceleration averages out over a
walk); the gyro bias is a running mean of the disagreement
between the gyro's and the ICP's rotation per sweep; the accelerometer bias is not estimated, so it
tilts the levelling by about bias/g (0.1° for 0.02 m/s²).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..io.rosbag import ImuSamples


def mount_rotation(log) -> tuple[np.ndarray, str]:
    """R lidar ← IMU (3×3) from the log's frames (the PointCloud2's and the Imu's frame_id) and
    its source ("/tf_static", "/tf"; "none": identity, the IMU taken as aligned with the lidar)."""
    frames, ids = getattr(log, "frames", None), getattr(log, "frame_ids", None) or {}
    if frames is None:
        return np.eye(3), "none"
    return frames.rotation(ids.get("cloud"), ids.get("imu"))


def rotated(samples: ImuSamples, R: np.ndarray) -> ImuSamples:
    """The samples in another frame: gyro and specific force turned by R (new ← IMU)."""
    return ImuSamples(samples.t, samples.gyro @ R.T, samples.acc @ R.T)


class Gyro:
    """Integrates the angular velocity (sensor frame) with a tracked bias."""

    def __init__(self, samples: ImuSamples, bias_rate: float = 0.05):
        self.s = samples
        self.bias = np.zeros(3)
        self.bias_rate = bias_rate
        self._last = None  # (t0, t1, bias) → the last rotations()

    def rotations(self, t0: float, t1: float) -> tuple[np.ndarray, Rotation]:
        """Knot times in [t0, t1] and the orientation of the sensor at each knot relative to its
        orientation at t0 (R(t0)ᵀ R(t)), integrated segment by segment at the segments' mid rates."""
        t = self.s.t
        i0, i1 = np.searchsorted(t, [t0, t1], side="right")
        knots = np.concatenate([[t0], t[i0:i1], [t1]])
        knots = knots[np.concatenate([[True], np.diff(knots) > 0])]
        if len(knots) < 2:
            return np.array([t0, t0 + 1e-9]), Rotation.identity(2)
        key = (t0, t1, *self.bias)
        if self._last is not None and self._last[0] == key:  # increment and update_bias ask twice
            return self._last[1]
        mid = 0.5 * (knots[1:] + knots[:-1])
        w = np.column_stack([np.interp(mid, t, self.s.gyro[:, k]) for k in range(3)]) - self.bias
        steps = Rotation.from_rotvec(w * np.diff(knots)[:, None]).as_matrix()
        cum = np.empty((len(knots), 3, 3))
        cum[0] = np.eye(3)
        for k, r in enumerate(steps):  # ~20 samples per sweep: a short loop of 3×3 products
            cum[k + 1] = cum[k] @ r
        out = knots, Rotation.from_matrix(cum)
        self._last = (key, out)
        return out

    def increment(self, t0: float, t1: float) -> np.ndarray:
        """The rotation from the sensor's frame at t0 to its frame at t1 (3×3)."""
        _, rots = self.rotations(t0, t1)
        return rots[-1].as_matrix()

    def rotvecs_at(self, t0: float, t1: float, times: np.ndarray) -> np.ndarray:
        """(N, 3) rotation vectors of the sensor at ``times`` (within [t0, t1]) relative to t0:
        the knots' rotation vectors interpolated linearly (knots 5 ms apart: exact to µrad, and
        twenty times faster than a slerp per point)."""
        knots, rots = self.rotations(t0, t1)
        rv = rots.as_rotvec()
        return np.column_stack([np.interp(times, knots, rv[:, k]) for k in range(3)])

    def update_bias(self, t0: float, t1: float, icp_rotation: np.ndarray) -> None:
        """Track the bias from the ICP rotation of the same interval (first order in the angle)."""
        dt = t1 - t0
        if dt <= 0:
            return
        r_gyro = Rotation.from_matrix(self.increment(t0, t1))
        err = (r_gyro * Rotation.from_matrix(icp_rotation).inv()).as_rotvec() / dt
        if np.linalg.norm(err) < 0.1:  # rad/s: larger is an ICP failure, not a bias
            self.bias += self.bias_rate * err


def _velocity(times: np.ndarray, positions: np.ndarray, at_start: bool, window: float = 1.0) -> np.ndarray:
    """The mean velocity over the first (last) ``window`` seconds of the trajectory."""
    sel = times <= times[0] + window if at_start else times >= times[-1] - window
    if sel.sum() < 2:
        return np.zeros(3)
    t, p = times[sel], positions[sel]
    return (p[-1] - p[0]) / (t[-1] - t[0])


def gravity_up(samples: ImuSamples, times: np.ndarray, rotations: np.ndarray,
               positions: np.ndarray | None = None) -> np.ndarray | None:
    """The up direction in the trajectory's frame: the accelerometer (specific force f = a + g up)
    rotated by the trajectory's orientations and averaged over the walk, less the walk's own mean
    acceleration (v_end − v_start) / T from the trajectory's positions (a curved walk's centripetal
    acceleration does not average out over an arc)."""
    inside = (samples.t >= times[0]) & (samples.t <= times[-1])
    if inside.sum() < 10:
        return None
    rot = Slerp(times, Rotation.from_matrix(rotations))(samples.t[inside])
    f = rot.apply(samples.acc[inside]).mean(axis=0)
    if positions is not None and times[-1] - times[0] > 0:
        f -= (_velocity(times, positions, False) - _velocity(times, positions, True)) / (times[-1] - times[0])
    n = np.linalg.norm(f)
    if not (5.0 < n < 15.0):  # not gravity (units, or not an accelerometer)
        return None
    return f / n


def levelling(up: np.ndarray, first_rotation: np.ndarray) -> np.ndarray:
    """The rotation of the MAP frame: z along ``up``, x along the first pose's heading projected on
    the horizontal plane (so the frame is levelled, not tilted with the first pose)."""
    z = up / np.linalg.norm(up)
    heading = first_rotation[:, 0]
    x = heading - z * (heading @ z)
    if np.linalg.norm(x) < 1e-6:  # looking straight up or down: any horizontal axis
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.vstack([x, y, z])  # rows: the map axes in the trajectory's frame (map ← trajectory)
