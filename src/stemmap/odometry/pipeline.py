"""The odometry of a raw log: read sweeps → de-skew → KISS-ICP (gyro rotation as the initial guess)
→ (loop closure) → levelled MAP frame → trajectory.tum and map.laz.

MAP frame: origin at the sensor's first pose, z up (gravity from the IMU; without an IMU the first
pose's own axes), x along the first heading projected on the horizontal plane.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..cloud import Cloud
from ..errors import StemmapError
from ..io.atomic import OutputDir
from ..io.las import write_las
from ..io.rosbag import ImuSamples, Log
from ..progress import Steps
from .deskew import deskew, deskewed_sweep
from .imu import Gyro, gravity_up, levelling, mount_rotation, rotated
from .kiss import Kiss, auto_voxel
from .poses import motion_vectors, relative, write_tum
from .settings import OdometryConfig


@dataclass
class StoredSweep:
    """A sweep kept for the map (float32, range-filtered): points at their own time."""
    stamp: float
    xyz: np.ndarray
    time: np.ndarray | None
    intensity: np.ndarray | None


@dataclass
class Tracked:
    """The odometry's output in the frame of the first pose (before levelling)."""
    stamps: np.ndarray                     # (N,) s
    poses: np.ndarray                      # (N, 4, 4) sensor → first-pose frame
    sweeps: list[StoredSweep]
    voxel: float
    deskewed: bool
    imu: ImuSamples | None                 # the IMU used, in the lidar's frame (None: absent, disabled or on another clock)
    imu_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # R lidar ← IMU applied
    imu_rotation_source: str = "none"      # "/tf_static", "/tf" or "none" (identity)


@dataclass
class OdometryResult:
    times: np.ndarray                      # (N,) s, the sweeps' stamps
    poses: np.ndarray                      # (N, 4, 4) sensor → MAP frame
    n_map_points: int
    levelled: bool
    deskewed: bool
    imu_used: bool
    voxel_m: float
    loop_closures: int = 0
    imu_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the lidar ← IMU rotation applied (roll, pitch, yaw)
    imu_rotation_source: str = "none"      # where it came from: "/tf_static", "/tf" or "none" (identity)
    written: list[Path] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def trajectory(self) -> np.ndarray:
        """(N, 8) rows t x y z qx qy qz qw (the TUM file's)."""
        from .poses import tum_rows
        return tum_rows(self.times, self.poses)


def _check_imu(log: Log, imu: ImuSamples | None, stamp: float, warn: Callable[[str], None]) -> ImuSamples | None:
    if imu is None:
        return None
    if not imu.covers(stamp, stamp):
        warn(f"{log.path.name}: the IMU ({log.imu_topic}) stamps {imu.t[0]:.3f} … {imu.t[-1]:.3f} s do not "
             f"cover the point clouds' ({stamp:.3f} s): another clock; the IMU is ignored")
        return None
    return imu


class Tracker:
    """Sweep-by-sweep registration: de-skew with the previous motion (rotation from the gyro when
    there is one), the gyro's rotation as the initial guess, KISS-ICP.

    The first sweeps have no motion to de-skew with and a one-sweep map: after ``RESTART`` sweeps
    the odometry starts again from the first sweep with the mean motion measured so far (a few
    registrations more), so the map does not keep the distortion of its first sweeps."""

    RESTART = 3

    def __init__(self, cfg: OdometryConfig, gyro: Gyro | None, voxel: float, deskewing: bool):
        self.cfg, self.gyro, self.voxel, self.deskewing = cfg, gyro, voxel, deskewing
        self.kiss = Kiss(cfg, voxel)
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.period = 0.1

    def register(self, stamp: float, xyz: np.ndarray, t: np.ndarray | None) -> None:
        guess = None
        if self.stamps and self.gyro is not None:
            guess = self.gyro.increment(self.stamps[-1], stamp)
        src = xyz
        if t is not None and self.deskewing:
            rv, tr = motion_vectors(self.kiss.last_delta)
            rotvecs = self.gyro.rotvecs_at(stamp, stamp + float(t.max()), stamp + t) if self.gyro else None
            src = deskew(xyz, t, self.period, rv, tr, rotvecs)
        pose = self.kiss.register(src, guess)
        if self.stamps:
            if self.gyro is not None:
                self.gyro.update_bias(self.stamps[-1], stamp, relative(self.poses[-1], pose)[:3, :3])
            self.period = stamp - self.stamps[-1]
        self.stamps.append(stamp)
        self.poses.append(pose)

    def restart(self, sweeps: list["StoredSweep"]) -> None:
        """Register ``sweeps`` (the first ones) again with the mean motion per sweep so far."""
        from scipy.spatial.transform import Rotation

        n = len(self.poses) - 1
        total = relative(self.poses[0], self.poses[-1])
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(total[:3, :3]).as_rotvec() / n).as_matrix()
        step[:3, 3] = total[:3, 3] / n
        period = (self.stamps[-1] - self.stamps[0]) / n
        self.kiss = Kiss(self.cfg, self.voxel)
        self.stamps, self.poses = [], []
        for k, sw in enumerate(sweeps):
            self.kiss.icp.last_delta = step.copy() if k else np.eye(4)
            self.period = period
            t = None if sw.time is None else sw.time.astype(np.float64)
            if k == 0 and t is not None and self.deskewing:  # the first sweep with the measured motion
                rv, tr = motion_vectors(step)
                rotvecs = self.gyro.rotvecs_at(sw.stamp, sw.stamp + float(t.max()), sw.stamp + t) if self.gyro else None
                self.kiss.register(deskew(sw.xyz.astype(np.float64), t, period, rv, tr, rotvecs))
                self.stamps.append(sw.stamp)
                self.poses.append(np.eye(4))
                continue
            self.register(sw.stamp, sw.xyz.astype(np.float64), t)


