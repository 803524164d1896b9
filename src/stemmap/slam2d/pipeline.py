"""The forest machine's tree-landmark SLAM (issue 5): one scan at a time, as it arrives.

Per scan (:meth:`TreeSlam.scan`):

1. laser odometry (scan correlation, :mod:`.scanmatch`) predicts the pose from the last one;
2. the scan's trunk echoes (:mod:`.echoes`);
3. association with the tree map (:mod:`.associate`): statistical gating, batch gating on
   groups where it fails;
4. the pose from the matched echoes, with the odometry's prediction as a prior;
5. the map updated: known trees refined (diameters weighted by the echoes' variance), new
   trees added tentatively, confirmed after ``confirm_sightings`` scans;
6. false trees removed by ray casting (:mod:`.negative`);
7. a keyframe of the map graph every ``keyframe_m``; when trees not seen for ``loop_age_s`` are
   seen again, the loop is closed by relaxing the map graph (:mod:`.relax`). The SLAM's pose
   takes the correction at once; the real-time pose (:attr:`TreeSlam.pose_online`, the live
   view, trajectory.csv's x_online) glides to it at ``GLIDE_M_S`` / ``GLIDE_RAD_S`` at most, so
   what steers the machine does not jump.

The IMU's clock against the laser's (:mod:`.timing`) is estimated online from the yaw rates
and applied to the gyro's yaw rate prior; the GNSS fixes' latency in the final fit.

GNSS fixes go to :class:`.gnss.GnssFusion`; at the end the whole relaxed path is matched to the
fixes for UTM coordinates (:func:`.gnss.align_path`). Nothing here reads a file: the CLI's
pipeline (:func:`run`) feeds events from a log or live sensors.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..config import Slam2DConfig
from ..io.log2d import Fix, Scan
from .associate import Association, batch_gating, solve_pose, statistical_failed, statistical_gating
from .echoes import EchoConfig, compact_beams, find_echoes, segments
from .graph import CONFIRMED, REMOVED, TENTATIVE, Keyframes, TreeMap, between, compose, to_local, to_world, wrap
from .negative import cast_through
from .relax import relax
from .scanmatch import ScanOdometry
from .tilt import TiltFilter, level, unlevel
from .timing import ImuClock

FAILED_ODOMETRY_SD = (0.5, 0.1)  # a keyframe step whose scan matching failed: σ xy (m), θ (rad)
GLIDE_M_S = 0.5     # the real-time pose takes a loop closure's correction at most this fast, m/s …
GLIDE_RAD_S = 0.05  # … and turns to it at most this fast, rad/s


def no_return_as_inf(ranges: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The ranges in REP 117's terms, whatever the driver's convention: +inf no return (also a
    range at or beyond ``hi``: the scan's range_max or ours), NaN no evidence (an error, −inf or
    anything nearer than ``lo``: too close, the machine itself, a driver's 0)."""
    r = np.asarray(ranges, float)
    with np.errstate(invalid="ignore"):
        return np.where(np.isnan(r) | (r < lo), np.nan, np.where(r >= hi, np.inf, r))


@dataclass
class Counters:
    scans: int = 0
    empty_scans: int = 0
    backwards: int = 0
    invalid_ranges: int = 0
    odometry_failures: int = 0
    echoes: int = 0
    statistical: int = 0
    batch: int = 0
    unmatched_scans: int = 0
    removed: int = 0
    loop_closures: int = 0
    gaps: int = 0
    fixes: int = 0
    imu: int = 0
    relax_s: float = 0.0
    warnings: list = field(default_factory=list)


