"""Georeferencing of an inventory (stemmap georeference): a known local → UTM transform is
recovered from station GNSS (lat/lon and easting/northing), from a bag's NavSatFix against
trajectory.tum (with a no-fix and an outlier), and from a centre + bearing; user errors are one line."""
import hashlib
import json
import math

import numpy as np
import pyogrio.raw
import pyproj
import pytest
from typer.testing import CliRunner

from stemmap import georef
from stemmap.cli import app
from stemmap.errors import InputError, StemmapError
from stemmap.geometry.rigid import apply, se2
from stemmap.inventory import Tree, read_trees_csv, write_trees_csv
from stemmap.io.tum import write_tum

UTM = "EPSG:32633"
THETA = math.radians(37.5)          # local x axis, counter-clockwise from grid east
TRUE_T = se2(THETA, 500_123.4, 6_650_321.7)
BEARING_Y = (-37.5) % 360           # grid bearing of local +y under TRUE_T
STATIONS = np.array([[0.0, 0.0], [-3.99, 2.74], [-6.72, 6.24], [-11.88, 9.41], [-15.3, 13.03]])
TO_WGS = pyproj.Transformer.from_crs(UTM, "EPSG:4326", always_xy=True)
runner = CliRunner()


def trees():
    ts = [Tree(1, -3.2268, -19.8583, -7.22, 31.8, 11.4, 7.5, 0.31, 13, 0.9, 0.39, 3.3, 80.0, True),
          Tree(2, 12.5, 7.25, -5.25, 26.3, None, None, None, 36, None, 0.58, None, None, None),
          Tree(3, -25.0, 30.0, 2.0, 45.5, 20.0, 9.0, 1.2, 800, 0.5, 0.7, 1.0, 300.0, False)]
    ts[0].slices = {(1.0, 1.1): (33.4, 1.0)}
    ts[1].slices = {(1.0, 1.1): (None, None)}
    return ts


def make_inventory(d, stations=True):
    d.mkdir(parents=True, exist_ok=True)
    write_trees_csv(d / "trees.csv", trees())
    (d / "summary.json").write_text(json.dumps({"n_trees": 3, "crs": None}))
    if stations:
        lines = ["station,file,x,y,z,yaw_deg"]
        lines += [f"{k + 1},station_{k + 1:02d}.laz,{x:.9f},{y:.9f},{0.5 * k:.9f},0.0"
                  for k, (x, y) in enumerate(STATIONS)]
        (d / "stations.csv").write_text("\n".join(lines) + "\n")
    return d


def digests(d):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir()) if p.is_file()}


def assert_recovers(geo, T=TRUE_T, tol_m=1e-3, tol_deg=0.01):
    corners = np.array([[-50.0, -50.0], [50.0, -50.0], [50.0, 50.0], [-50.0, 50.0], [0.0, 0.0]])
    err = np.hypot(*(geo.apply(corners) - apply(T, corners)).T).max()
    assert err < tol_m, err
    want = math.degrees(math.atan2(T[0, 1], T[1, 1])) % 360
    d = (geo.rotation_deg - want + 180) % 360 - 180
    assert abs(d) < tol_deg, (geo.rotation_deg, want)
    np.testing.assert_allclose(geo.apply_inverse(geo.apply(corners)), corners, atol=1e-6)


def latlon(en):
    lon, lat = TO_WGS.transform(en[:, 0], en[:, 1])
    return np.asarray(lat), np.asarray(lon)


