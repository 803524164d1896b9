"""Scenario ``atv-2d``: a forest machine with a 2D laser, a DGPS and an IMU drives a strip-road loop
twice through a 1 ha pine stand (issue 5, item 1).

The world (world frame: x = UTM easting − E0, y = northing − N0, z up; EPSG:32635, UTM 35N, a
Scots pine stand near Hyytiälä, Finland; origin at the stand centre):

1. **ground** (:func:`make_ground`): a plane of a few degrees (2–5°, a random downhill direction),
   long undulations (wavelengths 20–60 m, ±``undulation_m``) and bumps (mounds 0.5–1.5 m wide,
   ±``bump_m``: stones, roots), rasterised at 0.5 m;
2. **stand** (:func:`build_atv_stand`): the ``stand_m`` square (1 ha) and ``surround_m`` of forest
   round it (so the scans do not end in a clearing; ``in_stand`` in the truth), tiled with
   ``tile_m`` squares, each cut from a random plot of the shared field tally (radius 20 m), rotated
   at random, shifted and jittered; heights from the tally or its Näslund curve; stems taper
   (0.7–1.5 cm of diameter per m), lean (0–3°) and have elliptic sections (axis ratio 0.9–1, same
   area as the DBH's circle);
3. **distractors**: saplings (2–6 cm, 1.5–5 m tall), shrubs (porous clusters of small circles,
   0.3–1.5 m across, 0.5–2 m tall), stumps (20–50 cm, 0.2–0.6 m tall: seen only when the scan
   plane dips), boulders (irregular clusters of domes, 0.4–1.5 m across, ≤ 1.5 m tall);
4. **strip road** (:func:`road_loop`): a smooth closed loop (``loop_length_m``, 220–280 m) round the
   stand centre; trees and distractors within ``road_clear_m`` of its centre line are removed.

The drive (:func:`make_drive`): ``laps`` (2) times round the loop from a stand-still, target speeds
changing every 8–30 s within 0.5–2.5 m/s (a fifth of the stretches below 1 m/s), slower in the
tighter bends, ``n_stops`` stops of 3–8 s, acceleration limited, braking to a stop at the end (~500
m, ~5 minutes); the driver wanders up to ``lane_wander_m`` off the centre line, differently on each
lap. The vehicle sits on its wheels: pitch from the ground under the front and rear axles, roll from
the left and right wheels, smoothed by the suspension, plus vibration growing with speed. The laser
is ``laser_forward_m`` ahead of the vehicle centre and ``laser_height_m`` above the ground, levelled
with the chassis (so it tilts with roll and pitch). The mounts (``/tf_static``: base_link → laser,
gnss, imu; base_link = the vehicle centre on the ground): the GNSS antenna at ``antenna_offset_m``
in the laser's frame (on the cabin roof, not above the laser: the true antenna is the laser's pose
⊕ the offset with the full attitude); the IMU at the laser, rotated by ``imu_rpy_deg`` (roll,
pitch, yaw of the IMU in the laser's frame, R = Rz Ry Rx), its gyro and accelerometer in its own
frame.

The log (:class:`~stemmap.io.log2d.LogWriter2D`): ``/scan`` (LaserScan, 25 Hz, :mod:`.laser2d`),
``/gnss/fix`` (NavSatFix, 5 Hz, :mod:`.gnss`), ``/imu/data`` (Imu, 100 Hz) as ``log.bag``,
``log_ros2/`` and ``csv/``; clock from ``CLOCK_START`` (s). Every scan is taken at one instant
(no motion within the 20 ms of a sweep). Stamps are late as on real hardware: a fix by
``gnss_latency_s`` (70 ms) after its epoch, a scan by ``scan_stamp_offset_s`` (20 ms: the end of
the sweep plus the driver), an IMU sample by ``imu_time_offset_s`` (0).

The truth (world frame and UTM; times on the log's clock):

- ``truth_trees.csv``: tree_id, x, y (axis at 1.3 m), x_utm, y_utm, dbh_cm, d_scan_cm (at the
  laser's mount height), height_m, min_distance_to_path_m (to the laser's path), in_stand,
  z_ground, taper_cm_m, lean_deg, axis_ratio, field_plot;
- ``truth_distractors.csv``: id, kind (sapling, shrub, stump, boulder), x, y, size_m (diameter or
  extent), height_m, min_distance_to_path_m, in_stand;
- ``truth_trajectory.csv``: t, x, y, yaw_deg, roll_deg, pitch_deg, x_utm, y_utm, speed_m_s, z —
  the laser at every scan;
- ``truth_gnss.csv``: t, x_utm, y_utm (the true antenna), error_e_m, error_n_m (empty in an
  outage), jump, outage, emitted (a message was sent), sigma_reported_m — every 5 Hz epoch;
- ``truth_beams.npz``: ``t``, per scan and beam the ``kind`` (:data:`.laser2d.KIND_NAMES`) and
  ``obj`` (tree_id / distractor id) of the nearest thing the beam touched;
- ``truth.json``: EPSG, E0, N0, the frames, the laser mount, the sensor, DGPS and IMU
  parameters, the drive (length, lap end times), counts, the raw DGPS RMSE, the run time.

Cost: the whole drive (~8 000 scans) takes ~25–45 s on one core, most of it the ray casting
(``truth.json['seconds_laser']``); ``duration_s`` makes short logs for tests.

Left out: motion within a sweep, intensity (remission) values, the machine's own crane and cab in
the field of view, snow, rain and dust, GNSS antenna lever-arm calibration errors, IMU scale
factors.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter, gaussian_filter1d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import StemmapError
from ..io.atomic import atomic_path, write_text
from ..io.log2d import FORMATS, OUT_NAMES, LogWriter2D, Scan
from ..io.tf import rpy_deg
from ..progress import no_step
from .gnss import DGPSModel, make_fixes, simulate_dgps, wgs84_to_utm
from .laser2d import (BOULDER, KIND_NAMES, SAPLING, SHRUB, STUMP, TRUNK, LaserSensor, Obstacles, cast_scan,
                      sub_ray_directions)
from .scenarios import _csv, check_options
from .stand import BREAST_HEIGHT, TALLY, fit_height_curve, naslund, read_tally

CLOCK_START = 1_700_000_000.0   # s, log time of the drive's start
GRAVITY = 9.81                  # m/s²
EPSG = 32635                    # WGS 84 / UTM zone 35N
SITE_LAT_LON = (61.8475, 24.2950)  # a Scots pine stand near Hyytiälä, Finland: the stand centre
DISTRACTOR_KINDS = {SAPLING: "sapling", SHRUB: "shrub", STUMP: "stump", BOULDER: "boulder"}


@dataclass
class ATVOptions:
    """Options of the ``atv-2d`` scenario (all optional; units in the names or comments)."""
    duration_s: float | None = None      # log length, s (None: the whole double loop, ~5 minutes)
    laps: int = 2                        # times round the loop
    loop_length_m: float | None = None   # strip-road loop length (None: random 220–280 m)
    stand_m: float = 100.0               # side of the square stand, m
    surround_m: float = 20.0             # more forest (same tiling) this far round the stand, so the scans do not end in a clearing, m
    tile_m: float = 25.0                 # side of the tally tiles, m
    tree_jitter_m: float = 0.3           # σ of the shift of every tree, m
    road_clear_m: float = 2.0            # trees and distractors this close to the road's centre line are gone, m
    slope_deg: float | None = None       # ground slope (None: random 2–5°)
    undulation_m: float = 0.3            # amplitude of the long undulations, m
    bump_m: float = 0.08                 # height of the bumps (stones, roots), m
    min_speed_m_s: float = 0.5
    max_speed_m_s: float = 2.5
    max_accel_m_s2: float = 0.5
    lateral_accel_m_s2: float = 0.5      # the driver slows down in bends to stay below this
    n_stops: int = 2                     # stops during the drive
    lane_wander_m: float = 0.3           # the driver's lateral offset from the road's centre line (differs per lap), m
    wheelbase_m: float = 3.0
    track_m: float = 2.0
    vibration_deg: float = 0.3           # σ of the chassis vibration (roll, pitch) at 2 m/s, degrees
    laser_height_m: float = 1.3          # laser above the ground, m
    laser_forward_m: float = 1.5         # laser ahead of the vehicle centre, m
    antenna_height_m: float | None = None  # GNSS antenna above the ground when level (None: laser_height_m + the offset's z; given: sets the offset's z), m
    antenna_offset_m: tuple[float, float, float] = (-1.2, 0.3, 1.5)  # GNSS antenna in the laser's frame (x ahead, y left, z up), m
    imu_rpy_deg: tuple[float, float, float] = (180.0, 0.0, 90.0)   # the IMU's roll, pitch, yaw in the laser's frame (R = Rz Ry Rx), degrees
    rate_hz: float = 25.0                # laser scans per second
    max_range_m: float = 40.0
    noise_m: float = 0.01                # range noise σ, m
    beam_width_mrad: float = 10.0        # full divergence of the laser footprint, mrad
    beam_exit_mm: float = 0.0            # width of the beam at the laser's window, mm
    resolution_deg: float = 0.5          # the laser's beam step, degrees
    sub_rays: int = 7                    # rays across the footprint
    dropout: float = 0.015               # chance of a beam giving no return
    saplings_per_ha: float = 250.0
    shrubs_per_ha: float = 200.0
    stumps_per_ha: float = 80.0
    boulders_per_ha: float = 25.0
    gnss_rate_hz: float = 5.0
    gnss_bias_m: float = 0.8             # σ of the slowly varying bias per axis, m
    gnss_white_m: float = 0.3            # σ of the white noise per axis, m
    gnss_jumps_per_min: float = 2.0      # multipath episodes per minute
    gnss_outages_per_min: float = 0.3    # outages (10–30 s) per minute
    imu_rate_hz: float = 100.0
    gyro_bias_rad_s: float = 0.003       # σ of the constant gyro bias per axis, rad/s
    gyro_noise_rad_s: float = 0.002      # white noise per sample, rad/s
    accel_bias_m_s2: float = 0.05        # σ of the constant accelerometer bias per axis, m/s²
    accel_noise_m_s2: float = 0.05       # white noise per sample, m/s²
    gnss_latency_s: float = 0.07         # fixes are stamped this much after their epoch, s
    scan_stamp_offset_s: float = 0.02    # scans are stamped this much after their instant (end of sweep + driver), s
    imu_time_offset_s: float = 0.0       # IMU samples are stamped this much after their instant, s
    formats: tuple = FORMATS             # log formats: ros1 (log.bag), ros2 (log_ros2/), csv (csv/)

    def __post_init__(self):
        if self.duration_s is not None and self.duration_s <= 0.1:
            raise StemmapError("duration_s must be > 0.1 s")
        if self.laps < 1:
            raise StemmapError("laps must be >= 1")
        if not 40 <= self.stand_m <= 400 or not 5 <= self.tile_m <= 28 or not 0 <= self.surround_m <= 100:
            raise StemmapError("stand_m must be within 40–400 m, surround_m within 0–100 m and tile_m within 5–28 m "
                               "(tiles are cut from 20 m plots)")
        if self.loop_length_m is not None and not 50 <= self.loop_length_m <= 3.0 * self.stand_m:
            raise StemmapError("loop_length_m must be within 50 m and 3 × stand_m")
        if self.slope_deg is not None and not 0 <= self.slope_deg <= 20:
            raise StemmapError("slope_deg must be within 0–20 degrees")
        if not 0 < self.min_speed_m_s <= self.max_speed_m_s <= 5:
            raise StemmapError("speeds must satisfy 0 < min_speed_m_s <= max_speed_m_s <= 5 m/s")
        if self.max_accel_m_s2 <= 0 or self.lateral_accel_m_s2 <= 0:
            raise StemmapError("max_accel_m_s2 and lateral_accel_m_s2 must be > 0")
        for name, lim in (("antenna_offset_m", 10.0), ("imu_rpy_deg", 360.0)):
            v = getattr(self, name)
            try:
                v = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                v = ()
            if len(v) != 3 or not all(np.isfinite(v)) or max(map(abs, v)) > lim:
                raise StemmapError(f"{name} must be three numbers within ±{lim:g}")
            setattr(self, name, v)
        if self.antenna_height_m is not None:
            self.antenna_offset_m = (*self.antenna_offset_m[:2], float(self.antenna_height_m) - self.laser_height_m)
        if not 0.3 <= self.laser_height_m <= 4 or self.laser_height_m + self.antenna_offset_m[2] <= 0:
            raise StemmapError("laser_height_m must be within 0.3–4 m and the antenna above the ground "
                               "(antenna_height_m > 0, laser_height_m + antenna_offset_m z > 0)")
        if self.imu_rate_hz <= 0 or self.gnss_rate_hz <= 0 or self.rate_hz <= 0:
            raise StemmapError("rate_hz, imu_rate_hz and gnss_rate_hz must be > 0")
        if self.road_clear_m < 0 or self.n_stops < 0:
            raise StemmapError("road_clear_m and n_stops must be >= 0")
        for name in ("gnss_latency_s", "scan_stamp_offset_s", "imu_time_offset_s"):
            if not abs(getattr(self, name)) <= 0.5:
                raise StemmapError(f"{name} must be within ±0.5 s, got {getattr(self, name)}")
        bad = [f for f in self.formats if f not in FORMATS]
        if bad or not self.formats:
            raise StemmapError(f"formats must be some of {', '.join(FORMATS)}")
        self.formats = tuple(self.formats)

    def sensor(self) -> LaserSensor:
        return LaserSensor(rate_hz=self.rate_hz, max_range_m=self.max_range_m, noise_m=self.noise_m,
                           beam_width_mrad=self.beam_width_mrad, beam_exit_mm=self.beam_exit_mm,
                           resolution_deg=self.resolution_deg, sub_rays=self.sub_rays,
                           min_sub_hits=min(2, self.sub_rays), dropout=self.dropout)

    def dgps(self) -> DGPSModel:
        return DGPSModel(rate_hz=self.gnss_rate_hz, bias_m=self.gnss_bias_m, white_m=self.gnss_white_m,
                         jumps_per_min=self.gnss_jumps_per_min, outages_per_min=self.gnss_outages_per_min,
                         antenna_height_m=self.laser_height_m + self.antenna_offset_m[2])

    def mounts(self) -> dict[str, np.ndarray]:
        """The sensors' 4×4 poses in base_link (the vehicle centre on the ground, x ahead, z up)."""
        from ..io.tf import pose
        laser = pose((self.laser_forward_m, 0.0, self.laser_height_m))
        return {"laser": laser, "gnss": laser @ pose(self.antenna_offset_m), "imu": laser @ pose(rpy=self.imu_rpy_deg)}

    def imu_rotation(self) -> np.ndarray:
        """R laser ← IMU (3×3)."""
        r, p, y = self.imu_rpy_deg
        return Rotation.from_euler("ZYX", [y, p, r], degrees=True).as_matrix()


