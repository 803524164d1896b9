"""GIS outputs (issue 3): trees.gpkg / trees.geojson hold trees.csv with its CRS or a local frame,
and cloud.laz carries classes, tree_id and the CRS in its LAS 1.4 header."""
import json
import math
import sqlite3
import struct

import laspy
import numpy as np
import pyogrio
import pyogrio.raw
import pyproj
import pytest

from stemmap.cloud import Cloud
from stemmap.errors import StemmapError
from stemmap.inventory import TREE_COLUMNS, Tree, read_trees_csv, write_trees_csv
from stemmap.io import read_cloud, write_cloud
from stemmap.io import gis
from stemmap.io.gis import LOCAL_CRS, write_trees_gis

OFFSET = np.array([500_000.0, 5_000_000.0, 300.0])
UTM = "EPSG:32632"


def some_trees():
    return [
        Tree(1, 0.123, 0.456, 1.25, 31.4, 22.5, 8.1, 0.81, 420, 0.35, 0.9, 1.5, 300.0, True),
        Tree(2, 12.5, -7.25, 0.5, 18.0, None, None, None, 95, None, 0.4, None, None, None),
        Tree(3, -3.0001, 9.9999, 2.0, 45.5, 28.0, float("nan"), 1.9, 800, 0.5, 0.7, float("inf"), 90.0, False),
    ]


def write_all(tmp_path, crs, trees=None):
    trees = some_trees() if trees is None else trees
    write_trees_csv(tmp_path / "trees.csv", trees, OFFSET)
    write_trees_gis(tmp_path / "trees.gpkg", tmp_path / "trees.geojson", trees, OFFSET, crs)
    return read_trees_csv(tmp_path / "trees.csv")


def same(value, expected) -> bool:
    """A file's value against trees.csv's (None where empty); NULLs read back as None or NaN."""
    if expected is None:
        return value is None or (isinstance(value, float) and math.isnan(value))
    return value is not None and float(value) == expected


def expected_crs(crs):
    return pyproj.CRS(crs or LOCAL_CRS)


@pytest.mark.parametrize("crs", [None, UTM])
def test_gpkg_holds_trees_csv(tmp_path, crs):
    rows = write_all(tmp_path, crs)
    info = pyogrio.read_info(tmp_path / "trees.gpkg")
    assert pyogrio.list_layers(tmp_path / "trees.gpkg")[:, 0].tolist() == ["trees"]
    assert info["layer_name"] == "trees" and info["geometry_type"] == "Point" and info["features"] == 3
    assert list(info["fields"]) == TREE_COLUMNS
    assert pyproj.CRS(info["crs"]).equals(expected_crs(crs))
    meta, _, geometry, values = pyogrio.raw.read(tmp_path / "trees.gpkg")
    assert list(meta["fields"]) == TREE_COLUMNS
    for i, row in enumerate(rows):
        for name, col in zip(meta["fields"], values):
            assert same(col[i].item(), row[name]), (i, name, col[i], row[name])
        # the point is (x, y) of trees.csv, to the last bit at UTM size
        assert struct.unpack("<BIdd", geometry[i]) == (1, 1, row["x"], row["y"])
    assert rows[0]["x"] == 500_000.123 and rows[0]["y"] == 5_000_000.456


@pytest.mark.parametrize("crs", [None, UTM])
def test_gpkg_tables_declare_the_crs(tmp_path, crs):
    write_all(tmp_path, crs)
    with sqlite3.connect(tmp_path / "trees.gpkg") as con:
        table, kind, srs_id = con.execute("SELECT table_name, data_type, srs_id FROM gpkg_contents").fetchone()
        assert (table, kind) == ("trees", "features")
        assert con.execute("SELECT table_name, geometry_type_name, srs_id, z, m FROM gpkg_geometry_columns"
                           ).fetchall() == [("trees", "POINT", srs_id, 0, 0)]
        name, org, code, definition = con.execute(
            "SELECT srs_name, organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys "
            "WHERE srs_id = ?", (srs_id,)).fetchone()
        assert pyproj.CRS(definition).equals(expected_crs(crs))
        if crs:
            assert (srs_id, org, code) == (32632, "EPSG", 32632)
        else:  # not the undefined SRS (-1 / 0) that a GIS would take for WGS84 or unknown
            assert srs_id > 0 and org == "NONE" and name == gis.LOCAL_NAME
            assert pyproj.CRS(definition).is_engineering
        # missing values are SQL NULL, never a sentinel
        h, cb, top = con.execute("SELECT height_m, crown_base_m, top_visible FROM trees WHERE tree_id = 2").fetchone()
        assert (h, cb, top) == (None, None, None)
        lean, top = con.execute("SELECT lean_deg, top_visible FROM trees WHERE tree_id = 3").fetchone()
        assert (lean, top) == (None, 0)


def test_geojson_in_a_local_frame_says_so(tmp_path):
    rows = write_all(tmp_path, None)
    doc = json.loads((tmp_path / "trees.geojson").read_text())
    assert doc["name"] == "trees" and "NOT WGS84" in doc["description"]
    assert pyproj.CRS(doc["crs"]["properties"]["name"]).equals(pyproj.CRS(LOCAL_CRS))
    assert pyproj.CRS(pyogrio.read_info(tmp_path / "trees.geojson")["crs"]).equals(pyproj.CRS(LOCAL_CRS))
    assert len(doc["features"]) == len(rows)
    for f, row in zip(doc["features"], rows):
        assert f["geometry"] == {"type": "Point", "coordinates": [row["x"], row["y"]]}  # metres, as in trees.csv
        assert list(f["properties"]) == TREE_COLUMNS
        assert all(same(f["properties"][k], row[k]) for k in TREE_COLUMNS)