class TreeSlam:
    """The SLAM state: the tree map, the keyframes, the current pose and the path."""

    def __init__(self, cfg: Slam2DConfig | None = None):
        cfg = cfg or Slam2DConfig()
        self.beam = cfg.beam()  # the sensor's beam and noise, as configured or from its datasheet
        self.cfg = cfg = cfg.model_copy(update={k: self.beam[k] for k in ("divergence_mrad", "noise_m")}
                                        | {"beam_exit_mm": self.beam["exit_mm"]})
        self.echo_cfg = EchoConfig(min_range_m=cfg.min_range_m, max_range_m=cfg.max_range_m, jump_m=cfg.jump_m,
                                   divergence_rad=cfg.divergence_mrad * 1e-3, exit_m=cfg.beam_exit_mm * 1e-3,
                                   noise_m=cfg.noise_m, min_dbh_cm=cfg.min_dbh_cm, max_dbh_cm=cfg.max_dbh_cm)
        self.odometry = self._new_odometry()
        self.trees = TreeMap()
        self.kfs = Keyframes()
        self.pose = np.zeros(3)
        self.var_xy, self.var_th = 0.0, 0.0
        self.count = Counters()
        self.path_t: list[float] = []
        self.path_tilt: list[tuple[float, float]] = []  # each scan's roll and pitch, rad
        self.path_online: list[np.ndarray] = []
        self.path_kf: list[int] = []           # the keyframe each scan's pose hangs from …
        self.path_rel: list[np.ndarray] = []   # … and its pose in that keyframe's frame
        self.last_t = -np.inf
        self._odom_prev = None
        self._odom_at_kf = None
        self._kf_failed = False
        self._gap_sd = None  # the σ of the keyframe step across a gap in the scans
        self.lost = False    # after a gap, until the echoes match known trees again
        self._last_relax_t = -np.inf
        self._old_seen: dict[int, float] = {}
        self._gyro: list[tuple[float, float]] = []
        self.tilt = TiltFilter()
        self.roll = self.pitch = 0.0
        self.fixes: list[Fix] = []
        self._last_scan = (np.zeros((0, 2)), np.zeros(3), 0.0, 0.0)  # levelled later, for the live view only
        self._pending = None
        self._drop = [0, 0]  # (dropouts, beams that could have been one)
        self.spacing = 0.0
        self._v = self._dv = 0.0
        self._glide = np.zeros(3)         # real-time pose − SLAM pose, decaying (loop closures)
        self._prev_pose = None            # the SLAM pose of the previous scan (for the speed)
        self._t_prev_scan = -np.inf
        self.imu_clock = ImuClock()
        self.imu_offset_s = 0.0 if cfg.imu_time_offset_s is None else float(cfg.imu_time_offset_s)
        self._gyro_fed = -np.inf

    # ------------------------------------------------------------------ inputs
    #: R laser ← IMU (3×3), from the log's frames; None: the IMU is aligned with the laser
    imu_rotation: np.ndarray | None = None

    def imu(self, t: float, gyro, acc) -> None:
        """One IMU sample in the IMU's frame, turned into the laser's before the tilt filter."""
        self.count.imu += 1
        if self.imu_rotation is not None:
            R = self.imu_rotation
            gyro, acc = R @ np.asarray(gyro, float), R @ np.asarray(acc, float)
        self.tilt.add(float(t), gyro, acc)
        if np.isfinite(gyro[2]):
            self._gyro.append((float(t), float(gyro[2])))

    def fix(self, fix: Fix) -> None:
        self.count.fixes += 1
        self.fixes.append(fix)

    def _yaw_rate(self, t0: float, t1: float) -> float | None:
        """The gyro's mean yaw rate between two scans, read on the IMU's clock (t + offset);
        the samples go to the offset's estimator first when it is still to be estimated."""
        g = self._gyro
        if not g:
            return None
        if self.cfg.imu_time_offset_s is None and not self.imu_clock.done:
            self.imu_clock.gyro([s for s in g if s[0] > self._gyro_fed])
            self._gyro_fed = g[-1][0]
        d = self.imu_offset_s
        vals = [w for t, w in g if t0 + d < t <= t1 + d]
        if not vals and d > 0:  # the samples of the scan's interval not in yet: the latest
            vals = [w for t, w in g[-4:] if t > t0]
        if len(g) > 128:
            del g[:len(g) - 128]
        return float(np.mean(vals)) if vals else None

    # ------------------------------------------------------------------ one scan
    def scan(self, scan: Scan) -> bool:
        """Steps 1–7 for one scan; False when the scan was skipped (time going backwards)."""
        c, cfg = self.count, self.cfg
        t = float(scan.t)
        if not np.isfinite(t) or t <= self.last_t:
            c.backwards += 1
            if c.backwards <= 3:
                c.warnings.append(f"scan at t={t:.3f} s is not after the previous one ({self.last_t:.3f} s): skipped")
            return False
        if self.path_t and t - self.last_t > cfg.max_gap_s:
            self._lost_for(t - self.last_t, t)
        ranges = np.asarray(scan.ranges, float)
        c.invalid_ranges += int(np.isnan(ranges).sum())
        c.scans += 1
        self.spacing = abs(float(scan.angle_increment))
        rate = self._yaw_rate(self.last_t, t)
        self.last_t = t
        if self.cfg.level_with_imu:
            self.roll, self.pitch = self.tilt.roll, self.tilt.pitch
        # 1. the odometry's prediction, from the compact objects of the scan (trunks; not the
        #    ground where the tilted plane meets it, nor a thicket's front)
        rr = no_return_as_inf(ranges, max(cfg.min_range_m, scan.range_min or 0.0),
                              min(cfg.max_range_m, scan.range_max if scan.range_max and scan.range_max > 0 else np.inf))
        valid = np.isfinite(rr)
        angles = scan.angles()
        segs = segments(rr, angles, self.echo_cfg)
        compact = valid & compact_beams(rr, scan.angle_min, scan.angle_increment, self.echo_cfg, segs=segs)
        a, pts = angles[compact], rr[compact]
        pts = level(np.column_stack([pts * np.cos(a), pts * np.sin(a)]), self.roll, self.pitch)[0]
        odom = self.odometry.step(scan, rate, points=pts)
        m = self.odometry.last_match
        ok = m is not None and m.ok
        delta = np.zeros(3) if self._odom_prev is None else between(self._odom_prev, odom)
        if ok and self._odom_prev is not None and self.cfg.imu_time_offset_s is None and not self.imu_clock.done:
            self.imu_clock.step(self._t_prev_scan, t, float(delta[2]))
            if self.imu_clock.done:
                self.imu_offset_s = float(self.imu_clock.estimate.offset_s)
        self._odom_prev = odom
        self._t_prev_scan = t
        if self._odom_at_kf is None:
            self._odom_at_kf = odom
        if not ok and c.scans > 1:
            c.odometry_failures += 1
            self._kf_failed = True
        step = np.hypot(*delta[:2])
        self.var_xy += (0.01 + 0.02 * step) ** 2 if ok else FAILED_ODOMETRY_SD[0] ** 2
        self.var_th += (0.002 + 0.02 * abs(delta[2])) ** 2 if ok else FAILED_ODOMETRY_SD[1] ** 2
        pred = compose(self.pose, delta)
        # 2. trunk echoes
        if not valid.any():
            c.empty_scans += 1
            echoes = []
        else:
            echoes = find_echoes(rr, scan.angle_min, scan.angle_increment, self.echo_cfg, segs=segs)
        c.echoes += len(echoes)
        pose = pred
        if len(echoes):
            pose = self._localise(echoes, pred, t)
        else:
            c.unmatched_scans += 1
        self._speed(t, pose)
        self.pose = pose
        # 6. ray casting
        self._count_dropouts(rr)
        if cfg.ray_casting and self.trees.n and not self.lost:
            self._ray_cast(rr, scan, pose)
        # 7. keyframes, loops (which may move self.pose), the real-time pose
        self._keyframe(t, odom)
        self._glide_on(t - self.path_t[-1] if self.path_t else 0.0)
        self.path_t.append(t)
        self.path_tilt.append((self.roll, self.pitch))
        self.path_online.append(self.pose_online)
        self.path_kf.append(len(self.kfs) - 1)
        self.path_rel.append(between(self.kfs.poses[-1], self.pose))
        self._prev_pose = self.pose.copy()
        r, a = rr[valid], angles[valid]
        self._last_scan = (np.column_stack([r * np.cos(a), r * np.sin(a)]), pose.copy(), self.roll, self.pitch)
        return True

    @property
    def pose_online(self) -> np.ndarray:
        """The real-time pose: the SLAM's plus what is left of the loop closures' corrections."""
        p = self.pose + self._glide
        p[2] = wrap(p[2])
        return p

    def _glide_on(self, dt: float) -> None:
        """The correction left shrinks by at most GLIDE_M_S·dt (xy) and GLIDE_RAD_S·dt (θ)."""
        g = self._glide
        n = float(np.hypot(g[0], g[1]))
        if n > 0:
            g[:2] *= max(0.0, n - GLIDE_M_S * max(dt, 0.0)) / n
        g[2] = np.sign(g[2]) * max(0.0, abs(g[2]) - GLIDE_RAD_S * max(dt, 0.0))

    @property
    def last_scan_xy(self) -> np.ndarray:
        """The latest scan's returns in the map frame (levelled), computed when asked (live view)."""
        xy, pose, roll, pitch = self._last_scan
        return to_world(pose, level(xy, roll, pitch)[0])

    def _new_odometry(self) -> ScanOdometry:
        cfg = self.cfg
        return ScanOdometry(method=cfg.odometry, max_range_m=cfg.max_range_m, min_range_m=cfg.min_range_m)

    def _localise(self, echoes, pred: np.ndarray, t: float) -> np.ndarray:
        """Steps 3–5."""
        c, cfg, T = self.count, self.cfg, self.trees
        el = level(np.column_stack([echoes.x, echoes.y]), self.roll, self.pitch)[0]
        ed = echoes.diameter_m
        er = np.hypot(el[:, 0], el[:, 1])
        esd = echoes.sd_diameter_m
        e_var = (0.02 + 0.003 * er) ** 2 + (0.5 * esd) ** 2
        ew = to_world(pred, el)
        cand = T.active()
        if len(cand):
            near = np.hypot(*(T.xy[cand] - pred[:2]).T) < cfg.max_range_m + 3
            cand = cand[near]
        assoc = Association(np.zeros(0, int), np.zeros(0, int), "none")
        if len(cand):
            t_var = 1 / T.w_xy[cand]
            assoc = statistical_gating(ew, e_var, T.xy[cand], t_var, self.var_xy, self.var_th, er)
            if (cfg.batch_gating or self.lost) and (statistical_failed(assoc) or self.lost):
                gate = float(np.clip(3 * np.sqrt(self.var_xy + 400 * self.var_th) + 0.3, 0.6, cfg.max_gate_m))
                batch = batch_gating(el, ew, ed, e_var, T.xy[cand], T.d_m[cand], t_var, gate,
                                     min_group=4 if self.lost else 3)
                if len(batch.echo) > len(assoc.echo) or self.lost:
                    assoc = batch
            assoc.tree = cand[assoc.tree]
        if self.lost and len(assoc.echo) < max(4, 0.5 * int((er < cfg.map_range_m).sum())):
            # still lost: the prediction, and nothing added to the map from a pose this unsure
            c.unmatched_scans += 1
            self._pending = None
            return pred
        self.lost = False
        pose = pred
        if len(assoc.echo):
            if assoc.method == "batch":
                c.batch += 1
            else:
                c.statistical += 1
            var = e_var[assoc.echo] + 1 / T.w_xy[assoc.tree]
            pose, cov = solve_pose(el[assoc.echo], T.xy[assoc.tree], var, pred,
                                   np.sqrt(max(self.var_xy, 1e-6)), np.sqrt(max(self.var_th, 1e-8)))
            self.var_xy = float(max(cov[0, 0], cov[1, 1]))
            self.var_th = float(cov[2, 2])
            self._note_old(assoc.tree, t)
        else:
            c.unmatched_scans += 1
        ew = to_world(pose, el)
        # 5. the map: known trees refined, new ones added
        w_d = 1 / (esd ** 2 + 0.005 ** 2)
        if len(assoc.echo):
            i = assoc.echo
            T.update(assoc.tree, ew[i], 1 / e_var[i], ed[i], w_d[i], t, er[i], echoes.width_rad[i], echoes.near_m[i],
                     echoes.arc_m[i], echoes.arc_sd_m[i])
        new = np.ones(len(echoes), bool)
        new[assoc.echo] = False
        new &= er < cfg.map_range_m
        act = T.active()
        if new.any() and len(act):  # beside a mapped tree: the same tree or its shrub, not a new one
            j = np.flatnonzero(new)
            gap = np.hypot(*(T.xy[act][None, :, :] - ew[j][:, None, :]).transpose(2, 0, 1)) \
                - 0.5 * (T.d_m[act][None, :] + ed[j][:, None])
            new[j[gap.min(1) < 0.3]] = False
        kf_new = [(T.add(ew[i], 1 / e_var[i], ed[i], w_d[i], t, er[i], echoes.width_rad[i], echoes.near_m[i],
                         echoes.arc_m[i], echoes.arc_sd_m[i]), i)
                  for i in np.flatnonzero(new)]
        seen = T.n_seen[:T.n]
        T.status[:T.n][(T.status[:T.n] == TENTATIVE) & (seen >= cfg.confirm_sightings)] = CONFIRMED
        self._pending = (assoc, kf_new, el, e_var)
        return pose

    def _lost_for(self, gap: float, t: float) -> None:
        """A gap in the scans (a sensor that dropped out and came back): the machine may have
        moved ``max_speed_m_s`` × gap and turned; the laser odometry starts afresh, the pose's
        uncertainty grows to match, and the map is left alone until a group of echoes matches
        known trees again (batch gating, :meth:`_localise`)."""
        cfg = self.cfg
        self.odometry = self._new_odometry()
        self._odom_prev = self._odom_at_kf = None
        self._gap_sd = (cfg.max_speed_m_s * gap + 0.5, min(np.pi, cfg.max_turn_deg_s * np.pi / 180 * gap + 0.1))
        self.var_xy += self._gap_sd[0] ** 2
        self.var_th += self._gap_sd[1] ** 2
        self.pose = compose(self.pose, np.array([self._v * gap, 0.0, 0.0]))  # it drove on, most likely
        self.lost = True
        self.count.gaps += 1
        if self.count.gaps <= 3:
            self.count.warnings.append(f"no scans for {gap:.1f} s before t={t:.3f} s: relocalised on the map")

    def _note_old(self, trees: np.ndarray, t: float) -> None:
        """A loop closes when trees not seen for ``loop_age_s`` are seen again."""
        old = trees[t - self.trees.t_last[trees] > self.cfg.loop_age_s]
        for j in old:
            self._old_seen[int(j)] = t
        self._old_seen = {j: s for j, s in self._old_seen.items() if t - s < 3.0}

    def _speed(self, t: float, pose: np.ndarray) -> None:
        """The forward speed and its rate (smoothed over ~0.5 s) for the tilt filter."""
        if self.path_t and self._prev_pose is not None:
            dt = t - self.path_t[-1]
            if 0 < dt < 1.0:
                v = float(between(self._prev_pose, pose)[0] / dt)
                a = min(1.0, dt / 0.5)
                v_new = self._v + a * (v - self._v)
                self._dv += a * ((v_new - self._v) / dt - self._dv)
                self._v = v_new
                self.tilt.motion(self._v, self._dv)

    def _count_dropouts(self, r: np.ndarray) -> None:
        """Beams with no return between two neighbours that see the same surface: the laser's
        own dropouts, which a real trunk shows too (ray casting allows for them)."""
        a, b = r[:-2], r[2:]
        with np.errstate(invalid="ignore"):
            same = np.isfinite(a) & np.isfinite(b) & (np.abs(a - b) < 0.1)
        self._drop[0] += int((same & ~np.isfinite(r[1:-1])).sum())
        self._drop[1] += int(same.sum())

    def dropout_rate(self) -> float:
        return self._drop[0] / self._drop[1] if self._drop[1] > 1000 else 0.02

    def _ray_cast(self, ranges: np.ndarray, scan: Scan, pose: np.ndarray) -> None:
        T, cfg = self.trees, self.cfg
        act = T.active()
        loc = unlevel(to_local(pose, T.xy[act]), self.roll, self.pitch)
        rho = np.hypot(*loc.T)
        view = rho < cfg.max_range_m
        act, loc = act[view], loc[view]
        if not len(act):
            return
        sd = np.sqrt(1 / T.w_xy[act] + self.var_xy + rho[view] ** 2 * self.var_th)
        core = np.maximum(0.5 * T.d_m[act] - sd, 0.0)
        tol = 3 * cfg.noise_m + 2 * sd
        hits, miss = cast_through(loc, core, ranges, scan.angle_min, scan.angle_increment, tol, cfg.max_range_m)
        T.hits[act] += hits
        T.misses[act] += miss
        T.hit_scans[act] += hits > 0
        frac = cfg.max_miss_fraction or float(np.clip(4 * self.dropout_rate(), 0.1, 0.5))
        gone = act[(T.misses[act] >= cfg.min_misses) & (T.misses[act] > frac * (T.hits[act] + T.misses[act]))]
        if len(gone):
            T.status[gone] = REMOVED
            self.count.removed += len(gone)

    def _keyframe(self, t: float, odom: np.ndarray) -> None:
        cfg, K = self.cfg, self.kfs
        pend = getattr(self, "_pending", None)
        self._pending = None
        if len(K):
            step = between(self._odom_at_kf, odom)
            far = np.hypot(*step[:2]) >= cfg.keyframe_m or abs(step[2]) >= np.radians(cfg.keyframe_deg)
            if not far:
                return
            d = np.hypot(*step[:2])
            sd = self._gap_sd or (FAILED_ODOMETRY_SD if self._kf_failed else (0.01 + 0.02 * d, 0.002 + 0.02 * abs(step[2])))
            k = K.add(t, self.pose, step, sd)
        else:
            k = K.add(t, self.pose, None)
        self._odom_at_kf = odom
        self._kf_failed = False
        self._gap_sd = None
        if pend is not None:
            assoc, new, el, e_var = pend
            idx = list(assoc.echo) + [i for _, i in new]
            trees = list(assoc.tree) + [j for j, _ in new]
            if idx:
                K.observe(k, np.array(trees), el[idx], np.sqrt(e_var[idx]))
        # a loop closed: relax the map graph
        if (self.cfg.relaxation and len(self._old_seen) >= 3 and t - self._last_relax_t > 2 * self.cfg.loop_age_s):
            self.close_loop(t)

    def close_loop(self, t: float) -> dict:
        """Relax the map graph and carry the current pose along with its keyframe; the real-time
        pose keeps where it was and glides to the corrected one (:meth:`_glide_on`)."""
        t0 = time.perf_counter()
        before = self.kfs.poses[-1].copy()
        old = self.pose.copy()
        info = relax(self.kfs, self.trees, iterations=4)
        self.pose = compose(self.kfs.poses[-1], between(before, self.pose))
        self._glide += old - self.pose
        self._glide[2] = wrap(self._glide[2])
        self._last_relax_t = t
        self._old_seen.clear()
        self.count.loop_closures += 1
        self.count.relax_s += time.perf_counter() - t0
        return info

    # ------------------------------------------------------------------ results
    def finish(self) -> None:
        """The final relaxation over the whole drive (and the IMU's offset, if still unknown)."""
        if self.cfg.imu_time_offset_s is None and not self.imu_clock.done and self.count.imu:
            self.imu_clock.gyro([s for s in self._gyro if s[0] > self._gyro_fed])
            self.imu_clock.solve()
        if self.cfg.relaxation and len(self.kfs) > 1:
            t0 = time.perf_counter()
            relax(self.kfs, self.trees)
            self.count.relax_s += time.perf_counter() - t0

    def path(self) -> tuple[np.ndarray, np.ndarray]:
        """Times and poses of every scan, hung from the (relaxed) keyframes."""
        if not self.path_t:
            return np.zeros(0), np.zeros((0, 3))
        kp = np.array(self.kfs.poses)
        rel = np.array(self.path_rel)
        base = kp[np.array(self.path_kf)]
        c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
        P = np.column_stack([base[:, 0] + c * rel[:, 0] - s * rel[:, 1], base[:, 1] + s * rel[:, 0] + c * rel[:, 1],
                             wrap(base[:, 2] + rel[:, 2])])
        return np.array(self.path_t), P

    def mapped(self) -> np.ndarray:
        """Indices of the trees of the map: confirmed, not removed, and not a thicket's twig —
        a candidate with ``thicket_candidates`` or more others (any status: most come and go)
        within ``thicket_radius_m`` and seen in fewer than a quarter of the scans a typical
        mapped tree is seen in. A shrub's stems and twigs look like thin trunks one at a time;
        a trunk beside a shrub is seen steadily, and kept."""
        T, cfg = self.trees, self.cfg
        n = T.n
        ok = T.status[:n] == CONFIRMED
        if cfg.thicket_candidates and ok.sum() > 10:
            from scipy.spatial import cKDTree
            kd = cKDTree(T.xy[:n])
            crowd = np.array([len(c) - 1 for c in kd.query_ball_point(T.xy[:n], cfg.thicket_radius_m)])
            weak = T.n_seen[:n] < 0.25 * np.median(T.n_seen[:n][ok])
            ok &= ~((crowd >= cfg.thicket_candidates) & weak)
        return np.flatnonzero(ok)