# ----------------------------------------------------------------------------- station GNSS
def test_station_fixes_latlon_recovers_transform_and_writes(tmp_path):
    inv = make_inventory(tmp_path / "inv")
    before = digests(inv)
    lat, lon = latlon(apply(TRUE_T, STATIONS))
    names = ["1", "station_02.laz", "station_03", "4", "STATION_05"]
    rows = ["station,lat,lon,alt"] + [f"{n},{a:.10f},{o:.10f},100.0" for n, a, o in zip(names, lat, lon)]
    (tmp_path / "gnss.csv").write_text("\n".join(rows) + "\n")
    geo = georef.from_station_fixes(tmp_path / "gnss.csv", inv)
    assert geo.crs == UTM  # the UTM zone of the mean lat/lon
    assert geo.method == "station-gnss" and geo.n_fixes == 5
    assert_recovers(geo)
    assert abs(geo.rotation_deg - BEARING_Y) < 0.01
    assert geo.rmse_m < 1e-3
    assert [r["station"] for r in geo.residuals] == [1, 2, 3, 4, 5]
    assert max(r["residual_m"] for r in geo.residuals) < 1e-3

    written = georef.write_georeference(inv, geo)
    assert {p.name for p in written} == {"georeference.json", "trees_georef.csv",
                                         "trees_georef.gpkg", "trees_georef.geojson"}
    assert all(p.is_file() for p in written)
    assert {k: v for k, v in digests(inv).items() if k in before} == before  # inputs untouched
    assert not [p for p in inv.iterdir() if ".part" in p.name]

    back = georef.load_georeference(inv)
    assert back.crs == geo.crs and back.method == geo.method and back.n_fixes == 5
    np.testing.assert_allclose(back.T, geo.T, rtol=0, atol=1e-9)
    j = json.loads((inv / "georeference.json").read_text())
    assert j["crs"] == UTM and len(j["transform"]) == 3 and j["rmse_m"] < 1e-3

    # trees_georef.csv: the same columns and values, x, y in the CRS
    src, out = read_trees_csv(inv / "trees.csv"), read_trees_csv(inv / "trees_georef.csv")
    assert (inv / "trees.csv").read_text().splitlines()[0] == (inv / "trees_georef.csv").read_text().splitlines()[0]
    xy = np.array([[r["x"], r["y"]] for r in src])
    en = np.array([[r["x"], r["y"]] for r in out])
    assert np.abs(en - apply(TRUE_T, xy)).max() < 1e-3
    for a, b in zip(src, out):
        assert {k: v for k, v in a.items() if k not in "xy"} == {k: v for k, v in b.items() if k not in "xy"}

    # the GIS files: the gpkg in UTM, the GeoJSON in WGS84 lon/lat
    meta, _, geom, fields = pyogrio.raw.read(str(inv / "trees_georef.gpkg"))
    assert pyproj.CRS.from_user_input(meta["crs"]).to_epsg() == 32633
    x = np.array([np.frombuffer(g[-16:], "<f8") for g in geom])
    assert np.abs(x - en).max() < 1e-3
    gj = json.loads((inv / "trees_georef.geojson").read_text())
    lon_lat = np.array([f["geometry"]["coordinates"] for f in gj["features"]])
    want_lat, want_lon = latlon(en)
    np.testing.assert_allclose(lon_lat, np.column_stack([want_lon, want_lat]), atol=1e-7)


def test_station_fixes_easting_northing(tmp_path):
    inv = make_inventory(tmp_path / "inv")
    en = apply(TRUE_T, STATIONS[[0, 2, 4]])
    en[1] += [0.03, -0.04]  # 5 cm off: shows in the residuals
    rows = ["station;e;n"] + [f"{s};{e:.4f};{n:.4f}" for s, (e, n) in zip((1, 3, 5), en)]
    (tmp_path / "gnss.csv").write_text("\n".join(rows) + "\n")
    geo = georef.from_station_fixes(tmp_path / "gnss.csv", inv, crs="EPSG:32633")
    assert geo.crs == UTM and geo.n_fixes == 3
    assert_recovers(geo, tol_m=0.05, tol_deg=0.5)
    res = {r["station"]: r["residual_m"] for r in geo.residuals}
    assert res[3] == max(res.values()) and 0.02 < res[3] < 0.05
    assert 0.01 < geo.rmse_m < 0.05
    # two exact fixes suffice
    en2 = apply(TRUE_T, STATIONS[[1, 3]])
    (tmp_path / "two.csv").write_text("station,easting,northing\n" + "".join(
        f"{s},{e:.4f},{n:.4f}\n" for s, (e, n) in zip(("station_02", "station_04"), en2)))
    assert_recovers(georef.from_station_fixes(tmp_path / "two.csv", inv, crs="EPSG:32633"))