def option_names() -> list[str]:
    return [f.name for f in fields(ATVOptions)]


# ------------------------------------------------------------------ step 1: the ground

@dataclass
class Ground:
    """A smooth height field on a raster (world frame), read by bilinear interpolation."""
    x0: float
    y0: float
    dx: float
    z: np.ndarray             # (ny, nx) m
    slope_deg: float
    downhill_deg: float       # azimuth of the steepest descent (from +x, counter-clockwise)

    def z_at(self, xy) -> np.ndarray:
        xy = np.asarray(xy, float)
        ny, nx = self.z.shape
        fx = np.clip((xy[..., 0] - self.x0) / self.dx, 0, nx - 1.000001)
        fy = np.clip((xy[..., 1] - self.y0) / self.dx, 0, ny - 1.000001)
        ix, iy = fx.astype(np.intp), fy.astype(np.intp)
        ax, ay = fx - ix, fy - iy
        z = self.z
        return ((z[iy, ix] * (1 - ax) + z[iy, ix + 1] * ax) * (1 - ay)
                + (z[iy + 1, ix] * (1 - ax) + z[iy + 1, ix + 1] * ax) * ay)


def make_ground(rng: np.random.Generator, half_m: float, opt: ATVOptions, dx: float = 0.5) -> Ground:
    """Step 1: plane + long undulations + bumps over [−half_m, half_m]² (module docstring)."""
    slope = rng.uniform(2.0, 5.0) if opt.slope_deg is None else float(opt.slope_deg)
    down = rng.uniform(0, 2 * np.pi)
    g = np.arange(-half_m, half_m + dx / 2, dx)
    X, Y = np.meshgrid(g, g)
    z = -np.tan(np.radians(slope)) * (X * np.cos(down) + Y * np.sin(down))
    k = 4
    lam, ang, ph = rng.uniform(20, 60, k), rng.uniform(0, 2 * np.pi, k), rng.uniform(0, 2 * np.pi, k)
    amp = opt.undulation_m * rng.dirichlet(np.ones(k))
    for a, la, an, p in zip(amp, lam, ang, ph):
        z += a * np.sin(2 * np.pi / la * (X * np.cos(an) + Y * np.sin(an)) + p)
    if opt.bump_m > 0:  # mounds and hollows ~1 m across: filtered noise scaled to ±bump_m
        b = gaussian_filter(rng.standard_normal(X.shape), 1.0 / dx)
        z += opt.bump_m * b / (2 * b.std() + 1e-12)
    return Ground(float(g[0]), float(g[0]), dx, z, float(slope), float(np.degrees(down)))


