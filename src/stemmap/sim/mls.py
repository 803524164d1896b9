"""Scenario ``mls-loop``: a handheld VLP-16 + IMU walked once around a plot, as its raw log.

The world (world frame: x up the slope, z up, origin at the plot centre): a mildly sloped
(5–10°, by the seed), undulating ground with micro-relief and litter (:mod:`.terrain`); the
stand of a real tally plot (:mod:`.stand`: stems with taper, lean, ovality and bark furrows,
branches, porous crowns, shrubs, saplings, dead wood), surrounded by more trees of the same
plot out to ``surround_m`` (35 m). The plot of the truth is the circle of ``plot_radius_m``
(23 m: the tallies give 40–80 trees in it).

The walk (:class:`Walk`): a smooth closed loop around the plot centre (mean radius 0.75 × the
plot radius, two or three random lobes, bent round the stems it would hit, ~100–120 m long),
walked once at ~1.2 m/s with slow speed changes and a couple of slow-downs, after and before
``still_s`` of standing still (so the start and end poses are close: a loop closure is
possible). The scanner is carried ``carry_height_m`` (1.6 m) above the ground with the gait:
bobbing ±3 cm at the step frequency (speed / 0.6 m stride ≈ 2 Hz), side sway ±2 cm and roll
±3 cm… ±``sway_deg`` (4°) at half of it, pitch at the step frequency, slow roll/pitch/yaw
wander, the heading along the loop. All six pose channels are sampled at 1 kHz and
interpolated by cubic splines; poses, velocities, accelerations and angular rates come from
the same splines, so the IMU agrees with the poses.

The log (:mod:`.velodyne`, :mod:`.rosbag_out`): every firing has its own pose; one
PointCloud2 per sweep (10 Hz) in the sensor frame at each point's time (not de-skewed); an
IMU at 200 Hz (angular velocity with a bias of ~``gyro_bias_rad_s`` per axis, a slow bias
random walk and white noise; specific force including gravity, with bias and noise), mounted at
the lidar but rotated by ``imu_rpy_deg`` (roll, pitch, yaw of the IMU in the lidar's frame,
R = Rz Ry Rx): its samples are in its own frame, and ``/tf_static`` says so (base_link =
velodyne → imu).
Clock: ``CLOCK_START`` (1.7e9 s) at the first firing, for both topics and the map's gps_time.

The lidar (``sensor``, :mod:`.lidar`): ``vlp16`` (the default, above), or an Ouster ``os0-64``
(64 beams over ±45°, ~50 m) or ``os1-128`` (128 beams over ±22.5°, ~120 m), 1024 columns at
10 Hz, written as ouster-ros does (:mod:`.rosbag_out`: organized clouds on ``/ouster/points``,
frame ``os_sensor``, ``t`` in ns); ``noise_m``, ``max_range_m`` and ``divergence_mrad`` are the
sensor's datasheet values unless given, ``azimuth_step_deg`` sets its columns (360 / step).
The cost grows with the beams: an os0-64 sweep at 1024 columns costs ~3 VLP-16 sweeps at 0.2°
(~2.6 s of one core), at 256 columns ~1.8 (the per-block casting does not shrink with the columns).

The map (``map.laz``): every sweep's points placed with the true poses plus a drift (a smooth
random walk of the pose error, largest ``drift_m`` in translation (z: a third of it) and
``drift_deg`` in heading (roll/pitch: a fifth), zero at the start and, as in a finished SLAM map
whose loop was closed, back to zero where the loop ends), voxel-filtered at
``voxel_m`` (first point of each voxel), with gps_time and intensity, in the MAP frame.
The poses the map was built with are in ``map_trajectory.tum``.

Defaults and cost: the default walk (the whole loop, ~90 s, 0.2° azimuth = the real sensor,
~28.8 k beams and ~22 k returns per sweep) is ~900 sweeps and takes minutes on two cores (see
``truth.json['seconds']``); ``duration_s`` (walk only the first seconds of the loop) and
``azimuth_step_deg`` (e.g. 0.8: a quarter of the beams) make short test logs. The bags are
~0.7 GB each for the default walk (uncompressed, like the driver's output).

Left out: the operator's body (a real handheld log has it in a sector behind), the VLP-16's
dual-return mode and its 12.7 × 9.5 mm exit aperture (the footprint is the 3 mrad divergence
alone), intensity saturation on retro-reflectors, IMU scale-factor errors and the sensor's
clock drift.
"""
from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from ..cloud import Cloud
from ..errors import StemmapError
from ..io import write_cloud
from ..io.atomic import atomic_path, write_text
from ..io.tum import write_tum
from ..parallel import cpu_count
from ..progress import no_step
from .raycast import BRANCH, FOLIAGE, STEM, build_scene
from .pcap_out import PcapWriter
from .rosbag_out import OUSTER_DTYPE, POINT_DTYPE, LogWriter, pack_ouster
from .scenarios import _csv, check_options, clear_stations, write_truth_trees
from .stand import build_stand
from .terrain import make_terrain
from .lidar import AMBIENT_STREAM, SENSORS, make_sensor, ouster_ambient, ouster_signal
from .velodyne import SceneIndex, firing_pattern, sweep

