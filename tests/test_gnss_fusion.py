"""GNSS fusion (issue 5): the SLAM path matched to a canopy DGPS path (slam2d/gnss.py).

A synthetic 500 m loop driven twice in 5 min at a real place; the local path (frame = first
pose, unknown heading) with ~0.1 m drift; a DGPS at 5 Hz with an OU bias (1 m, τ 90 s), white
noise (0.3 m), multipath jumps (3–5 m, 2–10 s, ~3 a minute, not in the reported covariance)
and outages (no fixes / status −1), converted to lat/lon with pyproj.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pyproj import Transformer

from stemmap.errors import StemmapError
from stemmap.geometry.rigid import apply, se2
from stemmap.io.log2d import Fix
from stemmap.slam2d.gnss import (GnssFusion, GnssParams, align_path, fixes_to_grid, parse_crs,
                                 utm_crs)

LEVER_ARM = (1.2, 0.3)  # antenna (forward, left) on the machine, m


def wrap_deg(a):
    return (np.degrees(a) + 180.0) % 360.0 - 180.0


def loop_drive(seed: int, lat0=61.5, lon0=24.5, epsg="EPSG:32635", duration=300.0, laps=2,
               bias_m=1.0, tau_s=90.0, noise_m=0.3, jumps_per_min=3.0, pose_gap=(150.0, 153.0)):
    """Truth, the SLAM's local path and the DGPS fixes of a loop driven `laps` times."""
    rng = np.random.default_rng(seed)
    # a wiggly ellipse of ~500 m perimeter, sampled densely, parameterised by arc length
    u = np.linspace(0, 2 * np.pi, 4001)
    shape = np.column_stack([100 * np.cos(u) + 6 * np.sin(5 * u), 60 * np.sin(u) + 5 * np.cos(3 * u)])
    s_curve = np.r_[0, np.cumsum(np.hypot(*np.diff(shape, axis=0).T))]
    L = s_curve[-1]
    t = np.arange(0, duration, 1 / 25)
    v = 1 + 0.35 * np.sin(2 * np.pi * t / 45 + rng.uniform(0, 6.3))            # speed changes
    s = np.r_[0, np.cumsum(v[:-1])] / np.sum(v[:-1]) * laps * L % L
    rot = rng.uniform(-np.pi, np.pi)
    fwd = Transformer.from_crs("EPSG:4326", epsg, always_xy=True)
    e0, n0 = fwd.transform(lon0, lat0)
    xy = np.column_stack([np.interp(s, s_curve, shape[:, 0]), np.interp(s, s_curve, shape[:, 1])])
    grid = apply(se2(rot, e0, n0), xy - xy[0])
    d = np.gradient(grid, axis=0)
    th_grid = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    T_true = se2(th_grid[0], *grid[0])                     # local frame = the first pose
    local_true = apply(np.linalg.inv(T_true), grid)
    drift = np.cumsum(rng.normal(0, 1, (len(t), 2)), axis=0)
    drift = (drift - drift[0]) * 0.1 / np.sqrt((drift ** 2).sum(axis=1).mean())
    keep = ~((t > pose_gap[0]) & (t < pose_gap[1]))        # the SLAM lost track for 3 s
    # DGPS at 5 Hz
    tf = np.arange(0.1, duration - 0.1, 0.2)
    thf = np.interp(tf, t, th_grid)
    c, sn = np.cos(thf), np.sin(thf)
    ant = np.column_stack([np.interp(tf, t, grid[:, 0]), np.interp(tf, t, grid[:, 1])])
    ant += np.column_stack([c * LEVER_ARM[0] - sn * LEVER_ARM[1], sn * LEVER_ARM[0] + c * LEVER_ARM[1]])
    a = np.exp(-0.2 / tau_s)
    sd_b = bias_m / np.sqrt(2)                             # per axis: horizontal RMS = bias_m
    bias = np.zeros((len(tf), 2))
    bias[0] = rng.normal(0, sd_b, 2)
    kick = rng.normal(0, sd_b * np.sqrt(1 - a * a), (len(tf), 2))
    for k in range(1, len(tf)):
        bias[k] = a * bias[k - 1] + kick[k]
    err = bias + rng.normal(0, noise_m, (len(tf), 2))
    jump = np.zeros(len(tf), bool)
    for t0 in rng.uniform(0, duration, rng.poisson(jumps_per_min * duration / 60)):
        m = (tf >= t0) & (tf < t0 + rng.uniform(2, 10))
        ang = rng.uniform(0, 2 * np.pi)
        err[m] += rng.uniform(3, 5) * np.array([np.cos(ang), np.sin(ang)])
        jump |= m
    meas = ant + err
    status = np.full(len(tf), 2)
    o1, o2 = rng.uniform(30, 120), rng.uniform(180, 260)
    gone = (tf > o1) & (tf < o1 + rng.uniform(10, 30))                 # outage: no fixes
    nofix = (tf > o2) & (tf < o2 + rng.uniform(10, 30))                # outage: status −1
    status[nofix] = -1
    lon, lat = fwd.transform(meas[:, 0], meas[:, 1], direction="INVERSE")
    lat[nofix], lon[nofix] = 0.0, 0.0
    var = noise_m ** 2 * rng.uniform(0.8, 1.5, len(tf))
    fixes = [Fix(t=float(tf[k]), lat=float(lat[k]), lon=float(lon[k]), alt=150.0, status=int(status[k]),
                 cov_enu=np.diag([var[k], var[k], 4 * var[k]])) for k in np.flatnonzero(~gone)]
    sel = ~gone
    return dict(t=t[keep], xy=(local_true + drift)[keep], theta=(th_grid - th_grid[0])[keep],
                grid=grid[keep], T_true=T_true, fixes=fixes, ant=ant[sel], jump=jump[sel],
                status=status[sel], epsg=epsg)


