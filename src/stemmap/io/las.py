"""LAS/LAZ 1.2–1.4 with laspy + lazrs, float64 coordinates relative to the header offset."""
from __future__ import annotations

import datetime
from pathlib import Path

import laspy
import numpy as np

from ..cloud import Cloud
from ..errors import InputError, StemmapError
from .atomic import atomic_path

#: standard dimensions kept as Cloud attributes when present and not all zero
_KEEP = ("intensity", "classification", "return_number", "number_of_returns", "gps_time",
         "point_source_id", "user_data")


def read_las(path: str | Path) -> Cloud:
    """Read a LAS or LAZ file; coordinates stay relative to the header offset."""
    path = Path(path)
    try:
        par = laspy.LazBackend.LazrsParallel
        las = laspy.read(str(path), laz_backend=par) if par.is_available() else laspy.read(str(path))
    except Exception as exc:  # laspy raises several kinds for a corrupt file
        raise InputError(path, f"not a readable LAS/LAZ file ({exc.__class__.__name__}: {exc})") from None
    hdr = las.header
    offset = np.asarray(hdr.offsets, dtype=np.float64)
    scale = np.asarray(hdr.scales, dtype=np.float64)
    if not (np.isfinite(scale).all() and np.isfinite(offset).all()):
        raise InputError(path, f"the header's scales {scale.tolist()} or offsets {offset.tolist()} are not finite")
    xyz = np.empty((len(las.points), 3))
    # integer counts times scale keep full float64 precision relative to the offset
    # (multiplied straight into the columns: no float copy of the counts)
    for k, name in enumerate("XYZ"):
        np.multiply(las.points.array[name], scale[k], out=xyz[:, k])
    attrs: dict[str, np.ndarray] = {}
    names = set(las.point_format.dimension_names)
    for k in _KEEP:
        if k in names:
            v = np.asarray(las[k])
            if v.size and v.any():
                attrs[k] = v.copy()
    for dim in las.point_format.extra_dimension_names:
        attrs[dim] = np.asarray(las[dim]).copy()
    crs = None
    try:
        c = hdr.parse_crs()
        crs = c.to_wkt() if c is not None else None
    except Exception:
        crs = None
    date = hdr.creation_date if isinstance(hdr.creation_date, datetime.date) else None
    return Cloud(xyz, offset, attrs, crs, str(path), date)


def _add_crs(hdr: laspy.LasHeader, crs: str) -> None:
    """The CRS into a fresh header: an OGC WKT VLR and the global-encoding WKT bit (LAS 1.4,
    point formats 6-10). WKT1, the OGC 01-009 WKT the LAS 1.4 specification names (LAStools and
    older readers know no other), unless the CRS needs WKT2. An unreadable CRS is an error,
    never silently dropped.
    """
    import pyproj

    try:
        c = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise StemmapError(f"cannot write the CRS {crs!r} into the LAS header: {exc}") from None
    try:
        wkt = c.to_wkt("WKT1_GDAL")
    except pyproj.exceptions.CRSError:
        wkt = None
    hdr.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt or c.to_wkt()))
    hdr.global_encoding.wkt = True


def _point_format(attrs: dict) -> int:
    return 6 if "gps_time" in attrs else 6


def write_las(path: str | Path, cloud: Cloud, *, scale: float = 0.0001) -> None:
    """Write LAS 1.4 (LAZ when the name ends in .laz), point format 6, atomically.

    Standard attributes (classification, intensity, gps_time, ...) go into their LAS fields,
    any other attribute becomes an extra dimension of its dtype. The CRS, when known, is
    written as WKT in the header, the survey date (when known) as the creation date.
    """
    path = Path(path)
    n = len(cloud)
    hdr = laspy.LasHeader(point_format=_point_format(cloud.attrs), version="1.4")
    # per-column extremes: one pass each, five times faster than reducing the (N, 3) array on axis 0
    lo = np.array([cloud.xyz[:, k].min() for k in range(3)]) if n else np.zeros(3)
    hi = np.array([cloud.xyz[:, k].max() for k in range(3)]) if n else np.zeros(3)
    hdr.offsets = np.floor(lo + cloud.offset) if n else cloud.offset
    extent = (hi - lo).max() if n else 0.0
    s = scale
    while extent / s > 2.0e9:  # keep integer counts in int32 range
        s *= 10
    hdr.scales = np.array([s, s, s])
    std = set(laspy.PointFormat(hdr.point_format.id).dimension_names)
    extra = [k for k in cloud.attrs if k not in std]
    for k in extra:
        hdr.add_extra_dim(laspy.ExtraBytesParams(name=k, type=np.asarray(cloud.attrs[k]).dtype))
    if cloud.crs:
        _add_crs(hdr, cloud.crs)
    if cloud.date is not None:
        hdr.creation_date = cloud.date
    # the record at its final size (assigning N values to an empty LasData regrows it by copying)
    points = laspy.ScaleAwarePointRecord.zeros(n, header=hdr)
    shift = cloud.offset - hdr.offsets
    for k, name in enumerate("XYZ"):  # column by column: no (N, 3) temporaries
        col = cloud.xyz[:, k] + shift[k]
        col /= s
        points.array[name] = np.round(col, out=col)
    for k, v in cloud.attrs.items():
        if k in std:
            points[k] = np.asarray(v).astype(points[k].dtype)
        else:
            points[k] = np.asarray(v)
    with atomic_path(path) as tmp:
        compress = path.suffix.lower() == ".laz"
        backend = laspy.LazBackend.LazrsParallel if compress and laspy.LazBackend.LazrsParallel.is_available() else None
        # the writer itself (not LasData.write): LasData computes the header's extremes and
        # return counts once more before the writer does (the same file, two passes fewer)
        with open(tmp, "wb") as f, laspy.LasWriter(f, hdr, do_compress=compress, laz_backend=backend,
                                                   closefd=False) as writer:
            writer.write_points(points)
