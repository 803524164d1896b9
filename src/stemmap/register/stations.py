"""All stations into the frame of the first file (registration step 4).

Every station gets its ground model and its timber-centre map (step 1). Stations are then
registered one after the other against the union of the stem maps already registered
(constellations, step 2); the poses are adjusted jointly by least squares over all stem pairs
of all overlapping station pairs (station 1 fixed); each overlapping pair is refined by ICP on
its trunks (step 3) and the refined relative poses are adjusted jointly again (x, y, heading),
then the heights jointly from the pairwise ground differences.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import least_squares

from ..cloud import Cloud
from ..config import Config
from ..errors import RegistrationError
from ..geometry.rigid import roll_pitch_deg, se2, se3_from_se2, yaw_deg
from ..io.atomic import write_text
from ..stems.station_map import StemMap, station_map
from ..terrain import GroundModel, fit_ground
from .constellation import Match, match_constellations, pair_centres
from .icp import icp_trunks, trunk_normals, trunk_points, z_from_grounds

GROUND_SAMPLE = 200_000  # points used to fit a station's ground model


@dataclass
class Station:
    """One station prepared for registration, in its working frame (scanner at the origin)."""
    file: str
    origin: np.ndarray  # scanner position in the file's coordinates (absolute), m
    ground: GroundModel
    stems: StemMap
    trunks: np.ndarray  # (N, 3) trunk points (x, y, height above ground) at the ICP heights
    n_points: int


@dataclass
class StationDiagnostics:
    file: str
    n_points: int
    n_stems: int  # stems in the station's map
    n_pairs: int = 0  # stems paired with the other stations (all overlapping pairs)
    icp_residual_m: float = float("nan")  # mean trimmed trunk ICP residual over its pairs, m
    neighbours: list[int] = field(default_factory=list)  # overlapping stations (1-based)


@dataclass
class Registration:
    """Poses (4x4, station coordinates of its file → the first file's coordinates)."""
    poses: list[np.ndarray]
    files: list[str]
    stations: list[StationDiagnostics]

    def rows(self) -> list[dict]:
        """stations.csv rows: station, file, x, y, z, yaw/roll/pitch (deg), m00..m33."""
        rows = []
        for k, (f, T) in enumerate(zip(self.files, self.poses)):
            roll, pitch = roll_pitch_deg(T)
            row = {"station": k + 1, "file": Path(f).name, "x": T[0, 3], "y": T[1, 3], "z": T[2, 3],
                   "yaw_deg": yaw_deg(T), "roll_deg": roll, "pitch_deg": pitch}
            row.update({f"m{i}{j}": float(T[i, j]) for i in range(4) for j in range(4)})
            rows.append(row)
        return rows

    def write_csv(self, path: str | Path) -> Path:
        """Write ``stations.csv`` (atomically)."""
        rows = self.rows()
        cols = list(rows[0])
        lines = [",".join(cols)]
        for r in rows:
            lines.append(",".join(str(r[c]) if isinstance(r[c], (int, str)) else f"{r[c]:.9f}" for c in cols))
        write_text(Path(path), "\n".join(lines) + "\n")
        return Path(path)


def scanner_origin(cloud: Cloud) -> np.ndarray:
    """The scanner position in the file's coordinates: the origin for a station in its own
    frame; otherwise the densest 1 m cell (a TLS scan's density peaks at the scanner)."""
    lo = cloud.xyz.min(0) + cloud.offset
    hi = cloud.xyz.max(0) + cloud.offset
    if np.all(lo[:2] <= 0) and np.all(hi[:2] >= 0):
        return np.zeros(3)
    ij = np.floor(cloud.xyz[:, :2]).astype(np.int64)
    u, inv, cnt = np.unique(ij, axis=0, return_inverse=True, return_counts=True)
    k = int(cnt.argmax())
    sel = inv.reshape(-1) == k
    c = np.median(cloud.xyz[sel], axis=0)
    c[2] = cloud.xyz[sel, 2].min()
    return c + cloud.offset


def prepare_station(cloud: Cloud, cfg: Config, rng: np.random.Generator) -> Station:
    """Ground model, heights above ground, stem map and trunk points of one station."""
    origin = scanner_origin(cloud)
    xyz = cloud.xyz + (cloud.offset - origin)
    sample = xyz if len(xyz) <= GROUND_SAMPLE else xyz[rng.choice(len(xyz), GROUND_SAMPLE, replace=False)]
    ground = fit_ground(sample, cfg.terrain)
    zg_lo = float(np.min(ground.grid[np.isfinite(ground.grid)])) if ground.grid.size else -np.inf
    zg_hi = float(np.max(ground.grid[np.isfinite(ground.grid)])) if ground.grid.size else np.inf
    lo_h = min(0.5, cfg.registration.icp_heights_m[0])
    hi_h = max(3.0, cfg.registration.icp_heights_m[1])
    cand = np.flatnonzero((xyz[:, 2] >= zg_lo + lo_h - 1.0) & (xyz[:, 2] <= zg_hi + hi_h + 1.0))
    pts = xyz[cand]
    hag = ground.height_above(pts)
    keep = (hag >= lo_h) & (hag <= hi_h)
    pts, hag = pts[keep], hag[keep]
    stems = station_map(pts, hag, cfg)
    trunks, _ = trunk_points(pts, hag, stems, cfg.registration.icp_heights_m)
    if len(trunks) > 200_000:
        trunks = trunks[rng.choice(len(trunks), 200_000, replace=False)]
    return Station(cloud.source, origin, ground, stems, trunks, len(cloud))


def _pose_vec(T2: np.ndarray) -> np.ndarray:
    return np.array([T2[0, 2], T2[1, 2], np.arctan2(T2[1, 0], T2[0, 0])])


def _pose_mat(v: np.ndarray) -> np.ndarray:
    return se2(v[2], v[0], v[1])


def union_map(maps: list[StemMap], tol: float) -> StemMap:
    """Stem maps already in one frame merged: a centre within ``tol`` of one already kept is
    averaged into it."""
    c, r, s, e = [], [], [], []
    for m in maps:
        for k in range(len(m)):
            if c:
                d = np.hypot(*(np.array(c) - m.centres[k]).T)
                j = int(d.argmin())
                if d[j] <= tol:
                    w = s[j] / (s[j] + m.support[k])
                    c[j] = w * np.asarray(c[j]) + (1 - w) * m.centres[k]
                    r[j] = w * r[j] + (1 - w) * m.radii[k]
                    s[j] += m.support[k]
                    continue
            c.append(m.centres[k].copy())
            r.append(m.radii[k])
            s.append(int(m.support[k]))
            e.append(m.rmse[k])
    if not c:
        return StemMap.empty()
    return StemMap(np.array(c), np.array(r), np.array(s), np.array(e))


def register_sequentially(st: list[Station], cfg: Config, rng: np.random.Generator) -> list[np.ndarray]:
    """Step 4a: each station against the union of the stem maps already registered."""
    n = len(st)
    poses: list[np.ndarray | None] = [np.eye(3)] + [None] * (n - 1)
    pending = list(range(1, n))
    errors: dict[int, str] = {}
    while pending:
        union = union_map([st[k].stems.transformed(poses[k]) for k in range(n) if poses[k] is not None],
                          cfg.registration.pair_tolerance_m)
        done = None
        for k in pending:
            try:
                m: Match = match_constellations(union, st[k].stems, cfg.registration, rng)
            except RegistrationError as exc:
                errors[k] = str(exc)
                continue
            poses[k] = m.T
            done = k
            break
        if done is None:
            names = ", ".join(f"{Path(st[k].file).name or f'station {k + 1}'} ({errors.get(k, '')})" for k in pending)
            raise RegistrationError(f"stations that match no other station: {names}")
        pending.remove(done)
    return poses  # type: ignore[return-value]


def station_pairs(st: list[Station], poses: list[np.ndarray], cfg: Config) -> dict[tuple[int, int], np.ndarray]:
    """All overlapping station pairs (i < j) and their stem pairs under the current poses."""
    out = {}
    for i in range(len(st)):
        for j in range(i + 1, len(st)):
            p = pair_centres(st[i].stems.transformed(poses[i]), st[j].stems.transformed(poses[j]),
                             np.eye(3), cfg.registration.pair_tolerance_m)
            if len(p) >= cfg.registration.min_pairs:
                out[(i, j)] = p
    return out


def centre_sigma(sm: StemMap, floor_m: float = 0.003) -> np.ndarray:
    """Uncertainty of a mapped stem centre: a one-sided arc fixes its centre about three times
    worse than its RMS over the square root of its points; plus a floor for bark and lean, m."""
    return np.hypot(3.0 * sm.rmse / np.sqrt(np.maximum(sm.support, 1)), floor_m)


def adjust_on_stems(st: list[Station], poses: list[np.ndarray],
                    pairs: dict[tuple[int, int], np.ndarray]) -> list[np.ndarray]:
    """Step 4b: joint least squares over all stem pairs of all station pairs (station 1 fixed)."""
    n = len(st)
    if n < 2 or not pairs:
        return poses
    x0 = np.concatenate([_pose_vec(T) for T in poses[1:]])

    def world(v, k, P):
        if k == 0:
            return P
        x, y, th = v[3 * (k - 1): 3 * k]
        c, s = np.cos(th), np.sin(th)
        return np.column_stack([c * P[:, 0] - s * P[:, 1] + x, s * P[:, 0] + c * P[:, 1] + y])

    w = {ij: 1.0 / np.sqrt(centre_sigma(st[ij[0]].stems)[p[:, 0]] ** 2
                           + centre_sigma(st[ij[1]].stems)[p[:, 1]] ** 2)[:, None]
         for ij, p in pairs.items()}

    def fun(v):
        return np.concatenate([((world(v, i, st[i].stems.centres[p[:, 0]])
                                 - world(v, j, st[j].stems.centres[p[:, 1]])) * w[(i, j)]).ravel()
                               for (i, j), p in pairs.items()])

    res = least_squares(fun, x0, loss="soft_l1", f_scale=3.0)
    return [np.eye(3)] + [_pose_mat(res.x[3 * k: 3 * k + 3]) for k in range(n - 1)]


@dataclass
class Edge:
    """A relative pose between two overlapping stations, from ICP on their trunks."""
    T: np.ndarray  # 3x3, station j → station i
    sigma_m: float  # uncertainty of the trunks' positions under T, m
    centroid: np.ndarray  # centre of the trunk points of station j (its frame), m
    spread_m: float  # RMS distance of those points from their centre (heading lever), m


def adjust_relative_poses(n: int, poses: list[np.ndarray], edges: dict[tuple[int, int], Edge]) -> list[np.ndarray]:
    """Step 4c: joint least squares of the poses on the ICP-refined relative poses, station 1
    fixed. Each edge's residual is the displacement of its trunks' centroid and the heading
    error times the trunks' spread, in units of the edge's uncertainty (robust loss)."""
    if not edges:
        return poses
    x0 = np.concatenate([_pose_vec(T) for T in poses[1:]])

    def pose(v, k):
        return np.eye(3) if k == 0 else _pose_mat(v[3 * (k - 1): 3 * k])

    def fun(v):
        out = []
        for (i, j), e in edges.items():
            E = np.linalg.solve(e.T, np.linalg.solve(pose(v, i), pose(v, j)))  # Z^-1 T_i^-1 T_j
            d = E[:2, :2] @ e.centroid + E[:2, 2] - e.centroid
            out.append(np.array([d[0], d[1], e.spread_m * np.arctan2(E[1, 0], E[0, 0])]) / e.sigma_m)
        return np.concatenate(out)

    res = least_squares(fun, x0, loss="soft_l1", f_scale=3.0)
    return [np.eye(3)] + [_pose_mat(res.x[3 * k: 3 * k + 3]) for k in range(n - 1)]


def adjust_heights(n: int, dz: dict[tuple[int, int], tuple[float, int]]) -> np.ndarray:
    """Step 4d: heights of all stations jointly from the pairwise ground differences
    (``dz[(i, j)]`` = z_j − z_i in the output frame, weighted by the overlap), station 1 at 0."""
    rows, rhs, w = [], [], []
    for (i, j), (d, m) in dz.items():
        if not np.isfinite(d) or m == 0:
            continue
        a = np.zeros(n)
        a[j] += 1
        a[i] -= 1
        rows.append(a)
        rhs.append(d)
        w.append(np.sqrt(m))
    if not rows:
        return np.zeros(n)
    A = np.array(rows)[:, 1:] * np.array(w)[:, None]
    b = np.array(rhs) * np.array(w)
    z, *_ = np.linalg.lstsq(A, b, rcond=None)
    return np.concatenate([[0.0], z])


def register_stations(clouds: list[Cloud], cfg: Config | None = None,
                      progress: Callable[..., None] | None = None) -> Registration:
    """Step 4: every station into the frame of the first file.

    Returns the poses (4x4, a station's file coordinates → the first file's coordinates) and
    diagnostics per station. Raises RegistrationError naming a station without stems, or the
    stations that match no other.
    """
    cfg = cfg or Config()
    rc = cfg.registration
    rng = np.random.default_rng(cfg.seed)
    n = len(clouds)
    st: list[Station] = []
    for c in clouds:
        s = prepare_station(c, cfg, rng)
        if len(s.stems) < 3:
            raise RegistrationError(f"no stems found in station {Path(c.source).name or len(st) + 1} "
                                    f"({len(s.stems)} trunks mapped; need 3)")
        st.append(s)
        if progress:
            progress()
    diags = [StationDiagnostics(s.file, s.n_points, len(s.stems)) for s in st]
    if n == 1:
        return Registration([np.eye(4)], [clouds[0].source], diags)

    poses = register_sequentially(st, cfg, rng)
    pairs = station_pairs(st, poses, cfg)
    if rc.joint:
        poses = adjust_on_stems(st, poses, pairs)
        pairs = station_pairs(st, poses, cfg)

    # ICP on the trunks of every overlapping pair, then the joint adjustment of the results
    edges, dz = {}, {}
    icp_res: list[list[float]] = [[] for _ in range(n)]
    for (i, j), p in pairs.items():
        T0 = np.linalg.solve(poses[i], poses[j])  # j → i
        stems_j = StemMap(*(a[p[:, 1]] for a in (st[j].stems.centres, st[j].stems.radii,
                                                  st[j].stems.support, st[j].stems.rmse)))
        stems_i = StemMap(*(a[p[:, 0]] for a in (st[i].stems.centres, st[i].stems.radii,
                                                  st[i].stems.support, st[i].stems.rmse)))
        ref = _near_stems(st[i].trunks, stems_i)
        cur = _near_stems(st[j].trunks, stems_j)
        r = icp_trunks(ref, cur, T0, rc, rng, ref_normals=trunk_normals(ref, stems_i))
        edges[(i, j)] = edge_from_icp(r, T0, cur, stems_i, stems_j, rc.pair_tolerance_m)
        icp_res[i].append(r.residual)
        icp_res[j].append(r.residual)
        for a, b in ((i, j), (j, i)):
            diags[a].n_pairs += len(p)
            diags[a].neighbours.append(b + 1)
    if rc.joint:
        poses = adjust_relative_poses(n, poses, edges)
    else:
        poses = _chain(n, poses, edges)
    for (i, j) in pairs:
        Tij = np.linalg.solve(poses[i], poses[j])
        dz[(i, j)] = z_from_grounds(st[i].ground, st[j].ground, Tij)
    Z = adjust_heights(n, dz)

    out = []
    for k in range(n):
        Tw = se3_from_se2(poses[k], Z[k])  # working frame k → working frame 1
        A = np.eye(4)
        A[:3, 3] = st[0].origin
        B = np.eye(4)
        B[:3, 3] = -st[k].origin
        out.append(A @ Tw @ B)
    for k in range(n):
        diags[k].icp_residual_m = float(np.mean(icp_res[k])) if icp_res[k] else float("nan")
    return Registration(out, [c.source for c in clouds], diags)


def edge_from_icp(r, T0: np.ndarray, cur: np.ndarray, stems_ref: StemMap, stems_cur: StemMap,
                  tol: float) -> Edge:
    """The relative pose an overlapping pair contributes to the joint adjustment. An ICP
    result is accepted when it converged and moved the trunks by less than a quarter of the
    pairing tolerance from the constellation's pose (beyond that it slid along the trunks);
    otherwise the constellation's pose stands, with the centres' uncertainty."""
    P = cur[:, :2] if len(cur) else stems_cur.centres
    centroid = P.mean(axis=0)
    spread = float(np.sqrt(((P - centroid) ** 2).sum(1).mean())) + 0.1
    sig_c = float(np.sqrt(np.mean(centre_sigma(stems_ref) ** 2 + centre_sigma(stems_cur) ** 2) / max(len(stems_cur), 1)))
    ok = r.converged and np.isfinite(r.residual) and len(cur) > 0
    if ok:
        moved = np.hypot(*(P @ (r.T[:2, :2] - T0[:2, :2]).T + (r.T[:2, 2] - T0[:2, 2])).T)
        ok = float(np.percentile(moved, 95)) < tol / 4
    if not ok:
        return Edge(T0, max(sig_c, 1e-4), centroid, spread)
    # trunk points are correlated along a trunk: count stems, not points
    sig = max(r.residual, 1e-3) / np.sqrt(max(len(stems_cur), 1))
    return Edge(r.T, max(sig, 1e-4), centroid, spread)


def _near_stems(trunks: np.ndarray, stems: StemMap) -> np.ndarray:
    if len(stems) == 0 or len(trunks) == 0:
        return trunks[:0]
    from scipy.spatial import cKDTree

    d, j = cKDTree(stems.centres).query(trunks[:, :2])
    return trunks[d <= stems.radii[j] + 0.05]


def _chain(n: int, poses: list[np.ndarray], edges: dict) -> list[np.ndarray]:
    """Without the joint adjustment: each station from its ICP edge to the lowest-numbered
    overlapping station already placed."""
    out = [np.eye(3)] + [None] * (n - 1)
    for k in range(1, n):
        cand = [(i, e.T) for (i, j), e in edges.items() if j == k and out[i] is not None]
        out[k] = out[cand[0][0]] @ cand[0][1] if cand else poses[k]
    return out  # type: ignore[return-value]


def merge_stations(clouds: list[Cloud], reg: Registration) -> Cloud:
    """All stations' points in the first file's frame (relative to its offset), with their
    intensity where every station has one and the station number as ``point_source_id``."""
    off = clouds[0].offset
    parts = []
    for k, (c, T) in enumerate(zip(clouds, reg.poses)):
        xyz = c.xyz @ T[:3, :3].T + (T[:3, :3] @ c.offset + T[:3, 3] - off)
        attrs = {"point_source_id": np.full(len(c), k + 1, np.uint16)}
        if "intensity" in c.attrs:
            attrs["intensity"] = c.attrs["intensity"]
        parts.append(Cloud(xyz, off.copy(), attrs, c.crs, c.source, c.date))
    merged = Cloud.concat(parts)
    merged.source = ",".join(c.source for c in clouds)
    return merged