# ---------------------------------------------------------------------- the command's pipeline
LIVE_TREES_EVERY_S = 0.25  # the live view's tree list is rebuilt at most this often (scan time), s


def _live_trees(slam: TreeSlam) -> list:
    T = slam.trees
    names = {TENTATIVE: "tentative", CONFIRMED: "confirmed", REMOVED: "removed"}
    return [(int(i) + 1, float(T.xy[i, 0]), float(T.xy[i, 1]), float(100 * T.d_m[i]), names[int(T.status[i])])
            for i in range(T.n)]


def run(source, out_dir, cfg=None, *, force: bool = False, quiet: bool = False, crs: str | None = None,
        live_view=None, steps=None) -> dict:
    """``stemmap slam2d``: the events of a log (``io.log2d.open_log2d``) or of live sensors
    (``io.live.open_live``) through :class:`TreeSlam`, then GNSS fusion and the outputs.
    A log that breaks off, a Ctrl-C or a sensor that stays away ends the run early with
    everything mapped so far written and a warning."""
    from ..config import Config
    from ..errors import StemmapError
    from ..io.atomic import OutputDir
    from ..progress import Steps

    cfg = cfg or Config()
    od = OutputDir(out_dir, force)
    try:
        with (steps or Steps(quiet)) as st:
            summary = _run(source, od, cfg, st, crs, live_view)
    except BaseException:
        od.abort()
        raise
    summary["written"] = [str(p) for p in od.commit()]
    if not summary["n_trees"] and not summary["counts"]["scans"]:
        raise StemmapError(f"{getattr(source, 'path', 'the sensors')}: no usable laser scan")
    return summary


