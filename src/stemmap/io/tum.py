"""TUM trajectories: one pose per line, ``t x y z qx qy qz qw`` (seconds, metres, a unit
quaternion in x, y, z, w order), ``#`` comments."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import write_text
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


def tum_text(times: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray, comment: str = "t x y z qx qy qz qw") -> str:
    """The lines of a TUM file: ``# comment`` then one pose per line (times and positions to
    the microsecond and micrometre, quaternions to 1e-9)."""
    return f"# {comment}\n" + "".join(
        f"{a:.6f} {b[0]:.6f} {b[1]:.6f} {b[2]:.6f} {c[0]:.9f} {c[1]:.9f} {c[2]:.9f} {c[3]:.9f}\n"
        for a, b, c in zip(times, xyz, quat_xyzw))


def write_tum(path: str | Path, times: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray,
              comment: str = "t x y z qx qy qz qw") -> None:
    """A TUM trajectory file, written atomically."""
    write_text(path, tum_text(times, xyz, quat_xyzw, comment))
