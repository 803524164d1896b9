"""Georeferencing of an inventory: its local frame placed in a projected CRS (metres).

An inventory output folder (``stemmap inventory`` / ``stemmap odometry --inventory``) holds the
trees in a local frame (the first station's, or the mobile map's). One 2D rigid transform
(rotation + translation, no scale) local xy → CRS xy is found from one of three sources:

1. :func:`from_station_fixes` — GNSS positions of the stations (a CSV: ``station`` and ``lat``,
   ``lon`` WGS84 degrees, or ``easting``, ``northing`` in ``--crs``) matched to stations.csv's
   local x, y; ≥ 2 stations ≥ 2 m apart; Kabsch fit and per-station residuals;
2. :func:`from_navsatfix` — the ``sensor_msgs/NavSatFix`` fixes of a ROS bag matched to the mobile
   scan's trajectory.tum interpolated at the fix times (fixes without a fix, status < 0, and
   outside the trajectory are dropped); Kabsch on all pairs, one pass of outlier rejection
   (residual > 3 × the median, and more than :data:`MIN_OUTLIER_M`), Kabsch again;
3. :func:`from_centre_bearing` — a known plot centre and the grid bearing of the local +y axis.

The CRS of lat/lon input is the UTM zone (WGS84, north/south) of the fixes' mean position unless
one is given (``stemmap.slam2d.gnss.utm_crs`` / ``parse_crs``). The fit is 2D: heights (``alt``,
``z_ground``) are not transformed.

4. :func:`write_georeference` writes ``georeference.json`` and the trees in the CRS
   (``trees_georef.csv``, ``trees_georef.gpkg``, ``trees_georef.geojson``) beside the inventory's
   own files, which are never modified; :func:`load_georeference` reads the JSON back.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InputError, StemmapError
from .geometry.rigid import apply, kabsch

GEOREF_JSON = "georeference.json"
OUT_FILES = ("trees_georef.csv", "trees_georef.gpkg", "trees_georef.geojson")
METHODS = ("station-gnss", "navsatfix", "centre-bearing")
MIN_STATION_SPREAD_M = 2.0   # the stations with fixes must be at least this far apart, m
MIN_FIX_SPAN_M = 5.0         # the NavSatFix fixes used must span at least this much, m
OUTLIER_FACTOR = 3.0         # a fix with a residual beyond this × the median is an outlier
MIN_OUTLIER_M = 0.05         # ... and beyond this (so exact fixes are not split by rounding), m
FORMAT_VERSION = 1

_EN_COLUMNS = (("easting", "northing"), ("e", "n"), ("x", "y"))
_LATLON_COLUMNS = (("lat", "lon"), ("latitude", "longitude"))


# ----------------------------------------------------------------------------- the transform
@dataclass
class Georeference:
    """A rigid transform local xy → CRS xy (metres) and how it was found."""
    crs: str                       # "EPSG:xxxx" when it has an EPSG code, else WKT
    T: np.ndarray                  # 3×3 homogeneous, crs_xy = T · local_xy
    method: str                    # "station-gnss" | "navsatfix" | "centre-bearing"
    n_fixes: int                   # positions used in the fit (centre-bearing: 1, the centre)
    rmse_m: float | None           # RMS horizontal residual of the fixes used, m (None: no fit)
    residuals: list[dict] = field(default_factory=list)  # one dict per fix (see the fit)
    source: dict = field(default_factory=dict)           # inputs and counts, for the record

    def __post_init__(self):
        self.T = np.asarray(self.T, float).reshape(3, 3)

    def apply(self, xy) -> np.ndarray:
        """Local (n, 2) → CRS (n, 2), metres."""
        return apply(self.T, np.asarray(xy, float).reshape(-1, 2))

    def inverse(self) -> np.ndarray:
        """The 3×3 transform CRS → local."""
        R, t = self.T[:2, :2], self.T[:2, 2]
        Ti = np.eye(3)
        Ti[:2, :2] = R.T
        Ti[:2, 2] = -R.T @ t
        return Ti

    def apply_inverse(self, en) -> np.ndarray:
        """CRS (n, 2) → local (n, 2), metres."""
        return apply(self.inverse(), np.asarray(en, float).reshape(-1, 2))

    @property
    def rotation_deg(self) -> float:
        """Grid bearing of the local +y axis: degrees clockwise from grid north, [0, 360)."""
        e, n = self.T[0, 1], self.T[1, 1]      # the image of local (0, 1)
        return float(np.degrees(np.arctan2(e, n)) % 360.0)

    @property
    def origin(self) -> tuple[float, float]:
        """The CRS position of the local origin (E, N), m."""
        return float(self.T[0, 2]), float(self.T[1, 2])

    def to_dict(self) -> dict:
        """georeference.json's content (see :func:`write_georeference`)."""
        from pyproj import CRS
        from . import __version__
        return {
            "format": "stemmap-georeference", "version": FORMAT_VERSION,
            "stemmap_version": __version__,
            "crs": self.crs, "crs_name": CRS.from_user_input(self.crs).name,
            "method": self.method,
            "transform": [[float(v) for v in row] for row in self.T],
            "rotation_deg": self.rotation_deg, "origin": list(self.origin),
            "n_fixes": int(self.n_fixes),
            "rmse_m": None if self.rmse_m is None else float(self.rmse_m),
            "residuals": self.residuals, "source": self.source,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Georeference":
        """The inverse of :meth:`to_dict`; ValueError/KeyError/TypeError when malformed."""
        if not isinstance(d, dict):
            raise ValueError("not a JSON object")
        T = np.array(d["transform"], float)
        if T.shape != (3, 3) or not np.isfinite(T).all():
            raise ValueError("transform is not a finite 3×3 matrix")
        R = T[:2, :2]
        if (not np.allclose(R.T @ R, np.eye(2), atol=1e-9) or np.linalg.det(R) < 0
                or not np.allclose(T[2], [0, 0, 1])):
            raise ValueError("transform is not a rigid rotation + translation")
        if d["method"] not in METHODS:
            raise ValueError(f"unknown method {d['method']!r}")
        rmse = d.get("rmse_m")
        return cls(crs=_crs_text(_parse_crs(str(d["crs"]))), T=T, method=d["method"],
                   n_fixes=int(d["n_fixes"]), rmse_m=None if rmse is None else float(rmse),
                   residuals=list(d.get("residuals") or []), source=dict(d.get("source") or {}))


# ----------------------------------------------------------------------------- helpers
def _parse_crs(text):
    from .slam2d.gnss import parse_crs
    return parse_crs(text)


def _crs_text(crs) -> str:
    from .slam2d.gnss import _srs
    return _srs(crs)


def _latlon_to_grid(lat: np.ndarray, lon: np.ndarray, crs) -> np.ndarray:
    """WGS84 degrees → (n, 2) grid metres in ``crs`` (the GNSS fusion's cached transformer)."""
    from .slam2d.gnss import _srs, _transformer
    E, N = _transformer(_srs(crs)).transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.column_stack([E, N])


def _grid_crs(lat: np.ndarray, lon: np.ndarray, crs):
    """The CRS: ``crs`` if given, else the UTM zone of the mean position."""
    from .slam2d.gnss import utm_crs
    return utm_crs(float(np.mean(lat)), float(np.mean(lon)), crs)


def _fit(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Kabsch local p → grid q (n, 2), the grid centred for conditioning."""
    q0 = q.mean(axis=0)
    T = kabsch(p, q - q0)
    T[:2, 2] += q0
    return T


def _check_inventory(inventory_dir) -> Path:
    """The inventory folder, or a one-line error when it is not one."""
    d = Path(inventory_dir)
    if not d.is_dir():
        raise InputError(d, "no such folder (expected an inventory output folder of stemmap)")
    missing = [n for n in ("trees.csv", "summary.json") if not (d / n).is_file()]
    if missing:
        raise InputError(d, f"not an inventory output folder (no {' or '.join(missing)}; "
                            "made by `stemmap inventory` or `stemmap odometry --inventory`)")
    return d


def _summary_crs(d: Path) -> str | None:
    try:
        summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(d / "summary.json", f"not readable as JSON ({exc.__class__.__name__})") from None
    return summary.get("crs") if isinstance(summary, dict) else None


def _read_table(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Header (lower case, stripped) and (line number, stripped cells) of a small CSV (, ; or tab)."""
    from .io.text import read_table
    header, rows, _ = read_table(path, "cannot read as a CSV table")
    return header, [(k, [c.strip() for c in r]) for k, r in rows]


def _num(path: Path, line: int, col: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(path, f"line {line}, column {col}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(path, f"line {line}, column {col}: {text!r} is not a finite number")
    return v


# ----------------------------------------------------------------------------- 1. station fixes
def _read_stations(d: Path) -> list[dict]:
    """stations.csv of the inventory: station number, file, local x, y."""
    path = d / "stations.csv"
    if not path.is_file():
        raise InputError(d, "no stations.csv (a single scan or a mobile map): georeference it "
                            "with --centre/--centre-latlon and --bearing, or --bag")
    header, rows = _read_table(path)
    missing = [c for c in ("station", "file", "x", "y") if c not in header]
    if missing:
        raise InputError(path, f"missing column(s): {', '.join(missing)}")
    ix = {c: header.index(c) for c in ("station", "file", "x", "y")}
    out = []
    for k, r in rows:
        if len(r) < len(header):
            raise InputError(path, f"line {k}: {len(r)} values for {len(header)} columns")
        out.append({"station": int(_num(path, k, "station", r[ix["station"]])),
                    "file": r[ix["file"]],
                    "x": _num(path, k, "x", r[ix["x"]]), "y": _num(path, k, "y", r[ix["y"]])})
    if not out:
        raise InputError(path, "no stations")
    return out


def _match_station(name: str, stations: list[dict]) -> dict | None:
    """The station a GNSS row names: its number, its file name or the file's stem."""
    s = name.strip()
    with contextlib.suppress(ValueError):
        v = float(s)
        if v.is_integer():
            return next((st for st in stations if st["station"] == int(v)), None)
    low = s.lower()
    for st in stations:
        f = st["file"].lower()
        if low in (f, Path(f).stem, Path(f).name):
            return st
    return None


def from_station_fixes(csv_path, inventory_dir, crs=None) -> Georeference:
    """Step 1: GNSS fixes of the stations (CSV) against stations.csv → the transform.

    CSV columns: ``station`` (number, file name or stem of stations.csv) and ``lat``, ``lon``
    (WGS84 degrees; ``alt`` optional, not used) or ``easting``, ``northing`` (also ``e``, ``n`` or
    ``x``, ``y``) in ``crs``. lat/lon win when both are given. ``crs`` None: the UTM zone of the
    mean lat/lon (easting/northing need it).
    """
    path = Path(csv_path)
    d = _check_inventory(inventory_dir)
    stations = _read_stations(d)
    header, rows = _read_table(path)
    if "station" not in header:
        raise InputError(path, f"missing column 'station' (columns: {', '.join(header)})")
    latlon = next((c for c in _LATLON_COLUMNS if all(k in header for k in c)), None)
    en = next((c for c in _EN_COLUMNS if all(k in header for k in c)), None)
    if latlon is None and en is None:
        raise InputError(path, "missing columns: lat, lon (WGS84 degrees) or easting, northing "
                               f"(in --crs) (columns: {', '.join(header)})")
    cols = latlon or en
    if latlon is None and crs is None:
        raise StemmapError(f"{path}: easting/northing need their CRS: give --crs EPSG:xxxx")
    i_st, i_a, i_b = header.index("station"), header.index(cols[0]), header.index(cols[1])
    known = ", ".join(f"{s['station']} ({s['file']})" for s in stations)
    seen: dict[int, int] = {}
    matched, a, b = [], [], []
    for k, r in rows:
        if len(r) <= max(i_st, i_a, i_b):
            raise InputError(path, f"line {k}: {len(r)} values for {len(header)} columns")
        st = _match_station(r[i_st], stations)
        if st is None:
            raise InputError(path, f"line {k}: unknown station {r[i_st]!r} (known: {known})")
        if st["station"] in seen:
            raise InputError(path, f"line {k}: station {st['station']} is also on line {seen[st['station']]}")
        seen[st["station"]] = k
        matched.append(st)
        a.append(_num(path, k, cols[0], r[i_a]))
        b.append(_num(path, k, cols[1], r[i_b]))
    a, b = np.array(a, float), np.array(b, float)
    if not matched:
        raise InputError(path, "no fixes (the file has a header but no rows)")
    if latlon is not None:
        bad = next((j for j in range(len(a)) if not (abs(a[j]) <= 90 and abs(b[j]) <= 180)), None)
        if bad is not None:
            raise InputError(path, f"station {matched[bad]['station']}: lat {a[bad]}, lon {b[bad]} "
                                   "is not a WGS84 position in degrees")
        grid = _grid_crs(a, b, crs)
        q = _latlon_to_grid(a, b, grid)
    else:
        grid = _parse_crs(crs)
        q = np.column_stack([a, b])
    if len(matched) < 2:
        raise StemmapError(f"{path}: only one station with a GNSS fix (station {matched[0]['station']}): "
                           "give a second station's fix, or the bearing of the plot with "
                           "--centre/--centre-latlon and --bearing")
    p = np.array([[s["x"], s["y"]] for s in matched], float)
    spread = float(np.max(np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))))
    if spread < MIN_STATION_SPREAD_M:
        raise StemmapError(f"{path}: the stations with fixes are {spread:.2f} m apart at most "
                           f"(< {MIN_STATION_SPREAD_M} m): too close to fix the heading")
    T = _fit(p, q)
    r = q - apply(T, p)
    rn = np.hypot(*r.T)
    residuals = [{"station": s["station"], "file": s["file"], "x": s["x"], "y": s["y"],
                  "easting": float(qq[0]), "northing": float(qq[1]),
                  "de_m": float(rr[0]), "dn_m": float(rr[1]), "residual_m": float(n)}
                 for s, qq, rr, n in zip(matched, q, r, rn)]
    return Georeference(crs=_crs_text(grid), T=T, method="station-gnss", n_fixes=len(matched),
                        rmse_m=float(np.sqrt(np.mean(rn ** 2))), residuals=residuals,
                        source={"stations_gnss": str(path),
                                "columns": list(cols), "input": "latlon" if latlon else "grid"})


# ----------------------------------------------------------------------------- 2. NavSatFix
def read_navsatfix(bag_path, topic: str | None = None):
    """(topic, fixes) of the NavSatFix topic of a ROS 1 .bag or ROS 2 bag folder (by type unless
    named; the readers of ``stemmap.io.rosbag`` / ``stemmap.io.log2d``)."""
    from .io.log2d import NAVSATFIX, _fix_msg
    from .io.rosbag import _pick, _reader, is_bag

    path = Path(bag_path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if not is_bag(path):
        raise InputError(path, "not a ROS bag: expected a ROS 1 .bag file or a ROS 2 bag folder (metadata.yaml)")
    reader = _reader(path)
    fixes = []
    try:
        conns = _pick(reader, path, NAVSATFIX, topic, True)
        name = conns[0].topic
        try:
            for conn, _, raw in reader.messages(connections=conns):
                fixes.append(_fix_msg(reader.deserialize(raw, conn.msgtype)))
        except Exception as exc:  # a damaged chunk deep inside the bag
            raise InputError(path, f"corrupt bag after {len(fixes)} fixes "
                                   f"({exc.__class__.__name__}: {exc})") from None
    finally:
        reader.close()
    if not fixes:
        raise InputError(path, f"the NavSatFix topic {name} has no messages")
    return name, fixes


def from_navsatfix(bag_path, inventory_dir, topic: str | None = None, crs=None) -> Georeference:
    """Step 2: the NavSatFix fixes of a bag against the mobile scan's trajectory.tum.

    Fixes with status < 0 or an invalid lat/lon are dropped, the trajectory (the sensor's
    position; no lever arm) is interpolated at the other fix times inside it; Kabsch on all
    pairs, the outliers (residual > 3 × median and > :data:`MIN_OUTLIER_M`) dropped once, Kabsch
    again. Errors: < 2 usable fixes, fix times outside the trajectory, fixes spanning < 5 m.
    """
    from .stems.footprint import read_tum

    path = Path(bag_path)
    d = _check_inventory(inventory_dir)
    tum = d / "trajectory.tum"
    if not tum.is_file():
        raise InputError(d, "no trajectory.tum: --bag needs the inventory of a mobile scan "
                            "(made by `stemmap odometry --inventory`)")
    traj = read_tum(tum)
    name, fixes = read_navsatfix(path, topic)
    t = np.array([f.t for f in fixes], float)
    lat = np.array([f.lat for f in fixes], float)
    lon = np.array([f.lon for f in fixes], float)
    status = np.array([f.status for f in fixes], int)
    valid = (status >= 0) & np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180)
    n_nofix = int((~valid).sum())
    if valid.sum() < 2:
        raise StemmapError(f"{path}: {int(valid.sum())} usable fix(es) on {name} ({len(fixes)} in all, "
                           f"{n_nofix} without a fix): at least 2 needed")
    t0, t1 = float(traj.t[0]), float(traj.t[-1])
    inside = valid & (t >= t0) & (t <= t1)
    if inside.sum() < 2:
        tv = t[valid]
        raise StemmapError(f"{path}: {int(inside.sum())} usable fix(es) within the trajectory's time: "
                           f"the fixes span {tv.min():.3f}–{tv.max():.3f} s, trajectory.tum "
                           f"{t0:.3f}–{t1:.3f} s (the same clock is needed)")
    grid = _grid_crs(lat[inside], lon[inside], crs)
    idx = np.flatnonzero(inside)
    q = _latlon_to_grid(lat[idx], lon[idx], grid)
    p = np.column_stack([np.interp(t[idx], traj.t, traj.xyz[:, k]) for k in (0, 1)])
    T = _fit(p, q)
    rn = np.hypot(*(q - apply(T, p)).T)
    limit = max(OUTLIER_FACTOR * float(np.median(rn)), MIN_OUTLIER_M)
    inlier = rn <= limit
    if inlier.sum() < 2:
        raise StemmapError(f"{path}: {int(inlier.sum())} fix(es) left after the outlier rejection "
                           f"(residual > {limit:.2f} m): at least 2 needed")
    span = float(np.hypot(*np.ptp(q[inlier], axis=0)))
    if span < MIN_FIX_SPAN_M:
        raise StemmapError(f"{path}: the fixes span {span:.2f} m (< {MIN_FIX_SPAN_M} m): "
                           "too short a path to fix the heading")
    T = _fit(p[inlier], q[inlier])
    r = q - apply(T, p)
    rn = np.hypot(*r.T)
    residuals = [{"t": float(t[i]), "lat": float(lat[i]), "lon": float(lon[i]),
                  "status": int(status[i]), "x": float(pp[0]), "y": float(pp[1]),
                  "easting": float(qq[0]), "northing": float(qq[1]),
                  "de_m": float(rr[0]), "dn_m": float(rr[1]), "residual_m": float(n),
                  "outlier": bool(not ok)}
                 for i, pp, qq, rr, n, ok in zip(idx, p, q, r, rn, inlier)]
    return Georeference(
        crs=_crs_text(grid), T=T, method="navsatfix", n_fixes=int(inlier.sum()),
        rmse_m=float(np.sqrt(np.mean(rn[inlier] ** 2))), residuals=residuals,
        source={"bag": str(path), "topic": name, "trajectory": str(tum),
                "n_messages": len(fixes), "n_no_fix": n_nofix,
                "n_outside_trajectory": int((valid & ~inside).sum()),
                "n_outliers": int((~inlier).sum()), "outlier_limit_m": limit})


# ----------------------------------------------------------------------------- 3. centre + bearing
def from_centre_bearing(centre: Sequence[float], bearing_deg: float, crs=None,
                        local_centre: Sequence[float] = (0.0, 0.0), latlon: bool = False) -> Georeference:
    """Step 3: ``local_centre`` (local x, y, m) sits on ``centre`` — (E, N) in ``crs`` (required),
    or (lat, lon) WGS84 degrees with ``latlon`` (``crs`` None: its UTM zone) — and the local +y
    axis points at ``bearing_deg`` (grid bearing, degrees clockwise from grid north)."""
    c = np.asarray(centre, float).reshape(-1)
    lc = np.asarray(local_centre, float).reshape(-1)
    if c.shape != (2,) or not np.isfinite(c).all():
        raise StemmapError(f"centre {tuple(centre)}: expected two finite numbers")
    if lc.shape != (2,) or not np.isfinite(lc).all():
        raise StemmapError(f"--local-centre {tuple(local_centre)}: expected two finite numbers X,Y (m)")
    if not math.isfinite(bearing_deg):
        raise StemmapError(f"--bearing {bearing_deg}: not a finite angle in degrees")
    if latlon:
        if not (abs(c[0]) <= 90 and abs(c[1]) <= 180):
            raise StemmapError(f"--centre-latlon {c[0]},{c[1]}: not a WGS84 position (LAT,LON degrees)")
        grid = _grid_crs(c[:1], c[1:], crs)
        q = _latlon_to_grid(c[:1], c[1:], grid)[0]
    else:
        if crs is None:
            raise StemmapError("--centre E,N needs the CRS of E, N: give --crs EPSG:xxxx "
                               "(or --centre-latlon LAT,LON)")
        grid = _parse_crs(crs)
        q = c
    th = -math.radians(bearing_deg)  # the local frame turns counter-clockwise by −bearing
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    T = np.eye(3)
    T[:2, :2] = R
    T[:2, 2] = q - R @ lc
    src = {"centre": [float(v) for v in c], "centre_input": "latlon" if latlon else "grid",
           "bearing_deg": float(bearing_deg), "local_centre": [float(v) for v in lc]}
    return Georeference(crs=_crs_text(grid), T=T, method="centre-bearing", n_fixes=1, rmse_m=None,
                        residuals=[], source=src)


# ----------------------------------------------------------------------------- 4. outputs
def _georef_csv(path: Path, geo: Georeference) -> str:
    """trees.csv's text with its x, y cells replaced by CRS coordinates (4 decimals)."""
    from .io.text import read_text
    text = read_text(path, "file not found", "cannot read as a trees.csv table")
    rows = list(csv.reader(io.StringIO(text)))
    header = [h.strip() for h in rows[0]]
    ix, iy = header.index("x"), header.index("y")
    body = [r for r in rows[1:] if r]
    xy = np.array([[float(r[ix]), float(r[iy])] for r in body], float).reshape(-1, 2)
    en = geo.apply(xy)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(rows[0])
    for r, (e, n) in zip(body, en):
        r = list(r)
        r[ix], r[iy] = f"{e:.4f}", f"{n:.4f}"
        w.writerow(r)
    return buf.getvalue()


def write_georeference(inventory_dir, geo: Georeference, force: bool = False) -> list[Path]:
    """Write georeference.json and trees_georef.{csv,gpkg,geojson} into the inventory folder.

    georeference.json (:meth:`Georeference.to_dict`): ``crs``, ``crs_name``, ``method``,
    ``transform`` (3×3 local → CRS, row-major), ``rotation_deg`` (grid bearing of local +y),
    ``origin`` (CRS E, N of local 0, 0), ``n_fixes``, ``rmse_m``, ``residuals``, ``source``.
    The inventory's own files are not touched; an existing georeference.json is replaced only
    with ``force``. Every file is written to a temporary name first; georeference.json last.
    """
    from .evaluate import read_trees
    from .io.atomic import atomic_path
    from .io.gis import write_trees_gis

    d = _check_inventory(inventory_dir)
    target = d / GEOREF_JSON
    if target.exists() and not force:
        raise StemmapError(f"{target}: the inventory is already georeferenced (use --force to replace it)")
    inv_crs = _summary_crs(d)
    if inv_crs:
        raise StemmapError(f"{d}: the inventory is already in a CRS ({inv_crs}), not a local frame")
    trees = read_trees(d / "trees.csv")
    en = geo.apply([[t.x, t.y] for t in trees]) if trees else np.zeros((0, 2))
    placed = []
    for t, (e, n) in zip(trees, en):
        t2 = dataclasses.replace(t, x=float(e), y=float(n))
        t2.slices = dict(getattr(t, "slices", {}))  # not a field: __post_init__ empties it
        placed.append(t2)
    text = _georef_csv(d / "trees.csv", geo)
    paths = [d / n for n in OUT_FILES]
    with atomic_path(target) as tmp_json, atomic_path(paths[0]) as tmp_csv:
        tmp_csv.write_text(text, encoding="utf-8")
        tmp_json.write_text(json.dumps(geo.to_dict(), indent=2) + "\n", encoding="utf-8")
        write_trees_gis(paths[1], paths[2], placed, None, geo.crs)
    return [target, *paths]


def load_georeference(inventory_dir) -> Georeference | None:
    """The georeference.json of an inventory folder; None when there is none."""
    path = Path(inventory_dir) / GEOREF_JSON
    if not path.is_file():
        return None
    try:
        return Georeference.from_dict(json.loads(path.read_text(encoding="utf-8")))
    except StemmapError as exc:
        raise InputError(path, f"not a valid georeference file ({exc})") from None
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        what = f"missing {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(path, f"not a valid georeference file ({what})") from None