def mounts(source, s2: Slam2DConfig) -> dict:
    """The lever arm (the GNSS antenna in the laser's frame, x ahead, y left, z up: tilted with
    the machine's roll and pitch by the fusion) and R laser ← IMU, each with its source: the configured lever
    arm ("config"), else the log's frames (the NavSatFix's and the Imu's frame in the LaserScan's:
    "/tf_static", "/tf", "frames.csv"), else none (0, 0 and identity; the live sensors)."""
    frames, ids = getattr(source, "frames", None), getattr(source, "frame_ids", None) or {}
    laser = ids.get("scan")
    ant, ant_src = frames.mount(laser, ids.get("fix")) if frames is not None else (None, "none")
    R, imu_src = frames.rotation(laser, ids.get("imu")) if frames is not None else (np.eye(3), "none")
    if s2.gnss_lever_arm_m is not None:
        lever, lever_src = np.asarray(s2.gnss_lever_arm_m, float), "config"
    elif ant is not None:
        lever, lever_src = ant[:3, 3].copy(), ant_src
    else:
        lever, lever_src = np.zeros(2), "none"
    return {"lever_arm_m": lever, "lever_arm_source": lever_src,
            "antenna_in_laser_m": None if ant is None else ant[:3, 3], "imu_rotation": R,
            "imu_rotation_source": imu_src, "frame_ids": dict(ids),
            "tf": frames.source if frames is not None else "none"}