CLOCK_START = 1_700_000_000.0  # s, sim time of the first firing
GRAVITY = 9.81                 # m/s²


@dataclass
class MLSOptions:
    """Options of the ``mls-loop`` scenario (all optional; units in the names or comments)."""
    duration_s: float | None = None     # log length, s (None: the whole loop, ~90 s)
    sensor: str = "vlp16"               # the lidar (.lidar.SENSORS): vlp16, os0-64 or os1-128
    azimuth_step_deg: float | None = None  # between firings / columns (None: the sensor's, VLP-16 0.2; 0.8 for tests)
    plot_radius_m: float = 23.0         # the truth's plot (in_plot), m
    loop_radius_m: float | None = None  # mean radius of the walked loop (None: 0.75 × plot_radius_m), m
    surround_m: float = 35.0            # trees out to this distance from the plot centre, m
    slope_deg: float | None = None      # ground slope (None: random 5–10° by the seed)
    undulation_m: float | None = None   # ground undulation amplitude (None: random 0.1–0.3 m)
    micro_m: float = 0.02               # σ of the micro-relief, m
    litter: bool = True
    walk_speed_mps: float = 1.2         # mean walking speed, m/s
    still_s: float = 1.0                # standing still at the start and at the end, s
    carry_height_m: float = 1.6         # scanner above the ground, m
    sway_deg: float = 4.0               # largest roll from the gait and wander, degrees
    bob_m: float = 0.03                 # vertical bobbing amplitude, m
    stride_m: float = 0.6               # step length (step frequency = speed / stride), m
    noise_m: float | None = None        # range noise σ (None: the sensor's, VLP-16 0.015), m
    max_range_m: float | None = None    # sensor range (None: the sensor's, VLP-16 100), m
    divergence_mrad: float | None = None  # beam divergence (None: the sensor's, VLP-16 3.0), mrad
    sub_rays: int = 8                   # footprint rays at depth edges (1: no footprint)
    block_deg: float = 10.0             # azimuth block cast from one pose, degrees
    imu_rate_hz: float = 200.0
    imu_rpy_deg: tuple[float, float, float] = (180.0, 0.0, -90.0)  # the IMU's roll, pitch, yaw in the lidar's frame (R = Rz Ry Rx), degrees
    gyro_bias_rad_s: float = 0.005      # σ of the constant gyro bias per axis, rad/s
    gyro_noise_rad_s: float = 0.003     # white noise per sample, rad/s
    accel_bias_m_s2: float = 0.05       # σ of the constant accelerometer bias per axis, m/s²
    accel_noise_m_s2: float = 0.03      # white noise per sample, m/s²
    drift_m: float = 0.03               # largest translation error of the map poses, m
    drift_deg: float = 0.15             # largest heading error of the map poses, degrees
    voxel_m: float = 0.01               # voxel filter of map.laz, m
    path_clearance_m: float = 0.6       # the walk keeps this clear of stems; shrubs, saplings, dead wood cleared, m
    shrubs_per_ha: float = 300.0
    saplings_per_ha: float = 150.0
    near_stem_shrub_fraction: float = 0.35
    deadwood_per_ha: float = 120.0
    max_lean_deg: float = 5.0
    swell_max: float = 0.3              # largest butt swell of a tree (relative radius at the base)
    swell_m: float = 0.4                # length along the stem over which the butt swell fades (1/e), m
    bark_mm: float | None = None
    branches: bool = True
    write_point_truth: bool = True      # map_truth.npz: kind and object of every map point
    pcap: bool = False                  # also log.pcap: the same sweeps as a Velodyne capture (~1 MB per s of log)
    workers: int = 0                    # processes for the sweeps (0: one per core)

    def __post_init__(self):
        if self.duration_s is not None and self.duration_s <= 0.2:
            raise StemmapError("duration_s must be > 0.2 s")
        if self.sensor not in SENSORS:
            raise StemmapError(f"unknown sensor {self.sensor!r}: choose one of {', '.join(SENSORS)}")
        if self.pcap and self.sensor != "vlp16":
            raise StemmapError(f"pcap writes a Velodyne capture; the {self.sensor} is logged to the bags only")
        spec = SENSORS[self.sensor]  # the datasheet's values where none is given
        if self.azimuth_step_deg is None:
            self.azimuth_step_deg = 360.0 / spec["columns"]
        for name in ("noise_m", "max_range_m", "divergence_mrad"):
            if getattr(self, name) is None:
                setattr(self, name, spec[name])
        if not 5 <= self.plot_radius_m <= 60 or self.surround_m < self.plot_radius_m:
            raise StemmapError("plot_radius_m must be within 5–60 m and surround_m >= plot_radius_m")
        if self.slope_deg is not None and not 0 <= self.slope_deg < 30:
            raise StemmapError("slope_deg must be within 0–30 degrees")
        if not 0.3 <= self.walk_speed_mps <= 3:
            raise StemmapError("walk_speed_mps must be within 0.3–3 m/s")
        if self.voxel_m <= 0 or self.imu_rate_hz <= 0:
            raise StemmapError("voxel_m and imu_rate_hz must be > 0")
        try:
            rpy = tuple(float(v) for v in self.imu_rpy_deg)
        except (TypeError, ValueError):
            rpy = ()
        if len(rpy) != 3 or not all(np.isfinite(rpy)) or max(map(abs, rpy)) > 360:
            raise StemmapError("imu_rpy_deg must be three angles within ±360 degrees")
        self.imu_rpy_deg = rpy

    def imu_mount(self) -> np.ndarray:
        """The IMU's 4×4 pose in the lidar's frame (at the lidar, rotated)."""
        from ..io.tf import pose
        return pose(rpy=self.imu_rpy_deg)