def track(log: Log, cfg: OdometryConfig, steps: Steps, warn: Callable[[str], None]) -> Tracked:
    """Register every sweep with KISS-ICP; keep the range-filtered sweeps for the map."""
    imu = log.imu() if cfg.use_imu else None
    R_li, r_src = mount_rotation(log)
    if imu is not None and r_src != "none":
        imu = rotated(imu, R_li)
    tracker: Tracker | None = None
    kept: list[StoredSweep] = []
    warned_time = False
    with steps.step(f"Odometry ({log.cloud_topic})", total=log.n_sweeps) as advance:
        for sw in log.sweeps():
            advance()
            if len(sw) == 0:
                continue
            if kept and sw.stamp <= kept[-1].stamp:
                warn(f"{log.path.name}: a sweep at {sw.stamp:.3f} s is not after the previous one; skipped")
                continue
            r = np.sqrt(np.einsum("ij,ij->i", sw.xyz, sw.xyz))
            keep = (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
            if keep.sum() < 100:
                continue
            xyz = sw.xyz[keep]
            t = sw.time[keep] if sw.time is not None else None
            if t is None and cfg.deskew and not warned_time:
                warn(f"{log.path.name}: the point clouds have no per-point time; sweeps are not de-skewed")
                warned_time = True
            if tracker is None:
                imu = _check_imu(log, imu, sw.stamp, warn)
                tracker = Tracker(cfg, Gyro(imu) if imu is not None else None,
                                  cfg.voxel_m or auto_voxel(r[keep], cfg.icp_range_m), cfg.deskew)
            tracker.register(sw.stamp, xyz, t)
            kept.append(StoredSweep(sw.stamp, xyz.astype(np.float32),
                                    None if t is None else t.astype(np.float32),
                                    None if sw.intensity is None else sw.intensity[keep]))
            if len(kept) == Tracker.RESTART:
                tracker.restart(kept)
    if tracker is None or len(tracker.poses) < 2:
        raise StemmapError(f"{log.path}: fewer than 2 usable sweeps on {log.cloud_topic}")
    return Tracked(np.array(tracker.stamps), np.array(tracker.poses), kept, tracker.voxel,
                   deskewed=cfg.deskew and not warned_time, imu=imu, imu_rotation=R_li, imu_rotation_source=r_src)


def map_frame(tr: Tracked, warn: Callable[[str], None]) -> tuple[np.ndarray, bool]:
    """The 4×4 from the first-pose frame to the MAP frame, and whether it is levelled."""
    L = np.eye(4)
    if tr.imu is None:
        return L, False
    up = gravity_up(tr.imu, tr.stamps, tr.poses[:, :3, :3], tr.poses[:, :3, 3])
    if up is None:
        warn("the accelerometer does not measure gravity (|a| far from 9.8 m/s²): the map is not levelled")
        return L, False
    L[:3, :3] = levelling(up, tr.poses[0][:3, :3])
    L[:3, 3] = -L[:3, :3] @ tr.poses[0][:3, 3]
    return L, True


def voxel_keys(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per voxel (21 bits per axis: ±10 km at 1 cm), column by column (no (N, 3)
    temporaries)."""
    key = np.zeros(len(xyz), np.int64)
    for axis, shift in ((0, 42), (1, 21), (2, 0)):
        c = xyz[:, axis] / voxel
        np.floor(c, out=c)
        k = c.astype(np.int64)
        k += 1 << 20
        k <<= shift
        key |= k
    return key


def _map_chunk(times: np.ndarray, poses: np.ndarray, sweeps: list[StoredSweep], ks: range, voxel: float,
               deskewed: bool) -> tuple[np.ndarray, ...]:
    """Sweeps ``ks`` in the MAP frame, de-skewed with the motion between each one's pose and the
    next: (xyz, voxel keys, gps_time, intensity)."""
    xyz, t, inten = [], [], []
    for k in ks:
        sw = sweeps[k]
        pts = deskewed_sweep(sw, k, times, poses, deskewed, into=poses[k])
        xyz.append(pts)
        t.append(np.full(len(pts), times[k]))
        inten.append(sw.intensity if sw.intensity is not None else np.zeros(len(pts), np.float32))
    xyz = np.vstack(xyz)
    return xyz, voxel_keys(xyz, voxel), np.concatenate(t), np.concatenate(inten)


def build_map(times: np.ndarray, poses: np.ndarray, sweeps: list[StoredSweep], voxel: float,
              deskewed: bool, advance=lambda n=1: None, chunk: int = 50) -> Cloud:
    """All sweeps in the MAP frame, each de-skewed with the motion between its pose and the next,
    one point per ``voxel``, in time order, gps_time = the sweep's time, intensity.

    Chunks of ``chunk`` sweeps are built on two threads (numpy's loops release the GIL); one
    sort of the voxel keys then keeps a point of each voxel."""
    from concurrent.futures import ThreadPoolExecutor

    from ..parallel import cpu_count

    ranges = [range(a, min(a + chunk, len(sweeps))) for a in range(0, len(sweeps), chunk)]
    parts = []
    with ThreadPoolExecutor(max(1, min(2, cpu_count()))) as pool:
        for ks, part in zip(ranges, pool.map(lambda ks: _map_chunk(times, poses, sweeps, ks, voxel, deskewed),
                                               ranges)):
            parts.append(part)
            advance(len(ks))
    keys = np.concatenate([p[1] for p in parts])
    order = np.argsort(keys)
    ks = keys[order]
    head = np.ones(len(ks), bool)
    np.not_equal(ks[1:], ks[:-1], out=head[1:])
    keep = np.zeros(len(keys), bool)  # a point of each voxel, in the order seen (time order)
    keep[order[head]] = True
    del keys, order, ks, head
    bounds = np.cumsum([0] + [len(p[1]) for p in parts])
    xyz = np.vstack([np.compress(keep[a:b], p[0], axis=0)  # (a boolean index of an (N, 3) is 8x slower)
                     for p, a, b in zip(parts, bounds[:-1], bounds[1:])])
    t = np.concatenate([p[2] for p in parts])[keep]
    inten = np.concatenate([p[3] for p in parts])[keep]
    attrs = {"gps_time": t, "intensity": np.clip(np.round(inten), 0, 65535).astype(np.uint16)}
    return Cloud(xyz, attrs=attrs, source="odometry map")


def odometry(log: Log, outdir: OutputDir, cfg: OdometryConfig, steps: Steps) -> OdometryResult:
    """Track, close loops, level, write trajectory.tum and map.laz into ``outdir``."""
    tr = track(log, cfg, steps, steps.log)
    L, levelled = map_frame(tr, steps.log)
    tr.poses = L[None] @ tr.poses
    poses = tr.poses
    closures = 0
    if cfg.loop_closure:
        from .loops import close_loops
        with steps.step("Loop closure"):
            poses, closures = close_loops(tr, cfg, steps.log)
    write_tum(outdir.path("trajectory.tum"), tr.stamps, poses)
    with steps.step("Building map.laz", total=len(tr.sweeps)) as advance:
        cloud = build_map(tr.stamps, poses, tr.sweeps, cfg.map_voxel_m, tr.deskewed, advance)
        tr.sweeps.clear()
        write_las(outdir.path("map.laz"), cloud)
    from ..io.tf import rpy_deg
    return OdometryResult(tr.stamps, poses, len(cloud), levelled, tr.deskewed, tr.imu is not None,
                          tr.voxel, closures, tuple(round(v, 4) for v in rpy_deg(tr.imu_rotation)),
                          tr.imu_rotation_source, timings=steps.timings)
