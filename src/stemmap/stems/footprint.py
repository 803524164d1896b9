"""Beam-divergence (footprint) bias of stem diameters, and its correction from the trajectory.

Why stems look wider the farther they are. A beam of full divergence θ has, at range ρ, a
footprint of angular half-width θ/2 (lateral half-width ρθ/2). Its return is the nearest
surface the footprint touches, so a beam whose footprint partly covers a stem edge returns the
stem's range. For a beam at angle φ from the sensor→centre direction the returned range is the
stem's range at φ − θ/2 (toward the centre), placed along the beam at φ: every visible point
is the true one rotated about the sensor by θ/2 away from the centre line, i.e. moved
laterally (perpendicular to its line of sight) by δ = ρθ/2. Projected on the stem's radius
that is a radial excess

    e(a) = δ·|sin a|,   a = the angle at the stem centre between the point and the sensor,

zero where the bark faces the sensor, δ at the silhouette edges.

Expected widening of a least-squares circle fit (linearised: e ≪ R). The beams are uniform in
angle, so a view's points are uniform in the lateral offset x = R sin a (density ∝ cos a):

* stem seen from all round (many views, an MLS loop around it): the centre stays, the radius
  grows by the mean excess, δ·E|sin a| = δ/2, so the diameter by Δd = ρθ/2 (k = 0.5 in
  Δd = 2·(ρθ/2)·k);
* stem seen from one side (a half arc): regressing e = δ|u| (u = sin a uniform in [−1, 1])
  on the circle's radius and its centre shift along the line of sight, with E|u| = 1/2,
  E cos a = π/4, E cos² a = 2/3, E |u| cos a = 1/3, gives Δr = 1.436 δ and a centre moved
  1.19 δ away from the sensor: Δd ≈ 1.44 ρθ (k ≈ 1.44).

The widening thus depends on how the tree was seen, and a single k would be wrong for
either kind of tree. The corrections here need no k: with the trajectory, each point's own
sensor position (its time → the pose) gives its range ρ and its place in that view.

Two footprint models (``measure.divergence_model``):

* ``"fringe"`` (default; the VLP-16's strongest-return mode, and :mod:`stemmap.sim.velodyne`):
  a beam whose CENTRE hits the bark returns the bark along its centre line; only a beam whose
  centre misses the stem but whose footprint partly covers its edge returns the stem's range
  — a fringe of points up to ρθ/2 beyond each silhouette edge of each view, at the edge's
  depth (a circle fit widens by much less than ρθ, and by how much depends on the point
  spacing and the fit's threshold). ``fringe_circle`` leaves out every point whose lateral
  offset from its own line of sight through the centre exceeds r − k·ρθ/2 (the outer
  k·ρθ/2 of each view's silhouette: the fringe, and a little true bark, which is on the
  circle anyway) and refits, until the circle settles.
* ``"nearest"`` (a footprint returning the nearest surface it touches, as derived above):
  ``corrected_circle`` moves every point back radially by k·ρθ/2·|sin a| and refits.

``divergence_k`` scales the footprint's half-width in both (1 = θ/2, the 1/e² half-width).
Without a trajectory no correction is made.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.circle import Circle, fit_geometric

TIME_SLACK_S = 0.2  # a point up to this long before the first / after the last pose still has a position


@dataclass
class Trajectory:
    """Sensor positions over time: t (N,) seconds, xyz (N, 3) in the cloud's frame."""
    t: np.ndarray
    xyz: np.ndarray
    source: str = ""

    def shifted(self, offset) -> "Trajectory":
        """The trajectory in a cloud's frame whose coordinates are relative to ``offset``
        (``Cloud.offset``: the TUM file holds absolute map coordinates)."""
        return Trajectory(self.t, self.xyz - np.asarray(offset, float)[:3], self.source)

    def position_at(self, t: np.ndarray) -> np.ndarray:
        """Sensor positions (M, 3) at times ``t`` (linear interpolation; NaN more than
        ``TIME_SLACK_S`` outside the trajectory)."""
        t = np.asarray(t, float)
        out = np.column_stack([np.interp(t, self.t, self.xyz[:, k]) for k in range(3)])
        out[(t < self.t[0] - TIME_SLACK_S) | (t > self.t[-1] + TIME_SLACK_S)] = np.nan
        return out


