"""`stemmap slam2d` end to end on a simulated forest-machine drive (sim atv-2d): accuracy against
the truth, the three log formats, bad input (no GNSS, NaN/inf ranges, time going backwards,
empty scans, a log that breaks off), live sensors over TCP with a disconnect, and the live view."""
from __future__ import annotations

import csv
import json
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.config import Config
from stemmap.io.log2d import open_log2d
from stemmap.sim import simulate
from stemmap.slam2d.metrics import evaluate_run
from stemmap.slam2d.pipeline import run

runner = CliRunner()


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """A 45 s drive (about 80 m of the strip road) with DGPS and IMU."""
    d = tmp_path_factory.mktemp("atv") / "sim"
    simulate("atv-2d", d, seed=3, duration_s=45.0)
    return d


@pytest.fixture(scope="module")
def result(drive, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("atv") / "out"
    r = runner.invoke(app, ["slam2d", str(drive / "log.bag"), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    return out, evaluate_run(out, drive)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_a_short_drive_maps_the_trees_and_the_path(result):
    out, ev = result
    tr, tm = ev["trajectory"], ev["trees"]
    assert tr["relative_rmse_m"] < 0.15
    # (45 s is shorter than the DGPS bias's correlation time: no fusion can average it away
    # here; the 2× of the issue is measured on whole drives in benchmarks/slam2d.py)
    assert tr["absolute_rmse_m"] < tr["raw_dgps_rmse_m"]
    assert tr["max_jump_m"] < 0.2
    assert tm["found_near_pct"] >= 90
    assert tm["position_rmse_m"] < 0.15
    assert tm["diameter_rmse_cm"] < 2.5 and abs(tm["diameter_bias_cm"]) < 1.5
    assert tm["false"] - tm["false_on_distractors"] <= 0.03 * tm["mapped"]  # false trees not on a distractor


def test_outputs_carry_local_and_utm_coordinates(drive, result):
    out, _ = result
    names = {p.name for p in out.iterdir()}
    assert {"trajectory.csv", "trees.csv", "trees.gpkg", "trees.geojson", "report.html", "summary.json"} <= names
    trees = _rows(out / "trees.csv")
    assert trees and all(r["x_utm"] and r["dbh_cm"] and r["z_ground"] == "" for r in trees)
    assert float(trees[0]["x_utm"]) > 1e5  # UTM eastings
    s = json.loads((out / "summary.json").read_text())
    assert s["gnss"]["crs"] == "EPSG:32635" and s["n_trees"] == len(trees)
    assert 2.0 < s["map"]["beam_widening_mrad"] < 12.0  # calibrated on the drive (the sim's beam: 10 mrad, 2 of 7 rays)
    # the stand density of the strip within 15 m of the path, against the truth's (no volume: no heights)
    fig = s["plot"]
    assert fig["volume_m3_per_ha"] is None and fig["area_m2"] > 1000
    truth = _rows(drive / "truth_trees.csv")
    path = np.array([(float(r["x"]), float(r["y"])) for r in _rows(drive / "truth_trajectory.csv")])
    from scipy.spatial import cKDTree
    d, _ = cKDTree(path).query(np.array([(float(r["x"]), float(r["y"])) for r in truth]))
    true_per_ha = (d <= 15).sum() / (fig["area_m2"] / 1e4)
    assert 0.85 < fig["stems_per_ha"] / true_per_ha < 1.25
    traj = _rows(out / "trajectory.csv")
    assert float(traj[0]["x"]) == 0 and float(traj[0]["y"]) == 0 and traj[-1]["x_utm"]


@pytest.mark.parametrize("fmt", ["log_ros2", "csv"])
def test_the_other_log_formats_give_the_same_map(drive, result, tmp_path, fmt):
    out, ev = result
    r = runner.invoke(app, ["slam2d", str(drive / fmt), "-o", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 0, r.output
    ev2 = evaluate_run(tmp_path / "o", drive)
    assert abs(ev2["trees"]["mapped"] - ev["trees"]["mapped"]) <= 0.05 * ev["trees"]["mapped"]
    assert ev2["trajectory"]["relative_rmse_m"] < 0.15


class Mangled:
    """The drive's events with bad input mixed in: NaN and inf ranges, empty scans, a scan whose
    stamp goes backwards, the GNSS left out, and (optionally) the log breaking off."""

    def __init__(self, path: Path, gnss: bool = False, break_after: int | None = None):
        self.log = open_log2d(path)
        self.path, self.kind, self.n_scans = path, "test", self.log.n_scans
        self.frames, self.frame_ids = self.log.frames, self.log.frame_ids  # the mounts (lever arm, IMU)
        self.gnss, self.break_after = gnss, break_after
        self.laser_topic = self.gnss_topic = None

    def events(self):
        from stemmap.errors import InputError
        rng = np.random.default_rng(0)
        k = 0
        for kind, ev in self.log.events():
            if kind == "fix" and not self.gnss:
                continue
            if kind == "scan":
                k += 1
                if self.break_after and k > self.break_after:
                    raise InputError(self.path, f"corrupt bag after {k} messages")
                r = ev.ranges.astype(np.float32).copy()
                r[rng.random(len(r)) < 0.03] = np.nan
                r[rng.random(len(r)) < 0.03] = -np.inf
                ev = replace(ev, ranges=r)
                if k % 200 == 0:
                    yield "scan", replace(ev, t=ev.t - 0.02, ranges=np.zeros(0, np.float32))  # an empty scan
                    yield "scan", replace(ev, t=ev.t - 0.01, ranges=np.full(361, np.inf, np.float32))  # nothing in range
                if k == 300:
                    yield "scan", replace(ev, t=ev.t - 5.0)  # a stamp that goes backwards
            yield kind, ev


def test_bad_input_is_handled_and_nothing_mapped_is_lost(drive, result, tmp_path):
    _, ev = result
    s = run(Mangled(drive / "log.bag"), tmp_path / "o", Config(), quiet=True)
    w = " ".join(s["warnings"])
    assert "no GNSS" in w and "local frame" in w and len([x for x in s["warnings"] if "GNSS" in x]) == 1
    assert "not after the previous one" in w
    assert s["counts"]["backwards"] == 1 and s["counts"]["empty_scans"] >= 2
    ev2 = evaluate_run(tmp_path / "o", drive)
    assert ev2["trees"]["found_near_pct"] >= ev["trees"]["found_near_pct"] - 5
    assert ev2["trajectory"]["relative_rmse_m"] < 0.15
    assert "x_utm" not in ev2["trajectory"] or "absolute_rmse_m" not in ev2["trajectory"]
    rows = _rows(tmp_path / "o" / "trees.csv")
    assert rows and all(r["x_utm"] == "" for r in rows)


class Gappy(Mangled):
    """The drive with the laser (and the IMU) silent for 4 s, twice: a sensor that dropped out
    and came back while the machine drove on."""

    def events(self):
        k = 0
        for kind, ev in self.log.events():
            k += kind == "scan"
            if kind != "fix" and (300 <= k < 400 or 700 <= k < 800):
                continue
            yield kind, ev


def test_after_a_sensor_gap_the_machine_relocalises_on_its_map(drive, result, tmp_path):
    _, ev = result
    s = run(Gappy(drive / "log.bag", gnss=True), tmp_path / "o", Config(), quiet=True)
    assert s["counts"]["gaps"] == 2 and any("relocalised" in w for w in s["warnings"])
    ev2 = evaluate_run(tmp_path / "o", drive)
    assert ev2["trajectory"]["relative_rmse_m"] < 0.15
    assert ev2["trees"]["found_near_pct"] >= ev["trees"]["found_near_pct"] - 5
    assert ev2["trees"]["false"] - ev2["trees"]["false_on_distractors"] <= 0.03 * ev2["trees"]["mapped"]


def test_a_log_that_breaks_off_keeps_the_map_so_far(drive, tmp_path):
    s = run(Mangled(drive / "log.bag", gnss=True, break_after=600), tmp_path / "o", Config(), quiet=True)
    assert any("ended early" in w and "kept" in w for w in s["warnings"])
    assert s["counts"]["scans"] >= 600 and s["n_trees"] > 20
    assert (tmp_path / "o" / "trees.csv").exists() and (tmp_path / "o" / "trajectory.csv").exists()


def test_user_mistakes_give_one_line_errors(drive, tmp_path):
    for args, msg in ((["slam2d", str(tmp_path / "missing.bag"), "-o", str(tmp_path / "a")], "no such"),
                      (["slam2d", "-o", str(tmp_path / "b")], "either a LOG"),
                      (["slam2d", str(drive / "log.bag"), "-o", str(tmp_path / "c"), "--odometry", "xyz"], "icp, sog or both"),
                      (["slam2d", str(drive / "log.bag"), "-o", str(tmp_path / "d"), "--crs", "EPSG:4326"], "projected"),
                      (["slam2d", "-o", str(tmp_path / "e"), "--laser", "http://x"], "sick://"),
                      (["emulate", str(tmp_path / "missing.bag")], "no such")):
        r = runner.invoke(app, args)
        assert r.exit_code != 0 and "Traceback" not in r.output, r.output
        assert msg in r.output, (args, r.output)


@pytest.mark.slow
def test_live_sensors_over_tcp_survive_a_disconnect(drive, tmp_path):
    """The drive replayed by the SICK (CoLa A) and NMEA emulators on loopback; the laser link
    drops once mid-run; `stemmap slam2d --laser … --gnss …` reconnects and keeps its map."""
    from stemmap.sim.emulators import NmeaEmulator, SickEmulator
    log = open_log2d(drive / "log.bag")
    scans = list(log.scans())[:500]  # 20 s
    fixes = [f for f in log.fixes() if f.t <= scans[-1].t]
    with SickEmulator(scans, disconnect_after=250) as sick, NmeaEmulator(fixes) as nmea:
        sick.start()
        nmea.start()
        r = runner.invoke(app, ["slam2d", "-o", str(tmp_path / "o"), "-q", "--laser", f"sick://127.0.0.1:{sick.port}",
                                "--gnss", f"nmea://127.0.0.1:{nmea.port}", "--duration", "23"])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["counts"]["scans"] >= 480  # one telegram cut by the disconnect at most
    assert s["n_trees"] > 20
    assert s["gnss"] is not None or any("GNSS" in w for w in s["warnings"])


def test_live_view_shows_the_map_grow_while_a_log_is_processed(drive, tmp_path):
    websockets = pytest.importorskip("websockets.sync.client")
    from stemmap.slam2d.live import LiveView
    counts = []
    with LiveView(port=0) as view:
        def listen():
            with websockets.connect(view.url.replace("http", "ws") + "ws") as ws:
                while True:
                    try:
                        msg = json.loads(ws.recv(timeout=3))
                    except TimeoutError:
                        return
                    if "trees" in msg:
                        counts.append(sum(t[4] != "removed" for t in msg["trees"]))
        th = threading.Thread(target=listen, daemon=True)
        th.start()
        time.sleep(0.3)
        run(open_log2d(drive / "log.bag"), tmp_path / "o", Config(), quiet=True, live_view=view)
        th.join(10)
    assert len(counts) >= 3 and counts[-1] > counts[0] and max(counts) > 30
