"""Loop closure (TODO): stems as landmarks and a pose graph. Not implemented yet: the odometry's
poses are returned unchanged."""
from __future__ import annotations

import numpy as np


def close_loops(tracked, cfg, warn) -> tuple[np.ndarray, int]:
    return tracked.poses, 0