def evaluate(d, a):
    """Raw DGPS RMSE, aligned-path absolute RMSE, heading error, jump recall/precision."""
    ok = d["status"] >= 0
    E, N, _, _ = fixes_to_grid(d["fixes"], a.crs)
    raw = np.sqrt(((np.column_stack([E, N])[ok] - d["ant"][ok]) ** 2).sum(axis=1).mean())
    abs_rmse = np.sqrt(((a.to_grid(d["xy"]) - d["grid"]) ** 2).sum(axis=1).mean())
    dth = wrap_deg(a.theta - np.arctan2(d["T_true"][1, 0], d["T_true"][0, 0]))
    cand = a.inlier | a.outlier
    tp = (a.outlier & d["jump"]).sum()
    return dict(raw=raw, abs=abs_rmse, dth=dth, recall=tp / max((d["jump"] & cand).sum(), 1),
                precision=tp / max(a.outlier.sum(), 1))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loop_alignment_beats_raw_dgps(seed):
    d = loop_drive(seed)
    a, why = align_path(d["t"], d["xy"], d["fixes"], theta_local=d["theta"], lever_arm_m=LEVER_ARM)
    assert a is not None, why
    m = evaluate(d, a)
    print(f"seed {seed}: raw DGPS RMSE {m['raw']:.2f} m, aligned {m['abs']:.2f} m, "
          f"heading {m['dth']:+.3f}° (σ {a.sd_heading_deg:.3f}°), jumps recall {m['recall']:.3f} "
          f"precision {m['precision']:.3f}, n_used {a.n_used}, outliers {a.n_outliers}")
    assert a.crs == "EPSG:32635" and a.epsg == 32635
    assert m["abs"] * 2 <= m["raw"]
    assert abs(m["dth"]) < 0.5
    assert m["recall"] >= 0.9 and m["precision"] >= 0.9
    assert abs(m["dth"]) < 4 * a.sd_heading_deg + 0.05          # its own σ is honest
    # skipped: status −1 fixes and fixes in the 3 s gap of the path
    in_gap = (a.t_fix > 150.0) & (a.t_fix < 153.0)
    assert not (a.inlier | a.outlier)[(d["status"] < 0) | in_gap].any()
    assert np.isnan(a.residual[d["status"] < 0]).all()


