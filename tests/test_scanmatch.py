"""Laser odometry by scan correlation (slam2d/scanmatch.py) on forest scans cast analytically.

The scene: random trunks (circles of 10–50 cm), shrubs (clusters of 2–3 cm stems), a few logs
(segments); the laser: 180° at 0.5°, 40 m, a 8.7 mrad footprint (the nearest of 5 rays across
it), 1 cm noise, 1 % dropouts; optionally ground hits of a vehicle pitched down.
"""
import numpy as np
import pytest

from stemmap.io.log2d import Scan
from stemmap.slam2d.scanmatch import (Match, Reference, ScanOdometry, between, compose, icp,
                                      match, scan_points, sog, transform, voxel_downsample)

INC = np.radians(0.5)
DIV = 0.0087
A0 = np.radians(-90)
N_BEAMS = 361


# ---------------------------------------------------------------------------------------------
# the scene and the caster
# ---------------------------------------------------------------------------------------------
def forest(seed=0, extent=((-30, 130), (-60, 60)), stems_per_ha=500, shrubs_per_ha=150,
           logs=6, keep_clear=None, clear_m=1.5):
    """Trunks (x, y, d) with shrubs' stems among them, and log segments (x0, y0, x1, y1)."""
    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1) = extent
    area_ha = (x1 - x0) * (y1 - y0) / 1e4
    n = rng.poisson(stems_per_ha * area_ha)
    trunks = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n),
                              rng.uniform(0.1, 0.5, n)])
    ns = rng.poisson(shrubs_per_ha * area_ha)
    centres = np.column_stack([rng.uniform(x0, x1, ns), rng.uniform(y0, y1, ns)])
    stems = (np.repeat(centres, 8, 0) + rng.normal(0, 0.3, (8 * ns, 2)))
    shrubs = np.column_stack([stems, rng.uniform(0.02, 0.03, len(stems))])
    circles = np.vstack([trunks, shrubs])
    p = np.column_stack([rng.uniform(x0, x1, logs), rng.uniform(y0, y1, logs)])
    a = rng.uniform(0, np.pi, logs)
    half = rng.uniform(2, 5, logs)[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    segments = np.hstack([p - half, p + half])
    if keep_clear is not None:  # no object on the path itself
        from scipy.spatial import cKDTree
        tree = cKDTree(keep_clear)
        d, _ = tree.query(circles[:, :2])
        circles = circles[d > clear_m + circles[:, 2] / 2]
        mid = 0.5 * (segments[:, :2] + segments[:, 2:])
        d, _ = tree.query(mid)
        segments = segments[d > 6.0]
    return circles, segments


def cast(circles, segments, pose, noise=0.01, divergence=DIV, sub=5, dropout=0.01, seed=0,
         pitch_ground=None, max_range=40.0):
    """Ranges of a scan from the laser pose (x, y, θ): each beam's footprint (``sub`` rays across
    ``divergence``) returns the nearest hit of any of its rays (so trunks look wider).
    ``pitch_ground=(h, β)``: the scan plane tilted down by β at height h meets the ground at
    h / (sin β cos φ)."""
    rng = np.random.default_rng(seed)
    ang = A0 + INC * np.arange(N_BEAMS)
    offs = np.linspace(-divergence / 2, divergence / 2, sub) if divergence > 0 else np.zeros(1)
    th = (ang[:, None] + offs[None, :]).ravel()
    order = np.argsort(th)
    ths = th[order]
    best = np.full(th.size, np.inf)
    # circles, in the laser frame, only the rays within each circle's angular extent
    c = transform(between(pose, np.zeros(3)), circles[:, :2])
    rad = circles[:, 2] / 2
    D = np.hypot(c[:, 0], c[:, 1])
    near = (D < max_range + 1) & (D > rad)
    c, rad, D = c[near], rad[near], D[near]
    phi = np.arctan2(c[:, 1], c[:, 0])
    alpha = np.arcsin(rad / D)
    lo = np.searchsorted(ths, phi - alpha)
    hi = np.searchsorted(ths, phi + alpha, side="right")
    cnt = hi - lo
    ci = np.repeat(np.arange(len(c)), cnt)
    ri = np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    u = np.column_stack([np.cos(ths[ri]), np.sin(ths[ri])])
    b = (u * c[ci]).sum(1)
    disc = b ** 2 - (D[ci] ** 2 - rad[ci] ** 2)
    t = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
    np.minimum.at(best, order[ri], np.where(t > 0, t, np.inf))
    # segments: ray p = t u against q0 + s (q1 − q0)
    if len(segments):
        inv = between(pose, np.zeros(3))
        q0, q1 = transform(inv, segments[:, :2]), transform(inv, segments[:, 2:])
        u = np.column_stack([np.cos(th), np.sin(th)])
        dq = q1 - q0
        den = u[:, None, 0] * dq[None, :, 1] - u[:, None, 1] * dq[None, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (q0[None, :, 0] * dq[None, :, 1] - q0[None, :, 1] * dq[None, :, 0]) / den
            ss = (q0[None, :, 0] * u[:, None, 1] - q0[None, :, 1] * u[:, None, 0]) / den
        hit = (tt > 0) & (ss >= 0) & (ss <= 1)
        best = np.minimum(best, np.where(hit, tt, np.inf).min(1))
    if pitch_ground is not None:
        h, beta = pitch_ground
        cphi = np.cos(th)
        g = np.where(cphi > 1e-3, h / (np.sin(beta) * np.maximum(cphi, 1e-3)), np.inf)
        best = np.minimum(best, g)
    r = best.reshape(N_BEAMS, -1).min(1)
    r = r + rng.normal(0, noise, len(r))
    r[(r > max_range) | (rng.random(len(r)) < dropout)] = np.inf
    return r.astype(np.float32)


def scan_at(scene, pose, t=0.0, seed=0, **kw) -> Scan:
    return Scan(t=t, angle_min=A0, angle_increment=INC, ranges=cast(*scene, pose, seed=seed, **kw),
                range_min=0.05, range_max=40.0)


def pair(scene, a, motion, seed):
    """Reference points at pose a, current points at a ⊕ motion (thinned as the odometry does)."""
    b = compose(a, motion)
    ref = voxel_downsample(scan_points(scan_at(scene, a, seed=2 * seed)), 0.08)
    cur = voxel_downsample(scan_points(scan_at(scene, b, seed=2 * seed + 1)), 0.08)
    return Reference(ref), cur


def errors(m: Match, truth):
    d = m.pose - truth
    return float(np.hypot(d[0], d[1])), float(np.degrees(abs((d[2] + np.pi) % (2 * np.pi) - np.pi)))


@pytest.fixture(scope="module")
def scene():
    return forest(seed=1, extent=((-50, 50), (-50, 50)), keep_clear=np.zeros((1, 2)), clear_m=3.0)


# ---------------------------------------------------------------------------------------------
# points
# ---------------------------------------------------------------------------------------------
def test_scan_points_keeps_the_valid_beams_in_the_laser_frame():
    r = np.array([1.0, np.inf, np.nan, 0.2, 50.0, 2.0], np.float32)
    s = Scan(t=0, angle_min=0.0, angle_increment=np.pi / 2, ranges=r)
    p = scan_points(s, max_range_m=40, min_range_m=0.5)
    assert p.shape == (2, 2)
    assert np.allclose(p[0], [1, 0], atol=1e-6) and np.allclose(p[1], [0, 2], atol=1e-6)
    none = Scan(t=0, angle_min=0, angle_increment=0.1, ranges=np.full(5, np.inf))
    assert scan_points(none).shape == (0, 2)


# ---------------------------------------------------------------------------------------------
# single pairs
# ---------------------------------------------------------------------------------------------
MOTIONS = [(0.1, 0.0, 0.5), (0.6, 0.1, 3.0), (1.0, -0.2, -8.0), (0.4, 0.05, 10.0)]


def pairs(scene, n=12, seed=3):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        a = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
        dx, dy, dth = MOTIONS[k % len(MOTIONS)]
        truth = np.array([dx, dy, np.radians(dth)])
        out.append((truth,) + pair(scene, a, truth, seed=k))
    return out


@pytest.fixture(scope="module")
def scene_pairs(scene):
    return pairs(scene)


# measured (12 pairs, guess off by 7 cm / 1°): median / max translation error (m), angle (deg)
#   icp  0.003 / 0.006 m, 0.02 / 0.08°;  sog 0.007 / 0.010 m, 0.05 / 0.11°;  both as icp
TOLERANCE = {"icp": (0.006, 0.012, 0.06, 0.15), "sog": (0.012, 0.02, 0.1, 0.2),
             "both": (0.006, 0.012, 0.06, 0.15)}


@pytest.mark.parametrize("method", ["icp", "sog", "both"])
def test_a_pair_of_forest_scans_is_matched_to_millimetres(scene_pairs, method):
    et, ea = [], []
    for truth, ref, cur in scene_pairs:
        guess = truth + np.array([0.05, -0.05, np.radians(1.0)])  # a rough prediction
        m = match(ref, cur, guess, method)
        assert m.ok and m.method == method and m.n_inliers > 50
        e_t, e_a = errors(m, truth)
        et.append(e_t)
        ea.append(e_a)
        assert m.cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(m.cov) > 0)
        assert 0.0 < m.rmse_m < 0.05
    tol = TOLERANCE[method]
    assert np.median(et) < tol[0] and np.max(et) < tol[1]
    assert np.median(ea) < tol[2] and np.max(ea) < tol[3]


def test_icp_covariance_is_of_the_size_of_its_errors(scene_pairs):
    err, sd = [], []
    for truth, ref, cur in scene_pairs:
        m = icp(ref, cur, truth + np.array([0.02, 0.02, 0.005]))
        err.append(m.pose - truth)
        sd.append(np.sqrt(np.diag(m.cov)))
    rms, sd = np.sqrt(np.mean(np.square(err), 0)), np.mean(sd, 0)
    assert np.all(rms / sd > 0.3) and np.all(rms / sd < 3.0)  # measured 0.77, 0.72, 1.9 (x, y, θ)


def basin(scene_pairs, method, shift_m, turn_deg, trials=4, seed=7, **kw):
    """How many matches from a guess off by ``shift_m`` (any direction) and ±``turn_deg`` land
    within 5 cm / 0.5° of the truth."""
    rng = np.random.default_rng(seed)
    hits = n = 0
    for truth, ref, cur in scene_pairs:
        for _ in range(trials):
            d = rng.normal(size=2)
            d *= shift_m / np.linalg.norm(d)
            guess = truth + [d[0], d[1], np.radians(turn_deg) * rng.choice([-1, 1])]
            e_t, e_a = errors(match(ref, cur, guess, method, **kw), truth)
            hits += e_t < 0.05 and e_a < 0.5
            n += 1
    return hits / n


def test_sum_of_gaussians_recovers_from_a_wrong_guess_where_icp_may_not(scene_pairs):
    # measured on 48 guesses off by 0.5 m / 5°: sog 47, both 48, icp (0.5 m trim) 33
    sog_rate = basin(scene_pairs, "sog", 0.5, 5.0)
    both_rate = basin(scene_pairs, "both", 0.5, 5.0)
    icp_rate = basin(scene_pairs, "icp", 0.5, 5.0)
    assert sog_rate >= 0.95 and both_rate >= 0.95
    assert icp_rate < sog_rate - 0.15
    # and ICP does as well once its first trim is wide (measured 48 of 48)
    assert basin(scene_pairs, "icp", 0.5, 5.0, icp_kw={"max_corr_m": 1.0}) >= 0.9


def test_match_validates_its_method_and_fails_softly_on_too_few_points(scene_pairs):
    truth, ref, cur = scene_pairs[0]
    with pytest.raises(ValueError):
        match(ref, cur, truth, "ndt")
    for method in ("icp", "sog", "both"):
        m = match(ref, cur[:2], (0.1, 0.2, 0.3), method)
        assert not m.ok and np.allclose(m.pose, [0.1, 0.2, 0.3])
        m = match(np.zeros((0, 2)), cur, (0.1, 0.2, 0.3), method)
        assert not m.ok


def test_a_raw_array_reference_works_like_a_prepared_one(scene_pairs):
    truth, ref, cur = scene_pairs[1]
    for fit in (icp, sog):
        a, b = fit(ref.points, cur, truth), fit(ref, cur, truth)
        assert a.ok and np.allclose(a.pose, b.pose)


# ---------------------------------------------------------------------------------------------
# odometry along a drive
# ---------------------------------------------------------------------------------------------
def drive(length_m=100.0, rate_hz=25.0, seed=0):
    """A curvy drive: speed 1–2 m/s, curvature up to 0.12 1/m; laser poses (n, 3) and times."""
    rng = np.random.default_rng(seed)
    dt = 1 / rate_hz
    t, s, poses = 0.0, 0.0, [np.zeros(3)]
    times = [0.0]
    ph = rng.uniform(0, 2 * np.pi, 2)
    while s < length_m:
        v = 1.5 + 0.5 * np.sin(2 * np.pi * t / 23 + ph[0])
        kappa = 0.12 * np.sin(2 * np.pi * s / 37 + ph[1])
        x, y, th = poses[-1]
        ds = v * dt
        mid = th + 0.5 * kappa * ds
        poses.append(np.array([x + ds * np.cos(mid), y + ds * np.sin(mid), th + kappa * ds]))
        s += ds
        t += dt
        times.append(t)
    return np.array(poses), np.array(times)


def pitched(t, every_s=10.0, for_s=1.5, start_s=5.0):
    return ((t - start_s) % every_s) < for_s and t > start_s


def drive_scans(poses, times, scene, pitch=(2.0, np.radians(8))):
    """The scans along the drive; for 1.5 s of every 10 s the vehicle pitches down and the scan
    plane meets the ground ~14 m ahead (a line that moves with the laser)."""
    return [scan_at(scene, p, t=t, seed=i, pitch_ground=pitch if pitched(t) else None)
            for i, (p, t) in enumerate(zip(poses, times))]


def run_odometry(scans, method="both", yaw_rates=None, **kw):
    odo = ScanOdometry(method=method, **kw)
    est, oks = [], []
    for i, scan in enumerate(scans):
        est.append(odo.step(scan, gyro_yaw_rate=None if yaw_rates is None else yaw_rates[i]))
        oks.append(odo.last_match.ok)
    return np.array(est), np.array(oks), odo


def drift(est, truth):
    """The largest position error (m) along the drive and the final heading error (deg), in the
    odometry frame (the first laser pose = origin)."""
    rel = np.array([between(truth[0], p) for p in truth])
    e = est - rel
    heading = np.degrees(abs((e[-1, 2] + np.pi) % (2 * np.pi) - np.pi))
    return float(np.hypot(e[:, 0], e[:, 1]).max()), float(heading)


@pytest.fixture(scope="module")
def drive100():
    """100 m at 1–2 m/s, 25 Hz, through a stand of 500 stems/ha with shrubs and logs, pitched
    down (ground hits) for 1.5 s of every 10 s."""
    poses, times = drive(100.0, seed=0)
    lo, hi = poses[:, :2].min(0) - 45, poses[:, :2].max(0) + 45
    scene = forest(seed=2, extent=((lo[0], hi[0]), (lo[1], hi[1])), keep_clear=poses[:, :2])
    return poses, times, drive_scans(poses, times, scene)


def path_length(poses):
    return float(np.hypot(*np.diff(poses[:, :2], axis=0).T).sum())


# measured on this drive (largest position error along it / final heading error):
#   both 0.30 m / 0.53° (0.19 m with the gyro), icp 0.36 m / 0.38°, sog 0.77 m / 0.59°;
#   without the moving-with-the-laser filter the ground hits pin the match: 2.3 m after 16 m
@pytest.mark.parametrize("method", ["both", "icp"])
def test_odometry_drifts_well_under_one_percent_along_a_curvy_drive(drive100, method):
    poses, times, scans = drive100
    est, oks, odo = run_odometry(scans, method)
    d, h = drift(est, poses)
    assert path_length(poses) > 99
    assert d < 0.006 * path_length(poses) and h < 1.0
    assert oks.mean() > 0.99
    assert 20 < odo.n_keyframes < 150


def test_the_gyro_prior_is_used_and_keeps_the_drift_as_low(drive100):
    poses, times, scans = drive100
    n = 800  # half the drive
    rates = np.r_[0.0, np.diff(poses[:n, 2]) / np.diff(times[:n])]
    est, oks, _ = run_odometry(scans[:n], "both", yaw_rates=rates)
    d, h = drift(est, poses[:n])
    assert d < 0.006 * path_length(poses[:n]) and h < 1.0 and oks.mean() > 0.99


def test_ground_hits_would_pin_the_match_without_the_moving_with_the_laser_filter(drive100):
    poses, times, scans = drive100
    n = 400  # 16 s, pitched from 5.0 to 6.5 s and from 15.0 to 16.0 s
    with_filter, _, odo = run_odometry(scans[:n], "both")
    without, _, _ = run_odometry(scans[:n], "both", static_filter=False)
    assert drift(with_filter, poses[:n])[0] < 0.15
    assert drift(without, poses[:n])[0] > 1.0


def test_empty_and_nan_scans_yield_the_prediction_flagged(drive100):
    poses, times, scans = drive100
    scans = list(scans[:600])
    holes = [60, 160, 250, 261, 262, 263, 460]
    for i in holes:
        r = np.full(N_BEAMS, np.nan if i == 250 else np.inf, np.float32)
        r[:5] = 3.0  # a few echoes are not a scan either
        scans[i] = Scan(t=scans[i].t, angle_min=A0, angle_increment=INC, ranges=r)
    est, oks, odo = run_odometry(scans, "both")
    assert np.all(np.isfinite(est))
    assert set(np.flatnonzero(~oks)) == set(holes)
    d, _ = drift(est, poses[:600])
    assert d < 0.15  # measured 0.06 m: the constant velocity bridges the holes


def test_the_first_scan_empty_then_the_odometry_starts_at_the_origin(drive100):
    poses, times, scans = drive100
    odo = ScanOdometry()
    empty = Scan(t=-0.04, angle_min=A0, angle_increment=INC,
                 ranges=np.full(N_BEAMS, np.inf, np.float32))
    assert np.allclose(odo.step(empty), 0) and not odo.last_match.ok
    first = odo.step(scans[0])
    assert np.allclose(first, 0) and odo.last_match.ok
    for s in scans[1:50]:
        p = odo.step(s)
    assert np.hypot(*(p - between(poses[0], poses[49]))[:2]) < 0.03


def test_time_going_backwards_does_not_break_the_prediction(drive100):
    poses, times, scans = drive100
    scans = list(scans[:200])
    s = scans[100]
    scans[100] = Scan(t=s.t - 5.0, angle_min=s.angle_min, angle_increment=s.angle_increment,
                      ranges=s.ranges)
    est, oks, _ = run_odometry(scans, "both")
    assert oks.all() and drift(est, poses[:200])[0] < 0.05


def test_odometry_validates_its_parameters():
    with pytest.raises(ValueError):
        ScanOdometry(method="ndt")
    with pytest.raises(ValueError):
        ScanOdometry(keyframe_dist_m=0)