@pytest.mark.parametrize("text,crs,exc,needles", [
    ("station,lat,lon\n1,60.0,15.0\n", None, StemmapError, ["only one station", "--bearing", "second"]),
    ("station,lat,lon\n1,60.0,15.0\n9,60.0001,15.0\n", None, InputError,
     ["unknown station '9'", "known: 1 (station_01.laz), 2 (station_02.laz)"]),
    ("station,height\n1,3\n", None, InputError, ["missing columns", "lat, lon", "easting, northing"]),
    ("name,lat,lon\n1,60,15\n", None, InputError, ["missing column 'station'"]),
    ("station,easting,northing\n1,500000,6650000\n3,500010,6650000\n", None, StemmapError, ["--crs"]),
    ("station,easting,northing\n1,500000,6650000\n3,500010,6650000\n", "EPSG:99999", StemmapError,
     ["EPSG:99999", "not a known coordinate reference system"]),
    ("station,easting,northing\n1,500000,6650000\n3,500010,6650000\n", "EPSG:4326", StemmapError,
     ["not a projected CRS"]),
    ("station,lat,lon\n1,60.0,15.0\n1,60.0001,15.0\n", None, InputError, ["station 1 is also on line 2"]),
    ("station,lat,lon\n1,sixty,15.0\n2,60.0001,15.0\n", None, InputError, ["line 2, column lat", "not a number"]),
    ("station,lat,lon\n1,160.0,15.0\n2,60.0001,15.0\n", None, InputError, ["not a WGS84 position"]),
])
def test_station_fixes_errors(tmp_path, text, crs, exc, needles):
    inv = make_inventory(tmp_path / "inv")
    (tmp_path / "gnss.csv").write_text(text)
    with pytest.raises(exc) as e:
        georef.from_station_fixes(tmp_path / "gnss.csv", inv, crs=crs)
    msg = str(e.value)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, msg


def test_station_fixes_too_close_and_not_an_inventory(tmp_path):
    inv = make_inventory(tmp_path / "inv")
    lines = "station,lat,lon\n1,60.0,15.0\n2,60.0,15.00001\n"  # ~0.56 m apart in lat/lon, but
    (tmp_path / "g.csv").write_text(lines)                      # stations 1, 2 are 4.8 m apart locally
    bad = georef.from_station_fixes(tmp_path / "g.csv", inv)     # → the misfit shows in the residuals
    assert abs(bad.rmse_m - (np.hypot(*STATIONS[1]) - 0.556) / 2) < 0.02
    close = tmp_path / "close"
    make_inventory(close, stations=False)
    (close / "stations.csv").write_text("station,file,x,y\n1,a.laz,0,0\n2,b.laz,0.5,1.0\n")
    with pytest.raises(StemmapError, match=r"1\.12 m apart at most"):
        georef.from_station_fixes(tmp_path / "g.csv", close)
    with pytest.raises(InputError, match="not an inventory output folder"):
        georef.from_station_fixes(tmp_path / "g.csv", tmp_path)
    single = make_inventory(tmp_path / "single", stations=False)
    with pytest.raises(InputError, match="no stations.csv.*--bearing"):
        georef.from_station_fixes(tmp_path / "g.csv", single)


# ----------------------------------------------------------------------------- NavSatFix
T_WALK = np.linspace(100.0, 160.0, 601)  # s, 10 Hz trajectory


def walk_xy(t):
    """A curved walk: a 20 m radius arc plus a drift, local metres."""
    a = (t - 100.0) / 60.0 * 1.5
    return np.column_stack([20 * np.sin(a) + 0.1 * (t - 100), 20 * (1 - np.cos(a))])


def write_mobile_inventory(d):
    make_inventory(d, stations=False)
    xy = walk_xy(T_WALK)
    xyz = np.column_stack([xy, 1.5 + 0.01 * (T_WALK - 100)])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (len(T_WALK), 1))
    write_tum(d / "trajectory.tum", T_WALK, xyz, q)
    return d