def read_tum(path) -> Trajectory:
    """A TUM trajectory (:mod:`stemmap.io.tum`): the sensor positions by time."""
    from ..io.tum import read_tum_rows

    a = read_tum_rows(path)
    return Trajectory(a[:, 0], a[:, 1:4], str(path))


def point_ranges(xyz: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    """Range of every point from its sensor position, m (NaN where the position is unknown)."""
    return np.linalg.norm(xyz - sensor, axis=1)


def radial_excess(xy: np.ndarray, sensor_xy: np.ndarray, ranges: np.ndarray, centre: np.ndarray,
                  divergence_rad: float, k: float = 1.0) -> np.ndarray:
    """The expected outward displacement of each point (m) by the footprint:
    k·ρθ/2·|sin a| (module docstring)."""
    n = xy - centre
    v = sensor_xy - centre
    sin_a = (n[:, 0] * v[:, 1] - n[:, 1] * v[:, 0]) / np.maximum(np.hypot(*n.T) * np.hypot(*v.T), 1e-12)
    return k * 0.5 * divergence_rad * ranges * np.abs(sin_a)


def fringe_circle(xy: np.ndarray, sensor_xyz: np.ndarray, z: np.ndarray, circle: Circle,
                  divergence_rad: float, k: float = 1.0, min_known: float = 0.5,
                  iterations: int = 5) -> Circle | None:
    """The ``"fringe"`` model's circle (module docstring): the points beyond r − k·ρθ/2 from
    their own line of sight through the centre left out, the circle refitted, repeated until
    the kept points stay. None when fewer than ``min_known`` of the points have a sensor
    position or fewer than 5 points remain."""
    known = np.isfinite(sensor_xyz).all(axis=1)
    if known.sum() < max(5, min_known * len(xy)):
        return None
    p, s = xy[known], sensor_xyz[known]
    half = k * 0.5 * divergence_rad * point_ranges(np.column_stack([p, z[known]]), s)
    c, keep = circle, None
    for _ in range(iterations):
        v = np.array([c.cx, c.cy]) - s[:, :2]
        v /= np.maximum(np.hypot(*v.T), 1e-12)[:, None]
        n = p - [c.cx, c.cy]
        lateral = np.abs(n[:, 0] * v[:, 1] - n[:, 1] * v[:, 0])
        new = lateral <= c.r - half
        if new.sum() < 5:
            return None
        if keep is not None and np.array_equal(new, keep):
            break
        keep = new
        c = fit_geometric(p[keep], start=c)
    c.n = int(keep.sum())
    return c


def corrected_circle(xy: np.ndarray, sensor_xyz: np.ndarray, z: np.ndarray, circle: Circle,
                     divergence_rad: float, k: float = 1.0, min_known: float = 0.5) -> Circle | None:
    """The circle refitted after every point is moved back toward the centre by its expected
    footprint excess. ``xy`` (n, 2) and ``z`` the circle's points, ``sensor_xyz`` (n, 3) their
    sensor positions (NaN when unknown). None when fewer than ``min_known`` of the points have
    a sensor position."""
    known = np.isfinite(sensor_xyz).all(axis=1)
    if known.sum() < max(5, min_known * len(xy)):
        return None
    p, s = xy[known], sensor_xyz[known]
    rho = point_ranges(np.column_stack([p, z[known]]), s)
    c = np.array([circle.cx, circle.cy])
    e = radial_excess(p, s[:, :2], rho, c, divergence_rad, k)
    n = p - c
    n /= np.maximum(np.hypot(*n.T), 1e-12)[:, None]
    q = p - e[:, None] * n
    out = fit_geometric(q, start=circle)
    out.n = int(len(q))
    return out
