"""All stations into the first one's frame, on ray-cast synthetic slope scenes."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from stemmap.cloud import Cloud
from stemmap.config import Config
from stemmap.errors import RegistrationError
from stemmap.geometry.rigid import yaw_deg
from stemmap.register import merge_stations, register_stations
from stemmap.register.icp import icp_trunks

from test_register_scene import make_forest, make_stations, scan, to_station


def pose_errors(reg, truth):
    """Per station: translation error (m, 3D) and heading error (degrees)."""
    out = []
    for T, Tt in zip(reg.poses, truth):
        E = np.linalg.solve(Tt, T)
        out.append((float(np.linalg.norm(E[:3, 3])), abs(yaw_deg(E))))
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1])
def test_three_stations_on_a_slope(seed, tmp_path):
    _, clouds, truth = make_stations(seed, step_deg=0.4)
    reg = register_stations(clouds, Config())
    err = pose_errors(reg, truth)
    assert np.all(err[:, 0] < 0.01), err
    assert np.all(err[:, 1] < 0.05), err
    assert np.allclose(reg.poses[0], np.eye(4))
    for d in reg.stations:
        assert d.n_stems >= 10 and d.n_pairs >= 10 and len(d.neighbours) == 2
        assert np.isfinite(d.icp_residual_m)
    # stations.csv: the contract's columns, the matrices row-major
    path = reg.write_csv(tmp_path / "stations.csv")
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0])[:8] == ["station", "file", "x", "y", "z", "yaw_deg", "roll_deg", "pitch_deg"]
    assert list(rows[0])[8:] == [f"m{i}{j}" for i in range(4) for j in range(4)]
    M = np.array([[float(rows[2][f"m{i}{j}"]) for j in range(4)] for i in range(4)])
    assert np.allclose(M, reg.poses[2], atol=1e-8)
    assert rows[1]["file"] == "station_02.laz"
    assert float(rows[1]["yaw_deg"]) == pytest.approx(yaw_deg(reg.poses[1]), abs=1e-6)


def test_offsets_and_merge():
    """Files stored relative to different offsets: the poses act on the file coordinates."""
    offsets = [(0, 0, 0), (1000.0, -500.0, 200.0), (-3.0, 7.0, 1.0)]
    _, clouds, truth = make_stations(5, step_deg=0.5, offsets=offsets)
    reg = register_stations(clouds, Config())
    err = pose_errors(reg, truth)
    assert np.all(err[:, 0] < 0.015) and np.all(err[:, 1] < 0.08), err
    merged = merge_stations(clouds, reg)
    assert len(merged) == sum(len(c) for c in clouds)
    # a point of station 2 lands where the truth puts it
    p = clouds[1].absolute[:1]
    q = merged.xyz[len(clouds[0]):len(clouds[0]) + 1] + merged.offset
    want = p @ truth[1][:3, :3].T + truth[1][:3, 3]
    assert np.linalg.norm(q - want) < 0.02


def test_station_without_trees_is_named():
    _, clouds, _ = make_stations(2, positions=((0, 0), (4, 0)), step_deg=0.6)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-10, 10, (30000, 2))
    bare = Cloud(np.column_stack([xy, 0.5 * xy[:, 1] + rng.normal(0, 0.01, len(xy))]), source="/x/bare.laz")
    with pytest.raises(RegistrationError, match=r"no stems found in station bare\.laz"):
        register_stations([clouds[0], bare, clouds[1]], Config())


def test_station_that_overlaps_nothing_is_named():
    _, clouds, _ = make_stations(3, positions=((0, 0), (4, 1)), step_deg=0.6)
    rng = np.random.default_rng(99)
    other = make_forest(rng, n=50)
    w = scan(other, (0, 0), rng, step_deg=0.6)
    local, _ = to_station(w, other, (0, 0), 1.0)
    stray = Cloud(local, source="elsewhere.laz")
    with pytest.raises(RegistrationError, match=r"match no other station: elsewhere\.laz"):
        register_stations([clouds[0], clouds[1], stray], Config())


def test_icp_recovers_a_small_offset_on_trunk_points():
    """ICP in (x, y, height): a 3 cm / 0.3° perturbation is removed to the millimetre."""
    rng = np.random.default_rng(4)
    th = rng.uniform(0, 2 * np.pi, 20000)
    k = rng.integers(0, 12, 20000)
    centres = rng.uniform(-8, 8, (12, 2))
    rad = rng.uniform(0.08, 0.2, 12)
    h = rng.uniform(0.5, 2.5, 20000)
    pts = np.column_stack([centres[k, 0] + rad[k] * np.cos(th), centres[k, 1] + rad[k] * np.sin(th), h])
    ref, cur = pts[:10000], pts[10000:].copy()
    a = np.radians(0.3)
    T = np.array([[np.cos(a), -np.sin(a), 0.03], [np.sin(a), np.cos(a), -0.02], [0, 0, 1]])
    cur[:, :2] = (cur[:, :2] - T[:2, 2]) @ T[:2, :2]  # cur = T^-1 ref-frame points
    r = icp_trunks(ref, cur, np.eye(3))
    assert r.converged
    E = np.linalg.solve(T, r.T)
    assert np.hypot(*E[:2, 2]) < 0.002 and abs(np.degrees(np.arctan2(E[1, 0], E[0, 0]))) < 0.02