def write_fix_bag(path, fixes, ros2=False, topic="/gps/fix"):
    """fixes: (t, lat, lon, status) rows, as sensor_msgs/msg/NavSatFix (+ an Imu topic beside)."""
    from stemmap.io.rosbag import open_writer, time_msg
    writer, ts, serialize = open_writer(path, ros2)
    T = ts.types
    conn = writer.add_connection(topic, "sensor_msgs/msg/NavSatFix", typestore=ts)
    other = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
    V = T["geometry_msgs/msg/Vector3"]
    for k, (t, lat, lon, status) in enumerate(fixes):
        kw = {} if ros2 else {"seq": k}
        h = T["std_msgs/msg/Header"](stamp=time_msg(ts, t), frame_id="gps", **kw)
        msg = T["sensor_msgs/msg/NavSatFix"](
            header=h, status=T["sensor_msgs/msg/NavSatStatus"](status=int(status), service=1),
            latitude=float(lat), longitude=float(lon), altitude=50.0,
            position_covariance=np.diag([0.1, 0.1, 0.4]).ravel(), position_covariance_type=2)
        ns = int(round(t * 1e9))
        writer.write(conn, ns, serialize(msg, "sensor_msgs/msg/NavSatFix"))
        imu = T["sensor_msgs/msg/Imu"](
            header=h, orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9), angular_velocity=V(x=0.0, y=0.0, z=0.0),
            angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=0.0, y=0.0, z=9.8),
            linear_acceleration_covariance=np.zeros(9))
        writer.write(other, ns + 1, serialize(imu, "sensor_msgs/msg/Imu"))
    writer.close()
    return path


def fix_rows(t, shift_m=None):
    en = apply(TRUE_T, walk_xy(t))
    if shift_m is not None:
        en = en + shift_m
    lat, lon = latlon(en)
    return [[a, b, c, 0] for a, b, c in zip(t, lat, lon)]


@pytest.mark.parametrize("ros2", [False, True])
def test_navsatfix_recovers_with_nofix_and_outlier(tmp_path, ros2):
    inv = write_mobile_inventory(tmp_path / "inv")
    t = np.arange(98.5, 162.0, 1.0)            # 1 Hz; the first 2 and last 2 outside the walk
    rows = fix_rows(t)
    rows[10][3] = -1                            # no fix: its position is garbage
    rows[10][1], rows[10][2] = 0.0, 0.0
    en = apply(TRUE_T, walk_xy(np.array([t[30]])))[0] + [18.0, -11.0]  # multipath: 21 m off
    rows[30][1], rows[30][2] = (v[0] for v in latlon(en[None]))
    bag = write_fix_bag(tmp_path / ("log_ros2" if ros2 else "log.bag"), rows, ros2)
    geo = georef.from_navsatfix(bag, inv)
    assert geo.method == "navsatfix" and geo.crs == UTM
    assert_recovers(geo)
    assert geo.rmse_m < 1e-3
    src = geo.source
    assert src["topic"] == "/gps/fix" and src["n_messages"] == len(t)
    assert src["n_no_fix"] == 1 and src["n_outside_trajectory"] == 4 and src["n_outliers"] == 1
    bad = [r for r in geo.residuals if r["outlier"]]
    assert len(bad) == 1 and abs(bad[0]["t"] - t[30]) < 1e-6 and 20 < bad[0]["residual_m"] < 22
    assert geo.n_fixes == len(t) - 1 - 4 - 1 == len(geo.residuals) - 1
    assert not any(abs(r["t"] - t[10]) < 1e-6 for r in geo.residuals)
    written = georef.write_georeference(inv, geo)
    assert (inv / "trees_georef.gpkg") in written
    assert georef.load_georeference(inv).method == "navsatfix"