def test_gross_errors_with_a_fix_status_are_flagged():
    d = loop_drive(8, duration=120, laps=1)
    bad = list(range(100, 400, 60))
    for k in bad:                                           # (0, 0) with a fix status
        d["fixes"][k] = Fix(d["fixes"][k].t, 0.0, 0.0, status=1)
    a, why = align_path(d["t"], d["xy"], d["fixes"], theta_local=d["theta"], lever_arm_m=LEVER_ARM)
    assert a is not None, why
    assert a.outlier[bad].all()
    d["status"][bad] = -1                                   # not counted in the raw RMSE
    m = evaluate(d, a)
    assert m["abs"] < 1.0 and abs(m["dth"]) < 0.5


def test_southern_hemisphere_zone_and_alignment():
    d = loop_drive(7, lat0=-38.5, lon0=146.0, epsg="EPSG:32755")
    a, why = align_path(d["t"], d["xy"], d["fixes"], theta_local=d["theta"], lever_arm_m=LEVER_ARM)
    assert a is not None, why
    m = evaluate(d, a)
    assert a.crs == "EPSG:32755"
    assert m["abs"] * 2 <= m["raw"] and abs(m["dth"]) < 0.5


def test_crs_override_is_used():
    d = loop_drive(3, duration=120, laps=1)
    a, _ = align_path(d["t"], d["xy"], d["fixes"], "EPSG:32634", theta_local=d["theta"],
                      lever_arm_m=LEVER_ARM)
    assert a.crs == "EPSG:32634"                 # the neighbouring zone, as asked