def option_names() -> list[str]:
    return [f.name for f in fields(MLSOptions)]


# ------------------------------------------------------------------ the walk

def loop_path(rng: np.random.Generator, stems: np.ndarray, radius: float, clearance: float,
              n: int = 1200) -> np.ndarray:
    """A smooth closed loop (n, 2) around the origin, mean radius ``radius``, bent round the
    stems (x, y, r) so that it stays ``clearance`` off their surfaces."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a2, a3 = rng.uniform(0.04, 0.12), rng.uniform(0.06, 0.15)
    p2, p3 = rng.uniform(0, 2 * np.pi, 2)
    r = radius * (1 + a2 * np.cos(2 * phi + p2) + a3 * np.cos(3 * phi + p3))
    xy = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    near = stems[np.abs(np.hypot(stems[:, 0], stems[:, 1]) - radius) < radius * 0.4 + 3]
    c = near[:, 2] + clearance
    for _ in range(60):  # push off the stems, smooth, until clear
        d = xy[:, None, :] - near[None, :, :2]
        dist = np.maximum(np.linalg.norm(d, axis=2), 1e-6)
        push = np.clip(c[None, :] + 0.05 - dist, 0, None)
        if not push.any():
            break
        xy = xy + np.sum(push[..., None] * d / dist[..., None], axis=1)
        xy = gaussian_filter1d(xy, 2.0, axis=0, mode="wrap")
    if rng.random() < 0.5:
        xy = xy[::-1]
    return np.roll(xy, -int(rng.integers(n)), axis=0)


def _slow(rng: np.random.Generator, t: np.ndarray, periods=(3.0, 12.0), k: int = 3) -> np.ndarray:
    """Slow wander in [-1, 1]: a few sinusoids of random periods and phases."""
    per = rng.uniform(*periods, k)
    a = rng.dirichlet(np.ones(k))
    ph = rng.uniform(0, 2 * np.pi, k)
    return np.sum(a[:, None] * np.sin(2 * np.pi * t[None, :] / per[:, None] + ph[:, None]), axis=0)


@dataclass
class Walk:
    """The true sensor trajectory (world frame) as cubic splines of x, y, z, yaw, pitch, roll
    (intrinsic z-y'-x'': R = Rz(yaw) Ry(pitch) Rx(roll), sensor → world)."""
    spline: CubicSpline
    t_end: float
    length_m: float

    def pose(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 3) and rotations (n, 3, 3) at times ``t`` (s from the start)."""
        v = self.spline(np.atleast_1d(np.asarray(t, float)))
        return v[:, :3], Rotation.from_euler("ZYX", v[:, 3:6]).as_matrix()

    def imu(self, t) -> tuple[np.ndarray, np.ndarray]:
        """True angular velocity and specific force (incl. gravity) in the sensor frame."""
        t = np.atleast_1d(np.asarray(t, float))
        v, dv, ddv = self.spline(t), self.spline(t, 1), self.spline(t, 2)
        pitch, roll = v[:, 4], v[:, 5]
        dy, dp, dr = dv[:, 3], dv[:, 4], dv[:, 5]
        omega = np.column_stack([dr - dy * np.sin(pitch),
                                 dp * np.cos(roll) + dy * np.sin(roll) * np.cos(pitch),
                                 -dp * np.sin(roll) + dy * np.cos(roll) * np.cos(pitch)])
        R = Rotation.from_euler("ZYX", v[:, 3:6]).as_matrix()
        acc = ddv[:, :3] + np.array([0.0, 0.0, GRAVITY])
        return omega, np.einsum("iba,ib->ia", R, acc)


def make_walk(rng: np.random.Generator, terrain, path_xy: np.ndarray, opt: MLSOptions, dt: float = 1e-3) -> Walk:
    """Walk the closed ``path_xy`` once (see the module docstring)."""
    closed = np.vstack([path_xy, path_xy[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    L = float(s_knots[-1])
    curve = CubicSpline(s_knots, closed, bc_type="periodic")
    r_v, r_dip, r_ph, r_sl = rng.spawn(4)

    # speed: slow changes, slow-downs, a smooth start, braking to a stop at the loop's end
    v0 = opt.walk_speed_mps
    T1, T2 = r_v.uniform(15, 30), r_v.uniform(5, 10)
    q1, q2 = r_v.uniform(0, 2 * np.pi, 2)
    t_guess = L / v0 + 2 * opt.still_s + 10
    dips = r_dip.uniform(opt.still_s + 5, max(opt.still_s + 6, L / v0 - 5), 2)
    ramp, brake = 1.5, 1.5

    def v_walk(t):
        v = v0 * (1 + 0.12 * np.sin(2 * np.pi * t / T1 + q1) + 0.08 * np.sin(2 * np.pi * t / T2 + q2))
        for tc in dips:
            v = v * (1 - 0.45 * np.exp(-((t - tc) / 1.2) ** 2))
        x = np.clip((t - opt.still_s) / ramp, 0, 1)
        return v * x * x * (3 - 2 * x)

    n_max = int(t_guess * 3 / dt)
    tt = np.arange(n_max) * dt
    vw = v_walk(tt)
    s = np.zeros(n_max)
    v = np.zeros(n_max)
    si = 0.0
    stop = n_max - 1
    for i in range(1, n_max):  # braking depends on the distance left: integrate step by step
        rem = L - si
        vi = min(vw[i], vw[i] * np.sqrt(max(rem, 0.0) / brake) + 1e-3) if rem < brake else vw[i]
        si = min(L, si + vi * dt)
        s[i], v[i] = si, vi
        if si >= L:
            stop = i
            break
    n_end = stop + int(round(opt.still_s / dt)) + 1
    tt = np.arange(n_end) * dt
    s = np.concatenate([s[:stop + 1], np.full(n_end - stop - 1, L)])
    v = np.concatenate([v[:stop + 1], np.zeros(n_end - stop - 1)])
    s = gaussian_filter1d(s, 20, mode="nearest")  # 20 ms: no jerk spikes at the ramps
    w = np.clip(gaussian_filter1d(v, 50, mode="nearest") / v0, 0, 1.3)  # gait intensity

    # the gait and the wander
    c = curve(s % L)
    tan = curve(s % L, 1)
    fine = np.linspace(0, L, int(L / 0.05) + 1)
    tf = curve(fine, 1)
    head_fine = np.unwrap(np.arctan2(tf[:, 1], tf[:, 0]))
    heading = np.interp(s, fine, head_fine)
    nrm = np.column_stack([-tan[:, 1], tan[:, 0]]) / np.maximum(np.linalg.norm(tan, axis=1), 1e-9)[:, None]
    return Walk(gait(terrain, opt, tt, s, w, c, nrm, heading, r_ph, r_sl), float(tt[-1]), L)


def gait(terrain, opt, tt: np.ndarray, s: np.ndarray, w: np.ndarray, c: np.ndarray, nrm: np.ndarray,
         heading: np.ndarray, r_ph: np.random.Generator, r_sl: np.random.Generator) -> CubicSpline:
    """The carried scanner's pose along a walked line (times ``tt``, distance walked ``s``, gait
    intensity ``w``, centre ``c`` with its left normal ``nrm`` and heading): bobbing at the step
    frequency, side sway and roll at half of it, pitch, slow wander; a spline of (x, y, z, yaw,
    pitch, roll). ``opt``: stride_m, sway_deg, carry_height_m, bob_m."""
    step = 2 * np.pi * s / opt.stride_m
    ph = r_ph.uniform(0, 2 * np.pi, 6)
    sway = np.radians(opt.sway_deg)
    xy = c + nrm * (0.02 * np.sin(step / 2 + ph[0]) * w)[:, None]
    z = (terrain.z_smooth_at(c) + opt.carry_height_m + opt.bob_m * np.sin(step + ph[1]) * w
         + 0.03 * _slow(r_sl, tt, (6, 20)))
    yaw = heading + (np.radians(1.5) * np.sin(step / 2 + ph[2]) + np.radians(4) * _slow(r_sl, tt, (4, 12))) * w
    roll = (0.75 * sway * np.sin(step / 2 + ph[3]) + 0.25 * sway * _slow(r_sl, tt)) * w
    pitch = (0.4 * sway * np.sin(step + ph[4]) + 0.5 * sway * _slow(r_sl, tt)) * w
    return CubicSpline(tt, np.column_stack([xy, z, yaw, pitch, roll]))


def drift_model(rng: np.random.Generator, t_end: float, drift_m: float, drift_deg: float):
    """The map's pose error as a function of time: the integral of a slowly wandering error
    rate (odometry drift grows with the distance walked), zero at the start, scaled to at most
    ``drift_m`` (horizontal; z a third) and ``drift_deg`` (heading; roll, pitch a fifth).
    The map is a finished SLAM map of a loop: its loop closure has brought the error back to
    zero at ``t_end`` (a bridge: the drift minus its linear share of the end error), so what is
    left is the residual between the loop's ends, largest halfway.
    Returns ``f(t) -> (n, 6)``: translation (m) and rotation vector (rad)."""
    knots = np.arange(0.0, t_end + 10.0, 10.0)
    rate = CubicSpline(knots, rng.standard_normal((len(knots), 6)) + rng.standard_normal(6))
    tt = np.linspace(0.0, t_end + 10.0, 2000)
    r = rate(tt)
    w = np.vstack([np.zeros(6), np.cumsum((r[1:] + r[:-1]) / 2 * np.diff(tt)[:, None], axis=0)])
    w -= np.minimum(tt / t_end, 1.0)[:, None] * np.array([np.interp(t_end, tt, w[:, i]) for i in range(6)])
    inside = tt <= t_end
    sc_t = drift_m / max(np.linalg.norm(w[inside, :2], axis=1).max(), 1e-12)
    sc_r = np.radians(drift_deg) / max(np.abs(w[inside, 5]).max(), 1e-12)
    w = w * np.array([sc_t, sc_t, sc_t / 3, sc_r / 5, sc_r / 5, sc_r])

    def f(t):
        t = np.atleast_1d(np.asarray(t, float))
        return np.column_stack([np.interp(t, tt, w[:, i]) for i in range(6)])
    return f


# ------------------------------------------------------------------ the sweeps (in worker processes)

_STATE = None


def _sweep_job(k: int):
    index, walk, sensor, rngs = _STATE
    _, _, t_fire = firing_pattern(sensor)
    t0 = k * sensor.period_s
    p, R = walk.pose(t0 + t_fire)
    s = sweep(index, p, R, sensor, rngs[k])
    return k, s.xyz, s.intensity, s.ring, s.time, s.firing.astype(np.int32), s.world, s.kind, s.obj, s.range_m


def _sweeps(n: int, workers: int, state):
    """Sweeps 0..n-1 in order, on ``workers`` forked processes."""
    global _STATE
    _STATE = state
    try:
        if workers <= 1 or n < 8 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
            for k in range(n):
                yield _sweep_job(k)
        else:
            with mp.get_context("fork").Pool(workers) as pool:
                yield from pool.imap(_sweep_job, range(n), chunksize=2)
    finally:
        _STATE = None


def voxel_first(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the first point in each voxel of size ``voxel`` (in input order)."""
    ijk = np.floor((xyz - xyz.min(axis=0)) / voxel).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 2] * dims[1] + ijk[:, 1]) * dims[0] + ijk[:, 0]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


