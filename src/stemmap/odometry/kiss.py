"""KISS-ICP, the library (kiss_icp.kiss_icp.KissICP), configured for a 16-beam handheld sensor.

KISS-ICP's own python layer predicts each pose as ``last_pose @ last_delta`` (constant velocity)
and de-skews with ``last_delta``; it has no initial-guess argument. We feed it points that are
already de-skewed (its ``data.deskew`` off, empty timestamps) and, where the gyro measured the
rotation of the step, put that rotation into ``last_delta`` before registering, so that the
prediction (the ICP's initial guess and the adaptive threshold's model deviation) uses it.

The local map keeps KISS-ICP's resolution (``voxel``), which a stem needs; the points that are
registered against it (KISS-ICP: one per 1.5 voxels) are thinned to one per ``SOURCE_VOXELS``
voxels, and the ICP stops after ``ITERATIONS``: the gyro's prediction leaves little to
correct. On the simulated walks (0.25 m voxels) this ran 1.7x faster than KISS-ICP's 1.5
voxels and 10 iterations (29-30 s against 52-58 s for 97-100 s walks) with the same ATE
(1.9-2.6 cm) and stems; thinning the map itself to 0.5 m smeared the stems (45/56 trees).
"""
from __future__ import annotations

from functools import cache

import numpy as np

from .settings import OdometryConfig

_NO_TIMES = np.zeros(0)
SOURCE_VOXELS = 4.0  # the registered points: one per this many map voxels (KISS-ICP: 1.5)
ITERATIONS = 7  # the ICP's most iterations per sweep (KISS-ICP: 500)


def auto_voxel(ranges: np.ndarray, icp_range: float) -> float:
    """A map voxel from the ranges seen: KISS-ICP's rule (max range / 100) applied to the range
    the sensor actually sees (the 95th percentile, within the ICP's range), within 0.2 … 1.0 m:
    a forest seen to 25 m gets 0.25 m voxels, which keep several points across a stem. (0.5 m
    voxels run 1.7x faster with as small an ATE, but the map's stems come out smeared: on the
    simulated walk 45/56 trees and a DBH RMSE of 2 cm, against 55-56/56 and 0.6-1.1 cm.)"""
    ranges = ranges[ranges <= icp_range]
    r95 = float(np.percentile(ranges, 95)) if len(ranges) else icp_range
    return float(np.clip(r95 / 100.0, 0.2, 1.0))


def kiss_config(cfg: OdometryConfig, voxel: float):
    from kiss_icp.config import KISSConfig

    kc = KISSConfig()
    kc.data.max_range = min(cfg.max_range_m, cfg.icp_range_m)
    kc.data.min_range = cfg.min_range_m
    kc.data.deskew = False  # the points come de-skewed (deskew.py)
    kc.mapping.voxel_size = voxel
    # fewer points per voxel and iterations than KISS-ICP's 20 and 500: faster, no less
    # accurate on a walk (the prediction is close)
    kc.mapping.max_points_per_voxel = 4
    kc.registration.max_num_iterations = ITERATIONS
    # walking speed: the prediction errs by centimetres, not the car's metres (KISS-ICP's defaults
    # 2.0 m and 0.1 m keep the correspondence distance at 6 m for a whole walk)
    kc.adaptive_threshold.initial_threshold = 0.5
    kc.adaptive_threshold.min_motion_th = 0.01
    return kc


@cache
def _kiss_icp_class():
    from kiss_icp.kiss_icp import KissICP
    from kiss_icp.voxelization import voxel_down_sample

    class SparseSourceKissICP(KissICP):
        """KissICP with the registered points thinned to ``SOURCE_VOXELS`` map voxels."""

        def voxelize(self, iframe):
            frame_downsample = voxel_down_sample(iframe, self.config.mapping.voxel_size * 0.5)
            source = voxel_down_sample(frame_downsample, self.config.mapping.voxel_size * SOURCE_VOXELS)
            return source, frame_downsample

    return SparseSourceKissICP


class Kiss:
    """One KISS-ICP odometry; ``register`` returns the sensor's pose at the sweep's stamp."""

    def __init__(self, cfg: OdometryConfig, voxel: float):
        self.voxel = voxel
        self.icp = _kiss_icp_class()(kiss_config(cfg, voxel))

    @property
    def last_delta(self) -> np.ndarray:
        return self.icp.last_delta

    def register(self, xyz: np.ndarray, rotation_guess: np.ndarray | None = None) -> np.ndarray:
        if rotation_guess is not None:
            delta = self.icp.last_delta.copy()
            delta[:3, :3] = rotation_guess
            self.icp.last_delta = delta
        self.icp.register_frame(np.ascontiguousarray(xyz, dtype=np.float64), _NO_TIMES)
        return self.icp.last_pose.copy()