def _frames_summary(m: dict) -> dict:
    from ..io.tf import rpy_deg
    rnd = lambda v: None if v is None else [round(float(x), 4) for x in v]  # noqa: E731
    return {"lever_arm_m": rnd(m["lever_arm_m"]), "lever_arm_source": m["lever_arm_source"],
            "antenna_in_laser_m": rnd(m["antenna_in_laser_m"]),
            "imu_rpy_deg": rnd(rpy_deg(m["imu_rotation"])), "imu_rotation_source": m["imu_rotation_source"],
            "frame_ids": m["frame_ids"], "transforms": m["tf"]}


def _run(source, od, cfg, st, crs, live_view) -> dict:
    from ..errors import StemmapError
    s2 = cfg.slam2d
    slam = TreeSlam(s2)
    mount = mounts(source, s2)
    if mount["imu_rotation_source"] != "none":
        slam.imu_rotation = mount["imu_rotation"]
    path_xy: list = []
    t0 = time.perf_counter()
    ended = None
    next_trees = -np.inf
    total = getattr(source, "n_scans", None) or None
    with st.step("Tree-landmark SLAM", total=total) as advance:
        try:
            for kind, ev in source.events():
                if kind == "scan":
                    if slam.scan(ev):
                        advance()
                        if live_view is not None:
                            online = slam.pose_online
                            path_xy.append((float(online[0]), float(online[1])))
                            trees = None
                            if ev.t >= next_trees:
                                trees, next_trees = _live_trees(slam), ev.t + LIVE_TREES_EVERY_S
                            live_view.publish(scan_xy=slam.last_scan_xy, pose=online, trees=trees, path=path_xy,
                                              stats={"removed": slam.count.removed, "loops": slam.count.loop_closures})
                elif kind == "fix":
                    slam.fix(ev)
                elif kind == "imu":
                    slam.imu(*ev)
        except StemmapError as exc:  # a log that breaks off: keep what was mapped
            ended = f"the log ended early ({exc}); the map of the {slam.count.scans} scans before is kept"
        except KeyboardInterrupt:
            ended = f"interrupted after {slam.count.scans} scans; the map so far is kept"
    t_slam = time.perf_counter() - t0
    warnings = list(slam.count.warnings)
    if ended:
        warnings.append(ended)
    if slam.count.backwards > 3:
        warnings.append(f"{slam.count.backwards} scans in all had time stamps that went backwards and were skipped")
    with st.step("Relaxing the map graph"):
        slam.finish()
    t, P = slam.path()
    online = np.array(slam.path_online) if slam.path_online else np.zeros((0, 3))
    # GNSS fusion
    alignment, grid, utm = None, None, None
    if s2.gnss and slam.fixes and len(t):
        from .gnss import align_path
        with st.step("Matching the path to the GNSS fixes"):
            alignment, why = align_path(t, P[:, :2], slam.fixes, crs, theta_local=P[:, 2],
                                        lever_arm_m=mount["lever_arm_m"], latency_s=s2.gnss_time_offset_s,
                                        tilt=np.array(slam.path_tilt))
        if alignment is None:
            warnings.append(f"GNSS fixes not usable ({why}): the map is in the local frame (the first pose)")
        elif alignment.latency_note.startswith("0 used"):
            warnings.append(f"GNSS latency: {alignment.latency_note}")
    elif not slam.fixes:
        warnings.append("no GNSS in the log: the map is in the local frame (the first pose)")
    from .graph import calibrate_beam
    diam, widening, beam = calibrate_beam(slam.trees, slam.beam, s2.diameter_range_m, slam.spacing or 0.0087)
    mapped = slam.mapped()
    if alignment is not None:
        EN = alignment.to_grid(P[:, :2])
        grid = {"E": EN[:, 0], "N": EN[:, 1], "heading_deg": np.degrees(wrap(P[:, 2] + alignment.theta))}
        utm = np.full((slam.trees.n, 2), np.nan)
        utm[mapped] = alignment.to_grid(slam.trees.xy[mapped])
    from .outputs import tree_table, write_summary, write_trajectory, write_trees
    with st.step("Writing outputs"):
        write_trajectory(od.path("trajectory.csv"), t, P, online, grid)
        trees, extra = tree_table(slam, mapped, diam, utm)
        write_trees(od.path("trees.csv"), trees, extra)
        summary = _summary(slam, source, trees, alignment, t, P, t_slam, warnings, cfg)
        summary["frames"] = _frames_summary(mount)
        summary.update(_stand_figures(trees, P[:, :2]))
        summary["map"]["beam_widening_mrad"] = round(1e3 * widening, 3)
        summary["beam"] = beam
        summary["map"]["dropout_rate"] = round(slam.dropout_rate(), 4)
        if trees:
            from ..io.gis import write_trees_gis
            gis_trees = trees
            if alignment is not None:
                from dataclasses import replace
                gis_trees = [replace(tr, x=e["x_utm"], y=e["y_utm"]) for tr, e in zip(trees, extra)]
            write_trees_gis(od.path("trees.gpkg"), od.path("trees.geojson"), gis_trees, None,
                            alignment.crs if alignment is not None else None)
    if trees:
        from ..report.html import write_report
        with st.step("Writing report.html"):
            xy = np.column_stack([grid["E"], grid["N"]]) if grid is not None else P[:, :2]
            write_report(od.path("report.html"), gis_trees, summary, trajectory=xy[::5],
                         run_info=summary["run"], title="stemmap slam2d — tree map of a forest machine's drive")
    summary["run"]["timings_s"] = dict(st.timings)
    write_summary(od.path("summary.json"), summary)
    for w in warnings:
        st.log(f"[yellow]warning:[/] {w}")
    return summary