def test_navsatfix_errors(tmp_path):
    inv = write_mobile_inventory(tmp_path / "inv")
    t = np.arange(101.0, 159.0, 2.0)
    # the fixes on another clock
    late = write_fix_bag(tmp_path / "late.bag", [[a + 1e4, b, c, s] for a, b, c, s in fix_rows(t)])
    with pytest.raises(StemmapError, match="within the trajectory's time.*same clock"):
        georef.from_navsatfix(late, inv)
    # all without a fix
    nofix = write_fix_bag(tmp_path / "nofix.bag", [[a, b, c, -1] for a, b, c, _ in fix_rows(t)])
    with pytest.raises(StemmapError, match="0 usable fix"):
        georef.from_navsatfix(nofix, inv)
    # a span of less than 5 m: the first 1.5 s of the walk
    short = write_fix_bag(tmp_path / "short.bag", fix_rows(np.linspace(100.0, 101.5, 6)))
    with pytest.raises(StemmapError, match=r"span .* m \(< 5"):
        georef.from_navsatfix(short, inv)
    ok = write_fix_bag(tmp_path / "ok.bag", fix_rows(t), topic="/fix")
    with pytest.raises(InputError, match="no topic '/gnss'.*/fix"):
        georef.from_navsatfix(ok, inv, topic="/gnss")
    with pytest.raises(InputError, match="topic '/imu' is sensor_msgs/msg/Imu"):
        georef.from_navsatfix(ok, inv, topic="/imu")
    assert_recovers(georef.from_navsatfix(ok, inv, topic="/fix"))
    with pytest.raises(InputError, match="no trajectory.tum"):
        georef.from_navsatfix(ok, make_inventory(tmp_path / "tls"))
    with pytest.raises(InputError, match="no such file"):
        georef.from_navsatfix(tmp_path / "missing.bag", inv)
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(InputError, match="not a readable ROS bag"):
        georef.from_navsatfix(tmp_path / "junk.bag", inv)


# ----------------------------------------------------------------------------- centre + bearing
def test_centre_bearing():
    geo = georef.from_centre_bearing((500_000.0, 6_650_000.0), 30.0, "EPSG:32633", local_centre=(10.0, -5.0))
    assert geo.method == "centre-bearing" and geo.rmse_m is None and geo.crs == UTM
    np.testing.assert_allclose(geo.apply([[10.0, -5.0]])[0], [500_000.0, 6_650_000.0], atol=1e-6)
    # local +y 1 m → 1 m at bearing 30°: (sin 30°, cos 30°)
    d = geo.apply([[10.0, -4.0]])[0] - [500_000.0, 6_650_000.0]
    np.testing.assert_allclose(d, [0.5, math.sqrt(3) / 2], atol=1e-9)
    assert abs(geo.rotation_deg - 30.0) < 1e-9
    # the known transform from its origin and bearing
    back = georef.from_centre_bearing(TRUE_T[:2, 2], BEARING_Y, UTM)
    assert_recovers(back)
    # lat/lon: its UTM zone, the centre on the point
    lat, lon = latlon(TRUE_T[:2, 2][None])
    ll = georef.from_centre_bearing((lat[0], lon[0]), BEARING_Y, None, latlon=True)
    assert ll.crs == UTM
    assert_recovers(ll)
    with pytest.raises(StemmapError, match="needs the CRS"):
        georef.from_centre_bearing((500_000.0, 6_650_000.0), 30.0, None)
    with pytest.raises(StemmapError, match="not a WGS84 position"):
        georef.from_centre_bearing((95.0, 10.0), 30.0, None, latlon=True)
    # a round trip of the dict
    g2 = georef.Georeference.from_dict(json.loads(json.dumps(geo.to_dict())))
    np.testing.assert_allclose(g2.T, geo.T, atol=1e-9)
    assert g2.rmse_m is None and g2.source["bearing_deg"] == 30.0


