"""The odometry's tunables: ``[odometry]`` of the config (defined in :mod:`stemmap.config`)."""
from ..config import OdometryConfig

__all__ = ["OdometryConfig"]
