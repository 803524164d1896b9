"""Loop closure of the odometry (odometry/loops.py): stems as landmarks, a 4-DOF pose graph."""
from __future__ import annotations

import numpy as np
import pytest

from stemmap.config import OdometryConfig
from stemmap.odometry import loops as L
from stemmap.odometry.pipeline import StoredSweep, Tracked

SENSOR_HEIGHT = 1.5
SLOPE = 0.05  # ground z = SLOPE · x − SENSOR_HEIGHT (the first pose at the origin)


def ground_z(xy: np.ndarray) -> np.ndarray:
    return SLOPE * xy[:, 0] - SENSOR_HEIGHT


def rz(th: float) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def forest(rng: np.random.Generator, path_xy: np.ndarray, n: int = 90, extent: float = 22.0) -> np.ndarray:
    """(K, 3) stems x, y, radius: spaced ≥ 2.5 m apart and ≥ 1.5 m off the path."""
    out: list[np.ndarray] = []
    while len(out) < n:
        c = rng.uniform(-extent, extent, 2) + path_xy.mean(0)
        if np.min(np.hypot(*(path_xy - c).T)) < 1.5:
            continue
        if out and np.min(np.hypot(*(np.array(out)[:, :2] - c).T)) < 2.5:
            continue
        out.append(np.array([c[0], c[1], rng.uniform(0.1, 0.22)]))
    return np.array(out)


def sweep_points(pose: np.ndarray, stems: np.ndarray, rng: np.random.Generator, reach: float = 11.0) -> np.ndarray:
    """One sweep in the sensor frame: the ground around it and the sides of the stems facing it."""
    p = pose[:3, 3]
    r = reach * np.sqrt(rng.uniform(0, 1, 2500))
    a = rng.uniform(-np.pi, np.pi, 2500)
    g = np.column_stack([p[0] + r * np.cos(a), p[1] + r * np.sin(a)])
    parts = [np.column_stack([g, ground_z(g)])]
    d = np.hypot(stems[:, 0] - p[0], stems[:, 1] - p[1])
    for x, y, rad in stems[d < reach]:
        facing = np.arctan2(p[1] - y, p[0] - x)
        th = facing + rng.uniform(-1.3, 1.3, 200)
        xy = np.column_stack([x + rad * np.cos(th), y + rad * np.sin(th)])
        z = ground_z(xy) + rng.uniform(0.0, 5.0, 200)
        parts.append(np.column_stack([xy, z]))
    world = np.vstack(parts) + rng.normal(0, 0.004, (sum(len(q) for q in parts), 3))
    return (world - p) @ pose[:3, :3]  # MAP → sensor


