"""Tiled processing on Dask (stemmap.tiles): tiles and ownership, coordinate-hashed samples,
tiled == untiled, a worker killed mid-run, an interrupted run resumed."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import REAL_LAZ
from stemmap.config import Config
from stemmap.errors import StemmapError
from stemmap.inventory import read_trees_csv
from stemmap.sampling import ground_sample, spacing_sample, spatial_seed
from stemmap.tiles import inventory_tiled
from stemmap.tiles.layout import make_tiles
from stemmap.tiles.source import Survey, read_tile, split_block


# --- layout and samples -------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.floats(-500, 500), st.floats(-500, 500), st.sampled_from([5.0, 12.0, 30.0]))
def test_every_point_has_exactly_one_owner(x, y, size):
    tiles = make_tiles((x - 40, y - 40, x + 40, y + 40), size, 3.0)
    owners = [t for t in tiles if t.owns(np.array([x]), np.array([y]))[0]]
    assert len(owners) == 1
    t = owners[0]
    bx = t.box  # the buffer is around the core: the point is at least 3 m inside the box
    assert bx[0] <= x - 3.0 + 1e-9 and x + 3.0 < bx[2] + 1e-9 and bx[1] <= y - 3.0 + 1e-9 and y + 3.0 < bx[3] + 1e-9
    assert bx[0] == t.x0 - 3.0 and bx[3] == t.y1 + 3.0


def test_tile_edges_are_shared_not_doubled():
    tiles = make_tiles((0, 0, 29.9, 29.9), 10.0, 2.0)
    assert len(tiles) == 9
    # on inner edges, at the corner, and beyond the survey's bounds (a stem centre behind its bark)
    x = np.array([10.0, 9.999999, 20.0, 0.0, -0.3, 31.0, 15.0])
    y = np.array([10.0, 10.0, 29.9, 0.0, -0.2, 15.0, 30.5])
    counts = sum(t.owns(x, y).astype(int) for t in tiles)
    assert counts.tolist() == [1, 1, 1, 1, 1, 1, 1]
    middle = [t for t in tiles if (t.row, t.col) == (1, 1)][0]
    assert not middle.owns(np.array([31.0]), np.array([15.0]))[0]


def test_samples_do_not_depend_on_the_split():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-20, 20, (200_000, 3))
    whole_g = ground_sample(xyz, len(xyz), 50_000)
    whole_s = spacing_sample(xyz, len(xyz), 40_000)
    assert 45_000 < whole_g.sum() < 55_000
    assert 30_000 < whole_s.sum() < 50_000
    # tiles by x: the same points are chosen in each part
    for lo, hi in [(-20, -3), (-3, 7), (7, 20)]:
        m = (xyz[:, 0] >= lo) & (xyz[:, 0] < hi)
        assert np.array_equal(ground_sample(xyz[m], len(xyz), 50_000), whole_g[m])
        assert np.array_equal(spacing_sample(xyz[m], len(xyz), 40_000), whole_s[m])
    # whole 1 m columns are in the spacing sample or out of it
    cell = np.floor(xyz[:, :2]).astype(int)
    key = cell[:, 0] * 1000 + cell[:, 1]
    for k in np.unique(key)[:50]:
        assert len(set(whole_s[key == k])) == 1
    assert spatial_seed(1.234, 5.678) == spatial_seed(1.234, 5.678) != spatial_seed(1.244, 5.678)


def test_parts_keep_the_points_exactly(tmp_path):
    """The first pass's parts give each tile the very coordinates (bit for bit) and order of
    the whole file."""
    from stemmap.io.las import read_las

    survey = Survey.open([REAL_LAZ], block_points=30_000)
    survey.parts_dir = str(tmp_path)
    tiles = make_tiles(survey.bounds, 4.0, 1.0)
    for k in range(len(survey.blocks)):
        _, names, _ = split_block(survey, k, tiles)
        for n in names:
            survey.parts.setdefault(n, []).append(k)
    whole = read_las(REAL_LAZ)
    survey.attrs = ("point_source_id", "gps_time")
    total = 0
    for t in tiles:
        pts = read_tile(survey, t)
        x0, y0, x1, y1 = t.box
        m = (whole.xyz[:, 0] >= x0) & (whole.xyz[:, 0] <= x1) & (whole.xyz[:, 1] >= y0) & (whole.xyz[:, 1] <= y1)
        assert np.array_equal(pts.xyz, whole.xyz[m])
        assert np.array_equal(pts.attrs["point_source_id"], np.zeros(m.sum(), np.uint16))  # (the file has none)
        assert set(pts.attrs) == {"point_source_id"}
        total += int(t.owns(pts.xyz[:, 0], pts.xyz[:, 1]).sum())
    assert total == len(whole)


# --- tiled inventory ------------------------------------------------------------------------

def _trees(path):
    rows = read_trees_csv(path)
    return np.array([[r["x"], r["y"], r["dbh_cm"]] for r in rows])


def assert_same_trees(a: np.ndarray, b: np.ndarray, tol_m: float = 0.001, tol_dbh_cm: float = 0.1):
    """The same trees (one to one), positions within ``tol_m`` and DBH within ``tol_dbh_cm``."""
    from scipy.spatial import cKDTree

    assert len(a) == len(b), f"{len(a)} trees untiled, {len(b)} tiled"
    d, j = cKDTree(b[:, :2]).query(a[:, :2])
    assert len(set(j.tolist())) == len(a)  # one to one
    assert d.max() <= tol_m, f"positions differ by up to {1000 * d.max():.2f} mm"
    assert np.abs(a[:, 2] - b[j, 2]).max() <= tol_dbh_cm


@pytest.fixture(scope="module")
def real_untiled(tmp_path_factory):
    from stemmap.pipeline import inventory

    out = tmp_path_factory.mktemp("untiled") / "out"
    inventory([REAL_LAZ], out, Config(), quiet=True)
    return out


def test_tiled_real_scan_equals_untiled(real_untiled, tmp_path):
    """The real plot in 5 m tiles (4 tiles, most stems near an edge) on two local workers."""
    out = tmp_path / "tiled"
    res = inventory_tiled([REAL_LAZ], out, Config(), tile_size=5.0, buffer=3.0, workers=2, quiet=True)
    a, b = _trees(real_untiled / "trees.csv"), _trees(out / "trees.csv")
    assert len(a) >= 10
    assert_same_trees(a, b)
    t = res.summary["tiles"]
    assert t["tiles"] == 4 and t["tiles_computed"] == 4 and t["tiles_reused"] == 0 and t["workers"] == 2
    # the classified cloud: every point once, in the tile that owns it, labelled like the untiled one's
    n = 0
    labelled = 0
    for p in sorted((out / "cloud").glob("*.laz")):
        las = laspy.read(p)
        n += len(las.points)
        labelled += int((np.asarray(las["tree_id"]) > 0).sum())
    ref = laspy.read(real_untiled / "cloud.laz")
    assert n == len(ref.points)
    assert labelled == int((np.asarray(ref["tree_id"]) > 0).sum())
    assert not (out / "tiles" / "parts").exists()  # the first pass's parts are gone
    s = json.loads((out / "summary.json").read_text())
    s0 = json.loads((real_untiled / "summary.json").read_text())
    assert s["plot"]["stems_per_ha"] == pytest.approx(s0["plot"]["stems_per_ha"], rel=1e-9)
    assert s["plot"]["basal_area_m2_per_ha"] == pytest.approx(s0["plot"]["basal_area_m2_per_ha"], rel=1e-6)
    assert (out / "report.html").stat().st_size > 10_000


def test_several_files_are_one_survey(real_untiled, tmp_path):
    """The plot as two files (as a survey's files in time order: each spans the whole plot,
    each with its own header offset): tiled over both, the trees of the one file untiled."""
    las = laspy.read(REAL_LAZ)
    half = len(las.points) // 2
    parts = [tmp_path / "a.laz", tmp_path / "b.laz"]
    for k, (path, sel) in enumerate(zip(parts, (slice(0, half), slice(half, None)))):
        hdr = laspy.LasHeader(point_format=las.header.point_format, version=las.header.version)
        hdr.scales = las.header.scales
        shift = np.array([1.0, 2.0, 0.0]) * k  # the second file's origin elsewhere: the same points
        hdr.offsets = las.header.offsets + shift
        rec = las.points[sel].copy()
        for i, dim in enumerate("XYZ"):
            rec.array[dim] -= np.round(shift[i] / las.header.scales[i]).astype(np.int32)
        with laspy.open(path, mode="w", header=hdr) as w:
            w.write_points(rec)
    assert not np.array_equal(laspy.open(parts[0]).header.offsets, laspy.open(parts[1]).header.offsets)
    res = inventory_tiled(parts, tmp_path / "out", Config(), tile_size=5.0, buffer=3.0, workers=2, quiet=True,
                          cloud=False)
    assert res.summary["tiles"]["points"] == len(las.points)
    assert_same_trees(_trees(real_untiled / "trees.csv"), _trees(tmp_path / "out" / "trees.csv"))


def test_a_finished_run_reruns_no_tile(real_untiled, tmp_path):
    out = tmp_path / "tiled"
    inventory_tiled([REAL_LAZ], out, Config(), tile_size=5.0, buffer=3.0, workers=1, quiet=True, cloud=False)
    again = inventory_tiled([REAL_LAZ], out, Config(), tile_size=5.0, buffer=3.0, workers=1, quiet=True,
                            cloud=False)
    t = again.summary["tiles"]
    assert t["resumed"] and t["tiles_reused"] == 4 and t["tiles_computed"] == 0
    assert_same_trees(_trees(real_untiled / "trees.csv"), _trees(out / "trees.csv"))
    # other settings in the same folder: refused, not mixed
    cfg = Config()
    cfg.stems.min_dbh_cm = 9.0
    with pytest.raises(StemmapError, match="other inputs or settings"):
        inventory_tiled([REAL_LAZ], out, cfg, tile_size=5.0, buffer=3.0, workers=1, quiet=True)


def test_bad_tiled_input_gives_clear_errors(tmp_path):
    from typer.testing import CliRunner

    from stemmap.cli import app

    r = CliRunner().invoke(app, ["inventory", str(REAL_LAZ), "-o", str(tmp_path / "a"), "--tile-size", "5",
                                 "--buffer", "0.5"])
    assert r.exit_code == 1 and "buffer" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["inventory", str(REAL_LAZ), "-o", str(tmp_path / "b"), "--workers", "2"])
    assert r.exit_code == 1 and "--tile-size" in r.output
    r = CliRunner().invoke(app, ["inventory", str(tmp_path / "missing.laz"), "-o", str(tmp_path / "c"),
                                 "--tile-size", "5"])
    assert r.exit_code == 1 and "missing.laz" in r.output and "Traceback" not in r.output
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "x.txt").write_text("keep me")
    r = CliRunner().invoke(app, ["inventory", str(REAL_LAZ), "-o", str(tmp_path / "d"), "--tile-size", "5"])
    assert r.exit_code == 1 and "not empty" in r.output
    assert (tmp_path / "d" / "x.txt").read_text() == "keep me"


# --- a simulated scan: killed workers, interrupted runs ------------------------------------

@pytest.fixture(scope="module")
def sim_scan(tmp_path_factory):
    """A simulated mobile scan of a 30 m square (about 3 M points) and its untiled inventory."""
    from stemmap.pipeline import inventory
    from stemmap.sim import simulate

    d = tmp_path_factory.mktemp("hectare")
    simulate("mls-hectare", d / "sim", seed=2, points=3_000_000, size_m=30.0)
    scan = d / "sim" / "map.laz"
    inventory([scan], d / "untiled", Config(), quiet=True)
    return scan, _trees(d / "untiled" / "trees.csv")


def _cli(args: list[str]) -> subprocess.Popen:
    code = "import sys; from stemmap.cli import app; sys.argv = ['stemmap'] + sys.argv[1:]; app()"
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


MEASURED = "tile_*.measured.json"  # a tile's first half done


def _wait_for_tiles(work: Path, n: int, proc: subprocess.Popen, pattern: str = MEASURED, timeout: float = 600) -> int:
    t0 = time.time()
    while time.time() - t0 < timeout:
        done = len(list(work.glob(pattern)))
        if done >= n:
            return done
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.stdout.read()}")
        time.sleep(0.2)
    raise AssertionError("no tiles finished in time")


@pytest.mark.slow
def test_sim_tiled_equals_untiled(sim_scan, tmp_path):
    scan, ref = sim_scan
    res = inventory_tiled([scan], tmp_path / "out", Config(), tile_size=10.0, buffer=3.0, workers=2,
                          quiet=True, cloud=False)
    assert len(ref) >= 20
    assert_same_trees(ref, _trees(tmp_path / "out" / "trees.csv"))
    assert res.summary["tiles"]["tiles_computed"] == res.summary["tiles"]["tiles"] >= 9


@pytest.mark.slow
def test_a_killed_worker_has_its_tile_recomputed(sim_scan, tmp_path):
    """SIGKILL one worker process while it measures a tile: Dask reruns the tile on a
    restarted worker, and the result is still the whole, correct one."""
    import psutil

    scan, ref = sim_scan
    out = tmp_path / "out"
    proc = _cli(["inventory", scan, "-o", out, "--tile-size", "10", "--workers", "2", "--no-cloud", "--quiet"])
    try:
        _wait_for_tiles(out / "tiles", 1, proc)
        workers = [c for c in psutil.Process(proc.pid).children(recursive=True)
                   if "resource_tracker" not in " ".join(c.cmdline())]
        assert workers, "no worker processes found"
        busy = max(workers, key=lambda c: c.cpu_percent(interval=0.2))
        busy.send_signal(signal.SIGKILL)
        killed_at = len(list((out / "tiles").glob(MEASURED)))
        output, _ = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, output
    s = json.loads((out / "summary.json").read_text())["tiles"]
    assert killed_at < s["tiles"]  # the kill happened while tiles were still to do
    assert s["tiles_computed"] == s["tiles_measured"] == s["tiles"]
    assert_same_trees(ref, _trees(out / "trees.csv"))


@pytest.mark.slow
def test_an_interrupted_run_resumes_with_the_missing_tiles_only(sim_scan, tmp_path):
    """Kill the whole run (client and workers) after a few tiles are measured; the same
    command then measures only the tiles that were not, and the result is the full one."""
    scan, ref = sim_scan
    out = tmp_path / "out"
    args = ["inventory", scan, "-o", out, "--tile-size", "10", "--workers", "2", "--no-cloud", "--quiet"]
    proc = _cli(args)
    try:
        _wait_for_tiles(out / "tiles", 3, proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not (out / "trees.csv").exists()
    done = {p.name for p in (out / "tiles").glob(MEASURED)}
    res = inventory_tiled([scan], out, Config(), tile_size=10.0, buffer=3.0, workers=2, quiet=True, cloud=False)
    t = res.summary["tiles"]
    assert t["resumed"] and len(done) >= 3
    assert t["tiles_measured"] == t["tiles"] - len(done) > 0  # only the missing ones
    assert t["tiles_computed"] == t["tiles"]
    assert_same_trees(ref, _trees(out / "trees.csv"))


# --- COPC input -----------------------------------------------------------------------------

def write_copc(src: Path, dst: Path, depth: int = 1) -> None:
    """A COPC file of ``src`` (copclib): every 16th point in the root node, the rest in the
    octree's leaves at ``depth`` (1: laspy walks the hierarchy from the root, level by level)."""
    copc = pytest.importorskip("copclib", reason="needs copclib (the dev extra) to write COPC")
    las = laspy.convert(laspy.read(src), point_format_id=6)
    h = las.header
    X = np.column_stack([las.x, las.y, las.z])
    lo, hi = X.min(0), X.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 + 0.01
    w = copc.FileWriter(str(dst), copc.CopcConfigWriter(6, copc.Vector3(*h.scales), copc.Vector3(*h.offsets)))
    w.copc_config.las_header.min, w.copc_config.las_header.max = copc.Vector3(*lo), copc.Vector3(*hi)
    info = w.copc_config.copc_info
    info.center_x, info.center_y, info.center_z = centre
    info.halfsize, info.spacing = half, 2 * half / 128
    rec = las.points.array
    root = np.arange(len(X)) % 16 == 0
    w.AddNode(copc.VoxelKey(0, 0, 0, 0), copc.VectorChar(np.frombuffer(rec[root].tobytes(), np.int8)))
    X, rec = X[~root], rec[~root]
    n = 2 ** depth
    ijk = np.clip(np.floor((X - (centre - half)) / (2 * half / n)).astype(int), 0, n - 1)
    key = (ijk[:, 0] * n + ijk[:, 1]) * n + ijk[:, 2]
    for k in np.unique(key):
        i, r = divmod(int(k), n * n)
        j, m = divmod(r, n)
        w.AddNode(copc.VoxelKey(depth, i, j, m), copc.VectorChar(np.frombuffer(rec[key == k].tobytes(), np.int8)))
    w.Close()


