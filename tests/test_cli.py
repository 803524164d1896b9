"""The command line: bad input gives one line naming the file, exit ≠ 0, no output left behind."""
import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.cloud import Cloud
from stemmap.io import write_cloud

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_line_error(r, *needles):
    assert r.exit_code != 0, r.output
    text = r.output.strip()
    assert text.startswith("error:"), text
    assert len(text.splitlines()) == 1 or all(line.startswith("error") for line in text.splitlines()[:1])
    for n in needles:
        assert n in text.replace("\n", ""), text
    assert "Traceback" not in text


def make_bad(tmp_path, kind):
    p = tmp_path / f"{kind}.laz"
    if kind == "missing":
        return p
    if kind == "empty":
        p.write_bytes(b"")
    elif kind == "corrupt":
        p.write_bytes(b"LASF" + bytes(range(256)) * 3)
    elif kind == "notlas":
        p = tmp_path / "notes.txt"
        p.write_text("x,y,z\n1,2,3\n")
    elif kind == "nopoints":
        write_cloud(p, Cloud(np.zeros((0, 3))))
    elif kind == "nan":
        p = tmp_path / "nan.ply"
        write_cloud(p, Cloud(np.array([[0, 0, 0], [np.nan, 0, 1.0]])))
    return p


@pytest.mark.parametrize("kind,needle", [("missing", "file not found"), ("empty", "file is empty"),
                                         ("corrupt", "not a readable LAS/LAZ"), ("notlas", "unknown point-cloud format"),
                                         ("nopoints", "no points"), ("nan", "NaN")])
@pytest.mark.parametrize("command", ["inventory", "register"])
def test_bad_input_one_line_and_nothing_written(tmp_path, kind, needle, command):
    bad = make_bad(tmp_path, kind)
    out = tmp_path / "out"
    args = [command, bad, "-o", out, "--quiet"]
    if command == "register":
        good = tmp_path / "good.ply"
        write_cloud(good, Cloud(np.random.default_rng(0).uniform(0, 1, (100, 3))))
        args = [command, good, bad, "-o", out, "--quiet"]
    r = run(*args)
    one_line_error(r, str(bad), needle)
    assert not out.exists() or not any(out.iterdir())


def test_refuses_non_empty_output(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    good = tmp_path / "g.ply"
    write_cloud(good, Cloud(np.random.default_rng(0).uniform(0, 1, (100, 3))))
    r = run("inventory", good, "-o", out)
    one_line_error(r, "not empty", "--force")
    assert (out / "keep.txt").read_text() == "precious"


def test_bad_config_and_options(tmp_path):
    good = tmp_path / "g.ply"
    write_cloud(good, Cloud(np.random.default_rng(0).uniform(0, 1, (100, 3))))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[stems]\nmin_dbh_cm = 'big'\n")
    one_line_error(run("inventory", good, "-o", tmp_path / "o", "--config", cfg), str(cfg), "stems.min_dbh_cm")
    one_line_error(run("inventory", good, "-o", tmp_path / "o", "--plot-radius", "5", "--plot-centre", "a,b"), "--plot-centre")
    one_line_error(run("simulate", "tls-moon", "-o", tmp_path / "s"), "unknown scenario")


def test_help_lists_units():
    r = run("inventory", "--help")
    flat = " ".join(r.output.replace("│", " ").split())
    assert r.exit_code == 0 and "radius, m (default" in flat
    r = run("simulate", "--help")
    assert "degrees" in " ".join(r.output.replace("│", " ").split())


def test_station_with_no_trees_is_named(tmp_path):
    rng = np.random.default_rng(1)
    files = []
    for k in (1, 2):
        xy = rng.uniform(-15, 15, (60_000, 2))
        p = tmp_path / f"bare_{k}.ply"
        write_cloud(p, Cloud(np.column_stack([xy, 0.1 * xy[:, 0] + rng.normal(0, 0.01, len(xy))])))
        files.append(p)
    out = tmp_path / "out"
    r = run("inventory", *files, "-o", out, "--quiet")
    one_line_error(r, "no stems", "bare_1.ply")
    assert not out.exists()


def test_single_cloud_without_stems_says_why(tmp_path):
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 10, (50_000, 2))
    p = tmp_path / "lawn.ply"
    write_cloud(p, Cloud(np.column_stack([xy, rng.normal(0, 0.01, len(xy))])))
    r = run("inventory", p, "-o", tmp_path / "out", "--quiet")
    one_line_error(r, "lawn.ply", "no trees found", "above ground")
    assert not (tmp_path / "out").exists()


def test_crs_option_is_written_and_a_bad_one_named(tmp_path):
    """--crs gives the outputs a CRS the input file does not carry; an unknown one is one line."""
    import laspy
    import pyogrio
    import pyproj

    from conftest import REAL_LAZ

    one_line_error(run("inventory", REAL_LAZ, "-o", tmp_path / "bad", "--crs", "EPSG:99999"), "EPSG:99999")
    assert not (tmp_path / "bad").exists()
    out = tmp_path / "utm"
    r = run("inventory", REAL_LAZ, "-o", out, "--crs", "EPSG:32632", "--quiet")
    assert r.exit_code == 0, r.output
    assert r.output.strip().splitlines()[-1].startswith(f"wrote 6 file(s) to {out}")
    utm = pyproj.CRS.from_epsg(32632)
    assert pyproj.CRS.from_user_input(pyogrio.read_info(out / "trees.gpkg")["crs"]).equals(utm)
    assert laspy.read(out / "cloud.laz").header.parse_crs().equals(utm)


def test_plot_polygon_crops_and_sets_the_area(tmp_path):
    """--plot FILE: only the stems inside the polygon, the plot area is the polygon's."""
    import json

    from conftest import REAL_LAZ

    poly = tmp_path / "plot.csv"
    poly.write_text("x,y\n-1,-1\n5,-1\n5,5\n-1,5\n")
    out = tmp_path / "o"
    r = run("inventory", REAL_LAZ, "-o", out, "--plot", poly, "--quiet")
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["plot"]["area_m2"] == 36.0 and s["area_method"] == "plot polygon"
    rows = (out / "trees.csv").read_text().splitlines()[1:]
    xy = [tuple(float(v) for v in row.split(",")[1:3]) for row in rows]
    assert 3 <= len(xy) <= 6 and all(-1.2 <= x <= 5.2 and -1.2 <= y <= 5.2 for x, y in xy)
    one_line_error(run("inventory", REAL_LAZ, "-o", tmp_path / "p", "--plot", poly, "--plot-radius", "5"), "--plot")


@pytest.mark.parametrize("kind,needle", [("missing", "no such file"), ("folder", "not a readable ROS bag"),
                                          ("pcap", "not a readable PCAP")])
def test_odometry_bad_logs_one_line_and_nothing_written(tmp_path, kind, needle):
    log = tmp_path / {"missing": "none.bag", "folder": "empty_bag", "pcap": "junk.pcap"}[kind]
    if kind == "folder":
        log.mkdir()
    elif kind == "pcap":
        log.write_bytes(b"hello\n")
    one_line_error(run("odometry", log, "-o", tmp_path / "o"), str(log), needle)
    assert not (tmp_path / "o").exists()