# ------------------------------------------------------------------ step 4: the strip road

def road_loop(rng: np.random.Generator, opt: ATVOptions, n: int = 2000) -> np.ndarray:
    """Step 4: a smooth closed loop (n, 2) round the stand centre, ``loop_length_m`` long, that
    stays 6 m inside the stand; starts at a random point, driven counter- or clockwise."""
    L = rng.uniform(220, 280) if opt.loop_length_m is None else float(opt.loop_length_m)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    e = 2.0 / rng.uniform(2.5, 4.0)  # a rounded rectangle (superellipse), slightly wavy
    c, s = np.cos(phi), np.sin(phi)
    xy = np.column_stack([np.sign(c) * np.abs(c) ** e * rng.uniform(0.85, 1.0),
                          np.sign(s) * np.abs(s) ** e * rng.uniform(0.85, 1.0)])
    a, p = rng.uniform(0.02, 0.06, 2), rng.uniform(0, 2 * np.pi, 2)
    xy *= (1 + a[0] * np.cos(3 * phi + p[0]) + a[1] * np.cos(5 * phi + p[1]))[:, None]
    th = rng.uniform(-0.2, 0.2)
    xy = xy @ np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    xy = gaussian_filter1d(xy, 5, axis=0, mode="wrap")
    xy *= L / np.sum(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1))
    lim = opt.stand_m / 2 - 6.0
    if np.abs(xy).max() > lim:
        if opt.loop_length_m is not None:
            raise StemmapError(f"a {L:.0f} m loop does not fit in a {opt.stand_m:.0f} m stand; "
                               "shorten loop_length_m or enlarge stand_m")
        xy *= lim / np.abs(xy).max()
    if rng.random() < 0.5:
        xy = xy[::-1]
    return np.roll(xy, -int(rng.integers(n)), axis=0)


