"""Stem detection and measurement against synthetic stems of known geometry, and the real scan.

The synthetic scenes sample surfaces directly (no ray casting): tapered, leaning, elliptic
stems whose visible side faces the given stations, radial range noise, a sloped ground,
crowns with whorls of branches above the crown base, shrubs and saplings.
"""
from __future__ import annotations

import numpy as np
import pytest

from stemmap.config import Config
from stemmap.errors import NoTreesError
from stemmap.stems import detect_stems, measure_stems
from stemmap.stems.detect import auto_sizes
from stemmap.stems.axis import StemSlice
from stemmap.stems.measure import stem_volume
from stemmap.terrain import fit_ground

from conftest import REAL_LAZ


# ------------------------------------------------------------------ synthetic scene

class Scene:
    def __init__(self, slope_deg: float = 0.0, extent: float = 6.0, spacing: float = 0.01,
                 seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.g = np.tan(np.radians(slope_deg))  # ground z = g * x
        self.spacing = spacing
        self.parts = []
        n = int(extent / 0.05)
        gx, gy = np.meshgrid(np.linspace(-extent, extent, n), np.linspace(-extent, extent, n))
        gx, gy = gx.ravel(), gy.ravel()
        self.parts.append(np.column_stack([gx, gy, self.ground(gx) + self.rng.normal(0, 0.005, gx.size)]))

    def ground(self, x):
        return self.g * np.asarray(x)

    def stem(self, x, y, dbh_cm, height, lean_deg=0.0, lean_az_deg=0.0, q=1.0, p=0.7,
             stations=((0.0, 0.0),), noise=0.002, h_visible=None, crown_base=None, crown_r=1.5,
             swell=0.0, swell_m=0.4):
        """A stem whose axis passes (x, y) at 1.3 m above the ground; DBH = area-equivalent
        diameter of the elliptic section (axis ratio q); taper exponent p; a butt swell of
        ``swell`` (relative, at the foot) fading over ``swell_m``; returns truth."""
        rng = self.rng
        lr, az = np.radians(lean_deg), np.radians(lean_az_deg)
        u = np.array([np.sin(lr) * np.cos(az), np.sin(lr) * np.sin(az), np.cos(lr)])
        zbh = self.ground(x) + 1.3
        # the base: where the axis meets the ground (iterate on the slope)
        s_bh = 1.3 / u[2]
        for _ in range(20):
            base = np.array([x, y, zbh]) - s_bh * u
            s_bh = (zbh - self.ground(base[0])) / u[2]
        base = np.array([x, y, zbh]) - s_bh * u
        L = (self.ground(x) + height - base[2]) / u[2]
        r_bh = dbh_cm / 200.0
        s_top = L if h_visible is None else min(L, (self.ground(x) + h_visible - base[2]) / u[2])
        s = np.arange(-0.2, s_top, self.spacing)
        r = r_bh * np.clip((L - s) / (L - s_bh), 0, None) ** p
        r *= (1 + swell * np.exp(-np.maximum(s, 0) / swell_m)) / (1 + swell * np.exp(-s_bh / swell_m))
        e1 = np.cross(u, [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        a, b = r / np.sqrt(q), r * np.sqrt(q)
        pts = []
        for si, ai, bi in zip(s, a, b):  # one ring per axis step (a few thousand rings)
            nt = max(8, int(2 * np.pi * ai / self.spacing))
            t = rng.uniform(0, 2 * np.pi, nt)
            ring = base + si * u + np.outer(ai * np.cos(t), e1) + np.outer(bi * np.sin(t), e2)
            normal = np.outer(bi * np.cos(t), e1) + np.outer(ai * np.sin(t), e2)
            seen = np.zeros(nt, bool)
            for sx, sy in stations:
                view = np.array([sx, sy, self.ground(sx) + 1.5]) - ring
                seen |= np.einsum("ij,ij->i", normal, view) > 0
            ring = ring[seen]
            ax_pt = base + si * u
            radial = ring - ax_pt
            radial /= np.linalg.norm(radial, axis=1, keepdims=True)
            pts.append(ring + radial * rng.normal(0, noise, (len(ring), 1)))
        stem_pts = np.vstack(pts)
        stem_pts = stem_pts[stem_pts[:, 2] >= self.ground(stem_pts[:, 0])]
        self.parts.append(stem_pts)
        truth = dict(x=x, y=y, dbh_cm=dbh_cm, height=height, lean=lean_deg,
                     volume=float(np.sum(np.pi * r[s >= 0] ** 2) * self.spacing) if h_visible is None else None)
        if crown_base is not None:
            self.crown(base, u, L, crown_base, crown_r, height, x)
            truth["crown_base"] = crown_base
        return truth

    def crown(self, base, u, L, crown_base, crown_r, height, x):
        """Whorls of branches every 0.5 m above the crown base and foliage points."""
        rng = self.rng
        pts = []
        zg = self.ground(x)
        h = crown_base
        while h < height - 0.3:
            s = (zg + h - base[2]) / u[2]
            a = base + s * u
            rel = (h - crown_base) / (height - crown_base)
            reach = crown_r * np.sqrt(max(1 - (2 * rel - 1) ** 2, 0.1))
            for ang in rng.uniform(0, 2 * np.pi, 5):
                t = np.arange(0.05, reach, 0.02)[:, None]
                d = np.array([np.cos(ang), np.sin(ang), 0.2])
                pts.append(a + t * d + rng.normal(0, 0.01, (len(t), 3)))
                # foliage around the branch
                k = int(40 * reach)
                pts.append(a + rng.uniform(0.1, reach, (k, 1)) * d + rng.normal(0, 0.15, (k, 3)))
            h += 0.5
        top = base + L * u
        pts.append(top + rng.normal(0, 0.05, (20, 3)) * [1, 1, 0.2] - [0, 0, 0.1])
        pts = np.vstack(pts)
        self.parts.append(pts[pts[:, 2] <= zg + height])

    def shrub(self, x, y, radius=0.4, height=1.8, n=3000):
        """A bushy blob of leaves and twigs."""
        rng = self.rng
        c = np.array([x, y])
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v *= rng.uniform(0, 1, (n, 1)) ** (1 / 3)
        p = np.column_stack([c + radius * v[:, :2], 0.5 * height * (1 + v[:, 2])])
        p[:, 2] += self.ground(p[:, 0])
        self.parts.append(p)

    def cloud(self) -> np.ndarray:
        return np.vstack(self.parts)


def run(xyz, cfg=None):
    cfg = cfg or Config()
    g = fit_ground(xyz, cfg.terrain)
    hag = g.height_above(xyz)
    cands = detect_stems(xyz, hag, cfg.stems)
    return measure_stems(xyz, g, cands, cfg, hag=hag)


def nearest(trees, x, y):
    d = [np.hypot(t.x - x, t.y - y) for t in trees]
    return trees[int(np.argmin(d))], float(min(d))


FULL = ((-5.0, 0.0), (5.0, 0.0), (0.0, 5.0), (0.0, -5.0))


# ------------------------------------------------------------------ DBH geometry

def test_cylinder_30cm_measures_30():
    sc = Scene(seed=1)
    sc.stem(0.0, 0.0, 30.0, 12.0, p=0.0, stations=FULL, noise=0.002, h_visible=4.0)
    trees = run(sc.cloud())
    assert len(trees) == 1
    t = trees[0]
    assert abs(t.dbh_cm - 30.0) <= 0.3
    assert np.hypot(t.x, t.y) < 0.01
    assert t.lean_deg < 0.5
    assert t.arc_deg >= 330
    assert t.fit_rmse_cm < 0.4
    assert abs(t.z_ground - 0.0) < 0.03


def test_leaning_elliptic_stem():
    sc = Scene(seed=2)
    sc.stem(0.5, -0.3, 30.0, 15.0, lean_deg=5.0, lean_az_deg=40.0, q=0.9, stations=FULL,
            noise=0.003, h_visible=6.0)
    t, d = nearest(run(sc.cloud()), 0.5, -0.3)
    assert d < 0.015  # the centre at breast height, not the base or a vertical projection
    assert abs(t.dbh_cm - 30.0) <= 0.5
    assert abs(t.lean_deg - 5.0) <= 1.0


def test_partial_arc_single_station():
    sc = Scene(seed=3)
    sc.stem(6.0, 2.0, 24.0, 14.0, stations=((0.0, 0.0),), noise=0.003, h_visible=5.0)
    trees = run(sc.cloud())
    assert len(trees) == 1
    t = trees[0]
    assert 120 <= t.arc_deg <= 200
    assert abs(t.dbh_cm - 24.0) <= 0.6
    assert np.hypot(t.x - 6.0, t.y - 2.0) < 0.02


def test_shrub_touching_stem_does_not_bias_dbh():
    sc = Scene(seed=4)
    sc.stem(0.0, 0.0, 26.0, 14.0, stations=FULL, noise=0.003, h_visible=5.0)
    sc.shrub(0.13 + 0.3, 0.0, radius=0.35, height=1.9)  # the blob touches the bark
    trees = run(sc.cloud())
    assert len(trees) == 1
    assert abs(trees[0].dbh_cm - 26.0) <= 0.5
    assert np.hypot(trees[0].x, trees[0].y) < 0.02


def test_sapling_not_reported_tree_is():
    sc = Scene(seed=5)
    sc.stem(-2.0, 1.0, 5.0, 3.0, stations=FULL, noise=0.002)
    sc.stem(2.0, -1.0, 20.0, 12.0, stations=FULL, noise=0.002, h_visible=4.0)
    trees = run(sc.cloud())
    assert len(trees) == 1
    t, d = nearest(trees, 2.0, -1.0)
    assert d < 0.02 and abs(t.dbh_cm - 20.0) <= 0.4


def test_slope_breast_height_above_local_ground():
    """On a 30° slope a strongly tapering stem measures its DBH 1.3 m above the ground at
    the stem centre (not the uphill or downhill side, not a global ground height)."""
    sc = Scene(slope_deg=30.0, seed=6)
    sc.stem(1.0, 0.5, 30.0, 10.0, p=1.0, stations=FULL, noise=0.002, h_visible=4.0)  # 3.4 cm/m
    t, d = nearest(run(sc.cloud()), 1.0, 0.5)
    assert d < 0.02
    assert abs(t.z_ground - sc.ground(1.0)) < 0.04
    assert abs(t.dbh_cm - 30.0) <= 0.4


def test_multiple_stems_sparse_and_dense():
    """The same stand at 3 cm and 5 mm point spacing: auto sizes find all four stems. (The stems
    are seen to 5 m: a 50 cm "stem" seen only to 2.5 m is as stumpy as a stump.)"""
    for spacing in (0.03, 0.005):
        sc = Scene(seed=7, spacing=spacing)
        truth = [sc.stem(x, y, d, 12.0, stations=FULL, noise=0.003, h_visible=5.0)
                 for x, y, d in [(-3, -3, 12.0), (3, -2, 18.0), (-2, 3, 35.0), (2.5, 2.5, 50.0)]]
        trees = run(sc.cloud())
        assert len(trees) == 4, spacing
        for tr in truth:
            t, d = nearest(trees, tr["x"], tr["y"])
            assert d < 0.03
            assert abs(t.dbh_cm - tr["dbh_cm"]) <= 0.8, (spacing, tr, t.dbh_cm)


# ------------------------------------------------------------------ height, crown, volume

def test_height_and_crown_base():
    sc = Scene(seed=8, spacing=0.015)
    tr = sc.stem(0.0, 0.0, 28.0, 16.0, stations=FULL, noise=0.003, crown_base=8.0, crown_r=2.0)
    t = run(sc.cloud())[0]
    assert abs(t.height_m - 16.0) <= 0.5
    assert abs(t.crown_base_m - tr["crown_base"]) <= 0.5
    assert abs(t.dbh_cm - 28.0) <= 0.4


def test_volume_of_a_paraboloid_taper():
    """Smalian sections and the fitted taper reproduce r = r_bh((H-h)/(H-1.3))^p."""
    H, r_bh, p = 18.0, 0.15, 0.7
    hs = np.arange(0.3, 9.0, 0.25)
    slices = [StemSlice(h, 0.0, 0.0, r_bh * ((H - h) / (H - 1.3)) ** p, 0.002, 300.0, 100) for h in hs]
    v = stem_volume(slices, r_bh, H, Config(), 0.0)
    zz = np.linspace(0, H, 20001)
    truth = np.trapezoid(np.pi * (r_bh * ((H - zz) / (H - 1.3)) ** p) ** 2, zz)
    assert abs(v - truth) / truth < 0.03


def test_volume_from_measured_stem():
    sc = Scene(seed=9, spacing=0.015)
    tr = sc.stem(0.0, 0.0, 30.0, 15.0, p=0.7, stations=FULL, noise=0.002)
    t = run(sc.cloud())[0]
    assert abs(t.volume_m3 - tr["volume"]) / tr["volume"] < 0.1
    assert 0.0 < t.quality <= 1.0


# ------------------------------------------------------------------ errors and sizes

def test_no_points_in_slice_message():
    sc = Scene(seed=10)
    xyz = sc.cloud()
    g = fit_ground(xyz)
    with pytest.raises(NoTreesError, match="no points 1–1.6 m above ground"):
        detect_stems(xyz, g.height_above(xyz), Config().stems)


def test_only_shrubs_are_no_trees():
    sc = Scene(seed=11)
    for x, y in [(-2, -2), (2, 1), (0, 3)]:
        sc.shrub(x, y, radius=0.6, height=2.0, n=6000)
    with pytest.raises(NoTreesError, match="stem"):
        run(sc.cloud())


def test_stumps_are_not_trees():
    """A stump (60 cm thick, 2 m high) is a trunk-shaped cylinder but not a tree; a tree
    beside it is measured."""
    sc = Scene(seed=13)
    sc.stem(0.0, 0.0, 60.0, 2.0, stations=FULL, noise=0.003, h_visible=2.0)
    sc.stem(3.0, 1.0, 25.0, 12.0, stations=FULL, noise=0.003, h_visible=6.0)
    trees = run(sc.cloud())
    assert len(trees) == 1
    assert np.hypot(trees[0].x - 3.0, trees[0].y - 1.0) < 0.03
    sc = Scene(seed=13)
    sc.stem(0.0, 0.0, 60.0, 2.0, stations=FULL, noise=0.003, h_visible=2.0)
    with pytest.raises(NoTreesError, match="times as tall as thick"):
        run(sc.cloud())


def test_none_stem_shaped_message():
    """The message names the slice, the clusters, the largest one and what was needed."""
    sc = Scene(seed=12)
    sc.stem(0.0, 0.0, 20.0, 10.0, stations=FULL, h_visible=2.0)
    xyz = sc.cloud()
    g = fit_ground(xyz)
    cfg = Config().stems.model_copy(update={"min_points": 100000})
    with pytest.raises(NoTreesError, match=r"has \d+ points in \d+ clusters but none is stem-shaped: "
                                           r"largest cluster \d+ points, need ≥ 100000 \(point spacing"):
        detect_stems(xyz, g.height_above(xyz), cfg)


def test_auto_sizes_follow_spacing():
    cfg = Config().stems
    v1, d1, n1 = auto_sizes(0.005, cfg)
    v2, d2, n2 = auto_sizes(0.03, cfg)
    assert v1 < v2 and d1 < d2 and n1 > n2
    assert n2 >= 10 and 0.05 <= d1 <= d2 <= 0.3


# ------------------------------------------------------------------ the real scan

@pytest.mark.skipif(not REAL_LAZ.exists(), reason="real scan not available")
def test_real_pine_plot():
    """The thinned real scan: 16 stems are visible in its 1.0–1.6 m slice (counted by eye on a
    rendering of the slice: four planting rows, one stem cut by the plot edge)."""
    from stemmap.io import read_cloud
    c = read_cloud(REAL_LAZ)
    trees = run(c.xyz)
    xy = np.array([[t.x, t.y] for t in trees]) + c.offset[:2]
    expected = np.array([[0.40, -0.04], [0.28, 2.04], [0.42, 3.99], [0.49, 6.13], [0.42, 8.23],
                         [3.45, 1.52], [3.39, 3.54], [3.44, 5.72], [3.51, 7.69], [6.21, 1.02],
                         [6.43, 4.71], [8.04, 4.62], [9.40, 1.23], [9.36, 3.39], [9.27, 5.42],
                         [9.26, 7.52]])
    assert len(trees) == len(expected)
    d = np.hypot(*(xy[:, None, :] - expected[None]).transpose(2, 0, 1)).min(axis=0)
    assert d.max() < 0.05
    dbh = np.array([t.dbh_cm for t in trees])
    assert dbh.min() > 7.0 and dbh.max() < 35.0
    h = np.array([t.height_m for t in trees])
    assert np.all((h > 12.0) & (h < 22.0))
    cb = np.array([np.nan if t.crown_base_m is None else t.crown_base_m for t in trees])
    assert np.isfinite(cb).sum() >= len(trees) - 2  # the stem cut by the plot edge may have none
    assert np.all((cb[np.isfinite(cb)] > 3.0) & (cb[np.isfinite(cb)] < h[np.isfinite(cb)]))


def test_label_points_marks_the_stem():
    from stemmap.stems.measure import label_points
    sc = Scene(seed=13)
    sc.stem(0.0, 0.0, 30.0, 12.0, stations=FULL, h_visible=4.0)
    xyz = sc.cloud()
    g = fit_ground(xyz)
    hag = g.height_above(xyz)
    trees = run(xyz)
    lab = label_points(xyz, hag, trees)
    on_stem = (np.hypot(xyz[:, 0], xyz[:, 1]) < 0.2) & (hag > 0.2)
    assert (lab[on_stem] == trees[0].tree_id).mean() > 0.98
    assert (lab[np.hypot(xyz[:, 0], xyz[:, 1]) > 0.5] == 0).all()


def test_stem_hidden_at_breast_height_found_above():
    """A stem hidden from 0.8 to 2.6 m (a shrub in front of it from every station) is found in
    an upper slice and its DBH carried down along the taper of the other stems."""
    sc = Scene(seed=14, spacing=0.015)
    truth = [sc.stem(x, y, d, 14.0, stations=FULL, noise=0.003, h_visible=6.0)
             for x, y, d in [(-3, -3, 22.0), (3, -2, 26.0), (-2, 3, 30.0), (2.5, 2.5, 28.0)]]
    hidden = sc.stem(0.0, 0.0, 32.0, 14.0, stations=FULL, noise=0.003, h_visible=6.0)
    stem = sc.parts.pop()
    near = np.hypot(stem[:, 0], stem[:, 1]) < 0.3
    sc.parts.append(stem[~(near & (stem[:, 2] > 0.8) & (stem[:, 2] < 2.6))])
    trees = run(sc.cloud())
    assert len(trees) == 5
    for tr in truth + [hidden]:
        t, d = nearest(trees, tr["x"], tr["y"])
        assert d < 0.03
        assert abs(t.dbh_cm - tr["dbh_cm"]) <= 0.8, (tr, t.dbh_cm)


def test_rough_shrub_front_beside_a_hidden_stem_does_not_hide_it_from_the_upper_slices():
    """A shrub's front that looks like a rough arc at breast height, beside a stem hidden there,
    is rejected as rough BEFORE the upper slices leave out the surroundings of the stems found
    at breast height: the hidden stem is found above (it was lost when the rough arc was
    rejected only at the end)."""
    sc = Scene(seed=15, spacing=0.015)
    others = [sc.stem(x, y, d, 14.0, stations=FULL, noise=0.003, h_visible=6.0)
              for x, y, d in [(-3, -3, 22.0), (3, -2, 26.0), (-2, 3, 30.0), (2.5, 2.5, 28.0)]]
    sc.stem(0.0, 0.0, 32.0, 14.0, stations=FULL, noise=0.003, h_visible=6.0)
    stem = sc.parts.pop()
    near = np.hypot(stem[:, 0], stem[:, 1]) < 0.3
    sc.parts.append(stem[~(near & (stem[:, 2] > 0.8) & (stem[:, 2] < 2.6))])
    rng = np.random.default_rng(3)  # the shrub's front: a half ring of r 0.2 m, 1.5 cm rough
    phi, z = rng.uniform(-np.pi / 2, np.pi / 2, 4000), rng.uniform(0.8, 2.0, 4000)
    rad = 0.2 + rng.normal(0, 0.015, 4000)
    sc.parts.append(np.column_stack([0.55 + rad * np.cos(phi), rad * np.sin(phi), z]))
    xyz = sc.cloud()
    cfg = Config()
    hag = fit_ground(xyz, cfg.terrain).height_above(xyz)
    cands = detect_stems(xyz, hag, cfg.stems)
    for x, y in [(o["x"], o["y"]) for o in others] + [(0.0, 0.0)]:
        assert min(np.hypot(c.x - x, c.y - y) for c in cands) < 0.05, (x, y)
    assert all(np.hypot(c.x - 0.55, c.y) > 0.1 for c in cands)  # the rough arc is not a stem


def test_fast_fit_helpers_match_their_references():
    """The speed-ups of the small fits give the numbers of the plain numpy versions."""
    from stemmap.geometry.circle import arc_coverage_deg
    from stemmap.geometry.circle import offsets_arc_deg
    from stemmap.stems.detect import _solve3, iter_ransac_hypotheses, ransac_hypotheses
    from stemmap.stems.measure import ColumnIndex, robust_start

    rng = np.random.default_rng(3)
    M = rng.normal(size=(3, 3))
    A = M @ M.T + np.eye(3)
    b = rng.normal(size=3)
    step = _solve3(A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2], *b)
    assert np.allclose(step, np.linalg.solve(A, b), atol=1e-9)
    # arc coverage by bincount == by np.unique
    phi = rng.uniform(0.3, 2.4, 200)
    d = np.column_stack([np.cos(phi), np.sin(phi)]) * 0.2
    occupied = np.unique(((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * 36).astype(int) % 36)
    assert offsets_arc_deg(d[:, 0], d[:, 1]) == 360.0 * len(occupied) / 36  # reference: np.unique
    assert offsets_arc_deg(d[:, 0], d[:, 1]) == arc_coverage_deg(d + [1.0, 2.0], 1.0, 2.0)
    # the lazy hypotheses are the listed ones
    ang = rng.uniform(0, 2 * np.pi, 300)
    xy = np.column_stack([0.15 * np.cos(ang), 0.15 * np.sin(ang)]) + rng.normal(0, 0.002, (300, 2))
    xy = np.vstack([xy, rng.uniform(-0.5, 0.5, (100, 2))])
    lazy = list(iter_ransac_hypotheses(xy, 0.01, 0.03, 0.5, np.random.default_rng(1), 300, top=3))
    listed = ransac_hypotheses(xy, 0.01, 0.03, 0.5, np.random.default_rng(1), 300, top=3)
    assert [(c.cx, c.cy, c.r) for c, _ in lazy] == [(c.cx, c.cy, c.r) for c, _ in listed]
    assert abs(listed[0][0].r - 0.15) < 0.002
    # robust start: a 15 cm arc with 10 % clutter outside it
    arc = np.column_stack([0.15 * np.cos(ang[:150] / 2), 0.15 * np.sin(ang[:150] / 2)])
    arc = arc + rng.normal(0, 0.002, arc.shape)
    clutter = arc[:15] * 1.3
    c = robust_start(np.vstack([arc, clutter]), 2.5)
    assert abs(c.r - 0.15) < 0.003 and np.hypot(c.cx, c.cy) < 0.003
    # the column index returns exactly the points within the radius
    pts = rng.uniform(0, 10, (5000, 2))
    idx = ColumnIndex(pts)
    got = np.sort(idx.query(4.2, 6.1, 1.3))
    want = np.flatnonzero(np.hypot(pts[:, 0] - 4.2, pts[:, 1] - 6.1) <= 1.3)
    assert np.array_equal(got, want)


def test_neighbour_crown_over_the_axis_is_not_the_height():
    """A short tree (top 10 m) whose tall neighbour's crown (top 18.5 m, 3.5 m away) reaches
    over its axis and down into its crown: the height is its own top, the neighbour's its own."""
    from stemmap.stems.axis import StemAxis
    from stemmap.stems.crown import assign_crowns
    rng = np.random.default_rng(3)
    # A: a stem to 10 m with a dome crown of radius 1.5 m from 8.5 m
    v = rng.uniform(-1, 1, (40000, 3))
    v = v[np.linalg.norm(v, axis=1) <= 1] * 1.5
    a = v[v[:, 2] >= 0] + [0.0, 0.0, 8.5]
    # B: an ellipsoid crown, semi-axes 3 m across and 6.5 m up, centred 12 m above the ground
    w = rng.uniform(-1, 1, (120000, 3))
    w = w[np.linalg.norm(w, axis=1) <= 1] * [3.0, 3.0, 6.5] + [3.5, 0.0, 12.0]
    stems = [np.column_stack([np.full(400, x) + 0.15, np.zeros(400), np.linspace(0, 9, 400)]) for x in (0.0, 3.5)]
    xyz = np.vstack([a, w, *stems])
    axes = [StemAxis(0.0, 0.0, 0.0, 0.0, 0.0, 5.0), StemAxis(3.5, 0.0, 0.0, 0.0, 0.0, 5.0)]
    heights, visible = assign_crowns(xyz, xyz[:, 2].copy(), axes, np.array([0.15, 0.15]), Config())
    assert abs(heights[0] - 10.0) <= 0.3  # was 16.8: the neighbour's crown over the axis
    assert abs(heights[1] - 18.5) <= 0.3
    assert visible.all()


def test_neighbour_crown_from_one_side_is_not_the_crown_base():
    """A stem (r 0.15 m, top 16 m) with its own crown all round it from 10 m, and a neighbour's
    crown reaching into its column from +x over 7–10 m: the crown base is its own, not 7 m."""
    from stemmap.stems.axis import StemAxis
    from stemmap.stems.crown import crown_base
    rng = np.random.default_rng(5)
    r = 0.15
    hs = rng.uniform(0.3, 16.0, 60000)
    az = rng.uniform(0, 2 * np.pi, hs.size)
    bark = np.column_stack([r * np.cos(az), r * np.sin(az), hs])

    def blob(n, h0, h1, az0, az1):  # crown voxels 0.2–1.0 m beyond the bark in an azimuth range
        a = rng.uniform(az0, az1, n)
        d = r + rng.uniform(0.2, 1.0, n)
        return np.column_stack([d * np.cos(a), d * np.sin(a), rng.uniform(h0, h1, n)])

    own = blob(40000, 10.0, 16.0, 0, 2 * np.pi)
    neighbour = blob(15000, 7.0, 10.0, -np.pi / 3, np.pi / 3)  # a 120° arc toward the neighbour
    p = np.vstack([bark, own, neighbour])
    slices = [StemSlice(h, 0.0, 0.0, r, 0.002, 360.0, 100) for h in np.arange(0.5, 16.0, 0.25)]
    axis = StemAxis(0.0, 0.0, 0.0, 0.0, 0.0, 16.0)
    cb = crown_base(p, p[:, 2].copy(), axis, slices, 16.0, Config(), 0.05)
    assert cb is not None and abs(cb - 10.0) <= 0.3  # was 7.0: the neighbour's crown


def test_section_ovality_recovers_the_area_equivalent_dbh():
    """An oval stem (axis ratio 0.9) seen over 250° of its circumference: the slab circles
    measure the curvature of the side seen; the common second harmonic recovers the
    area-equivalent DBH within 3 mm (the circles alone are off by more than 1 cm)."""
    from stemmap.stems.axis import StemAxis
    from stemmap.stems.section import dbh_from_section, section_circles

    rng = np.random.default_rng(11)
    r_eq, q, taper = 0.16, 0.9, -0.008  # area-equivalent radius, axis ratio, dr/dh
    a, b = r_eq / np.sqrt(q), r_eq * np.sqrt(q)
    h = rng.uniform(1.3, 4.0, 40000)
    phi = rng.uniform(np.radians(-35), np.radians(215), len(h))  # the side of the minor axis
    scale = 1 + taper * (h - 1.3) / r_eq
    xy = np.column_stack([a * np.cos(phi), b * np.sin(phi)]) * scale[:, None]
    xy += rng.normal(0, 0.003, xy.shape)
    p = np.column_stack([xy, h])
    axis = StemAxis(0.0, 0.0, 0.0, 0.0, 0.0, 20.0)
    fit = dbh_from_section(p, axis, 0.165, taper, 1.3, 0.02, 2.5)
    assert fit.arc_deg >= 240 and fit.n_points > 30000 and fit.rmse < 0.006
    assert abs(200 * fit.r - 200 * r_eq) <= 0.3
    sl = section_circles(p, axis, 0.165, taper, 1.3, 0.02, 2.5)
    assert abs(200 * np.median(sl.circles[:, 2] - taper * sl.offsets) - 200 * r_eq) > 1.0


def _swollen_stand(seed=11):
    """Six stems flaring towards the foot seen all round, three seen from one side only."""
    sc = Scene(seed=seed, extent=7.0)
    rng = np.random.default_rng(seed)
    truth = []
    for k in range(9):
        a = 2 * np.pi * k / 9
        x, y = 3.0 * np.cos(a), 3.0 * np.sin(a)
        one_side = k % 3 == 2
        st = ((x + 4 * np.cos(a), y + 4 * np.sin(a)),) if one_side else FULL
        truth.append(sc.stem(x, y, float(rng.uniform(25, 40)), 15.0, stations=st, h_visible=5.0,
                             swell=0.35, swell_m=0.9, noise=0.003) | {"one_side": one_side})
    return sc, truth


def test_butt_swell_is_measured_not_extrapolated(monkeypatch):
    """A stand whose stems flare well past breast height: the section above carried down the
    taper misses the flare (reads low), so the stand's swell at breast height, from the stems
    seen all round, both admits their section at breast height and widens the section above
    of those seen from one side."""
    import stemmap.stems.measure as measure
    sc, truth = _swollen_stand()
    xyz = sc.cloud()

    def errors():
        trees = run(xyz)
        out = []
        for t in truth:
            tr, d = nearest(trees, t["x"], t["y"])
            assert d < 0.05
            out.append((tr.dbh_cm - t["dbh_cm"], t["one_side"]))
        return np.array([e for e, _ in out]), np.array([o for _, o in out])

    err, one_side = errors()  # (measured: −0.15 … −0.07 cm on all nine)
    assert abs(err.mean()) <= 0.25 and np.abs(err).max() <= 0.5
    assert abs(err[one_side].mean()) <= 0.3
    monkeypatch.setattr(measure, "MIN_SWELL_STEMS", 10 ** 6)  # no stand swell: the old rule
    err0, _ = errors()
    assert err0[one_side].mean() < -1.0  # the flare missed (−1.3 … −1.5 cm)
    assert np.abs(err0[~one_side] - err[~one_side]).max() < 0.05  # seen all round: measured either way


def test_section_ovality_prior_keeps_a_narrow_arc_round():
    """A round stem seen over 100° only: the joint fit with the common harmonic (made on any
    arc once weak returns are out) stays within 5 mm of the true DBH instead of inventing an
    ovality the arc cannot show."""
    from stemmap.stems.axis import StemAxis
    from stemmap.stems.section import dbh_from_section

    rng = np.random.default_rng(5)
    r, taper = 0.15, -0.008
    h = rng.uniform(1.3, 4.0, 6000)
    phi = rng.uniform(np.radians(40), np.radians(140), len(h))
    rad = r + taper * (h - 1.3) + rng.normal(0, 0.004, len(h))
    p = np.column_stack([rad * np.cos(phi), rad * np.sin(phi), h])
    fit = dbh_from_section(p, StemAxis(0.0, 0.0, 0.0, 0.0, 0.0, 20.0), 0.155, taper, 1.3, 0.02, 2.5, 0.0)
    assert 80 <= fit.arc_deg <= 110
    assert abs(200 * fit.r - 200 * r) <= 0.5


def test_map_items_same_result_serial_and_pooled():
    """The per-item pool returns the items in order, the same as a loop, and runs in this
    process where it may not fork (a daemonic worker)."""
    import multiprocessing as mp

    from stemmap.parallel import map_items

    state = np.arange(100.0)
    serial = map_items(_square_item, 100, state, workers=1)
    pooled = map_items(_square_item, 100, state, workers=2)
    assert serial == pooled == [float(v * v) for v in state]
    with mp.get_context("fork").Pool(1) as pool:  # its worker is daemonic
        assert pool.apply(_map_in_worker) == serial


def _square_item(state, i):
    return float(state[i] ** 2)


def _map_in_worker():
    from stemmap.parallel import map_items
    return map_items(_square_item, 100, np.arange(100.0), workers=2)


def test_section_starts_from_the_clean_stem_above_a_shrub():
    """A shrub wrapping the stem foot spoils the breast-height circle and the tracked slices
    below 1.8 m; the section's start radius comes from the tracked slices above them."""
    from stemmap.geometry.circle import Circle
    from stemmap.stems.axis import StemAxis, StemSlice
    from stemmap.stems.measure import StemMeasurement, section_start

    taper = -0.004
    slices = [StemSlice(h, 0.0, 0.0, 0.33 if h < 1.8 else 0.15 + taper * (h - 1.3), 0.005, 200.0, 100)
              for h in np.arange(0.3, 6.0, 0.25)]
    sm = StemMeasurement(StemAxis(0, 0, 0, 0, 0, 6), Circle(0, 0, 0.30, 0.03, 200, 300.0), slices, 5.0)
    assert abs(section_start(sm, taper, 1.3) - 0.15) < 0.002


def test_strong_returns_leave_out_the_weak_edges_per_station():
    from stemmap.stems.section import strong_returns

    rng = np.random.default_rng(3)
    # two stations with different intensity levels (range): each one's weak edge returns go
    face = np.r_[rng.normal(1000, 50, 90), rng.normal(300, 15, 90)]
    edge = np.r_[rng.normal(300, 30, 10), rng.normal(90, 10, 10)]
    inten = np.r_[face[:90], edge[:10], face[90:], edge[10:]]
    source = np.r_[np.full(100, 1), np.full(100, 2)]
    keep = strong_returns(inten, source)
    assert keep[:90].all() and not keep[90:100].any() and keep[100:190].all() and not keep[190:].any()
    assert strong_returns(np.zeros(50), None) is None  # a cloud without intensities
    # whatever the scaling, at most half of a station's returns go (the rule is relative to its median)
    assert strong_returns(rng.lognormal(0, 2, 1000), None).mean() >= 0.5


@pytest.mark.parametrize("ring_fraction, found", [(0.03, True), (0.01, False)])
def test_stray_points_inside_a_ring_of_a_mobile_map_keep_the_stem(monkeypatch, ring_fraction, found):
    """A mobile map sees a stem from all round, each view with its mixed pixels and a few cm of
    drift: some points stray inside the ring. A ring seen from all round is never a bush's
    front, so it is allowed a few (3 %); the limit for arcs (1 %) would lose the tree."""
    import stemmap.stems.detect as detect
    monkeypatch.setattr(detect, "RING_INSIDE_FRACTION", ring_fraction)
    sc = Scene(seed=11)
    sc.stem(0.0, 0.0, 23.0, 12.0, stations=FULL, noise=0.004, h_visible=5.0)
    pts = sc.parts[-1]
    n = int(0.02 * len(pts))  # 2 % strays, anywhere in the disc of half the radius
    a, rr = sc.rng.uniform(0, 2 * np.pi, n), 0.115 * 0.5 * np.sqrt(sc.rng.uniform(0, 1, n))
    sc.parts.append(np.column_stack([rr * np.cos(a), rr * np.sin(a), sc.rng.uniform(0.0, 5.0, n)]))
    trees = run(sc.cloud()) if found else None
    if not found:
        with pytest.raises(NoTreesError):
            run(sc.cloud())
        return
    t, d = nearest(trees, 0.0, 0.0)
    assert d < 0.02 and abs(t.dbh_cm - 23.0) <= 0.5
