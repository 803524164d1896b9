"""Stems: detection in the breast-height slice (detect.py) and measurement of every stem
(measure.py: DBH perpendicular to the axis, height, crown base, taper and volume)."""
from .detect import StemCandidate, detect_stems
from .measure import measure_stems

__all__ = ["StemCandidate", "detect_stems", "measure_stems"]
