"""Laser sensors' beams and noise from their datasheets (see :mod:`.table`)."""
from .table import ECHO_FRACTION, SENSORS, Beam, sensor, sensor_names

__all__ = ["ECHO_FRACTION", "SENSORS", "Beam", "sensor", "sensor_names"]
