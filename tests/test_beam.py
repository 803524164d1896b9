"""The laser's beam per sensor: the datasheet table, the simulated exit aperture, the echo width
correction for exit + divergence, and the beam calibrated on the drive (slam2d)."""
from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.config import Slam2DConfig
from stemmap.errors import StemmapError
from stemmap.sensors import SENSORS, sensor
from stemmap.sim.laser2d import LaserSensor, Obstacles, cast_scan
from stemmap.slam2d.echoes import EchoConfig, find_echoes
from stemmap.slam2d.graph import TreeMap, calibrate_beam


def test_the_table_has_the_sensors_and_a_bad_name_lists_them():
    for name in ("sick-lms1xx", "sick-lms5xx", "hokuyo-utm-30lx", "velodyne-vlp16", "ouster-os0", "ouster-os1", "unknown"):
        assert name in SENSORS
    b = sensor("SICK_LMS1xx")
    assert (b.exit_mm, b.divergence_mrad, b.spacing_deg) == (8.0, 15.0, 0.5)
    assert sensor("velodyne-vlp16").divergence_mrad == 3.0
    with pytest.raises(StemmapError, match=r"unknown sensor 'lms9000': choose one of sick-lms1xx, .*, unknown"):
        sensor("lms9000")


def test_config_beam_takes_the_datasheet_unless_set():
    b = Slam2DConfig(sensor="sick-lms1xx").beam()
    assert (b["exit_mm"], b["divergence_mrad"], b["noise_m"]) == (8.0, 15.0, 0.012)
    b = Slam2DConfig(sensor="sick-lms1xx", divergence_mrad=4.0).beam()
    assert b["divergence_mrad"] == 4.0 and b["datasheet"]["divergence_mrad"] == 15.0
    assert Slam2DConfig().beam()["sensor"] == "unknown"


def test_cli_bad_sensor_is_one_line(tmp_path):
    r = CliRunner().invoke(app, ["slam2d", str(tmp_path / "none.bag"), "-o", str(tmp_path / "o"), "--sensor", "nope", "-q"])
    assert r.exit_code != 0
    assert "unknown sensor 'nope'" in r.output and "Traceback" not in r.output


def _spans(exit_mm: float, div_mrad: float, rho: float, R: float = 0.12, n: int = 80):
    """Mean angular span excess (rad) and the width-corrected echo diameters of a trunk cast by
    the simulator's laser at near range ``rho``."""
    sen = LaserSensor(beam_exit_mm=exit_mm, beam_width_mrad=div_mrad, dropout=0.0, noise_m=0.002)
    rng = np.random.default_rng(1)
    ex, d0, d1 = [], [], []
    for _ in range(n):
        b = rng.uniform(-0.5, 0.5)
        ob = Obstacles.make(1, x=(rho + R) * np.cos(b), y=(rho + R) * np.sin(b), r_ref=R, top=5.0)
        ret = cast_scan(ob, None, [0, 0, 0], np.eye(3), sen, rng)
        e0 = find_echoes(ret.ranges, sen.angle_min, sen.angle_increment, EchoConfig(noise_m=0.002))
        e1 = find_echoes(ret.ranges, sen.angle_min, sen.angle_increment, EchoConfig(noise_m=0.002, exit_m=exit_mm * 1e-3))
        ex.append(e0.width_rad[0] - 2 * np.arcsin(R / (e0.near_m[0] + R)))
        d0.append(e0.diameter_m[0])
        d1.append(e1.diameter_m[0])
    return np.mean(ex), np.mean(d0), np.mean(d1)


def test_the_exit_aperture_widens_trunks_by_a_share_of_exit_over_range():
    # 2 of 7 sub-rays make an echo: 4/7 of the footprint widens the span
    w0, _, _ = _spans(0.0, 5.0, 4.0)
    w1, d0, d1 = _spans(15.0, 5.0, 4.0)
    assert w1 - w0 == pytest.approx(4 / 7 * 0.015 / 4.0, abs=0.8e-3)  # (± the beams' quantisation)
    # the echo correction with the exit width takes it off (about the exit width, in diameter)
    assert d0 - d1 == pytest.approx(0.015, abs=0.004)


def _synthetic(c: float, delta: float, arcs: bool, seed: int = 2):
    """Trees passed at many ranges: whole-beam spans widened by δ + c / ρ, and (optionally) the
    near-arc diameters of those seen close."""
    rng = np.random.default_rng(seed)
    spacing = np.radians(0.5)
    tm = TreeMap()
    R = rng.uniform(0.08, 0.25, 60)
    for j in range(60):
        for k in range(40):
            near = rng.uniform(2, 15)
            span = 2 * np.arcsin(R[j] / (near + R[j])) + delta + c / near
            w = np.floor(span / spacing + rng.uniform()) * spacing
            a = 2 * R[j] + rng.normal(0, 0.02) if arcs and near < 4 else np.nan
            args = (0.0, near + R[j], w, near + rng.normal(0, 0.01), a, 0.02)
            if k == 0:
                tm.add(np.zeros(2), 1.0, 2 * R[j], 1.0, *args)
            else:
                tm.update(np.array([j]), np.zeros((1, 2)), np.ones(1), np.array([2 * R[j]]), np.ones(1),
                          *(np.array([v]) for v in args))
    return tm, R, spacing


def test_final_diameters_recover_exit_and_divergence_with_near_arcs():
    tm, R, spacing = _synthetic(0.008, 0.006, arcs=True)
    d, w = tm.final_diameters(15.0, 0.005, spacing, exit0=0.0, prior_sd=(1.0, 0.05))
    assert w == pytest.approx(0.006, abs=0.4e-3)
    assert tm.beam["exit_m"] == pytest.approx(0.008, abs=2.5e-3)
    assert 0.2e-3 < tm.beam["sd_exit_m"] < 2.5e-3 and tm.beam["sd_divergence_rad"] < 0.3e-3
    err = d - 2 * R
    assert abs(err.mean()) < 0.003 and np.sqrt((err ** 2).mean()) < 0.01


def test_without_near_arcs_the_exit_width_is_the_prior():
    tm, R, spacing = _synthetic(0.008, 0.006, arcs=False)
    d, w = tm.final_diameters(15.0, 0.005, spacing, exit0=0.004, prior_sd=(1.0, 0.002))
    assert tm.beam["exit_m"] == pytest.approx(0.004, abs=1e-3)  # the spans cannot tell it
    assert tm.beam["sd_exit_m"] == pytest.approx(0.002, rel=0.3)
    assert w == pytest.approx(0.006, abs=0.5e-3)
    # a known exit width (here the true one) gives unbiased diameters
    d, w = tm.final_diameters(15.0, 0.005, spacing, exit0=0.008, prior_sd=(1.0, 1e-4), use_arcs=False)
    assert abs((d - 2 * R).mean()) < 0.003


def test_calibrate_beam_reports_datasheet_estimate_and_what_was_used():
    tm, R, spacing = _synthetic(0.004, 0.0075, arcs=True)
    d, w, block = calibrate_beam(tm, Slam2DConfig(sensor="sick-lms1xx").beam(), 15.0, spacing)
    assert block["sensor"] == "sick-lms1xx" and block["datasheet"]["divergence_mrad"] == 15.0
    assert block["estimate"]["divergence_mrad"] == pytest.approx(7.5, abs=0.4)
    assert block["used"]["exit_mm"] == pytest.approx(4.0, abs=1.5)  # the prior: 0.5 × 8 mm
    assert "prior" in block["used"]["how"]
    assert abs((d - 2 * R).mean()) < 0.004