STRIP_M = 15.0  # the plot figures are those of the strip within this distance of the path, m


def _stand_figures(trees, path_xy: np.ndarray, cell: float = 1.0) -> dict:
    """Stems/ha, basal area/ha and the diameter classes of the strip within ``STRIP_M`` of the
    path (its area counted on a 1 m grid); no volume: a 2D laser measures no heights."""
    from scipy.spatial import cKDTree

    from ..inventory import diameter_classes, plot_figures
    if len(path_xy) < 2 or not trees:
        return {}
    lo, hi = path_xy.min(0) - STRIP_M, path_xy.max(0) + STRIP_M
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], cell) + cell / 2, np.arange(lo[1], hi[1], cell) + cell / 2)
    kd = cKDTree(path_xy[::2])
    area = float(np.isfinite(kd.query(np.column_stack([gx.ravel(), gy.ravel()]), distance_upper_bound=STRIP_M)[0]).sum()) * cell ** 2
    d, _ = kd.query(np.array([(tr.x, tr.y) for tr in trees]))
    inside = [tr for tr, di in zip(trees, d) if di <= STRIP_M]
    fig = plot_figures(inside, area)
    fig["volume_m3_per_ha"] = None
    return {"plot": fig, "diameter_classes": diameter_classes(inside, 5.0, area),
            "area_method": f"the strip within {STRIP_M:g} m of the path"}