def test_fusion_incremental_matches_batch():
    d = loop_drive(4, duration=120, laps=1)
    fus = GnssFusion(lever_arm_m=LEVER_ARM)
    assert fus.alignment() is None and "no GNSS" in fus.reason
    fixes = iter(sorted(d["fixes"], key=lambda f: f.t))
    f = next(fixes)
    seen = []
    for t, (x, y), th in zip(d["t"], d["xy"], d["theta"]):
        fus.add_pose(t, x, y, th)
        while f is not None and f.t <= t:
            fus.add_fix(f)
            f = next(fixes, None)
        if len(seen) < int(t // 5):                   # asked every 5 s while driving
            seen.append((t, fus.alignment(), fus.reason))
    fus.add_pose(d["t"][-1], 0.0, 0.0, 0.0)          # a stamp that does not increase: dropped
    assert seen[0][1] is None and fus.alignment() is not None
    assert fus.alignment() is fus.alignment()         # cached until new data come
    first = next(t for t, a, _ in seen if a is not None)
    print("fusion: first alignment at", first, "s; before:", [why for _, a, why in seen if a is None])
    assert first < 60                                 # the live map goes to UTM early in the drive
    batch, _ = align_path(d["t"], d["xy"], d["fixes"], theta_local=d["theta"], lever_arm_m=LEVER_ARM)
    np.testing.assert_allclose(fus.alignment().T, batch.T, atol=1e-6)
    fus.set_path(d["t"], d["xy"] + [5.0, 0.0], d["theta"])    # relaxed map: a new solve
    np.testing.assert_allclose(fus.alignment().to_grid([[5.0, 0.0]]), batch.to_grid([[0.0, 0.0]]),
                               atol=1e-6)


def test_none_with_a_reason():
    d = loop_drive(5, duration=60, laps=1)
    t, xy = d["t"], d["xy"]
    a, why = align_path(t, xy, [])
    assert a is None and "no GNSS fixes" in why
    dead = [Fix(f.t, 0.0, 0.0, status=-1) for f in d["fixes"]]
    a, why = align_path(t, xy, dead)
    assert a is None and "no usable" in why
    a, why = align_path(t, xy, d["fixes"][:10])
    assert a is None and "needed" in why
    # fixes only before the path starts
    a, why = align_path(t + 1000.0, xy, d["fixes"])
    assert a is None and "on the path" in why


def _straight(length_m, seed=0):
    rng = np.random.default_rng(seed)
    fwd = Transformer.from_crs("EPSG:4326", "EPSG:32635", always_xy=True)
    e0, n0 = fwd.transform(24.5, 61.5)
    t = np.arange(0, length_m / 1.0, 0.04)
    local = np.column_stack([t * 1.0, np.zeros_like(t)])
    T = se2(np.radians(37.0), e0, n0)
    tf = t[::5]
    g = apply(T, local[::5]) + rng.normal(0, 0.3, (len(tf), 2)) + [0.8, -0.5]
    lon, lat = fwd.transform(g[:, 0], g[:, 1], direction="INVERSE")
    fixes = [Fix(float(a), float(b), float(c), status=2, cov_enu=np.diag([0.09, 0.09, 0.4]))
             for a, b, c in zip(tf, lat, lon)]
    return t, local, fixes


def test_short_straight_path_gives_none_long_straight_is_fine():
    a, why = align_path(*_straight(25.0))
    assert a is None and "too short" in why
    a, why = align_path(*_straight(150.0))       # in 2D a long straight line fixes the heading
    assert a is not None, why
    assert abs(wrap_deg(a.theta) - 37.0) < 3 * a.sd_heading_deg + 0.05


@settings(max_examples=20, deadline=None)
@given(theta=st.floats(-np.pi, np.pi), e=st.floats(2e5, 8e5), n=st.floats(1e6, 9e6))
def test_noise_free_fixes_give_the_exact_transform(theta, e, n):
    t = np.linspace(0, 60, 301)
    local = np.column_stack([30 * np.cos(t / 10), 20 * np.sin(t / 10)])
    g = apply(se2(theta, e, n), local)
    inv = Transformer.from_crs("EPSG:32635", "EPSG:4326", always_xy=True)
    lon, lat = inv.transform(g[:, 0], g[:, 1])
    fixes = [Fix(float(a), float(b), float(c)) for a, b, c in zip(t, lat, lon)]
    a, why = align_path(t, local, fixes, "EPSG:32635")
    assert a is not None, why
    np.testing.assert_allclose(a.to_grid(local), g, atol=1e-4)
    assert a.n_outliers == 0


def test_utm_zone_choice():
    assert utm_crs(61.5, 24.0).to_epsg() == 32635          # zone boundary: the standard rule
    assert utm_crs(61.5, 23.99).to_epsg() == 32634
    assert utm_crs(-38.5, 146.0).to_epsg() == 32755
    assert utm_crs(-33.9, 151.2).to_epsg() == 32756
    assert utm_crs(0.0, 24.5).to_epsg() == 32635             # the equator: north
    assert utm_crs(-0.01, 24.5).to_epsg() == 32735
    with pytest.raises(StemmapError, match="--crs"):
        utm_crs(85.0, 10.0)                                   # polar: UPS, ask for --crs


def test_epsg_override_validation():
    assert utm_crs(61.5, 24.0, "EPSG:3067").to_epsg() == 3067  # ETRS-TM35FIN
    assert parse_crs(32635).to_epsg() == 32635
    for bad, msg in [("EPSG:999999", "not a known"), ("EPSG:4326", "not a projected"),
                     ("nonsense", "not a known"), ("EPSG:2263", "not metres")]:  # 2263: US ft
        with pytest.raises(StemmapError, match=msg):
            parse_crs(bad)


def test_bad_parameters_and_lever_arm_without_headings():
    with pytest.raises(StemmapError):
        GnssParams(jump_sigma=0)
    t, local, fixes = _straight(150.0)
    with pytest.raises(StemmapError, match="heading"):
        align_path(t, local, fixes, lever_arm_m=(1.0, 0.0))
