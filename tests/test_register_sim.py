"""Registration of simulated tls-slope plots against the simulator's true station poses."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from stemmap.config import Config
from stemmap.geometry.rigid import yaw_deg
from stemmap.io import read_cloud
from stemmap.register import register_stations

sim = pytest.importorskip("stemmap.sim")


def run(tmp: Path, seed: int, **options):
    sim.simulate("tls-slope", tmp, seed=seed, write_point_truth=False, **options)
    clouds = [read_cloud(f) for f in sorted(tmp.glob("station_??.laz"))]
    truth = [np.array([[float(r[f"m{i}{j}"]) for j in range(4)] for i in range(4)])
             for r in csv.DictReader((tmp / "truth_stations.csv").open())]
    reg = register_stations(clouds, Config())
    err = []
    for T, Tt in zip(reg.poses, truth):
        E = np.linalg.solve(Tt, T)
        err.append((float(np.linalg.norm(E[:3, 3])), abs(yaw_deg(E))))
    return reg, np.array(err)


def test_coarse_scan_registers_to_a_few_centimetres(tmp_path):
    """A coarse, fast scan (0.5° beam step, three stations): every pose within 3 cm / 0.15°."""
    reg, err = run(tmp_path, 0, angular_step_deg=0.5, n_stations=3)
    assert np.all(err[:, 0] < 0.03) and np.all(err[:, 1] < 0.15), err
    assert all(d.n_stems >= 8 for d in reg.stations)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_realistic_scan_registers_to_a_centimetre(tmp_path, seed):
    """Realistic density (0.25° step, five stations 5 m apart on a 30° slope): ≤ 1 cm, ≤ 0.05°."""
    _, err = run(tmp_path, seed, angular_step_deg=0.25)
    assert np.all(err[:, 0] <= 0.01) and np.all(err[:, 1] <= 0.05), err


def test_stations_without_common_trees_are_named(tmp_path):
    """Stations 20 m apart with an 8 m range see no common tree: a clear error names them."""
    from stemmap.errors import RegistrationError

    with pytest.raises(RegistrationError, match=r"station_02\.laz"):
        run(tmp_path, 1, angular_step_deg=0.35, station_xy=[(-10, 0), (10, 0)], max_range_m=8)