def _imu_offset_summary(slam: TreeSlam) -> dict:
    """The IMU's stamps minus the laser's: given, or estimated online (and what was used)."""
    r = (lambda v: None if v is None else round(float(v), 4))  # noqa: E731
    if slam.cfg.imu_time_offset_s is not None:
        return {"used_s": r(slam.imu_offset_s), "estimate_s": None, "sd_s": None, "source": "given"}
    e = slam.imu_clock.estimate
    if e is None:
        return {"used_s": r(slam.imu_offset_s), "estimate_s": None, "sd_s": None,
                "source": "0 used: no IMU" if not slam.count.imu else "0 used: not estimated"}
    return {"used_s": r(slam.imu_offset_s), "estimate_s": r(e.offset_s), "sd_s": r(e.sd_s),
            "source": "estimated" if e.offset_s is not None else f"0 used: {e.note}", "steps": e.n_steps}


def _summary(slam: TreeSlam, source, trees, alignment, t, P, t_slam, warnings, cfg) -> dict:
    c = slam.count
    dist = float(np.hypot(*np.diff(P[:, :2], axis=0).T).sum()) if len(P) > 1 else 0.0
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    n = slam.trees.n
    st = slam.trees.status[:n]
    return {
        "n_trees": len(trees),
        "inputs": {"log": str(getattr(source, "path", "live sensors")), "kind": getattr(source, "kind", "live"),
                   "laser_topic": getattr(source, "laser_topic", None), "gnss_topic": getattr(source, "gnss_topic", None)},
        "drive": {"scans": c.scans, "duration_s": round(duration, 3), "distance_m": round(dist, 2),
                  "real_time_factor": round(duration / t_slam, 2) if t_slam > 0 else None},
        "map": {"confirmed": int((st == CONFIRMED).sum()), "tentative": int((st == TENTATIVE).sum()),
                "removed_by_ray_casting": int((st == REMOVED).sum()), "keyframes": len(slam.kfs),
                "loop_closures": c.loop_closures},
        "gnss": None if alignment is None else {
            "crs": alignment.crs, "n_used": alignment.n_used, "n_outliers": alignment.n_outliers,
            "rms_m": round(alignment.rms_m, 3), "sd_position_m": round(alignment.sd_pos_m, 3),
            "sd_heading_deg": round(alignment.sd_heading_deg, 3), "fixes": c.fixes,
            "latency": alignment.latency_summary()},
        "imu": {"samples": c.imu, "time_offset": _imu_offset_summary(slam)},
        "counts": {k: v for k, v in vars(c).items() if k != "warnings"},
        "warnings": warnings,
        "run": {"settings": cfg.slam2d.model_dump(mode="json"), "slam_s": round(t_slam, 3)},
    }
