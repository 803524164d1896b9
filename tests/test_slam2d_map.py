"""The tree map of slam2d: association (statistical and batch gating), the pose from matched
echoes, ray casting, relaxation of the map graph, the beam-widening calibration, the scan tilt."""
import numpy as np
import pytest

from stemmap.slam2d.associate import batch_gating, solve_pose, statistical_gating
from stemmap.slam2d.graph import REMOVED, Keyframes, TreeMap, between, compose, to_local, to_world
from stemmap.slam2d.negative import cast_through
from stemmap.slam2d.relax import relax
from stemmap.slam2d.tilt import level, unlevel

RNG = np.random.default_rng(5)


def _stand(n=60, half=20.0, min_gap=1.5, seed=0):
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform(-half, half, 2)
        if all(np.hypot(*(p - q)) > min_gap for q in pts):
            pts.append(p)
    return np.array(pts)


def test_se2_compose_between_are_inverse():
    a, b = np.array([1.0, -2.0, 0.7]), np.array([0.3, 0.4, -1.2])
    assert np.allclose(between(a, compose(a, b)), b)
    xy = RNG.normal(size=(5, 2))
    assert np.allclose(to_local(a, to_world(a, xy)), xy)


def test_statistical_gating_matches_the_trees_under_a_small_pose_error():
    trees = _stand()
    true = np.array([0.5, -0.3, 0.2])
    seen = to_local(true, trees)
    near = np.hypot(*seen.T) < 15
    local = seen[near] + RNG.normal(0, 0.02, (near.sum(), 2))
    pred = true + [0.05, -0.04, 0.004]  # the odometry's small error
    a = statistical_gating(to_world(pred, local), np.full(len(local), 0.03 ** 2), trees,
                           np.full(len(trees), 0.02 ** 2), 0.05 ** 2, 0.005 ** 2, np.hypot(*local.T))
    assert len(a.echo) >= 0.9 * near.sum()
    assert (np.flatnonzero(near)[a.echo] == a.tree).all()  # every match is the right tree
    pose, cov = solve_pose(local[a.echo], trees[a.tree], np.full(len(a.echo), 0.03 ** 2), pred, 0.1, 0.01)
    assert np.hypot(*(pose[:2] - true[:2])) < 0.02 and abs(pose[2] - true[2]) < 0.002
    assert np.sqrt(cov[0, 0]) < 0.02


def test_batch_gating_recovers_the_association_after_a_large_pose_error():
    """A loop closing after drift: the prediction is 1.2 m and 3° off, trees ~2 m apart, so
    nearest neighbours would be wrong; the group's mutual distances are not."""
    trees = _stand(n=150, half=15.0, min_gap=1.2, seed=1)
    true = np.array([0.0, 0.0, 0.0])
    seen = to_local(true, trees)
    near = (np.hypot(*seen.T) < 10) & (seen[:, 0] > 0)
    local = seen[near] + RNG.normal(0, 0.02, (near.sum(), 2))
    pred = np.array([1.0, 0.7, np.radians(3)])
    d = np.full(len(trees), 0.3)
    a_stat = statistical_gating(to_world(pred, local), np.full(len(local), 0.03 ** 2), trees,
                                np.full(len(trees), 0.02 ** 2), 0.05 ** 2, 0.002 ** 2, np.hypot(*local.T))
    ok_stat = (np.flatnonzero(near)[a_stat.echo] == a_stat.tree).sum() if len(a_stat.echo) else 0
    a = batch_gating(local, to_world(pred, local), np.full(len(local), 0.3), np.full(len(local), 0.03 ** 2),
                     trees, d, np.full(len(trees), 0.02 ** 2), gate_m=2.5)
    assert len(a.echo) >= 0.8 * near.sum()
    assert (np.flatnonzero(near)[a.echo] == a.tree).all()
    assert ok_stat < 0.5 * near.sum()  # (the statistical gate alone could not)


def test_ray_casting_counts_hits_and_pass_throughs():
    inc = np.radians(0.5)
    a0 = -np.pi / 2
    ranges = np.full(361, 30.0)
    trees = np.array([[8.0, 0.0], [10.0, 3.0]])
    radius = np.array([0.15, 0.15])
    # the first tree is there (the beams through it return its near face), the second is not
    ang = a0 + inc * np.arange(361)
    hit = np.abs(np.sin(ang) * 8.0) < 0.15
    hit &= np.cos(ang) > 0
    ranges[hit] = 8.0 - 0.15 * np.cos(np.arcsin(np.clip(8 * np.sin(ang[hit]) / 0.15, -1, 1)))
    h, m = cast_through(trees, radius, ranges, a0, inc, np.full(2, 0.05), 40.0)
    assert h[0] >= 1 and m[0] == 0
    assert h[1] == 0 and m[1] >= 1
    # a nearer object in front: no evidence either way
    ranges[:] = 2.0
    h, m = cast_through(trees, radius, ranges, a0, inc, np.full(2, 0.05), 40.0)
    assert (h == 0).all() and (m == 0).all()


