"""TUM trajectories: one pose per line, ``t x y z qx qy qz qw`` (seconds, metres, a unit
quaternion in x, y, z, w order), ``#`` comments."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .text import read_text


def read_tum_rows(path: str | Path) -> np.ndarray:
    """The (N, 8) rows of a TUM file sorted by time; one-line errors for a missing, empty or
    malformed file."""
    path = Path(path)
    lines = read_text(path, "trajectory file not found", "cannot read as a TUM trajectory").splitlines()
    rows = []
    for k, ln in enumerate(lines, start=1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise InputError(path, f"line {k}: a TUM pose has 8 numbers (t x y z qx qy qz qw), found {len(parts)}")
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            raise InputError(path, f"line {k}: not a number in {s[:60]!r}") from None
    if len(rows) < 2:
        raise InputError(path, "a trajectory needs at least two poses")
    a = np.array(rows)
    if not np.isfinite(a).all():
        raise InputError(path, "non-finite values in the trajectory")
    return a[np.argsort(a[:, 0], kind="stable")]
