"""The scan plane's tilt from the IMU (issue 5): a machine on rough ground rolls and pitches, so
its 2D laser cuts the stand in a tilted plane. In that plane, distances along the tilt are
stretched by 1/cos(tilt) (0.9 % at 8°: 18 cm at 20 m), trunks seem to move as the machine
rocks, and pitched down the beams hit the ground.

1. :class:`TiltFilter` — roll and pitch by a complementary filter on gravity's direction: turned
   with the gyro, pulled towards the accelerometer's specific force with time constant ``tau_s``
   (the vehicle's own accelerations average out over it);
2. :func:`level` — points of the scan plane onto the horizontal (the yaw is the SLAM's), and
   their height relative to the laser; :func:`unlevel` — back into the scan plane.
"""
from __future__ import annotations

import math

import numpy as np


class TiltFilter:
    """Roll and pitch (rad) of the laser from IMU samples in the laser's frame.

    The accelerometer measures gravity *and* the machine's own acceleration; with the speed
    ``v`` (m/s) and its rate ``dv`` (m/s²) from the SLAM (:meth:`motion`), the forward and the
    centripetal (v × yaw rate) parts are taken off before gravity's direction is read."""

    def __init__(self, tau_s: float = 3.0):
        self.tau_s = tau_s
        self.g = None              # gravity's direction in the laser's frame (unit vector, up)
        self.t: float | None = None
        self.n = 0
        self.v = self.dv = 0.0

    def motion(self, v: float, dv: float) -> None:
        self.v, self.dv = float(v), float(dv)

    def add(self, t: float, gyro, acc) -> None:
        """One IMU sample: the up vector turned by the gyro, then pulled towards the measured
        specific force (a vector average: the accelerometer's vibration is metres per second²,
        and an average of angles computed from it would be biased). Plain floats: 100–400
        samples a second go through here."""
        wx, wy, wz = float(gyro[0]), float(gyro[1]), float(gyro[2])
        fx, fy, fz = float(acc[0]) - self.dv, float(acc[1]) - self.v * wz, float(acc[2])
        n2 = fx * fx + fy * fy + fz * fz
        if not (math.isfinite(wx + wy + wz) and math.isfinite(n2)) or n2 < 1.0:
            return
        if self.g is None:
            n = math.sqrt(n2)
            self.g = (fx / n, fy / n, fz / n)
        else:
            dt = t - self.t
            dt = dt if 0 < dt < 1.0 else 0.0
            gx, gy, gz = self.g
            # a fixed vector seen from a turning frame: dg/dt = −ω × g
            gx, gy, gz = (gx - (wy * gz - wz * gy) * dt, gy - (wz * gx - wx * gz) * dt, gz - (wx * gy - wy * gx) * dt)
            a = dt / (self.tau_s + dt) if dt > 0 else 0.0
            gx, gy, gz = ((1 - a) * gx + a * fx / 9.81, (1 - a) * gy + a * fy / 9.81, (1 - a) * gz + a * fz / 9.81)
            n = math.sqrt(gx * gx + gy * gy + gz * gz)
            self.g = (gx / n, gy / n, gz / n)
        self.t = t
        self.n += 1

    @property
    def roll(self) -> float:
        return 0.0 if self.g is None else float(np.arctan2(self.g[1], self.g[2]))

    @property
    def pitch(self) -> float:
        return 0.0 if self.g is None else float(np.arctan2(-self.g[0], np.hypot(self.g[1], self.g[2])))

    @property
    def known(self) -> bool:
        return self.n > 0


def level(xy: np.ndarray, roll: float, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """Scan-plane points (n, 2) → horizontal (n, 2) and their height above the laser (n,)."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    x, y = xy[:, 0], xy[:, 1]
    yz = y * sr
    return np.column_stack([x * cp + yz * sp, y * cr]), -x * sp + yz * cp


def unlevel(xy_h: np.ndarray, roll: float, pitch: float) -> np.ndarray:
    """Horizontal positions (n, 2) of vertical trunks → where the scan plane cuts them."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    y = xy_h[:, 1] / cr
    return np.column_stack([(xy_h[:, 0] - y * sr * sp) / cp, y])
