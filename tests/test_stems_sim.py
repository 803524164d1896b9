"""End-to-end stem detection and measurement on a simulated multi-station slope plot.

The stations are merged with the simulator's truth matrices (registration is tested
elsewhere); truth is used only here, to score the result.
"""
from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from stemmap.cloud import Cloud
from stemmap.config import Config
from stemmap.io import read_cloud
from stemmap.stems import detect_stems, measure_stems
from stemmap.terrain import fit_ground

sim = pytest.importorskip("stemmap.sim")


def merged_stations(out):
    clouds = []
    for r in csv.DictReader(open(out / "truth_stations.csv")):
        T = np.array([float(r[f"m{i}{j}"]) for i in range(4) for j in range(4)]).reshape(4, 4)
        c = read_cloud(out / r["file"])
        clouds.append(Cloud(c.absolute @ T[:3, :3].T + T[:3, 3]))
    return Cloud.concat(clouds).xyz


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1])
def test_tls_slope_plot_accuracy(tmp_path, seed):
    sim.simulate("tls-slope", tmp_path, seed=seed, angular_step_deg=0.5)
    xyz = merged_stations(tmp_path)
    cfg = Config()
    g = fit_ground(xyz, cfg.terrain)
    hag = g.height_above(xyz)
    trees = measure_stems(xyz, g, detect_stems(xyz, hag, cfg.stems), cfg, hag=hag)
    rows = list(csv.DictReader(open(tmp_path / "truth_trees.csv")))
    T = np.array([[float(r[k]) for k in ("x", "y", "dbh_cm", "height_m", "crown_base_m", "top_visible", "in_belt")]
                  for r in rows])
    D = np.array([[t.x, t.y, t.dbh_cm, np.nan if t.height_m is None else t.height_m,
                   np.nan if t.crown_base_m is None else t.crown_base_m] for t in trees])
    dist = np.hypot(D[:, None, 0] - T[None, :, 0], D[:, None, 1] - T[None, :, 1])
    cost = np.where(dist <= 0.5, dist, 1e6)
    ri, ci = linear_sum_assignment(cost)
    ok = cost[ri, ci] < 1e5
    ri, ci = ri[ok], ci[ok]
    target = np.flatnonzero((T[:, 6] == 1) & (T[:, 2] >= 10))
    found = np.isin(target, ci)
    assert found.mean() >= 0.9, f"detected {found.sum()} of {len(target)} belt trees"
    # commission: detections in the belt (nearest truth tree in the belt) matching no tree
    nearest = dist.argmin(axis=1)
    unmatched = np.setdiff1d(np.arange(len(D)), ri)
    assert (T[nearest[unmatched], 6] == 1).sum() <= 1
    belt = T[ci, 6] == 1
    e_dbh = D[ri[belt], 2] - T[ci[belt], 2]
    assert np.sqrt(np.mean(e_dbh ** 2)) <= 1.2, e_dbh
    e_cb = D[ri[belt], 4] - T[ci[belt], 4]
    assert np.sqrt(np.nanmean(e_cb ** 2)) <= 0.7, e_cb
    vis = belt & (T[ci, 5] == 1)
    e_h = D[ri[vis], 3] - T[ci[vis], 3]
    assert np.sqrt(np.nanmean(e_h ** 2)) <= 1.2, e_h