def test_copc_input_is_read_by_octree_queries(real_untiled, tmp_path):
    """The real plot as COPC: each tile asks the octree for its box (no parts are cut); the
    same trees as from the LAZ. (The COPC's node order is not the LAZ's point order, which a
    few choices still see: DBH within 2 mm here, positions within 1 mm.)"""
    from laspy.copc import CopcReader

    src = tmp_path / "plot.copc.laz"
    write_copc(REAL_LAZ, src)
    with CopcReader.open(str(src)) as r:
        assert len(r.query()) == 114024
    res = inventory_tiled([src], tmp_path / "out", Config(), tile_size=5.0, buffer=3.0, workers=2, quiet=True,
                          cloud=False)
    assert res.summary["tiles"]["points"] == 114024
    assert not any((tmp_path / "out" / "tiles").glob("parts/*"))
    assert_same_trees(_trees(real_untiled / "trees.csv"), _trees(tmp_path / "out" / "trees.csv"), tol_dbh_cm=0.2)


def test_a_running_scheduler_is_used(real_untiled, tmp_path):
    """--scheduler tcp://…: the tiles run on the workers of a cluster started apart (here a
    `dask scheduler` and a `dask worker` on this machine)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dask = Path(sys.executable).with_name("dask")
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        time.sleep(2)
        procs.append(subprocess.Popen([str(dask), "worker", addr, "--nthreads", "1", "--nworkers", "2",
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      start_new_session=True))
        from dask.distributed import Client
        with Client(addr, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        res = inventory_tiled([REAL_LAZ], tmp_path / "out", Config(), tile_size=5.0, buffer=3.0, scheduler=addr,
                              quiet=True, cloud=False)
    finally:
        for p in procs[::-1]:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout=30)
    assert res.summary["tiles"]["scheduler"] == addr and res.summary["tiles"]["workers"] == 2
    assert_same_trees(_trees(real_untiled / "trees.csv"), _trees(tmp_path / "out" / "trees.csv"))
    import dask
    with dask.config.set({"distributed.comm.timeouts.connect": "3s"}), pytest.raises(StemmapError, match="cannot connect"):
        inventory_tiled([REAL_LAZ], tmp_path / "out2", Config(), tile_size=5.0, buffer=3.0, scheduler=addr,
                        quiet=True)


@pytest.mark.slow
def test_a_tile_too_big_for_its_worker_gives_a_clear_error_and_resumes(sim_scan, tmp_path):
    """One worker with too little memory for a 60 m tile: Dask restarts it and retries the tile,
    then the run stops with a one-line error; the same command with more memory resumes."""
    scan, ref = sim_scan
    out = tmp_path / "out"
    with pytest.raises(StemmapError, match="killed its worker"):
        inventory_tiled([scan], out, Config(), tile_size=60.0, buffer=3.0, workers=1, memory_limit="250MB",
                        quiet=True, cloud=False)
    res = inventory_tiled([scan], out, Config(), tile_size=60.0, buffer=3.0, workers=1, memory_limit="3GB",
                          quiet=True, cloud=False)
    assert res.summary["tiles"]["resumed"]
    assert_same_trees(ref, _trees(out / "trees.csv"))
