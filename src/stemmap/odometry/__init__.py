"""Lidar odometry of a handheld scanner's raw log (ROS 1/2 bag, Velodyne PCAP): de-skew, KISS-ICP
with the gyro's rotation as initial guess, loop closure, a levelled MAP frame; trajectory.tum and
map.laz."""
from __future__ import annotations

from pathlib import Path

from .pipeline import OdometryResult, odometry
from .settings import OdometryConfig

__all__ = ["OdometryConfig", "OdometryResult", "odometry", "run_odometry"]


def run_odometry(log: str | Path, out: str | Path, cfg=None, *, force: bool = False, quiet: bool = False,
                 topic: str | None = None, imu_topic: str | None = None) -> OdometryResult:
    """``stemmap odometry LOG -o OUT``: open the log, run the odometry, write OUT/trajectory.tum and
    OUT/map.laz atomically (nothing is left half-written on failure). ``cfg``: a
    ``stemmap.config.Config`` (its ``odometry`` section when it has one), an ``OdometryConfig``
    or None (defaults)."""
    from ..io.atomic import OutputDir
    from ..io.rosbag import open_log
    from ..progress import Steps

    ocfg = cfg if isinstance(cfg, OdometryConfig) else getattr(cfg, "odometry", None) or OdometryConfig()
    the_log = open_log(Path(log), topic, imu_topic)
    outdir = OutputDir(out, force)
    try:
        with Steps(quiet) as steps:
            result = odometry(the_log, outdir, ocfg, steps)
    except BaseException:
        outdir.abort()
        raise
    result.written = outdir.commit()
    return result