# ------------------------------------------------------------------ the scenario

def run_mls(scenario: str, out_dir: str | Path, seed: int = 0, plot=None, steps=None, **options) -> dict:
    """Simulate the ``mls-loop`` scenario into ``out_dir``: log_ros2/, log.bag (and log.pcap with
    ``pcap``), map.laz, truth_trajectory.tum, map_trajectory.tum, truth_trees.csv, truth_saplings.csv,
    truth_ground.npz, truth_stations.csv, map_truth.npz, truth.json. Returns the summary."""
    if scenario != "mls-loop":
        raise StemmapError(f"unknown scenario {scenario!r}")
    check_options(options, option_names())
    opt = MLSOptions(**options)
    t_start = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r_ter, r_stand, r_path, r_walk, r_scan, r_imu, r_drift, r_slope = np.random.default_rng(seed).spawn(8)
    step = steps.step if steps is not None else no_step
    sensor = make_sensor(opt.sensor, azimuth_step_deg=opt.azimuth_step_deg, max_range_m=opt.max_range_m,
                         noise_m=opt.noise_m, divergence_mrad=opt.divergence_mrad, sub_rays=opt.sub_rays,
                         block_deg=opt.block_deg)
    ouster = opt.sensor != "vlp16"
    topic, frame = ("/ouster/points", "os_sensor") if ouster else ("/velodyne_points", "velodyne")

    with step("Building the stand and the walk"):
        slope = float(r_slope.uniform(5.0, 10.0)) if opt.slope_deg is None else float(opt.slope_deg)
        half = opt.surround_m + 15.0
        terrain = make_terrain(r_ter, (-half, half, -half, half), slope, opt.undulation_m, opt.micro_m, opt.litter)
        stand = build_stand(r_stand, terrain, plot, surround_m=opt.surround_m, shrubs_per_ha=opt.shrubs_per_ha,
                            saplings_per_ha=opt.saplings_per_ha, near_stem_shrub_fraction=opt.near_stem_shrub_fraction,
                            max_lean_deg=opt.max_lean_deg, bark_m=None if opt.bark_mm is None else opt.bark_mm / 1000,
                            branches=opt.branches, deadwood_per_ha=opt.deadwood_per_ha,
                        swell_max=opt.swell_max, swell_m=opt.swell_m)
        stems = np.array([[t.x, t.y, t.dbh_cm / 200] for t in stand.trees] +
                         [[s.x, s.y, s.dbh_cm / 200] for s in stand.saplings]).reshape(-1, 3)
        radius = 0.75 * opt.plot_radius_m if opt.loop_radius_m is None else float(opt.loop_radius_m)
        path = loop_path(r_path, stems[:len(stand.trees)], radius, opt.path_clearance_m)
        walk = make_walk(r_walk, terrain, path, opt)
        dense = walk.spline(np.arange(0, walk.t_end, 0.05))[:, :2]
        stand = clear_stations(stand, dense, opt.path_clearance_m)
        scene = build_scene(stand, terrain, chunk_m=5.0, band_m=4.0)
        index = SceneIndex(scene)
        # MAP frame: origin at the first pose, levelled, x along the initial heading
        y0 = float(walk.spline(0.0)[3])
        p0 = walk.spline(0.0)[:3]
        R_mw = Rotation.from_euler("z", -y0).as_matrix()
        T_mw = np.eye(4)
        T_mw[:3, :3], T_mw[:3, 3] = R_mw, -R_mw @ p0

    t_log = walk.t_end if opt.duration_s is None else min(float(opt.duration_s), walk.t_end)
    n_sweeps = int(np.floor(t_log / sensor.period_s + 1e-9))
    t_log = n_sweeps * sensor.period_s
    drift = drift_model(r_drift, walk.t_end, opt.drift_m, opt.drift_deg)  # over the whole loop

    # the IMU: true rates from the splines + bias (constant + slow random walk) + white noise
    n_imu = int(np.floor(t_log * opt.imu_rate_hz + 1e-9))
    t_imu = np.arange(n_imu) / opt.imu_rate_hz
    om, fs = walk.imu(t_imu)
    R_li = opt.imu_mount()[:3, :3]
    om, fs = om @ R_li, fs @ R_li  # into the IMU's frame: v_imu = R_liᵀ v_lidar, row by row
    rb = r_imu.spawn(4)
    dt_imu = 1.0 / opt.imu_rate_hz
    b_g = rb[0].normal(0, opt.gyro_bias_rad_s, 3) + np.cumsum(rb[0].normal(0, 1e-4 * np.sqrt(dt_imu), (n_imu, 3)), axis=0)
    b_a = rb[1].normal(0, opt.accel_bias_m_s2, 3) + np.cumsum(rb[1].normal(0, 1e-3 * np.sqrt(dt_imu), (n_imu, 3)), axis=0)
    gyro = om + b_g + rb[2].normal(0, opt.gyro_noise_rad_s, (n_imu, 3))
    acc = fs + b_a + rb[3].normal(0, opt.accel_noise_m_s2, (n_imu, 3))

    # the sweeps, streamed into the bags; the map accumulated
    trees = {t.tree_id: t for t in stand.trees}
    top_z = np.full(max(trees) + 1 if trees else 1, np.inf)
    for t in stand.trees:
        top_z[t.tree_id] = t.z_ground + t.height_m
    top_hits = np.zeros(len(top_z), np.int64)
    parts = {"xyz": [], "time": [], "intensity": [], "kind": [], "obj": []}
    stamps, n_points = [], []
    workers = cpu_count() if opt.workers <= 0 else opt.workers
    rngs = r_scan.spawn(max(n_sweeps, 1))
    i_imu = 0
    with step(f"Walking the loop: {n_sweeps} sweeps", total=n_sweeps) as advance, \
            LogWriter(out / "log_ros2", out / "log.bag", cloud_topic=topic, cloud_frame=frame,
                      mounts={"imu": opt.imu_mount()}, t_start=CLOCK_START,
                      record=OUSTER_DTYPE if ouster else POINT_DTYPE) as log, \
            (PcapWriter(out / "log.pcap", sensor, CLOCK_START) if opt.pcap else contextlib.nullcontext()) as pcap:
        for k, xyz, inten, ring, tau, fj, world, kind, obj, rng_m in _sweeps(n_sweeps, workers,
                                                                          (index, walk, sensor, rngs)):
            t0 = k * sensor.period_s
            first = float(tau.min()) if len(tau) else 0.0
            stamp = t0 + first
            t_rec = t0 + sensor.period_s
            while i_imu < n_imu and t_imu[i_imu] <= t_rec:
                log.imu(CLOCK_START + t_imu[i_imu], gyro[i_imu], acc[i_imu], opt.gyro_noise_rad_s ** 2,
                        opt.accel_noise_m_s2 ** 2)
                i_imu += 1
            if ouster:  # organized, t in ns after the first column with a return (the stamp)
                _, _, t_col = firing_pattern(sensor)
                t_ns = np.round(np.maximum(t_col - first, 0.0) * 1e9).astype(np.uint32)
                amb = ouster_ambient(sensor, ring, fj, np.random.default_rng([seed, k, AMBIENT_STREAM]))
                data = pack_ouster(sensor.n_beams, sensor.n_firings, fj, ring, xyz, ouster_signal(inten, rng_m),
                                   inten.astype(np.uint16), rng_m, t_ns, amb)
                log.cloud_data(CLOCK_START + t_rec, CLOCK_START + stamp, data, sensor.n_beams)
            else:
                log.cloud(CLOCK_START + t_rec, CLOCK_START + stamp, xyz, inten, ring, (tau - first).astype(np.float32))
            if pcap is not None:
                pcap.sweep(k, xyz, inten, ring, fj)
            stamps.append(stamp)
            n_points.append(len(xyz))
            # the map: true firing pose + the drift of this sweep
            _, _, t_fire = firing_pattern(sensor)
            p_w, _ = walk.pose(t0 + t_fire)
            p_m = p_w[fj] @ R_mw.T + T_mw[:3, 3]
            x_m = world @ R_mw.T + T_mw[:3, 3]
            e = drift(t0 + sensor.period_s / 2)[0]
            Rd = Rotation.from_rotvec(e[3:]).as_matrix()
            parts["xyz"].append(p_m + e[:3] + (x_m - p_m) @ Rd.T)
            parts["time"].append(t0 + tau)
            parts["intensity"].append(inten.astype(np.uint16))
            parts["kind"].append(kind)
            parts["obj"].append(obj)
            tree_part = np.isin(kind, (STEM, BRANCH, FOLIAGE)) & (obj < len(top_z))
            hi = tree_part & (world[:, 2] >= top_z[np.where(tree_part, obj, 0)] - 1.0)
            top_hits += np.bincount(obj[hi], minlength=len(top_z))[:len(top_z)]
            advance(1)
        while i_imu < n_imu:
            log.imu(CLOCK_START + t_imu[i_imu], gyro[i_imu], acc[i_imu], opt.gyro_noise_rad_s ** 2,
                    opt.accel_noise_m_s2 ** 2)
            i_imu += 1
        counts = dict(log.counts)
        if pcap is not None:
            counts["pcap"] = dict(pcap.counts)

    with step("Writing the map"):
        xyz = np.concatenate(parts.pop("xyz")) if n_sweeps else np.zeros((0, 3))
        keep = voxel_first(xyz, opt.voxel_m) if len(xyz) else np.zeros(0, np.intp)
        cat = {k: np.concatenate(v)[keep] if n_sweeps else np.zeros(0) for k, v in parts.items()}
        n_raw = len(xyz)
        write_cloud(out / "map.laz", Cloud(xyz[keep], np.zeros(3),
                                           {"intensity": cat["intensity"].astype(np.uint16),
                                            "gps_time": CLOCK_START + cat["time"]}, source="map.laz"))
        if opt.write_point_truth:
            with atomic_path(out / "map_truth.npz") as tmp:
                with open(tmp, "wb") as f:
                    np.savez_compressed(f, kind=cat["kind"].astype(np.uint8), obj=cat["obj"].astype(np.int32))
        del xyz, cat, parts

    with step("Writing the truth"):
        ts = np.asarray(stamps)
        p_w, R_w = walk.pose(ts) if len(ts) else (np.zeros((0, 3)), np.zeros((0, 3, 3)))
        p_m, R_m = p_w @ R_mw.T + T_mw[:3, 3], np.einsum("ab,ibc->iac", R_mw, R_w)
        write_tum(out / "truth_trajectory.tum", CLOCK_START + ts, p_m, Rotation.from_matrix(R_m).as_quat(),
                  "t x y z qx qy qz qw (true sensor poses, MAP frame)")
        e = drift(ts) if len(ts) else np.zeros((0, 6))
        R_e = np.einsum("iab,ibc->iac", Rotation.from_rotvec(e[:, 3:]).as_matrix(), R_m) if len(ts) else R_m
        write_tum(out / "map_trajectory.tum", CLOCK_START + ts, p_m + e[:, :3], Rotation.from_matrix(R_e).as_quat(),
                  "t x y z qx qy qz qw (poses map.laz was built with)")
        write_truth_trees(out, stand, R_mw, T_mw[:3, 3], top_visible=lambda t: top_hits[t.tree_id] >= 3,
                          in_plot=lambda t: np.hypot(t.x, t.y) <= opt.plot_radius_m, in_belt=lambda t: False)
        # the map as the one "station" of the output frame (for load_truth), and the ground
        write_text(out / "truth_stations.csv", _csv(
            ["station", "file", "x", "y", "z", "yaw_deg", "roll_deg", "pitch_deg"]
            + [f"m{r}{c}" for r in range(4) for c in range(4)],
            [["map", "map.laz", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *[float(v) for v in np.eye(4).ravel()]]]))
        g = np.arange(-opt.surround_m, opt.surround_m + 1e-9, 0.5)
        gx, gy = np.meshgrid(g, g)
        gxy = np.column_stack([gx.ravel(), gy.ravel()])
        gxy = gxy[np.hypot(*gxy.T) <= opt.surround_m]
        gp = np.column_stack([gxy, terrain.z_smooth_at(gxy)]) @ R_mw.T + T_mw[:3, 3]
        with atomic_path(out / "truth_ground.npz") as tmp:
            with open(tmp, "wb") as f:
                relief = np.clip(np.round((terrain.z - terrain.z_smooth) * 1000), -127, 127).astype(np.int8)
                np.savez_compressed(f, waves=terrain.waves, relief_mm=relief, x0=terrain.x0, y0=terrain.y0,
                                    dx=terrain.dx, slope_deg=slope, T_world_to_out=T_mw, xyz_smooth=gp)

    e_end = drift(t_log)[0] if n_sweeps else np.zeros(6)
    centre = T_mw[:3, 3]
    p_first, _ = walk.pose(0.0)
    p_last, _ = walk.pose(t_log)
    summary = {
        "scenario": scenario, "seed": seed, "plot": stand.plot, "slope_deg": slope,
        "plot_centre_xy": [float(centre[0]), float(centre[1])], "plot_radius_m": opt.plot_radius_m,
        "n_trees": len(stand.trees), "n_trees_in_plot": int(sum(np.hypot(t.x, t.y) <= opt.plot_radius_m for t in stand.trees)),
        "n_saplings": len(stand.saplings), "n_shrubs": len(stand.shrubs),
        "loop_length_m": round(walk.length_m, 2), "walk_s": round(walk.t_end, 3), "log_s": round(t_log, 3),
        "closed_loop": bool(opt.duration_s is None or opt.duration_s >= walk.t_end),
        "start_end_distance_m": float(np.linalg.norm(p_last[0] - p_first[0])),
        "n_sweeps": n_sweeps, "n_imu": n_imu, "messages": counts,
        "points_per_sweep_mean": float(np.mean(n_points)) if n_points else 0.0,
        "beams_per_sweep": sensor.n_firings * sensor.n_beams, "map_points_raw": int(n_raw), "map_points": int(len(keep)),
        "clock_start_s": CLOCK_START,
        "topics": {"points": topic, "imu": "/imu/data"},
        "frames": {"points": frame, "imu": f"imu: at the {frame}, rotated by imu_rpy_deg",
                   "imu_rpy_deg_in_lidar": list(opt.imu_rpy_deg),
                   "tf_static": {"imu": {"parent": frame, "xyz_m": [0.0, 0.0, 0.0],
                                         "rpy_deg": list(opt.imu_rpy_deg)}}},
        "sensor": asdict(sensor),
        "imu": {"rate_hz": opt.imu_rate_hz, "gravity_m_s2": GRAVITY,
                "gyro_bias_rad_s": [float(v) for v in b_g[0]] if n_imu else [],
                "accel_bias_m_s2": [float(v) for v in b_a[0]] if n_imu else [],
                "gyro_noise_rad_s": opt.gyro_noise_rad_s, "accel_noise_m_s2": opt.accel_noise_m_s2},
        "map_drift": {"max_translation_m": opt.drift_m, "max_heading_deg": opt.drift_deg,
                      "end_translation_m": [float(v) for v in e_end[:3]],
                      "end_rotation_deg": [float(v) for v in np.degrees(e_end[3:])],
                      "voxel_m": opt.voxel_m},
        "seconds": round(time.time() - t_start, 2), "options": asdict(opt),
    }
    write_text(out / "truth.json", json.dumps(summary, indent=2, default=str))
    names = {"log_ros2": "log_ros2", "log_bag": "log.bag", "map": "map.laz",
             "truth_trajectory": "truth_trajectory.tum", "map_trajectory": "map_trajectory.tum",
             "truth_trees": "truth_trees.csv", "truth_saplings": "truth_saplings.csv",
             "truth_ground": "truth_ground.npz", "truth_stations": "truth_stations.csv", "truth_json": "truth.json"}
    if opt.write_point_truth:
        names["map_truth"] = "map_truth.npz"
    if opt.pcap:
        names["log_pcap"] = "log.pcap"
    summary["paths"] = {k: str(out / v) for k, v in names.items()}
    return summary


__all__ = ["MLSOptions", "Walk", "run_mls", "make_walk", "loop_path", "voxel_first", "CLOCK_START"]
