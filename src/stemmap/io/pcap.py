"""Velodyne VLP-16 PCAP captures (velodyne-decoder): one sweep per revolution with per-point time.

velodyne-decoder yields (stamp, points) per revolution: ``stamp`` a TimePair (host = the capture's
clock, device = the sensor's), points an (N, 8) float32 array x, y, z, intensity, time (s relative
to the stamp), column, ring, return type. The capture's clock (host) is used: a PCAP has no IMU.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError
from .rosbag import Log, Sweep


def _config():
    import velodyne_decoder as vd

    cfg = vd.Config()
    cfg.model = vd.Model.VLP16
    return cfg


def _stamp(stamp) -> float:
    for attr in ("host", "device"):
        v = getattr(stamp, attr, None)
        if v:
            return float(v)
    return float(stamp)


def _iter_sweeps(path: Path) -> Iterator[Sweep]:
    import velodyne_decoder as vd

    fields = vd.PointField
    try:
        for stamp, pts in vd.read_pcap(str(path), _config()):
            pts = np.asarray(pts)
            if len(pts) == 0:
                continue
            t = pts[:, fields.time].astype(np.float64)
            t0 = float(t.min())  # the stamp of a sweep is the time of its first point
            yield Sweep(_stamp(stamp) + t0, pts[:, :3].astype(np.float64), t - t0,
                        pts[:, fields.intensity].astype(np.float32), pts[:, fields.ring].astype(np.uint16))
    except (ValueError, RuntimeError) as exc:
        raise InputError(path, f"not a VLP-16 capture (velodyne-decoder: {exc})") from None


def open_pcap(path: str | Path) -> Log:
    """Open a PCAP: the first sweep is decoded to check it is a VLP-16 capture (the number of
    sweeps is not known before reading them all)."""
    path = Path(path)
    try:
        first = next(_iter_sweeps(path), None)
    except InputError:
        raise
    except Exception as exc:  # dpkt: not a pcap at all
        raise InputError(path, f"not a readable PCAP ({exc.__class__.__name__}: {exc})") from None
    if first is None:
        raise InputError(path, "no VLP-16 data packets in this capture (another sensor, or not a "
                               "Velodyne capture)")
    return Log(path, "pcap", "pcap", None, None, _sweeps=lambda: _iter_sweeps(path), _imu=None)
