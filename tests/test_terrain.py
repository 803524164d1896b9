"""Slope ground against a known surface: 30° slope, undulation, shrubs, sparse low noise."""
import numpy as np

from stemmap.terrain import fit_ground, grid_minima


def slope_scene(n=400_000, seed=0, slope=30.0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-12, 12, (n, 2))
    zg = np.tan(np.radians(slope)) * xy[:, 0] + 0.2 * np.sin(xy[:, 1] / 3)
    z = zg + rng.normal(0, 0.01, n)
    shrub = rng.random(n) < 0.3
    z[shrub] += rng.uniform(0.05, 1.5, shrub.sum())
    low = rng.random(n) < 1e-4
    z[low] -= rng.uniform(0.2, 1.0, low.sum())
    truth = lambda q: np.tan(np.radians(slope)) * q[:, 0] + 0.2 * np.sin(q[:, 1] / 3)
    return np.column_stack([xy, z]), truth


def test_ground_on_30_degree_slope_within_2cm():
    xyz, truth = slope_scene()
    g = fit_ground(xyz)
    q = np.random.default_rng(9).uniform(-11, 11, (5000, 2))
    e = g.z_at(q) - truth(q)
    assert abs(np.median(e)) < 0.005
    assert np.percentile(np.abs(e), 90) < 0.02
    assert abs(g.slope_deg() - 30.0) < 0.5


def test_height_above_ground_and_extrapolation():
    xyz, truth = slope_scene(n=200_000, seed=1)
    g = fit_ground(xyz)
    pts = np.array([[0.0, 0.0, truth(np.array([[0.0, 0.0]]))[0] + 1.3],
                    [15.0, 0.0, truth(np.array([[15.0, 0.0]]))[0] + 1.3]])  # second is outside the data
    h = g.height_above(pts)
    assert abs(h[0] - 1.3) < 0.02 and abs(h[1] - 1.3) < 0.15


def test_grid_minima_one_per_cell():
    xyz = np.array([[0.1, 0.1, 5], [0.2, 0.2, 3], [1.5, 0.1, 7], [1.6, 0.2, 8.0]])
    m = grid_minima(xyz, 1.0)
    assert sorted(m[:, 2].tolist()) == [3.0, 7.0]