def test_relaxation_spreads_a_loop_closure_error():
    """A square loop driven with a small heading drift in the odometry; the trees at the start
    are seen again at the end: the relaxed path ends where it began."""
    trees = np.array([[-3.0, 2.0], [-3.0, -2.0], [3.0, 2.0], [3.0, -2.0]]) + [[0, 0]]
    kfs, tm = Keyframes(), TreeMap()
    for xy in trees:
        tm.add(xy, 1e4, 0.3, 1e4, 0.0, 3.0)
    true = []
    for k in range(41):  # a 10 x 10 m square, keyframes every 1 m
        s = k % 40
        side, f = divmod(s, 10)
        p = [np.array([f, 0.0, 0.0]), np.array([10.0, f, np.pi / 2]), np.array([10.0 - f, 10.0, np.pi]),
             np.array([0.0, 10.0 - f, -np.pi / 2])][side]
        true.append(p)
    true = np.array(true)
    drift = np.radians(0.5)  # per keyframe step, in the odometry (4σ of what it claims)
    kfs.add(0, true[0], None)
    for k in range(1, len(true)):
        step = between(true[k - 1], true[k])
        step[2] += drift
        kfs.add(k, compose(kfs.poses[-1], step), step, (0.01, 0.002))
    for k in (0, len(true) - 1):  # the start's trees, seen at the start and at the end
        for j, xy in enumerate(trees):
            kfs.observe(k, np.array([j]), to_local(true[k], xy[None])[0][None], np.array([0.02]))
    before = np.hypot(*(np.array(kfs.poses)[-1, :2] - true[-1, :2]))
    info = relax(kfs, tm)
    after = np.hypot(*(np.array(kfs.poses)[-1, :2] - true[-1, :2]))
    assert before > 1.0 and after < 0.1 * before
    assert info["cost_after"] < 0.7 * info["cost_before"]
    mid = np.hypot(*(np.array(kfs.poses)[20, :2] - true[20, :2]))
    assert mid < before  # the error spread along the loop, not left at its end


def test_beam_widening_calibrated_from_trees_seen_at_many_ranges():
    """Trunks seen as the machine drives past: the angular spans (whole beams) with a widening
    the configuration does not know; the calibration finds it and the diameters."""
    rng = np.random.default_rng(2)
    spacing, widen = np.radians(0.5), 0.006
    tm = TreeMap()
    R = rng.uniform(0.08, 0.25, 40)
    for j in range(40):
        for k in range(40):
            rho = rng.uniform(3, 15)
            span = 2 * np.arcsin(R[j] / rho) + widen
            n = np.floor(span / spacing + rng.uniform())  # the beams that fall in it
            near = rho - R[j] + rng.normal(0, 0.01)
            if k == 0:
                tm.add(np.zeros(2), 1.0, 2 * R[j], 1.0, 0.0, rho, n * spacing, near)
            else:
                tm.update(np.array([j]), np.zeros((1, 2)), np.ones(1), np.array([2 * R[j]]), np.ones(1), 0.0,
                          np.array([rho]), np.array([n * spacing]), np.array([near]))
    d, w = tm.final_diameters(15.0, 0.010, spacing)
    assert w == pytest.approx(widen, abs=0.0015)
    err = d - 2 * R
    assert abs(err.mean()) < 0.01 and np.sqrt((err ** 2).mean()) < 0.02


def test_level_and_unlevel_are_inverse_and_stretch_by_the_tilt():
    xy = np.array([[20.0, 0.0], [0.0, 20.0], [10.0, -5.0]])
    h, z = level(xy, np.radians(3), np.radians(8))
    assert h[0, 0] == pytest.approx(20 * np.cos(np.radians(8)))
    assert z[0] == pytest.approx(-20 * np.sin(np.radians(8)))
    assert np.allclose(unlevel(h, np.radians(3), np.radians(8)), xy)


def test_removed_status_is_kept_out_of_the_active_trees():
    tm = TreeMap(capacity=2)
    for k in range(5):  # (grows past its capacity)
        tm.add(np.array([k, 0.0]), 1.0, 0.2, 1.0, 0.0, 5.0)
    tm.status[2] = REMOVED
    assert list(tm.active()) == [0, 1, 3, 4]
    pairs, length = tm.edges(k=1)
    assert len(pairs) and np.allclose(length, 1.0)


def test_driver_conventions_for_no_return_follow_rep_117():
    """+inf no return, NaN no evidence, whatever the driver sends: 0 or −inf (too close),
    range_max itself (some drivers' "nothing"), ranges nearer than the machine's own body."""
    from stemmap.slam2d.pipeline import no_return_as_inf
    r = no_return_as_inf(np.array([0.0, -np.inf, np.nan, 0.3, 5.0, 20.0, 25.0, np.inf]), 0.5, 20.0)
    assert np.isnan(r[:4]).all()
    assert r[4] == 5.0 and np.isinf(r[5:]).all() and (r[5:] > 0).all()
    # in ray casting a NaN beam is no evidence, an inf beam passes through
    inc, a0 = np.radians(0.5), -np.pi / 2
    tree = np.array([[8.0, 0.0]])
    h, m = cast_through(tree, np.array([0.15]), np.full(361, np.nan), a0, inc, np.full(1, 0.05), 40.0)
    assert h[0] == 0 and m[0] == 0
    h, m = cast_through(tree, np.array([0.15]), np.full(361, np.inf), a0, inc, np.full(1, 0.05), 40.0)
    assert m[0] >= 1
