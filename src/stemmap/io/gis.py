"""GIS outputs of the tree table (issue 3): trees.gpkg and trees.geojson, written with pyogrio.

One point layer ``trees`` with every trees.csv column (same names, the values rounded as in
trees.csv, NULL where trees.csv is empty). The point is the stem centre at breast height
(trees.csv's x, y) as a 2D point: its height is the ``z_ground`` attribute, not a Z coordinate,
because a Z in GeoJSON means metres above the WGS84 ellipsoid, which z_ground is not.
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import fields
from pathlib import Path

import numpy as np

from ..inventory import Tree, tree_records
from .atomic import atomic_path

LAYER = "trees"
LOCAL_NAME = "stemmap local frame (first station / map origin)"
#: the output frame when no CRS is known: metres in the frame of the first station (or of the
#: map), declared so that a GIS does not take the coordinates for WGS84 degrees
LOCAL_CRS = (f'LOCAL_CS["{LOCAL_NAME}",LOCAL_DATUM["stemmap local origin",32767],'
             'UNIT["metre",1],AXIS["X",EAST],AXIS["Y",NORTH]]')


def _missing(v) -> bool:
    return v is None or (isinstance(v, (float, np.floating)) and not math.isfinite(v))


def _columns(trees: list[Tree], offset: np.ndarray | None):
    """Names, arrays and NULL masks of the trees.csv columns (``inventory.tree_records``:
    offset added to x, y, z_ground; the per-slice columns too)."""
    names, rows = tree_records(trees, offset)
    kinds = {f.name: str(f.type).split("|")[0].strip() for f in fields(Tree)}  # "int", "float", "bool"
    data, masks = [], []
    for name in names:
        kind = kinds.get(name, "float")
        values = [d.get(name) for d in rows]
        mask = np.array([_missing(v) for v in values], bool)
        if kind == "bool":
            col = np.array([bool(v) and not m for v, m in zip(values, mask)], bool)
        elif kind == "int":
            col = np.array([0 if m else int(v) for v, m in zip(values, mask)], np.int64)
        else:  # trees.csv's 4 decimals, so that all outputs hold the same numbers
            col = np.array([math.nan if m else float(f"{float(v):.4f}")
                            for v, m in zip(values, mask)], np.float64)
        data.append(col)
        masks.append(mask if mask.any() else None)
    return names, data, masks


def _points(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """WKB 2D points (little-endian, type 1); no geometry where x or y is missing."""
    wkb = np.empty(len(x), dtype=object)
    wkb[:] = [struct.pack("<BIdd", 1, 1, a, b) if math.isfinite(a) and math.isfinite(b) else None
              for a, b in zip(x, y)]
    return wkb


def write_trees_gis(gpkg: Path, geojson: Path, trees: list[Tree], offset: np.ndarray | None,
                    crs: str | None) -> None:
    """Write trees.gpkg and trees.geojson atomically (both complete or neither).

    trees.gpkg holds ``crs`` (WKT or "EPSG:xxxx"), or :data:`LOCAL_CRS` when it is None.
    trees.geojson is RFC 7946 (lon/lat WGS84, reprojected by GDAL) when ``crs`` is projected or
    geographic; otherwise it keeps the local metres and says so: a ``crs`` member naming the
    WKT (GDAL, hence QGIS, reads it instead of assuming WGS84) and a ``description``.
    The x, y, z_ground attributes are trees.csv's, in the output frame, in both files.
    """
    import pyogrio.raw
    import pyproj

    names, data, masks = _columns(trees, offset)
    geometry = _points(data[names.index("x")], data[names.index("y")])
    known = pyproj.CRS.from_user_input(crs) if crs else None
    wkt = known.to_wkt() if known is not None else LOCAL_CRS
    frame = known.name if known is not None else f"the {LOCAL_NAME}"
    common = dict(field_mask=masks, layer=LAYER, geometry_type="Point", crs=wkt)
    # 15 significant figures print trees.csv's decimals as they are (GDAL's 17 add noise)
    options = {"SIGNIFICANT_FIGURES": "15"}
    if known is not None and (known.is_projected or known.is_geographic):
        options |= {"RFC7946": "YES", "COORDINATE_PRECISION": "8",  # 1e-8° ≈ 1 mm
                    "DESCRIPTION": f"Stem map: points in WGS84 lon/lat; x, y, z_ground in {frame} (m)"}
    else:
        member = {"crs": {"type": "name", "properties": {"name": wkt}}}
        options |= {"FOREIGN_MEMBERS_COLLECTION": json.dumps(member),
                    "DESCRIPTION": f"Stem map: metres in {frame}, NOT WGS84 longitude/latitude"}
    with atomic_path(gpkg) as tmp_gpkg, atomic_path(geojson) as tmp_json:
        pyogrio.raw.write(str(tmp_gpkg), geometry, data, names, driver="GPKG", **common,
                          layer_options={"DESCRIPTION": f"Stem map: stem centres at breast height, {frame}"})
        pyogrio.raw.write(str(tmp_json), geometry, data, names, driver="GeoJSON", **common,
                          layer_options=options)