def _loop_spline(loop: np.ndarray) -> tuple[CubicSpline, float]:
    closed = np.vstack([loop, loop[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    return CubicSpline(s, closed, bc_type="periodic"), float(s[-1])


def distance_to_polyline(pts: np.ndarray, line: np.ndarray, step_m: float = 0.1) -> np.ndarray:
    """Horizontal distance from points (n, 2) to a densely resampled polyline (m, 2)."""
    pts = np.asarray(pts, float).reshape(-1, 2)
    if len(pts) == 0 or len(line) == 0:
        return np.full(len(pts), np.inf)
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    fine = np.linspace(0, s[-1], max(int(s[-1] / step_m), 2))
    dense = np.column_stack([np.interp(fine, s, line[:, 0]), np.interp(fine, s, line[:, 1])])
    return cKDTree(dense).query(pts)[0]


# ------------------------------------------------------------------ steps 2–3: stand and distractors

@dataclass
class ATVStand:
    """Trees (one row each) and distractors, and the obstacles the laser sees."""
    trees: dict                # columns: tree_id, x, y, z_ground, dbh_cm, height_m, taper_cm_m, lean_deg, axis_ratio, plot
    distractors: dict          # columns: id, kind, x, y, size_m, height_m
    obstacles: Obstacles


def _tile_trees(rng: np.random.Generator, opt: ATVOptions, tally: dict) -> tuple[np.ndarray, ...]:
    """Step 2: the stand as tiles cut from rotated, shifted tally plots (positions jittered)."""
    world_m = opt.stand_m + 2 * opt.surround_m
    n_t = int(np.ceil(world_m / opt.tile_m - 1e-9))
    half = opt.tile_m / 2
    ids = sorted(tally)
    curves = {}
    for pid in ids:
        rows = tally[pid]
        d = np.array([r["dbh_cm"] for r in rows])
        h = np.array([np.nan if r["height_m"] is None else r["height_m"] for r in rows])
        curves[pid] = fit_height_curve(d[np.isfinite(h)], h[np.isfinite(h)])
    xy, dbh, hgt, plot = [], [], [], []
    for i in range(n_t):
        for j in range(n_t):
            pid = int(ids[rng.integers(len(ids))])
            rows = tally[pid]
            p = np.array([[r["x"], r["y"]] for r in rows])
            d = np.array([r["dbh_cm"] for r in rows])
            h = np.array([np.nan if r["height_m"] is None else r["height_m"] for r in rows])
            a, b, sd = curves[pid]
            h = np.where(np.isfinite(h), h, naslund(d, a, b) + rng.normal(0, sd, len(d)))
            room = max(20.0 - half * np.sqrt(2), 0.0)
            shift = rng.uniform(-room, room, 2) / np.sqrt(2)
            th = rng.uniform(0, 2 * np.pi)
            Rm = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
            q = (p - shift) @ Rm.T
            inside = np.all(np.abs(q) <= half, axis=1)
            centre = (np.array([i, j]) + 0.5 - n_t / 2) * opt.tile_m
            xy.append(q[inside] + centre + rng.normal(0, opt.tree_jitter_m, (inside.sum(), 2)))
            dbh.append(d[inside] * rng.uniform(0.95, 1.05, inside.sum()))
            hgt.append(np.maximum(h[inside], 4.0))
            plot.append(np.full(inside.sum(), pid))
    xy, dbh, hgt, plot = map(np.concatenate, (xy, dbh, hgt, plot))
    # no two stems overlapping across tile borders: drop the thinner one of close pairs
    keep = np.ones(len(xy), bool)
    for a_, b_ in sorted(cKDTree(xy).query_pairs(0.8)):
        if keep[a_] and keep[b_]:
            keep[a_ if dbh[a_] < dbh[b_] else b_] = False
    return xy[keep], dbh[keep], hgt[keep], plot[keep]


def _scatter(rng: np.random.Generator, n: int, half: float, road: np.ndarray, clear: float,
             avoid: np.ndarray, avoid_r: float) -> np.ndarray:
    """``n`` random positions in the stand, off the road and ``avoid_r`` from the stems."""
    p = rng.uniform(-half, half, (3 * n + 10, 2))
    ok = distance_to_polyline(p, np.vstack([road, road[:1]])) > clear
    if len(avoid):
        ok &= cKDTree(avoid).query(p)[0] > avoid_r
    return p[ok][:n]


def build_atv_stand(rng: np.random.Generator, ground: Ground, road: np.ndarray, opt: ATVOptions,
                    tally_path: str | Path = TALLY) -> ATVStand:
    """Steps 2–4: trees from the tally tiles and the distractors, the road cleared."""
    r_tile, r_tree, r_dis = rng.spawn(3)
    xy, dbh, hgt, plot = _tile_trees(r_tile, opt, read_tally(tally_path))
    closed = np.vstack([road, road[:1]])
    off_road = distance_to_polyline(xy, closed) > opt.road_clear_m + dbh / 200
    xy, dbh, hgt, plot = xy[off_road], np.round(dbh[off_road], 1), hgt[off_road], plot[off_road]
    n = len(xy)
    zg = ground.z_at(xy)
    taper = r_tree.uniform(0.7, 1.5, n)                  # cm of diameter per m
    lean = r_tree.uniform(0, 3.0, n)
    lean_az = r_tree.uniform(0, 2 * np.pi, n)
    q = r_tree.uniform(0.9, 1.0, n)
    orient = r_tree.uniform(0, np.pi, n)
    tl = np.tan(np.radians(lean))
    ids = np.arange(1, n + 1)
    trees = {"tree_id": ids, "x": xy[:, 0], "y": xy[:, 1], "z_ground": zg, "dbh_cm": dbh, "height_m": hgt,
             "taper_cm_m": taper, "lean_deg": lean, "lean_az": lean_az, "axis_ratio": q, "orient": orient, "plot": plot}
    parts = [Obstacles.make(n, x=xy[:, 0], y=xy[:, 1], z_ground=zg, h_ref=BREAST_HEIGHT, r_ref=dbh / 200,
                            top=hgt, taper=taper / 200, lean_x=tl * np.cos(lean_az), lean_y=tl * np.sin(lean_az),
                            shape=0, q=q, orient=orient, kind=TRUNK, obj=ids)]

    # step 3: distractors (areas in ha)
    half = opt.stand_m / 2 + opt.surround_m
    ha = (2 * half) ** 2 / 1e4
    clear = opt.road_clear_m
    rs = r_dis.spawn(4)
    rows = []  # id, kind, x, y, size_m, height_m
    k = 0
    # saplings: thin tapering stems
    p = _scatter(rs[0], rs[0].poisson(opt.saplings_per_ha * ha), half, road, clear, xy, 0.6)
    d = rs[0].uniform(0.02, 0.06, len(p))
    h = rs[0].uniform(1.5, 5.0, len(p))
    sid = k + 1 + np.arange(len(p))
    k += len(p)
    la = rs[0].uniform(0, 2 * np.pi, len(p))
    tl = np.tan(np.radians(rs[0].uniform(0, 6, len(p))))
    parts.append(Obstacles.make(len(p), x=p[:, 0], y=p[:, 1], z_ground=ground.z_at(p), h_ref=BREAST_HEIGHT,
                                r_ref=d / 2, top=h, taper=d / 2 / h, lean_x=tl * np.cos(la), lean_y=tl * np.sin(la),
                                kind=SAPLING, obj=sid))
    rows += [[int(i), "sapling", float(a), float(b), float(s), float(t)] for i, (a, b), s, t in zip(sid, p, d, h)]
    # shrubs: porous clusters of twigs/leaves (small circles) in a blob 0.3–1.5 m across
    p = _scatter(rs[1], rs[1].poisson(opt.shrubs_per_ha * ha), half, road, clear, xy, 0.4)
    sh = []
    for c in p:
        k += 1
        size, hh = rs[1].uniform(0.3, 1.5), rs[1].uniform(0.5, 2.0)
        m = int(rs[1].integers(6, 20))
        rr = size / 2 * np.sqrt(rs[1].uniform(0, 1, m))
        aa = rs[1].uniform(0, 2 * np.pi, m)
        cx, cy = c[0] + rr * np.cos(aa), c[1] + rr * np.sin(aa)
        sh.append(Obstacles.make(m, x=cx, y=cy, z_ground=ground.z_at(np.column_stack([cx, cy])), h_ref=0.0,
                                 r_ref=rs[1].uniform(0.03, 0.1, m), top=hh * rs[1].uniform(0.6, 1.0, m), shape=1,
                                 q=rs[1].uniform(0.6, 1.0, m), orient=rs[1].uniform(0, np.pi, m),
                                 porosity=rs[1].uniform(0.3, 0.7), kind=SHRUB, obj=k))
        rows.append([k, "shrub", float(c[0]), float(c[1]), float(size), float(hh)])
    parts += sh
    # stumps: short cut cylinders
    p = _scatter(rs[2], rs[2].poisson(opt.stumps_per_ha * ha), half, road, clear, xy, 0.8)
    d = rs[2].uniform(0.2, 0.5, len(p))
    h = rs[2].uniform(0.2, 0.6, len(p))
    sid = k + 1 + np.arange(len(p))
    k += len(p)
    parts.append(Obstacles.make(len(p), x=p[:, 0], y=p[:, 1], z_ground=ground.z_at(p), h_ref=0.0, r_ref=d / 2,
                                top=h, taper=0.02, q=rs[2].uniform(0.85, 1.0, len(p)),
                                orient=rs[2].uniform(0, np.pi, len(p)), kind=STUMP, obj=sid))
    rows += [[int(i), "stump", float(a), float(b), float(s), float(t)] for i, (a, b), s, t in zip(sid, p, d, h)]
    # boulders: irregular clusters of 3–6 domes
    p = _scatter(rs[3], rs[3].poisson(opt.boulders_per_ha * ha), half, road, clear + 0.5, xy, 1.2)
    bo = []
    for c in p:
        k += 1
        size = rs[3].uniform(0.4, 1.5)
        hh = min(rs[3].uniform(0.4, 1.0) * size + 0.2, 1.5)
        m = int(rs[3].integers(3, 7))
        rr = size / 4 * rs[3].uniform(0, 1, m)
        aa = rs[3].uniform(0, 2 * np.pi, m)
        cx, cy = c[0] + rr * np.cos(aa), c[1] + rr * np.sin(aa)
        bo.append(Obstacles.make(m, x=cx, y=cy, z_ground=np.full(m, float(ground.z_at(c))), h_ref=0.0,
                                 r_ref=size / 2 * rs[3].uniform(0.5, 0.8, m), top=hh * rs[3].uniform(0.7, 1.0, m),
                                 shape=1, q=rs[3].uniform(0.7, 1.0, m), orient=rs[3].uniform(0, np.pi, m),
                                 kind=BOULDER, obj=k))
        rows.append([k, "boulder", float(c[0]), float(c[1]), float(size), float(hh)])
    parts += bo
    dist = {name: [r[i] for r in rows] for i, name in enumerate(["id", "kind", "x", "y", "size_m", "height_m"])}
    return ATVStand(trees, dist, Obstacles.concat(parts))


def trunk_diameter_cm(trees: dict, height_m: float) -> np.ndarray:
    """Area-equivalent stem diameter at ``height_m`` above the ground (the taper)."""
    return trees["dbh_cm"] - trees["taper_cm_m"] * (height_m - BREAST_HEIGHT)


# ------------------------------------------------------------------ the drive

@dataclass
class Drive:
    """The true motion at the IMU rate: the laser's pose and the vehicle's speed."""
    t: np.ndarray              # (n,) s from the start
    xyz: np.ndarray            # (n, 3) laser position, world m
    ypr: np.ndarray            # (n, 3) yaw, pitch, roll of the laser (= chassis), rad (R = Rz Ry Rx)
    speed: np.ndarray          # (n,) m/s
    s: np.ndarray              # (n,) distance driven along the road, m
    antenna: np.ndarray        # (n, 3) GNSS antenna position, world m
    loop_length_m: float
    lap_times: np.ndarray      # time each lap ends, s

    def rotation(self, i) -> np.ndarray:
        return Rotation.from_euler("ZYX", self.ypr[i]).as_matrix()


def speed_profile(rng: np.random.Generator, total_m: float, curvature, opt: ATVOptions, dt: float) -> np.ndarray:
    """Distance driven at every ``dt`` (from a stand-still to a stop at ``total_m``): target speeds
    changing every 8–30 s (a fifth of the stretches slow, 0.5–1 m/s for 4–10 s, the rest 1.2–2.5 m/s), capped
    in bends (lateral acceleration), stops, limited acceleration."""
    n_max = int(4 * total_m / opt.min_speed_m_s / dt) + 10
    slow = rng.random(200) < 0.2  # a fifth of the stretches slow and short (rough spots), the rest brisk
    t_change = np.cumsum(np.where(slow, rng.uniform(4, 10, 200), rng.uniform(8, 30, 200)))
    mid = min(max(1.0, opt.min_speed_m_s), opt.max_speed_m_s)
    targets = np.where(slow, rng.uniform(opt.min_speed_m_s, mid, 200),
                       rng.uniform(min(mid + 0.2, opt.max_speed_m_s), opt.max_speed_m_s, 200))
    stops_at = np.sort(rng.uniform(0.1, 0.9, opt.n_stops)) * total_m
    stop_len = rng.uniform(3, 8, opt.n_stops)
    s_out = [0.0]
    s = v = 0.0
    stop_i, stop_until = 0, -1.0
    for i in range(1, n_max):  # the driver: a step of dt at a time (a few 10 000 steps)
        t = i * dt
        if stop_until >= t:
            target = 0.0
        else:
            target = targets[np.searchsorted(t_change, t)]
            target = min(target, np.sqrt(opt.lateral_accel_m_s2 / max(curvature(s), 1e-6)))
            target = max(target, opt.min_speed_m_s)
            if stop_i < len(stops_at) and s >= stops_at[stop_i]:
                stop_until = t + stop_len[stop_i]
                stop_i += 1
            if stop_i < len(stops_at):  # brake before a stop
                target = min(target, np.sqrt(2 * opt.max_accel_m_s2 * max(stops_at[stop_i] - s, 0.0)) + 0.05)
        target = min(target, np.sqrt(2 * opt.max_accel_m_s2 * max(total_m - s, 0.0)))
        v += np.clip(target - v, -opt.max_accel_m_s2 * dt, opt.max_accel_m_s2 * dt)
        s = min(s + v * dt, total_m)
        s_out.append(s)
        if total_m - s < 1e-3:
            break
    s_out += [total_m] * int(1.0 / dt)  # a second at rest at the end
    return np.asarray(s_out)


def make_drive(rng: np.random.Generator, road: np.ndarray, ground: Ground, opt: ATVOptions) -> Drive:
    """The drive (module docstring): the speed along the road, the chassis on its wheels, vibration."""
    dt = 1.0 / opt.imu_rate_hz
    curve, L = _loop_spline(road)
    fine = np.linspace(0, L, int(L / 0.25) + 1)
    d1, d2 = curve(fine, 1), curve(fine, 2)
    kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-9)
    kappa = gaussian_filter1d(kappa, 20, mode="wrap")  # the driver looks ~5 m ahead

    r_v, r_vib = rng.spawn(2)
    total = opt.laps * L
    s = speed_profile(r_v, total, lambda x: float(np.interp(x % L, fine, kappa)), opt, dt)
    s = gaussian_filter1d(s, 5, mode="nearest")
    n = len(s)
    t = np.arange(n) * dt
    speed = np.gradient(s, dt)
    head_fine = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
    turn = head_fine[-1] - head_fine[0]
    lap = np.floor(s / L)
    road_yaw = np.interp(s % L, fine, head_fine) + lap * turn
    # the driver wanders about the centre line: sinusoids in the distance driven (20–60 m waves)
    lam, ph = r_v.uniform(20, 60, 3), r_v.uniform(0, 2 * np.pi, 3)
    amp = opt.lane_wander_m * r_v.dirichlet(np.ones(3))
    arg = 2 * np.pi * s[:, None] / lam[None, :] + ph[None, :]
    off = np.sum(amp * np.sin(arg), axis=1)
    d_off = np.sum(amp * 2 * np.pi / lam * np.cos(arg), axis=1)
    c = curve(s % L) + off[:, None] * np.column_stack([-np.sin(road_yaw), np.cos(road_yaw)])
    yaw = road_yaw + np.arctan(d_off)
    h = np.column_stack([np.cos(yaw), np.sin(yaw)])
    nrm = np.column_stack([-h[:, 1], h[:, 0]])
    # the chassis on its wheels, smoothed by the suspension (0.15 s)
    wb, tr = opt.wheelbase_m / 2, opt.track_m / 2
    z_f, z_r = ground.z_at(c + wb * h), ground.z_at(c - wb * h)
    z_l, z_rt = ground.z_at(c + tr * nrm), ground.z_at(c - tr * nrm)
    sm = 0.15 / dt
    pitch = gaussian_filter1d(-np.arctan2(z_f - z_r, 2 * wb), sm, mode="nearest")
    roll = gaussian_filter1d(np.arctan2(z_l - z_rt, 2 * tr), sm, mode="nearest")
    z_c = gaussian_filter1d((z_f + z_r + z_l + z_rt) / 4, sm, mode="nearest")
    # vibration: band-limited (≈ 1–4 Hz) noise, growing with speed (idling engine at rest)
    amp = np.radians(opt.vibration_deg) * (0.05 + np.abs(speed) / 2.0)

    def vib(k):
        w = gaussian_filter1d(r_vib.standard_normal(n), 0.05 / dt, mode="nearest")
        return w / (w.std() + 1e-12) * amp * k
    roll, pitch = roll + vib(1.0), pitch + vib(1.0)
    yaw = yaw + vib(0.3)
    bounce = gaussian_filter1d(r_vib.standard_normal(n), 0.08 / dt)
    bounce *= 0.005 * (np.abs(speed) / 2.0) / (bounce.std() + 1e-12)  # ±5 mm at 2 m/s
    ypr = np.column_stack([yaw, pitch, roll])
    Rv = Rotation.from_euler("ZYX", ypr).as_matrix()
    base = np.column_stack([c, z_c + bounce])
    xyz = base + Rv @ np.array([opt.laser_forward_m, 0.0, opt.laser_height_m])
    antenna = xyz + Rv @ np.array(opt.antenna_offset_m)
    lap_times = np.array([t[min(np.searchsorted(s, k * L - 1e-6), n - 1)] for k in range(1, opt.laps + 1)])
    return Drive(t, xyz, ypr, speed, s, antenna, L, lap_times)


def imu_samples(rng: np.random.Generator, drive: Drive, opt: ATVOptions) -> tuple[np.ndarray, np.ndarray, dict]:
    """Gyro (rad/s) and accelerometer (m/s², gravity included) in the IMU's frame at every
    drive sample: the true rates from the Euler-angle derivatives, the specific force
    ``Rᵀ (a + g)`` from the positions (the IMU sits at the laser), both turned from the laser's
    frame into the IMU's by ``imu_rpy_deg``; constant biases and white noise added."""
    dt = 1.0 / opt.imu_rate_hz
    yaw, pitch, roll = drive.ypr.T
    dy, dp, dr = (np.gradient(v, dt) for v in (yaw, pitch, roll))
    omega = np.column_stack([dr - dy * np.sin(pitch),
                             dp * np.cos(roll) + dy * np.sin(roll) * np.cos(pitch),
                             -dp * np.sin(roll) + dy * np.cos(roll) * np.cos(pitch)])
    acc_w = np.gradient(np.gradient(drive.xyz, dt, axis=0), dt, axis=0) + np.array([0.0, 0.0, GRAVITY])
    R = Rotation.from_euler("ZYX", drive.ypr).as_matrix()
    f = np.einsum("iba,ib->ia", R, acc_w)
    R_li = opt.imu_rotation()
    omega, f = omega @ R_li, f @ R_li  # v_imu = R_liᵀ v_laser, row by row
    b_g = rng.normal(0, opt.gyro_bias_rad_s, 3)
    b_a = rng.normal(0, opt.accel_bias_m_s2, 3)
    n = len(drive.t)
    gyro = omega + b_g + rng.normal(0, opt.gyro_noise_rad_s, (n, 3))
    acc = f + b_a + rng.normal(0, opt.accel_noise_m_s2, (n, 3))
    return gyro, acc, {"gyro_bias_rad_s": b_g.tolist(), "accel_bias_m_s2": b_a.tolist()}


def canopy_density(trees: dict, xy: np.ndarray, radius_m: float = 15.0) -> np.ndarray:
    """Canopy over the antenna in [0, 1] from the basal area (m²/ha) of the trees within
    ``radius_m``: 0 at ≤ 10 m²/ha, 1 at ≥ 40 m²/ha."""
    pts = np.column_stack([trees["x"], trees["y"]])
    ba = np.pi * (trees["dbh_cm"] / 200) ** 2
    tree = cKDTree(pts)
    out = np.array([ba[i].sum() for i in tree.query_ball_point(np.asarray(xy), radius_m)])
    out = out / (np.pi * radius_m ** 2) * 1e4
    return np.clip((out - 10) / 30, 0, 1)


# ------------------------------------------------------------------ the scenario

def world_origin() -> tuple[float, float]:
    """E0, N0 of the world frame: the site's UTM coordinates rounded to 100 m."""
    e, n = wgs84_to_utm(EPSG, np.array([SITE_LAT_LON[0]]), np.array([SITE_LAT_LON[1]]))
    return float(np.round(e[0], -2)), float(np.round(n[0], -2))


def run_atv(scenario: str, out_dir: str | Path, seed: int = 0, plot=None, steps=None, duration_s=None,
            **options) -> dict:
    """Simulate the ``atv-2d`` scenario into ``out_dir`` (deterministic from ``seed``): the log as
    ``log.bag``, ``log_ros2/`` and ``csv/`` and the truth files; returns the summary (``paths``,
    counts, the drive, the DGPS error, the run time). ``plot`` must be None (the stand is built from
    all tally plots); ``steps``: a ``progress.Steps`` showing the progress."""
    if scenario != "atv-2d":
        raise StemmapError(f"run_atv simulates the atv-2d scenario, not {scenario!r}")
    if plot is not None:
        raise StemmapError("atv-2d builds its stand from all plots of the tally; --plot is not an option of it")
    check_options(options, option_names())
    opt = ATVOptions(duration_s=duration_s, **options)
    t_start = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    step = steps.step if steps is not None else no_step
    r_ground, r_road, r_stand, r_drive, r_imu, r_gnss, r_fix, r_scan = np.random.default_rng(seed).spawn(8)
    E0, N0 = world_origin()

    with step("Building the stand and the drive"):
        ground = make_ground(r_ground, opt.stand_m / 2 + opt.surround_m + opt.max_range_m + 5, opt)
        road = road_loop(r_road, opt)
        stand = build_atv_stand(r_stand, ground, road, opt)
        drive = make_drive(r_drive, road, ground, opt)
        t_end = float(drive.t[-1]) if opt.duration_s is None else min(float(drive.t[-1]), opt.duration_s)
        sensor = opt.sensor()
        n_scans = int(np.floor(t_end * sensor.rate_hz + 1e-9)) + 1
        t_scan = np.arange(n_scans) / sensor.rate_hz
        gyro, acc, imu_bias = imu_samples(r_imu, drive, opt)
        n_imu = int(np.searchsorted(drive.t, t_end, side="right"))
        # the DGPS at its epochs
        t_gnss = np.arange(0.0, t_end + 1e-9, 1.0 / opt.gnss_rate_hz)
        ant = np.column_stack([np.interp(t_gnss, drive.t, drive.antenna[:, k]) for k in range(3)])
        track = simulate_dgps(r_gnss, t_gnss, canopy_density(stand.trees, ant[:, :2]), opt.dgps())
        ant_utm = ant[:, :2] + [E0, N0]
        fixes = make_fixes(track, ant_utm, ant[:, 2] + opt.dgps().altitude_m, EPSG, r_fix, CLOCK_START,
                           latency_s=opt.gnss_latency_s)
        # laser poses at the scans (interpolated from the drive)
        yprs = np.column_stack([np.interp(t_scan, drive.t, drive.ypr[:, k]) for k in range(3)])
        pos = np.column_stack([np.interp(t_scan, drive.t, drive.xyz[:, k]) for k in range(3)])
        R_scan = Rotation.from_euler("ZYX", yprs).as_matrix()

    kinds = np.zeros((n_scans, sensor.n_beams), np.int8)
    objs = np.zeros((n_scans, sensor.n_beams), np.int32)
    dirs = sub_ray_directions(sensor)
    i_imu = i_fix = 0
    t_laser = 0.0
    with LogWriter2D(out, formats=opt.formats) as log, \
            step(f"Scanning {n_scans} scans", total=n_scans) as advance:
        log.tf_static([("base_link", k, M) for k, M in opt.mounts().items()], CLOCK_START)
        for k in range(n_scans):  # loop over scans (7 500 for the whole drive)
            tk = t_scan[k]
            stamp = CLOCK_START + tk + opt.scan_stamp_offset_s  # the messages in the order of their stamps
            while i_imu < n_imu and CLOCK_START + drive.t[i_imu] + opt.imu_time_offset_s <= stamp:
                log.imu(CLOCK_START + drive.t[i_imu] + opt.imu_time_offset_s, gyro[i_imu], acc[i_imu])
                i_imu += 1
            while i_fix < len(fixes) and fixes[i_fix].t <= stamp:
                log.fix(fixes[i_fix])
                i_fix += 1
            t0 = time.perf_counter()
            ret = cast_scan(stand.obstacles, ground, pos[k], R_scan[k], sensor, r_scan, dirs)
            t_laser += time.perf_counter() - t0
            kinds[k], objs[k] = ret.kind, ret.obj
            log.scan(Scan(stamp, sensor.angle_min, sensor.angle_increment, ret.ranges,
                          sensor.min_range_m, sensor.max_range_m, 1.0 / sensor.rate_hz))
            if k % 25 == 0:
                advance(25 if k + 25 <= n_scans else n_scans - k)
        while i_imu < n_imu:
            log.imu(CLOCK_START + drive.t[i_imu] + opt.imu_time_offset_s, gyro[i_imu], acc[i_imu])
            i_imu += 1
        while i_fix < len(fixes):
            log.fix(fixes[i_fix])
            i_fix += 1
        counts = dict(log.counts)

    with step("Writing the truth"):
        summary = write_atv_truth(out, opt, seed, stand, drive, track, ant_utm, t_scan, pos, yprs, kinds, objs,
                                  E0, N0, sensor, t_end, imu_bias)
        summary.update({"messages": counts, "seconds_laser": round(t_laser, 2),
                        "seconds": round(time.time() - t_start, 2)})
        write_text(out / "truth.json", json.dumps(summary, indent=2, default=str))
    names = {f"log_{f}": OUT_NAMES[f] for f in opt.formats}
    names.update({"truth_trees": "truth_trees.csv", "truth_distractors": "truth_distractors.csv",
                  "truth_trajectory": "truth_trajectory.csv", "truth_gnss": "truth_gnss.csv",
                  "truth_beams": "truth_beams.npz", "truth_json": "truth.json"})
    summary["paths"] = {k: str(out / v) for k, v in names.items()}
    return summary


def write_atv_truth(out: Path, opt: ATVOptions, seed: int, stand: ATVStand, drive: Drive, track, ant_utm,
                    t_scan, pos, yprs, kinds, objs, E0, N0, sensor: LaserSensor, t_end: float, imu_bias) -> dict:
    """The truth files (module docstring) and the summary for truth.json."""
    tr = stand.trees
    path = pos[:, :2]
    dmin = distance_to_polyline(np.column_stack([tr["x"], tr["y"]]), path if len(path) > 1 else np.vstack([path, path]))
    d_scan = trunk_diameter_cm(tr, opt.laser_height_m)
    half = opt.stand_m / 2
    in_stand = (np.abs(tr["x"]) <= half) & (np.abs(tr["y"]) <= half)
    rows = [[int(i), float(x), float(y), float(x + E0), float(y + N0), float(d), float(ds), float(h), float(m),
             int(st), float(z), float(tp), float(le), float(q), int(p)]
            for i, x, y, d, ds, h, m, st, z, tp, le, q, p in zip(
                tr["tree_id"], tr["x"], tr["y"], tr["dbh_cm"], d_scan, tr["height_m"], dmin, in_stand, tr["z_ground"],
                tr["taper_cm_m"], tr["lean_deg"], tr["axis_ratio"], tr["plot"])]
    write_text(out / "truth_trees.csv", _csv(
        ["tree_id", "x", "y", "x_utm", "y_utm", "dbh_cm", "d_scan_cm", "height_m", "min_distance_to_path_m",
         "in_stand", "z_ground", "taper_cm_m", "lean_deg", "axis_ratio", "field_plot"], rows))
    ds = stand.distractors
    dxy = np.column_stack([ds["x"], ds["y"]]).reshape(-1, 2)
    d_in = (np.abs(dxy[:, 0]) <= half) & (np.abs(dxy[:, 1]) <= half)
    write_text(out / "truth_distractors.csv", _csv(
        ["id", "kind", "x", "y", "size_m", "height_m", "min_distance_to_path_m", "in_stand"],
        [[*r, float(m), int(i)] for r, m, i in zip(zip(*ds.values()), distance_to_polyline(dxy, path), d_in)]))
    speed = np.interp(t_scan, drive.t, drive.speed)
    write_text(out / "truth_trajectory.csv", _csv(
        ["t", "x", "y", "yaw_deg", "roll_deg", "pitch_deg", "x_utm", "y_utm", "speed_m_s", "z", "t_true"],
        [[CLOCK_START + opt.scan_stamp_offset_s + float(t), float(p[0]), float(p[1]), float(np.degrees(a[0])),
          float(np.degrees(a[2])), float(np.degrees(a[1])), float(p[0] + E0), float(p[1] + N0), float(v), float(p[2]),
          CLOCK_START + float(t)]
         for t, p, a, v in zip(t_scan, pos, yprs, speed)]))
    err = np.where(track.outage[:, None], np.nan, track.error_en)
    write_text(out / "truth_gnss.csv", _csv(
        ["t", "x_utm", "y_utm", "error_e_m", "error_n_m", "jump", "outage", "emitted", "sigma_reported_m"],
        [[CLOCK_START + float(t), float(u[0]), float(u[1]), None if np.isnan(e[0]) else float(e[0]),
          None if np.isnan(e[1]) else float(e[1]), int(j), int(o), int(m), float(s)]
         for t, u, e, j, o, m, s in zip(track.t, ant_utm, err, track.jump, track.outage, track.emitted, track.sigma_m)]))
    with atomic_path(out / "truth_beams.npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, t=CLOCK_START + opt.scan_stamp_offset_s + t_scan, kind=kinds, obj=objs)
    good = ~track.outage
    rmse = float(np.sqrt(np.mean(np.sum(track.error_en[good] ** 2, axis=1)))) if good.any() else float("nan")
    kinds_d = np.asarray(ds["kind"], object)
    n_dis = {name: int(np.sum(kinds_d == name)) for name in DISTRACTOR_KINDS.values()}
    n_dis_stand = {name: int(np.sum((kinds_d == name) & d_in)) for name in DISTRACTOR_KINDS.values()}
    driven = float(np.interp(t_end, drive.t, drive.s))
    trav = np.sum(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)) if len(pos) > 1 else 0.0
    hits = np.bincount(kinds.ravel(), minlength=7)
    return {
        "scenario": "atv-2d", "seed": seed, "epsg": EPSG, "E0": E0, "N0": N0, "site_lat_lon": list(SITE_LAT_LON),
        "frames": {"world": "x = easting − E0, y = northing − N0 (EPSG above), z up",
                   "laser": "x ahead, y left, z up; on the chassis, tilts with roll and pitch",
                   "attitude": "R = Rz(yaw) Ry(pitch) Rx(roll), laser → world; positive pitch = nose down, "
                               "positive roll = left side up",
                   "imu": "at the laser, rotated by imu_rpy_deg (R laser ← imu = Rz(yaw) Ry(pitch) Rx(roll))",
                   "gnss_antenna_in_laser_m": list(opt.antenna_offset_m),
                   "imu_rpy_deg_in_laser": list(opt.imu_rpy_deg),
                   "tf_static": {k: {"parent": "base_link", "xyz_m": [round(float(v), 9) for v in M[:3, 3]],
                                     "rpy_deg": [round(v, 9) for v in rpy_deg(M)]}
                                 for k, M in opt.mounts().items()}},
        "laser_mount": {"height_m": opt.laser_height_m, "forward_of_vehicle_centre_m": opt.laser_forward_m},
        "sensor": asdict(sensor), "n_beams": sensor.n_beams,
        "gnss": {**asdict(opt.dgps()), "bias_tau_s_drawn": track.tau_s, "raw_rmse_m": rmse,
                 "n_jump_epochs": int(track.jump.sum()), "n_outage_epochs": int(track.outage.sum()),
                 "n_fix_messages": int(track.emitted.sum())},
        "imu": {"rate_hz": opt.imu_rate_hz, "gravity_m_s2": GRAVITY, "gyro_noise_rad_s": opt.gyro_noise_rad_s,
                "accel_noise_m_s2": opt.accel_noise_m_s2, **imu_bias},
        "timing": {"gnss_latency_s": opt.gnss_latency_s, "scan_stamp_offset_s": opt.scan_stamp_offset_s,
                   "imu_time_offset_s": opt.imu_time_offset_s,
                   "gnss_latency_to_laser_s": round(opt.gnss_latency_s - opt.scan_stamp_offset_s, 6),
                   "imu_offset_to_laser_s": round(opt.imu_time_offset_s - opt.scan_stamp_offset_s, 6),
                   "note": "stamp = instant + offset; truth_trajectory.csv t = the scan's stamp, t_true its "
                           "instant; truth_gnss.csv t = the epoch"},
        "topics": {"laser": "/scan", "gnss": "/gnss/fix", "imu": "/imu/data"},
        "clock_start_s": CLOCK_START, "log_s": round(t_end, 3), "drive_s": round(float(drive.t[-1]), 3),
        "loop_length_m": round(drive.loop_length_m, 2), "laps": opt.laps,
        "drive_length_m": round(driven, 2), "path_length_m": round(float(trav), 2),
        "loop_start_t": CLOCK_START, "loop_end_t": [CLOCK_START + float(v) for v in drive.lap_times],
        "closed_loop": bool(t_end >= drive.lap_times[0]),
        "ground": {"slope_deg": ground_slope(stand), "undulation_m": opt.undulation_m, "bump_m": opt.bump_m},
        "roll_deg_max": float(np.degrees(np.abs(yprs[:, 2]).max())) if len(yprs) else 0.0,
        "pitch_deg_max": float(np.degrees(np.abs(yprs[:, 1]).max())) if len(yprs) else 0.0,
        "speed_m_s_max": float(speed.max()) if len(speed) else 0.0,
        "n_scans": len(t_scan), "n_trees": len(tr["x"]), "n_trees_in_stand": int(in_stand.sum()),
        "n_trees_within_15m": int(np.sum(dmin <= 15.0)), "n_distractors": n_dis,
        "n_distractors_in_stand": n_dis_stand,
        "stems_per_ha": round(float(in_stand.sum()) / (opt.stand_m ** 2 / 1e4), 1),
        "beam_hits": {KIND_NAMES[i]: int(hits[i]) for i in range(len(hits))},
        "options": asdict(opt),
    }


def ground_slope(stand: ATVStand) -> float:
    """The slope of the plane fitted to the trees' ground heights, degrees."""
    x, y, z = stand.trees["x"], stand.trees["y"], stand.trees["z_ground"]
    if len(x) < 3:
        return 0.0
    (a, b, _), *_ = np.linalg.lstsq(np.column_stack([x, y, np.ones_like(x)]), z, rcond=None)
    return float(np.degrees(np.arctan(np.hypot(a, b))))


__all__ = ["ATVOptions", "run_atv", "make_ground", "road_loop", "build_atv_stand", "make_drive", "imu_samples",
           "speed_profile", "canopy_density", "trunk_diameter_cm", "distance_to_polyline", "world_origin",
           "Ground", "Drive", "ATVStand", "CLOCK_START", "EPSG"]