def test_write_refuses_overwrite_and_load_errors(tmp_path):
    inv = make_inventory(tmp_path / "inv")
    assert georef.load_georeference(inv) is None
    geo = georef.from_centre_bearing((500_000.0, 6_650_000.0), 10.0, UTM)
    georef.write_georeference(inv, geo)
    first = (inv / "georeference.json").read_text()
    geo2 = georef.from_centre_bearing((500_000.0, 6_650_000.0), 20.0, UTM)
    with pytest.raises(StemmapError, match="already georeferenced.*--force"):
        georef.write_georeference(inv, geo2)
    assert (inv / "georeference.json").read_text() == first
    georef.write_georeference(inv, geo2, force=True)
    assert abs(georef.load_georeference(inv).rotation_deg - 20.0) < 1e-9
    for bad, needle in [("{not json", "not a valid georeference file"),
                        (json.dumps({"crs": UTM, "method": "centre-bearing", "n_fixes": 1}), "transform"),
                        (json.dumps({**geo.to_dict(), "transform": [[2, 0, 0], [0, 2, 0], [0, 0, 1]]}), "rigid"),
                        (json.dumps({**geo.to_dict(), "crs": "EPSG:99999"}), "EPSG:99999")]:
        (inv / "georeference.json").write_text(bad)
        with pytest.raises(InputError, match=needle) as e:
            georef.load_georeference(inv)
        assert "\n" not in str(e.value) and "georeference.json" in str(e.value)
    done = make_inventory(tmp_path / "utm")
    (done / "summary.json").write_text(json.dumps({"crs": "EPSG:32633"}))
    with pytest.raises(StemmapError, match="already in a CRS"):
        georef.write_georeference(done, geo)


# ----------------------------------------------------------------------------- CLI
def run(*args):
    return runner.invoke(app, ["georeference", *[str(a) for a in args]])


def test_cli_georeference(tmp_path):
    inv = make_inventory(tmp_path / "inv")
    lat, lon = latlon(apply(TRUE_T, STATIONS))
    (tmp_path / "gnss.csv").write_text("station,lat,lon\n" + "".join(
        f"{k + 1},{a:.10f},{o:.10f}\n" for k, (a, o) in enumerate(zip(lat, lon))))
    r = run(inv, "--stations-gnss", tmp_path / "gnss.csv", "--quiet")
    assert r.exit_code == 0, r.output
    assert "EPSG:32633" in r.output and "station-gnss" in r.output and "RMSE 0.000 m" in r.output
    assert "wrote 4 file(s)" in r.output and "trees_georef.gpkg" in r.output
    assert_recovers(georef.load_georeference(inv))
    # again: refused without --force, replaced with it
    r = run(inv, "--centre", "500000,6650000", "--bearing", "45", "--crs", UTM)
    assert r.exit_code == 1 and r.output.startswith("error:") and "--force" in r.output
    r = run(inv, "--centre", "500000,6650000", "--bearing", "45", "--crs", UTM, "--local-centre", "1,2", "--force")
    assert r.exit_code == 0, r.output
    g = georef.load_georeference(inv)
    assert abs(g.rotation_deg - 45.0) < 1e-9
    np.testing.assert_allclose(g.apply([[1.0, 2.0]])[0], [500_000.0, 6_650_000.0], atol=1e-6)


@pytest.mark.parametrize("args,needle", [
    ([], "give one source"),
    (["--stations-gnss", "g.csv", "--centre", "1,2", "--bearing", "3"], "--stations-gnss and --centre: give only one"),
    (["--centre", "1,2"], "needs --bearing"),
    (["--bearing", "3", "--stations-gnss", "g.csv"], "--bearing goes with --centre"),
    (["--centre", "a,b", "--bearing", "3", "--crs", UTM], "--centre 'a,b': expected E,N"),
    (["--centre-latlon", "60,15", "--bearing", "3", "--local-centre", "1"], "--local-centre '1'"),
    (["--centre", "1,2", "--bearing", "3", "--crs", "EPSG:99999"], "not a known coordinate reference system"),
    (["--topic", "/fix", "--centre", "1,2", "--bearing", "3"], "--topic is an option of --bag"),
])
def test_cli_errors_one_line(tmp_path, args, needle):
    inv = make_inventory(tmp_path / "inv")
    before = digests(inv)
    (tmp_path / "g.csv").write_text("station,lat,lon\n1,60,15\n")
    args = [tmp_path / a if a == "g.csv" else a for a in args]
    r = run(inv, *args)
    assert r.exit_code == 1, r.output
    text = r.output.strip().replace("\n", " ")
    assert r.output.startswith("error:") and needle in text, r.output
    assert "Traceback" not in r.output
    assert digests(inv) == before


def test_cli_not_an_inventory(tmp_path):
    r = run(tmp_path, "--centre-latlon", "60,15", "--bearing", "0")
    assert r.exit_code == 1 and "not an inventory output folder" in r.output.replace("\n", " ")