def walk(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    poses = np.repeat(np.eye(4)[None], len(xy), axis=0)
    for k, th in enumerate(heading):
        poses[k, :3, :3] = rz(th)
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = ground_z(xy) + SENSOR_HEIGHT
    return poses


def tracked(true_poses: np.ndarray, est_poses: np.ndarray, stems: np.ndarray, seed: int = 0) -> Tracked:
    rng = np.random.default_rng(seed)
    stamps = np.arange(len(true_poses)) * 0.4
    sweeps = [StoredSweep(t, sweep_points(P, stems, rng).astype(np.float32), None, None)
              for t, P in zip(stamps, true_poses)]
    return Tracked(stamps, est_poses, sweeps, voxel=0.2, deskewed=False, imu=None)


def drifted(poses: np.ndarray, yaw_per_m: float, z_per_m: float) -> np.ndarray:
    """The odometry's drift: a heading error growing with the distance walked (turning every
    later step) and a height error growing with it."""
    s = L.walked_distance(poses)
    th = yaw_per_m * s
    dp = np.diff(poses[:, :3, 3], axis=0)
    c, si = np.cos(th[:-1]), np.sin(th[:-1])
    dq = np.column_stack([c * dp[:, 0] - si * dp[:, 1], si * dp[:, 0] + c * dp[:, 1], dp[:, 2]])
    out = poses.copy()
    out[:, :3, 3] = poses[0, :3, 3] + np.vstack([np.zeros(3), np.cumsum(dq, axis=0)])
    out[:, 2, 3] += z_per_m * s
    for k in range(len(poses)):
        out[k, :3, :3] = rz(th[k]) @ poses[k, :3, :3]
    return out


def loop_walk(radius: float = 10.0, turns: float = 1.15, step: float = 0.4):
    """A circle through the origin (heading +x at the start), walked ``turns`` times."""
    n = int(turns * 2 * np.pi * radius / step)
    phi = np.arange(n) * step / radius
    xy = np.column_stack([radius * np.sin(phi), radius - radius * np.cos(phi)])
    return walk(xy, phi)


def end_to_start(est: np.ndarray, true: np.ndarray) -> float:
    """Error of the last pose relative to the first (m)."""
    rel_e = np.linalg.inv(est[0]) @ est[-1]
    rel_t = np.linalg.inv(true[0]) @ true[-1]
    return float(np.linalg.norm(rel_e[:3, 3] - rel_t[:3, 3]))


@pytest.fixture(scope="module")
def loop_case():
    true = loop_walk()
    stems = forest(np.random.default_rng(3), true[:, :2, 3])
    est = drifted(true, np.radians(0.05), 0.003)
    return true, est, tracked(true, est, stems)


def test_loop_closure_removes_drift(loop_case):
    true, est, tr = loop_case
    warnings: list[str] = []
    poses, n = L.close_loops(tr, OdometryConfig(), warnings.append)
    before, after = end_to_start(est, true), end_to_start(poses, true)
    assert n >= 1, warnings
    assert before > 0.4
    assert after < before / 10, (before, after)  # measured: 0.59 m → 0.014 m
    np.testing.assert_allclose(poses[0], est[0], atol=1e-9)  # the first pose stays
    # the whole walk gets closer to the truth, the heading error at the end too
    err_b = np.linalg.norm(est[:, :3, 3] - true[:, :3, 3], axis=1)
    err_a = np.linalg.norm(poses[:, :3, 3] - true[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(err_a ** 2)) < 0.2 * np.sqrt(np.mean(err_b ** 2))  # measured: 0.40 m → 0.029 m
    yaw_end = np.degrees(abs(L.wrap(L.headings(poses[-1:])[0] - L.headings(true[-1:])[0])))
    assert yaw_end < 0.5
    # rotations stay rotations, roll and pitch untouched
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(R[:, 2], est[:, :3, :3][:, 2], atol=1e-9)


def test_straight_walk_unchanged():
    n = 100
    xy = np.column_stack([np.arange(n) * 0.4, np.zeros(n)])
    true = walk(xy, np.zeros(n))
    stems = forest(np.random.default_rng(1), xy, n=60)
    tr = tracked(true, drifted(true, np.radians(0.05), 0.003), stems)
    poses, k = L.close_loops(tr, OdometryConfig(), lambda m: None)
    assert k == 0
    assert poses is tr.poses


def test_no_stems_no_closure():
    true = loop_walk(turns=1.15)
    est = drifted(true, np.radians(0.05), 0.003)
    tr = tracked(true, est, np.zeros((0, 3)))
    poses, k = L.close_loops(tr, OdometryConfig(), lambda m: None)
    assert k == 0
    np.testing.assert_array_equal(poses, est)


@pytest.mark.parametrize("n_sweeps", [1, 2])
def test_few_sweeps(n_sweeps):
    true = loop_walk()[:n_sweeps]
    tr = tracked(true, true.copy(), np.zeros((0, 3)))
    poses, k = L.close_loops(tr, OdometryConfig(), lambda m: None)
    assert k == 0 and poses.shape == (n_sweeps, 4, 4)


def test_empty_sweeps_do_not_crash():
    true = loop_walk()
    tr = Tracked(np.arange(len(true)) * 0.4, true.copy(),
                 [StoredSweep(0.4 * k, np.zeros((0, 3), np.float32), None, None) for k in range(len(true))],
                 voxel=0.2, deskewed=False, imu=None)
    poses, k = L.close_loops(tr, OdometryConfig(), lambda m: None)
    assert k == 0
    np.testing.assert_array_equal(poses, true)


def test_distribute_blends_between_anchors():
    """A correction at the second anchor only: poses before the first stay, after the second
    move by all of it, half-way by half."""
    n = 21
    poses = walk(np.column_stack([np.arange(n) * 0.5, np.zeros(n)]), np.zeros(n))
    walked = L.walked_distance(poses)
    anchors = np.array([5, 15])
    F0 = L.frames(poses[anchors])
    F1 = F0.copy()
    F1[1, 1] += 0.2
    out = L.distribute(poses, walked, anchors, F0, F1)
    dy = out[:, 1, 3] - poses[:, 1, 3]
    np.testing.assert_allclose(dy[:6], 0, atol=1e-12)
    np.testing.assert_allclose(dy[10], 0.1, atol=1e-12)
    np.testing.assert_allclose(dy[15:], 0.2, atol=1e-12)


def test_drift_gate_rejects_disagreeing_matches(loop_case):
    """A match that departs from the odometry by more than loop_max_drift is no loop."""
    _, est, tr = loop_case
    poses, n = L.close_loops(tr, OdometryConfig(loop_max_drift=0.001), lambda m: None)
    assert n == 0
    np.testing.assert_array_equal(poses, est)


def test_icp4_recovers_offset():
    """The 4-DOF point-to-plane ICP of a submap onto itself moved by a known offset."""
    rng = np.random.default_rng(5)
    g = rng.uniform(-10, 10, (6000, 2))
    parts = [np.column_stack([g, ground_z(g)])]
    for x, y, rad in [(3, 2, 0.2), (-4, 5, 0.15), (6, -5, 0.25), (-2, -6, 0.18)]:
        th = rng.uniform(-np.pi, np.pi, 800)
        xy = np.column_stack([x + rad * np.cos(th), y + rad * np.sin(th)])
        parts.append(np.column_stack([xy, ground_z(xy) + rng.uniform(0, 4, 800)]))
    ref = np.vstack(parts)
    truth = np.array([0.3, -0.2, 0.05, np.radians(2.0)])  # frame of cur in ref's
    R = L.rot2(truth[3])
    cur = np.column_stack([(ref[:, :2] - truth[:2]) @ R, ref[:, 2] - truth[2]])  # ref points seen from cur's frame
    sub = L.Submap(0, np.arange(1), np.zeros(4), 0.0, cloud=ref)
    x, rms, inliers, _ = L.icp4(sub, cur + rng.normal(0, 0.003, cur.shape),
                                truth + np.array([0.08, -0.06, 0.05, np.radians(0.8)]), max_dist=0.5)
    np.testing.assert_allclose(x[:3], truth[:3], atol=0.005)
    assert abs(np.degrees(x[3] - truth[3])) < 0.05
    assert inliers > 0.9 and rms < 0.01
