"""The survey's input files, read by blocks, and each tile's share of them.

``Survey.open(paths)`` checks every file's header (points, bounds, scales, CRS); the survey's
frame is the first file's header offset, every point is read relative to it (float64, as
``read_las`` does for one file, so a tile's coordinates are bit-identical to the whole
cloud's). A file is split into blocks of ``BLOCK_POINTS`` points, each read by seeking into
the LAZ chunk table (laspy's ``seek`` and ``read_points``: never the whole file at once).
The first pass reads every block once and writes, for every tile whose buffered box meets
it, the block's points inside that box as a *part* (the file's own point records, so the
numbers read back are the same); a tile then reads only its parts, in the files' order.
(A time-ordered mobile map has blocks that span the whole survey: reading each tile from
the input's blocks would decompress the survey once per tile.) A COPC file needs no parts:
laspy's ``CopcReader.query`` reads a tile's box from its octree.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np

from ..errors import InputError, StemmapError
from .layout import boxes_overlap

BLOCK_POINTS = 500_000  # points per block of a file (a multiple of the LAZ chunk of 50 000)
ATTRS = ("intensity", "point_source_id", "gps_time")  # kept per point when the files have them


@dataclass
class InputFile:
    """One input file's header facts."""
    path: str
    points: int
    offset: np.ndarray
    scale: np.ndarray
    mins: np.ndarray
    maxs: np.ndarray
    dims: tuple[str, ...]
    crs: str | None
    copc: bool
    size: int
    mtime_ns: int
    date: str | None = None  # the header's creation date (ISO), the survey date when set

    def fingerprint(self) -> dict:
        """What identifies the file's content for a resumed run."""
        return {"path": self.path, "points": self.points, "size": self.size, "mtime_ns": self.mtime_ns}


@dataclass
class Block:
    """Points ``start`` to ``start + count`` of file ``file``."""
    file: int
    start: int
    count: int


@dataclass
class Survey:
    files: list[InputFile]
    offset: np.ndarray  # the survey frame: coordinates are relative to this
    crs: str | None
    blocks: list[Block] = field(default_factory=list)
    parts_dir: str | None = None  # where the first pass wrote the tiles' parts
    parts: dict[str, list[int]] = field(default_factory=dict)  # tile name → blocks with a part for it
    attrs: tuple[str, ...] = ATTRS  # the ``ATTRS`` not all zero in the survey (as ``read_las`` keeps them)

    @property
    def points(self) -> int:
        return sum(f.points for f in self.files)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """The files' header bounds in the survey frame."""
        lo = np.min([f.mins for f in self.files], axis=0) - self.offset
        hi = np.max([f.maxs for f in self.files], axis=0) - self.offset
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @staticmethod
    def open(paths: list[Path], block_points: int = BLOCK_POINTS) -> "Survey":
        files = [_header(Path(p)) for p in paths]
        crs = files[0].crs
        for f in files[1:]:
            if (f.crs or None) != (crs or None) and f.crs and crs:
                import pyproj
                if not pyproj.CRS.from_user_input(f.crs).equals(pyproj.CRS.from_user_input(crs)):
                    raise StemmapError(f"{f.path}: its CRS differs from {files[0].path}'s; the files of a tiled "
                                       "run are parts of one survey in one frame")
        blocks = [Block(i, s, min(block_points, f.points - s))
                  for i, f in enumerate(files) if not f.copc for s in range(0, f.points, block_points)]
        return Survey(files, files[0].offset.copy(), crs, blocks)


def _header(path: Path) -> InputFile:
    if not path.exists():
        raise InputError(path, "no such file")
    if path.suffix.lower() not in (".las", ".laz"):
        raise InputError(path, "a tiled run reads LAS/LAZ (or COPC) files")
    try:
        with laspy.open(str(path)) as r:
            h = r.header
            copc = any(getattr(v, "user_id", "") == "copc" for v in h.vlrs)
            try:
                c = h.parse_crs()
                crs = c.to_wkt() if c is not None else None
            except Exception:
                crs = None
            dims = tuple(h.point_format.dimension_names)
            info = InputFile(str(path), int(h.point_count), np.asarray(h.offsets, float), np.asarray(h.scales, float),
                             np.asarray(h.mins, float), np.asarray(h.maxs, float), dims, crs, copc,
                             os.path.getsize(path), os.stat(path).st_mtime_ns,
                             h.creation_date.isoformat() if h.creation_date else None)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(path, f"not a readable LAS/LAZ file ({exc.__class__.__name__}: {exc})") from None
    if info.points == 0:
        raise InputError(path, "the file has no points")
    if not (np.isfinite(info.scale).all() and np.isfinite(info.offset).all()):
        raise InputError(path, "the header's scales or offsets are not finite")
    return info


@dataclass
class Points:
    """Points read from the survey: xyz relative to the survey offset and the kept attributes."""
    xyz: np.ndarray
    attrs: dict[str, np.ndarray]

    @staticmethod
    def concat(parts: list["Points"]) -> "Points":
        if not parts:
            return Points(np.zeros((0, 3)), {})
        keys = set(parts[0].attrs)
        for p in parts[1:]:
            keys &= set(p.attrs)
        return Points(np.concatenate([p.xyz for p in parts]) if len(parts) > 1 else parts[0].xyz,
                      {k: np.concatenate([p.attrs[k] for p in parts]) for k in sorted(keys)})

    def subset(self, m) -> "Points":
        return Points(self.xyz[m], {k: v[m] for k, v in self.attrs.items()})


