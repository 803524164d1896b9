"""Format dispatch and the sanity checks every input cloud gets."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cloud import Cloud
from ..errors import InputError
from .las import read_las, write_las
from .ply import read_ply, write_ply


def read_cloud(path: str | Path) -> Cloud:
    """Read LAS/LAZ/PLY, check it is a non-empty, finite cloud; errors name the file."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found")
    if path.is_dir():
        raise InputError(path, "is a folder, expected a point-cloud file")
    if path.stat().st_size == 0:
        raise InputError(path, "file is empty")
    with open(path, "rb") as f:
        magic = f.read(4)
    suffix = path.suffix.lower()
    if magic == b"LASF":
        cloud = read_las(path)
    elif magic[:3] == b"ply":
        cloud = read_ply(path)
    elif suffix in (".las", ".laz"):
        raise InputError(path, "not a LAS/LAZ file (no LASF signature)")
    elif suffix == ".e57":
        raise InputError(path, "E57 is not supported yet; convert it to LAZ (e.g. with PDAL or CloudCompare)")
    else:
        raise InputError(path, "unknown point-cloud format (expected LAS, LAZ or PLY)")
    if len(cloud) == 0:
        raise InputError(path, "cloud has no points")
    # (LAS coordinates are integer counts times finite scales, checked by read_las: finite)
    if magic != b"LASF" and not np.isfinite(cloud.xyz).all():  # (one pass; the count only when something is wrong)
        bad = ~np.isfinite(cloud.xyz).all(axis=1)
        raise InputError(path, f"{int(bad.sum())} of {len(cloud)} points have NaN or infinite coordinates")
    return cloud


def write_cloud(path: str | Path, cloud: Cloud) -> None:
    """Write by suffix: .las/.laz or .ply."""
    suffix = Path(path).suffix.lower()
    if suffix in (".las", ".laz"):
        write_las(path, cloud)
    elif suffix == ".ply":
        write_ply(path, cloud)
    else:
        raise InputError(path, "unknown output format (use .laz, .las or .ply)")
