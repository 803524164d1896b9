"""Plot polygons (``--plot FILE``): read a polygon and crop a cloud to it.

A polygon file is either a CSV of the vertices' x, y in metres (a header ``x,y`` or none; the
ring need not repeat its first vertex) or a GeoJSON Polygon / MultiPolygon (bare, in a Feature
or in a FeatureCollection of polygon features; holes are respected). Coordinates are in the
cloud's frame (the LAS coordinates, before ``Cloud.offset`` is taken off).
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass
class PlotPolygon:
    """Polygons, each an outer ring and its holes, as (K, 2) vertex arrays in metres."""
    parts: list[list[np.ndarray]]
    source: str = ""

    @property
    def area_m2(self) -> float:
        """Area (shoelace), holes taken off, m²."""
        return float(sum(_ring_area(p[0]) - sum(_ring_area(h) for h in p[1:]) for p in self.parts))

    def contains(self, xy: np.ndarray, offset=None) -> np.ndarray:
        """Mask of the points (N, 2+) inside the polygon (``offset``: added to the points first,
        for a cloud whose coordinates are relative to ``Cloud.offset``)."""
        from matplotlib.path import Path as MplPath

        xy = np.asarray(xy, float)[:, :2]
        if offset is not None:
            xy = xy + np.asarray(offset, float)[:2]
        inside = np.zeros(len(xy), bool)
        for outer, *holes in self.parts:
            lo, hi = outer.min(axis=0), outer.max(axis=0)
            box = np.flatnonzero((xy[:, 0] >= lo[0]) & (xy[:, 0] <= hi[0]) & (xy[:, 1] >= lo[1]) & (xy[:, 1] <= hi[1]))
            hit = MplPath(outer).contains_points(xy[box])
            for h in holes:
                hit &= ~MplPath(h).contains_points(xy[box])
            inside[box[hit]] = True
        return inside


def _ring_area(r: np.ndarray) -> float:
    x, y = r[:, 0], r[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _ring(path: Path, coords, what: str) -> np.ndarray:
    try:
        r = np.asarray(coords, float)
    except (TypeError, ValueError):
        raise InputError(path, f"{what}: the vertices are not numbers") from None
    if r.ndim != 2 or r.shape[1] < 2:
        raise InputError(path, f"{what}: expected a list of [x, y] vertices")
    r = r[:, :2]
    if not np.isfinite(r).all():
        raise InputError(path, f"{what}: non-finite vertex coordinates")
    if len(r) > 1 and np.array_equal(r[0], r[-1]):
        r = r[:-1]
    if len(r) < 3:
        raise InputError(path, f"{what}: a polygon needs at least 3 distinct vertices, found {len(r)}")
    if _ring_area(r) <= 0:
        raise InputError(path, f"{what}: the polygon has no area (vertices on a line)")
    return r


def _geojson_polygons(path: Path, obj) -> list[list[np.ndarray]]:
    if not isinstance(obj, dict) or "type" not in obj:
        raise InputError(path, "not a GeoJSON object (no 'type')")
    t = obj["type"]
    if t == "FeatureCollection":
        parts = [p for f in obj.get("features") or [] for p in _geojson_polygons(path, f)]
        if not parts:
            raise InputError(path, "the FeatureCollection has no Polygon feature")
        return parts
    if t == "Feature":
        g = obj.get("geometry")
        if not g:
            raise InputError(path, "a Feature without geometry")
        return _geojson_polygons(path, g)
    if t == "Polygon":
        rings = obj.get("coordinates") or []
        if not rings:
            raise InputError(path, "a Polygon without coordinates")
        return [[_ring(path, r, f"Polygon ring {k}") for k, r in enumerate(rings)]]
    if t == "MultiPolygon":
        return [[_ring(path, r, f"MultiPolygon part {j} ring {k}") for k, r in enumerate(p)]
                for j, p in enumerate(obj.get("coordinates") or [])]
    raise InputError(path, f"GeoJSON {t}: the plot must be a Polygon or MultiPolygon")


def _csv_ring(path: Path, text: str) -> np.ndarray:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(path, "empty polygon file")
    delim = max(",;\t ", key=lines[0].count) if any(c in lines[0] for c in ",;\t ") else ","
    rows = [[c.strip() for c in r if c.strip()] for r in csv.reader(lines, delimiter=delim)]
    head = [c.lower() for c in rows[0]]
    ix, iy = 0, 1
    if "x" in head and "y" in head:
        ix, iy = head.index("x"), head.index("y")
        rows = rows[1:]
    elif any(c.lower() in ("x_m", "easting") for c in head):
        ix = next(i for i, c in enumerate(head) if c in ("x_m", "easting"))
        iy = next((i for i, c in enumerate(head) if c in ("y_m", "northing")), ix + 1)
        rows = rows[1:]
    pts = []
    for k, r in enumerate(rows, start=1):
        if len(r) <= max(ix, iy):
            raise InputError(path, f"vertex {k}: expected x and y, found {len(r)} value(s)")
        try:
            pts.append([float(r[ix]), float(r[iy])])
        except ValueError:
            raise InputError(path, f"vertex {k}: {r[ix]!r}, {r[iy]!r} are not numbers (x, y in metres)") from None
    return _ring(path, pts, "polygon")


def read_polygon(path) -> PlotPolygon:
    """A plot polygon from a CSV of x, y vertices (m) or a GeoJSON (.geojson / .json, or any
    file starting with '{'); one-line errors naming the file."""
    from .io.text import read_text

    path = Path(path)
    text = read_text(path, "plot polygon file not found", "cannot read the plot polygon")
    if path.suffix.lower() in (".geojson", ".json") or text.lstrip().startswith("{"):
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(path, f"not valid JSON (line {exc.lineno}: {exc.msg})") from None
        return PlotPolygon(_geojson_polygons(path, obj), str(path))
    return PlotPolygon([[_csv_ring(path, text)]], str(path))


def crop_to_polygon(cloud, polygon: PlotPolygon):
    """The cloud's points inside the polygon (``Cloud.subset``); the polygon is in the
    cloud's absolute coordinates."""
    return cloud.subset(polygon.contains(cloud.xyz, cloud.offset))