def _to_points(rec, f: InputFile, offset: np.ndarray, attrs: tuple[str, ...] | None) -> Points:
    """A laspy record as survey-frame coordinates (integer counts × scale + the file's offset
    relative to the survey's: exactly ``read_las``'s numbers for the survey's first file)."""
    xyz = np.empty((len(rec), 3))
    shift = f.offset - offset
    for k, name in enumerate("XYZ"):
        np.multiply(rec.array[name], f.scale[k], out=xyz[:, k])
        if shift[k]:
            xyz[:, k] += shift[k]
    kept = {}
    for k in attrs or ():
        if k in f.dims:
            kept[k] = np.asarray(rec[k]).copy()
    return Points(xyz, kept)


def _open_block(survey: Survey, b: Block):
    f = survey.files[b.file]
    try:
        with laspy.open(f.path) as r:
            if b.start:
                r.seek(b.start)
            return r.header, r.read_points(b.count)
    except Exception as exc:
        raise InputError(Path(f.path), f"cannot read points {b.start}–{b.start + b.count} "
                                       f"({exc.__class__.__name__}: {exc})") from None


def part_path(survey: Survey, tile_name: str, block: int) -> Path:
    return Path(survey.parts_dir) / tile_name / f"{block:07d}.laz"


def split_block(survey: Survey, k: int, tiles: list) -> tuple[Points, list[str], set[str]]:
    """First pass over block ``k``: its points (xyz), and a part written for every tile whose
    buffered box holds some of them; returns the points, those tiles' names and which of the
    ``ATTRS`` are not all zero in the block."""
    from ..io.atomic import atomic_path

    b = survey.blocks[k]
    f = survey.files[b.file]
    header, rec = _open_block(survey, b)
    pts = _to_points(rec, f, survey.offset, None)
    x, y = pts.xyz[:, 0], pts.xyz[:, 1]
    nonzero = {a for a in ATTRS if a in f.dims and np.asarray(rec[a]).any()}
    names = []
    if len(x):
        box = box_of(pts.xyz)
        for t in tiles:
            x0, y0, x1, y1 = t.box
            if not boxes_overlap(box, t.box):
                continue
            m = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
            if not m.any():
                continue
            path = part_path(survey, t.name, k)
            path.parent.mkdir(parents=True, exist_ok=True)
            hdr = laspy.LasHeader(point_format=header.point_format, version=header.version)
            hdr.offsets, hdr.scales = header.offsets, header.scales
            with atomic_path(path) as tmp, laspy.open(tmp, mode="w", header=hdr, do_compress=True) as w:
                w.write_points(rec[m])
            names.append(t.name)
    return pts, names, nonzero


def read_tile(survey: Survey, tile, box=None) -> Points:
    """The points of ``tile``'s buffered box (or of ``box`` inside it), in the files' order:
    its parts, and its box of every COPC file."""
    box = box or tile.box
    parts = []
    for k in survey.parts.get(tile.name, []):
        f = survey.files[survey.blocks[k].file]
        path = part_path(survey, tile.name, k)
        try:
            with laspy.open(path) as r:
                parts.append(_to_points(r.read_points(r.header.point_count), f, survey.offset, survey.attrs))
        except Exception as exc:
            raise StemmapError(f"{path}: a part of the first pass cannot be read ({exc}); "
                               "rerun with --force to start over") from None
    for f in survey.files:
        if f.copc:
            parts.append(_query_copc(survey, f, box, survey.attrs))
    pts = Points.concat(parts)
    x, y = pts.xyz[:, 0], pts.xyz[:, 1]
    inside = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    return pts if inside.all() else pts.subset(inside)


def box_of(xyz: np.ndarray) -> tuple[float, float, float, float]:
    return (float(xyz[:, 0].min()), float(xyz[:, 1].min()), float(xyz[:, 0].max()), float(xyz[:, 1].max()))


def _query_copc(survey: Survey, f: InputFile, box, attrs) -> Points:
    """A COPC file's points in ``box`` (its octree nodes that meet the box, all levels), in
    the file's node order."""
    from laspy.copc import Bounds, CopcReader

    # (finite z from the header: laspy turns the bounds into integer counts)
    mins = np.array([box[0] + survey.offset[0], box[1] + survey.offset[1], f.mins[2] - 1.0])
    maxs = np.array([box[2] + survey.offset[0], box[3] + survey.offset[1], f.maxs[2] + 1.0])
    try:
        with CopcReader.open(f.path) as r:
            rec = r.query(Bounds(mins, maxs))
    except Exception as exc:
        raise InputError(Path(f.path), f"COPC query failed ({exc.__class__.__name__}: {exc})") from None
    return _to_points(rec, f, survey.offset, attrs)


def copc_points(survey: Survey, f_index: int, box) -> Points:
    """A COPC file's points in ``box`` (xyz only: its first pass)."""
    return _query_copc(survey, survey.files[f_index], box, None)