def test_geojson_with_a_projected_crs_is_rfc7946(tmp_path):
    rows = write_all(tmp_path, UTM)
    doc = json.loads((tmp_path / "trees.geojson").read_text())
    assert "crs" not in doc  # RFC 7946: WGS84 lon/lat, no crs member
    to_wgs84 = pyproj.Transformer.from_crs(UTM, "EPSG:4326", always_xy=True)
    for f, row in zip(doc["features"], rows):
        lon, lat = f["geometry"]["coordinates"]
        assert np.allclose((lon, lat), to_wgs84.transform(row["x"], row["y"]), rtol=0, atol=1e-8)
        assert 8.9 < lon < 9.1 and 45.1 < lat < 45.2
        assert all(same(f["properties"][k], row[k]) for k in TREE_COLUMNS)  # x, y stay UTM metres


def test_no_trees_and_no_half_files(tmp_path, monkeypatch):
    write_all(tmp_path, None, trees=[])
    assert pyogrio.read_info(tmp_path / "trees.gpkg")["features"] == 0
    assert json.loads((tmp_path / "trees.geojson").read_text())["features"] == []
    out = tmp_path / "crash"
    real, calls = pyogrio.raw.write, []

    def crash_on_geojson(path, *a, **k):
        calls.append(path)
        if k.get("driver") == "GeoJSON":
            raise RuntimeError("disk full")
        return real(path, *a, **k)

    monkeypatch.setattr(pyogrio.raw, "write", crash_on_geojson)
    with pytest.raises(RuntimeError):
        write_trees_gis(out / "trees.gpkg", out / "trees.geojson", some_trees(), OFFSET, UTM)
    assert len(calls) == 2 and list(out.iterdir()) == []  # neither file, no temporary left


def test_las_header_carries_crs_classes_and_tree_id(tmp_path):
    rng = np.random.default_rng(0)
    n = 2000
    cls = rng.choice(np.array([2, 3, 4, 5, 64], np.uint8), n)
    tid = np.where(cls == 64, rng.integers(1, 40, n), 0).astype(np.uint32)
    cloud = Cloud(rng.uniform(0, 30, (n, 3)), OFFSET, {"classification": cls, "tree_id": tid}, UTM)
    write_cloud(tmp_path / "cloud.laz", cloud)
    las = laspy.read(tmp_path / "cloud.laz")
    hdr = las.header
    assert (hdr.version.major, hdr.version.minor, hdr.point_format.id) == (1, 4, 6)
    assert hdr.global_encoding.wkt  # LAS 1.4: the CRS is WKT, and the header says so
    wkt = [v for v in hdr.vlrs if isinstance(v, laspy.vlrs.known.WktCoordinateSystemVlr)]
    assert len(wkt) == 1 and wkt[0].string.startswith('PROJCS["WGS 84 / UTM zone 32N"')  # WKT1
    assert not [v for v in hdr.vlrs if isinstance(v, laspy.vlrs.known.GeoKeyDirectoryVlr)]
    assert hdr.parse_crs().equals(pyproj.CRS(UTM))
    assert np.array_equal(np.asarray(las.classification), cls)
    assert np.array_equal(np.asarray(las.tree_id), tid)
    # and stemmap reads its own output back: same CRS, the WKT of a file passes through unchanged
    back = read_cloud(tmp_path / "cloud.laz")
    assert pyproj.CRS(back.crs).equals(pyproj.CRS(UTM))
    write_cloud(tmp_path / "again.laz", back)
    assert laspy.read(tmp_path / "again.laz").header.parse_crs().equals(pyproj.CRS(UTM))


def test_las_refuses_an_unreadable_crs(tmp_path):
    with pytest.raises(StemmapError, match="CRS"):
        write_cloud(tmp_path / "c.laz", Cloud(np.zeros((3, 3)), crs="EPSG:not-a-code"))


def test_inventory_outputs_agree(tmp_path):
    """A small simulated station moved to UTM with a CRS: cloud.laz, trees.gpkg and trees.csv."""
    from typer.testing import CliRunner

    from stemmap.cli import app
    from stemmap.io.las import read_las, write_las
    from stemmap.sim import simulate

    simulate("tls-flat", tmp_path / "sim", seed=0, plot=1, station_xy=[(0, 0)], max_range_m=10,
             angular_step_deg=0.5)
    station = read_las(tmp_path / "sim" / "station_01.laz")
    station.offset = station.offset + OFFSET
    station.crs = UTM
    write_las(tmp_path / "utm.laz", station)
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["inventory", str(tmp_path / "utm.laz"), "-o", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    rows = read_trees_csv(out / "trees.csv")
    assert rows
    las = laspy.read(out / "cloud.laz")
    assert las.header.global_encoding.wkt and las.header.parse_crs().equals(pyproj.CRS(UTM))
    cls, tid = np.asarray(las.classification), np.asarray(las.tree_id)
    assert set(np.unique(cls)) <= {2, 3, 4, 5, 64} and (cls == 2).any() and (cls == 64).any()
    assert (tid[cls == 64] > 0).all()  # every stem point names its tree
    assert set(np.unique(tid[tid > 0])) <= {int(r["tree_id"]) for r in rows}
    if (out / "trees.gpkg").exists():  # wired by the pipeline
        info = pyogrio.read_info(out / "trees.gpkg")
        assert info["features"] == len(rows) and pyproj.CRS(info["crs"]).equals(pyproj.CRS(UTM))
        _, _, geometry, values = pyogrio.raw.read(out / "trees.gpkg", columns=["tree_id", "x", "y"])
        for g, i, row in zip(geometry, values[0], rows):
            assert i == row["tree_id"] and struct.unpack("<BIdd", g)[2:] == (row["x"], row["y"])
