"""The mls-hectare simulator: a lane walk over a square written tile by tile (count, LAZ, stems, split, CLI)."""
from __future__ import annotations

import csv
import json

import laspy
import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.errors import StemmapError
from stemmap.sim import SCENARIOS, load_truth, simulate
from stemmap.sim import hectare as H

SMALL = dict(points=2_000_000, size_m=30.0)  # 4 walk tiles of 15 m, ~90 s of walk
runner = CliRunner()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """One small scene; every call of the LAZ writer recorded."""
    out = tmp_path_factory.mktemp("hectare")
    writes = []
    orig = laspy.LasWriter.write_points

    def spy(self, points):
        writes.append(len(points))
        return orig(self, points)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(laspy.LasWriter, "write_points", spy)
        summary = simulate("mls-hectare", out, seed=1, chunk_points=300_000, **SMALL)
    return out, summary, writes


def _truth_trees(out):
    with open(out / "truth_trees.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_point_count_near_the_target(small):
    out, s, _ = small
    assert "mls-hectare" in SCENARIOS
    with laspy.open(out / "map.laz") as r:
        n = r.header.point_count
    assert abs(n - SMALL["points"]) <= 0.1 * SMALL["points"], n
    j = json.loads((out / "truth.json").read_text())
    assert j["points"] == n == s["points"] and j["files"] == ["map.laz"] and j["tiles_per_side"] == 2
    assert {"seconds", "peak_rss_mb", "size_m", "tiles", "seed", "scenario"} <= set(j)
    assert sum(t["points"] for t in j["tiles"]) == n and len(j["tiles"]) == 4


def test_laz_reads_back_with_crs_time_and_intensity(small):
    out, s, _ = small
    las = laspy.read(out / "map.laz")
    h = las.header
    assert h.version.minor == 4 and h.point_format.id == 6
    assert np.allclose(h.scales, 0.001)
    assert h.parse_crs().to_epsg() == 32633
    x, y = np.asarray(las.x), np.asarray(las.y)
    assert 400_000 < x.min() < x.max() < 600_000 and 6_600_000 < y.min() < y.max() < 6_800_000
    # about the square and its range, rotated: within (size + 2 × range) · √2
    assert x.max() - x.min() < (30 + 2 * 25) * 1.5 and y.max() - y.min() < (30 + 2 * 25) * 1.5
    t = np.asarray(las.gps_time)
    assert t.min() >= H.CLOCK_START and t.max() <= H.CLOCK_START + s["walk_s"] + 0.2 and np.ptp(t) > 60
    inten = np.asarray(las.intensity)
    assert inten.max() > 20 and (inten > 0).mean() > 0.9
    # the ground is where the truth says (smooth ground + micro-relief within a few cm)
    tr = load_truth(out)
    z = np.asarray(las.z)
    lowest = z < np.percentile(z, 30)
    dz = z[lowest] - tr.ground_z(np.column_stack([x[lowest], y[lowest]]), smooth=False)
    assert np.median(np.abs(dz)) < 0.05


def test_stems_where_the_truth_says(small):
    """In-area trees of DBH ≥ 15 cm: the points 1.2–1.4 m above the ground within 1.5 radii of
    the truth centre are there, and their median distance from it (and a circle fit) is the truth
    radius within 1.5 cm for most trees (range noise 1.5 cm, drift ≤ 3 cm, bark furrows, ovality)."""
    out, _, _ = small
    las = laspy.read(out / "map.laz")
    xyz = np.column_stack([las.x, las.y, las.z])
    kd = cKDTree(xyz[:, :2])
    med, fit = [], []
    for r in _truth_trees(out):
        if r["in_area"] != "1" or float(r["dbh_cm"]) < 15:
            continue
        x, y, zg, R = float(r["x"]), float(r["y"]), float(r["z_ground"]), float(r["dbh_cm"]) / 200
        p = xyz[kd.query_ball_point([x, y], 1.5 * R)]
        p = p[(p[:, 2] - zg >= 1.2) & (p[:, 2] - zg <= 1.4)]
        assert len(p) >= 15, f"tree {r['tree_id']}: {len(p)} points at breast height"
        q = p[:, :2] - [x, y]
        med.append(np.median(np.hypot(*q.T)) - R)
        A = np.column_stack([2 * q, np.ones(len(q))])
        cx, cy, c = np.linalg.lstsq(A, (q ** 2).sum(axis=1), rcond=None)[0]
        fit.append(np.sqrt(c + cx * cx + cy * cy) - R)
    med, fit = np.abs(med), np.abs(fit)
    assert len(med) >= 15
    assert np.mean(med <= 0.015) >= 0.85, np.round(med * 100, 2)
    assert np.mean(fit <= 0.015) >= 0.75, np.round(fit * 100, 2)


def test_truth_files(small):
    out, s, _ = small
    rows = _truth_trees(out)
    assert {"tree_id", "x", "y", "z_ground", "dbh_cm", "height_m", "crown_base_m", "volume_m3", "lean_deg",
            "top_visible", "in_area"} <= set(rows[0])
    inside = [r for r in rows if r["in_area"] == "1"]
    assert 0 < len(inside) < len(rows) == s["n_trees"]
    # in_area: inside the square (world frame), the rest in the 10 m round it
    assert all(abs(float(r["x_world"])) <= 15 and abs(float(r["y_world"])) <= 15 for r in inside)
    assert all(max(abs(float(r["x_world"])), abs(float(r["y_world"]))) <= 25 for r in rows)
    tr = load_truth(out)
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    assert np.allclose(tr.ground_z(xy), [float(r["z_ground"]) for r in rows], atol=1e-6)
    traj = np.loadtxt(out / "truth_trajectory.tum")
    assert len(traj) == s["sweeps"] and np.all(np.diff(traj[:, 0]) > 0)
    # the scanner is carried ~1.6 m above the ground
    assert np.median(traj[:, 3] - tr.ground_z(traj[:, 1:3])) == pytest.approx(1.6, abs=0.1)


def test_written_in_chunks_never_the_whole_scene(small):
    """Memory is bounded by the chunk, not the scene: the writer gets at least one chunk per walk
    tile, none larger than chunk_points."""
    _, s, writes = small
    assert sum(writes) == s["points"] and len(writes) == s["chunks_written"]
    assert len(writes) >= len(s["tiles"]) == 4
    assert max(writes) <= 300_000 < s["points"] / 5


class _FakeCaster:
    """Stands in for a Caster in the forked workers: one small batch per task."""

    def cast_batch(self, turns, sel=None):
        return np.zeros(len(turns)), int(turns[0])


def test_stream_batches_runs_at_most_a_window_ahead():
    fed = []

    def tasks():
        for k in range(40):
            fed.append(k)
            yield np.array([k]), None

    for workers, window in ((1, 0), (2, 3)):
        fed.clear()
        got = []
        for r in H.stream_batches(_FakeCaster(), tasks(), workers, window):
            got.append(r[1])
            assert len(fed) - len(got) <= max(window, 0)  # results held or in flight
        assert got == list(range(40))


def test_split_writes_one_file_per_tile_with_the_same_points(small, tmp_path):
    """The CLI with --points 2M --size 30 --split: the same scene as the fixture, one LAZ per walk tile."""
    out0, s0, _ = small
    out = tmp_path / "split"
    r = runner.invoke(app, ["simulate", "mls-hectare", "-o", str(out), "--points", "2M", "--size", "30", "--split",
                            "--seed", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    files = sorted(out.glob("map_*.laz"))
    assert len(files) == 4 and not (out / "map.laz").exists()
    assert {f.name for f in files} == {"map_0_0.laz", "map_0_1.laz", "map_1_0.laz", "map_1_1.laz"}
    times = np.sort(np.concatenate([laspy.read(f).gps_time for f in files]))
    assert np.array_equal(times, np.sort(laspy.read(out0 / "map.laz").gps_time))  # same points (chunking aside)
    boxes = [laspy.open(f).header for f in files]
    overlap = [min(a.maxs[0], b.maxs[0]) - max(a.mins[0], b.mins[0]) for a, b in zip(boxes, boxes[1:])]
    assert min(overlap) > 5  # neighbouring tiles' files overlap spatially (the sensor's range)
    assert json.loads((out / "truth.json").read_text())["files"] == [f.name for f in files]


def test_cli_bad_points_and_other_scenarios(tmp_path):
    out = tmp_path / "o"
    for args, needle in ((["mls-hectare", "--points", "abc"], "--points 'abc'"),
                         (["mls-hectare", "--points", "1,5M"], "--points"),
                         (["mls-hectare", "--duration", "5"], "--duration"),
                         (["tls-flat", "--points", "2M"], "mls-hectare"),
                         (["mls-loop", "--split"], "mls-hectare")):
        r = runner.invoke(app, ["simulate", *args, "-o", str(out)])
        text = r.output.strip()
        assert r.exit_code == 1 and text.startswith("error:") and needle in text, text
        assert len(text.splitlines()) == 1 and "Traceback" not in text
        assert not out.exists() or not any(out.iterdir())
    assert H.parse_points("200M") == 200_000_000 and H.parse_points("2.5k") == 2500
    assert H.parse_points("20,000,000") == H.parse_points("20_000_000") == 20_000_000
    with pytest.raises(StemmapError, match="points"):
        H.parse_points("-2M")
    with pytest.raises(StemmapError, match="unknown simulate option"):
        simulate("mls-hectare", tmp_path / "x", point=5)
    r = runner.invoke(app, ["simulate", "--help"])
    flat = " ".join(r.output.replace("│", " ").split())
    assert "--points" in flat and "200M" in flat and "scanned area, m" in flat and "--split" in flat
