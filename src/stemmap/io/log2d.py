"""The forest machine's sensor log (issue 5): 2D laser scans, GNSS fixes and IMU samples.

The data model every slam2d source yields (bags, the CSV folder, the live SICK / NMEA sensors)
and every writer takes (the simulator):

- :class:`Scan` — one ``sensor_msgs/LaserScan``: ranges at bearings ``angle_min + i·angle_increment``
  in the laser's frame (x ahead, y left, angles counter-clockwise, rad); no return = ``inf``;
- :class:`Fix` — one ``sensor_msgs/NavSatFix``: WGS84 latitude/longitude (degrees), altitude
  (m), the reported ENU position covariance (m², row-major 3×3) and the fix status
  (−1 no fix, 0 fix, 1 SBAS, 2 GBAS/RTK);
- :class:`ImuSeries` — ``sensor_msgs/Imu`` samples as arrays (rad/s, m/s²).

Files (degrees in files, DESIGN.md):

- ROS 1 ``.bag`` / ROS 2 bag folder: topics found by message type unless named;
- the CSV folder: ``laser.csv`` (``t, angle_min_deg, angle_increment_deg, range_min_m,
  range_max_m, r_0 … r_{n-1}``; an empty cell is no return), ``gnss.csv`` (``t, lat_deg,
  lon_deg, alt_m, status, var_e_m2, var_n_m2, var_u_m2``), ``imu.csv`` (``t, gyro_x_deg_s,
  gyro_y_deg_s, gyro_z_deg_s, acc_x_m_s2, acc_y_m_s2, acc_z_m_s2``); times in seconds.

CSV details (what the writer does and the reader expects):

- ranges are written as ``%.3f`` (mm); ``+inf`` (no return) is an **empty cell**, a NaN range
  (an invalid measurement, REP 117) is ``nan`` and ``-inf`` (too close) is ``-inf``, so all three
  survive a round trip. The reader also accepts any float text (``inf``, ``1e1``).
- a row's beam count is its number of range cells: rows may have different beam counts (each row
  carries its own angle fields); the header has ``r_0 … r_{n-1}`` for the longest row. An optional
  ``angle_max_deg`` column (not written) is checked: ``(max − min)/increment + 1`` beams per row.
- times, angles, lat/lon and variances are written as the shortest exact decimal (``repr``); an
  empty cell elsewhere is a missing value (NaN), e.g. ``alt_m``.
- ``gnss.csv`` holds only the diagonal of ``cov_enu``; the off-diagonals are lost (bags keep
  them). Columns are found by name; extra columns are ignored. ``scan_time``, ``time_increment``
  and intensities are kept by the bags only.
- the sensor mounts: the bags' ``/tf_static``; the CSV folder's optional ``frames.csv``
  (``parent_frame, child_frame, x_m, y_m, z_m, roll_deg, pitch_deg, yaw_deg``: each child's pose
  in its parent, R = Rz(yaw) Ry(pitch) Rx(roll)), whose sensors are the frames ``laser``,
  ``gnss`` and ``imu``.

Record order: bags replay messages in their record time; the writer records each message at
its stamp (or ``t_record``) but never earlier than the previous one, so the bags replay in the
order the writer was called even when stamps go backwards. The CSV folder is merged by ``t``
(each file in its own order; equal times: scan, fix, imu).
"""
from __future__ import annotations

import heapq
import io
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..errors import InputError
from .rosbag import _pick, _reader, _stamp, _topic_list, time_msg
from .tf import Frames, first_frame_ids, frames_from_reader, rpy_deg, transform, write_tf_static

LASERSCAN = "sensor_msgs/msg/LaserScan"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
IMU = "sensor_msgs/msg/Imu"

LASER_COLUMNS = ("t", "angle_min_deg", "angle_increment_deg", "range_min_m", "range_max_m")
GNSS_COLUMNS = ("t", "lat_deg", "lon_deg", "alt_m", "status", "var_e_m2", "var_n_m2", "var_u_m2")
IMU_COLUMNS = ("t", "gyro_x_deg_s", "gyro_y_deg_s", "gyro_z_deg_s",
               "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2")
FRAMES_COLUMNS = ("parent_frame", "child_frame", "x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg")
#: the frames of the CSV folder's sensors (its files carry no frame ids)
CSV_FRAME_IDS = {"scan": "laser", "fix": "gnss", "imu": "imu"}
#: NavSatFix.position_covariance_type
COV_UNKNOWN, COV_APPROXIMATED, COV_DIAGONAL_KNOWN, COV_KNOWN = 0, 1, 2, 3
FORMATS = ("ros1", "ros2", "csv")
#: output names inside the writer's folder, by format
OUT_NAMES = {"ros1": "log.bag", "ros2": "log_ros2", "csv": "csv"}


@dataclass
class Scan:
    """One 2D laser scan (``sensor_msgs/LaserScan``)."""
    t: float                    # stamp of the first beam, s
    angle_min: float            # bearing of beam 0, rad (x ahead, counter-clockwise)
    angle_increment: float      # rad
    ranges: np.ndarray          # (n,) float32, m; inf (or nan) = no return
    range_min: float = 0.0      # m
    range_max: float = float("inf")  # m
    scan_time: float = 0.0      # s between scans (0: unknown)
    time_increment: float = 0.0  # s between beams (0: unknown); bags only
    intensities: np.ndarray | None = None  # (n,) float32 or None; bags only

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))


@dataclass
class Fix:
    """One GNSS fix (``sensor_msgs/NavSatFix``)."""
    t: float                    # s
    lat: float                  # deg (WGS84)
    lon: float                  # deg
    alt: float = float("nan")   # m
    status: int = 0             # -1 no fix, 0 fix, 1 SBAS, 2 GBAS (differential)
    # m², ENU (row-major 3×3); all NaN: the receiver did not say (COVARIANCE_TYPE_UNKNOWN)
    cov_enu: np.ndarray = field(default_factory=lambda: np.diag([1.0, 1.0, 4.0]))


@dataclass
class ImuSeries:
    """IMU samples (``sensor_msgs/Imu``) as arrays, in the IMU's frame."""
    t: np.ndarray               # (n,) s
    gyro: np.ndarray            # (n, 3) rad/s
    acc: np.ndarray             # (n, 3) m/s²

    def __len__(self) -> int:
        return len(self.t)


# --------------------------------------------------------------------------------------- writing

class _BagOut:
    """One bag being written (ROS 1 or ROS 2): three connections and the message factories."""

    def __init__(self, path: Path, ros2: bool, topics: dict[str, str], frames: dict[str, str]):
        from .rosbag import open_writer
        self.ros2, self.frames = ros2, frames
        self.writer, self.ts, self.serialize = open_writer(path, ros2)
        self.conns = {k: self.writer.add_connection(topics[k], typ, typestore=self.ts)
                      for k, typ in (("scan", LASERSCAN), ("fix", NAVSATFIX), ("imu", IMU))}
        self.seq = {"scan": 0, "fix": 0, "imu": 0}

    def _header(self, kind: str, t: float):
        H = self.ts.types["std_msgs/msg/Header"]
        kw = {} if self.ros2 else {"seq": self.seq[kind]}
        self.seq[kind] += 1
        return H(stamp=time_msg(self.ts, t), frame_id=self.frames[kind], **kw)

    def _write(self, kind: str, ns: int, msg, msgtype: str) -> None:
        self.writer.write(self.conns[kind], ns, self.serialize(msg, msgtype))

    def scan(self, ns: int, s: Scan) -> None:
        r = np.asarray(s.ranges, np.float32)
        inten = (np.zeros(0, np.float32) if s.intensities is None
                 else np.asarray(s.intensities, np.float32))
        msg = self.ts.types[LASERSCAN](
            header=self._header("scan", s.t), angle_min=float(s.angle_min),
            angle_max=float(s.angle_min + s.angle_increment * max(len(r) - 1, 0)),
            angle_increment=float(s.angle_increment), time_increment=float(s.time_increment),
            scan_time=float(s.scan_time), range_min=float(s.range_min), range_max=float(s.range_max),
            ranges=r, intensities=inten)
        self._write("scan", ns, msg, LASERSCAN)

    def fix(self, ns: int, f: Fix) -> None:
        T = self.ts.types
        cov = np.asarray(f.cov_enu, np.float64).reshape(3, 3)
        if np.isnan(cov).any():
            ctype, cov = COV_UNKNOWN, np.zeros((3, 3))
        else:
            ctype = COV_DIAGONAL_KNOWN if not (cov - np.diag(np.diag(cov))).any() else COV_KNOWN
        st = T["sensor_msgs/msg/NavSatStatus"](status=int(f.status), service=1)  # SERVICE_GPS
        msg = T[NAVSATFIX](header=self._header("fix", f.t), status=st, latitude=float(f.lat),
                           longitude=float(f.lon), altitude=float(f.alt),
                           position_covariance=cov.ravel().copy(), position_covariance_type=ctype)
        self._write("fix", ns, msg, NAVSATFIX)

    def imu(self, ns: int, t: float, gyro: np.ndarray, acc: np.ndarray) -> None:
        T = self.ts.types
        V = T["geometry_msgs/msg/Vector3"]
        ocov = np.zeros(9)
        ocov[0] = -1.0  # no orientation estimate
        msg = T[IMU](header=self._header("imu", t),
                     orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                     orientation_covariance=ocov,
                     angular_velocity=V(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
                     angular_velocity_covariance=np.zeros(9),
                     linear_acceleration=V(x=float(acc[0]), y=float(acc[1]), z=float(acc[2])),
                     linear_acceleration_covariance=np.zeros(9))
        self._write("imu", ns, msg, IMU)

    def tf_static(self, ns: int, edges, t: float) -> None:
        write_tf_static(self.writer, self.ts, self.serialize, edges, t, not self.ros2, ns)

    def close(self) -> None:
        self.writer.close()


def _num(v: float) -> str:
    """A float as the shortest exact text; NaN as an empty cell (a missing value)."""
    v = float(v)
    return "" if v != v else repr(v)


def _ranges_text(r: np.ndarray) -> str:
    """Ranges as ``%.3f`` cells: +inf empty, NaN ``nan``, -inf ``-inf``."""
    if len(r) == 0:
        return ""
    vals = np.asarray(r, np.float64)
    text = ("%.3f," * len(vals) % tuple(vals.tolist()))[:-1]
    if np.isposinf(vals).any():
        cells = text.split(",")
        for i in np.flatnonzero(np.isposinf(vals)):
            cells[i] = ""
        text = ",".join(cells)
    return text


class _CsvOut:
    """The CSV folder being written; laser rows go to a body file, the header (sized to the
    longest row) is put in front on close, so rows are streamed to disk as they come."""

    def __init__(self, folder: Path):
        folder.mkdir(parents=True)
        self.folder = folder
        self.body = open(folder / ".laser.body", "w", encoding="utf-8", newline="")
        self.gnss = open(folder / "gnss.csv", "w", encoding="utf-8", newline="")
        self.imu_f = open(folder / "imu.csv", "w", encoding="utf-8", newline="")
        self.gnss.write(",".join(GNSS_COLUMNS) + "\n")
        self.imu_f.write(",".join(IMU_COLUMNS) + "\n")
        self.n_max = 0

    def scan(self, s: Scan) -> None:
        r = np.asarray(s.ranges).ravel()
        self.n_max = max(self.n_max, len(r))
        meta = ",".join(_num(v) for v in (s.t, np.degrees(s.angle_min), np.degrees(s.angle_increment),
                                          s.range_min, s.range_max))
        self.body.write(meta + ("," + _ranges_text(r) if len(r) else "") + "\n")

    def fix(self, f: Fix) -> None:
        var = np.diag(np.asarray(f.cov_enu, np.float64).reshape(3, 3))
        self.gnss.write(",".join([_num(f.t), _num(f.lat), _num(f.lon), _num(f.alt), str(int(f.status)),
                                  *map(_num, var)]) + "\n")

    def imu(self, t: float, gyro: np.ndarray, acc: np.ndarray) -> None:
        self.imu_f.write(",".join(map(_num, (t, *np.degrees(gyro), *acc))) + "\n")

    def tf_static(self, edges) -> None:
        with open(self.folder / "frames.csv", "w", encoding="utf-8", newline="") as f:
            f.write(",".join(FRAMES_COLUMNS) + "\n")
            for parent, child, M in edges:
                M = np.asarray(M, float)
                f.write(",".join([parent, child, *map(_num, M[:3, 3]), *map(_num, rpy_deg(M))]) + "\n")

    def close(self, ok: bool) -> None:
        for f in (self.body, self.gnss, self.imu_f):
            f.close()
        if ok:
            with open(self.folder / "laser.csv", "w", encoding="utf-8", newline="") as out, \
                    open(self.folder / ".laser.body", encoding="utf-8", newline="") as body:
                out.write(",".join((*LASER_COLUMNS, *(f"r_{i}" for i in range(self.n_max)))) + "\n")
                shutil.copyfileobj(body, out, 1 << 20)
        (self.folder / ".laser.body").unlink()


class LogWriter2D:
    """Write a 2D-laser log as ``out_dir/log.bag`` (ROS 1), ``out_dir/log_ros2/`` (ROS 2) and
    ``out_dir/csv/`` (the CSV folder), streaming, in one pass.

    Use as a context manager; call :meth:`scan`, :meth:`fix` and :meth:`imu` in time order.
    Everything is written into a staging folder inside ``out_dir`` and moved into place on a clean
    exit (replacing earlier outputs of the same names); an exception removes the partial outputs.
    """

    def __init__(self, out_dir: str | Path, formats=FORMATS, laser_topic: str = "/scan",
                 gnss_topic: str = "/gnss/fix", imu_topic: str = "/imu/data", laser_frame: str = "laser",
                 gnss_frame: str = "gnss", imu_frame: str = "imu"):
        formats = tuple(dict.fromkeys(formats))
        bad = [f for f in formats if f not in FORMATS]
        if bad or not formats:
            raise ValueError(f"formats must be some of {FORMATS}, got {formats}")
        self.out_dir, self.formats = Path(out_dir), formats
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.staging = self.out_dir / f".log2d.tmp{os.getpid()}"
        _remove(self.staging)
        self.staging.mkdir()
        topics = {"scan": laser_topic, "fix": gnss_topic, "imu": imu_topic}
        frames = {"scan": laser_frame, "fix": gnss_frame, "imu": imu_frame}
        self.bags: list[_BagOut] = []
        self.csv: _CsvOut | None = None
        try:
            for f in formats:
                if f == "csv":
                    self.csv = _CsvOut(self.staging / OUT_NAMES[f])
                else:
                    self.bags.append(_BagOut(self.staging / OUT_NAMES[f], f == "ros2", topics, frames))
        except BaseException:
            self._close(ok=False)
            raise
        self.counts = {"scan": 0, "fix": 0, "imu": 0}
        self._last_ns = -1

    def _record_ns(self, t: float, t_record: float | None) -> int:
        ns = int(round((t if t_record is None else t_record) * 1e9))
        ns = max(ns, self._last_ns + 1)   # strictly increasing: the bags replay in call order
        self._last_ns = ns
        return ns

    def scan(self, scan: Scan, t_record: float | None = None) -> None:
        """One laser scan (recorded at ``t_record``, default its stamp)."""
        ns = self._record_ns(scan.t, t_record)
        for b in self.bags:
            b.scan(ns, scan)
        if self.csv is not None:
            self.csv.scan(scan)
        self.counts["scan"] += 1

    def fix(self, fix: Fix, t_record: float | None = None) -> None:
        """One GNSS fix."""
        ns = self._record_ns(fix.t, t_record)
        for b in self.bags:
            b.fix(ns, fix)
        if self.csv is not None:
            self.csv.fix(fix)
        self.counts["fix"] += 1

    def imu(self, t: float, gyro, acc, t_record: float | None = None) -> None:
        """One IMU sample: ``gyro`` (3,) rad/s, ``acc`` (3,) m/s² (gravity included)."""
        gyro, acc = np.asarray(gyro, np.float64).reshape(3), np.asarray(acc, np.float64).reshape(3)
        ns = self._record_ns(t, t_record)
        for b in self.bags:
            b.imu(ns, t, gyro, acc)
        if self.csv is not None:
            self.csv.imu(t, gyro, acc)
        self.counts["imu"] += 1

    def tf_static(self, edges, t: float) -> None:
        """The sensor mounts: (parent, child, parent ← child 4×4) edges, as one /tf_static
        message at ``t`` in the bags and ``frames.csv`` in the CSV folder."""
        ns = self._record_ns(t, None)
        for b in self.bags:
            b.tf_static(ns, edges, t)
        if self.csv is not None:
            self.csv.tf_static(edges)

    def paths(self) -> dict[str, Path]:
        """The final output of each format."""
        return {f: self.out_dir / OUT_NAMES[f] for f in self.formats}

    def _close(self, ok: bool) -> None:
        err = None
        for b in self.bags:
            try:
                b.close()
            except Exception as exc:  # keep closing the others
                err = err or exc
        if self.csv is not None:
            try:
                self.csv.close(ok and err is None)
            except Exception as exc:
                err = err or exc
        try:
            if ok and err is None:
                for f in self.formats:
                    final = self.out_dir / OUT_NAMES[f]
                    _remove(final)
                    os.replace(self.staging / OUT_NAMES[f], final)
        finally:
            _remove(self.staging)
        if ok and err is not None:
            raise err

    def __enter__(self) -> "LogWriter2D":
        return self

    def __exit__(self, exc_type, exc, tb):
        self._close(ok=exc_type is None)
        return False


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


# --------------------------------------------------------------------------------------- reading

Event = tuple  # ("scan", Scan) | ("fix", Fix) | ("imu", (t, gyro (3,), acc (3,)))


@dataclass
class Log2D:
    """A 2D-laser log opened for reading; scans and events are streamed, fixes and IMU read on call."""
    path: Path
    kind: str                           # "ros1", "ros2", "csv"
    laser_topic: str                    # the topic, or "laser.csv"
    n_scans: int
    gnss_topic: str | None = None       # None: no GNSS in the log
    imu_topic: str | None = None        # None: no IMU in the log
    frames: Frames = field(default_factory=Frames)   # the sensor mounts (/tf_static, /tf, frames.csv)
    frame_ids: dict = field(default_factory=dict)    # "scan"/"fix"/"imu" → the messages' frame_id
    _events: Callable[[tuple[str, ...]], Iterator[Event]] = field(default=None, repr=False)

    def scans(self) -> Iterator[Scan]:
        """The scans in log order, one at a time."""
        return (obj for _, obj in self._events(("scan",)))

    def fixes(self) -> list[Fix]:
        """All GNSS fixes in log order ([] without GNSS)."""
        return [obj for _, obj in self._events(("fix",))] if self.gnss_topic else []

    def imu(self) -> ImuSeries | None:
        """All IMU samples in log order (None without IMU or without samples)."""
        if not self.imu_topic:
            return None
        rows = [(t, *g, *a) for _, (t, g, a) in self._events(("imu",))]
        if not rows:
            return None
        arr = np.array(rows, dtype=np.float64)
        return ImuSeries(arr[:, 0], arr[:, 1:4], arr[:, 4:7])

    def events(self) -> Iterator[Event]:
        """Every message as ``(kind, payload)`` in record order (bags) or merged by ``t`` (CSV)."""
        kinds = ("scan",) + (("fix",) if self.gnss_topic else ()) + (("imu",) if self.imu_topic else ())
        return self._events(kinds)


def open_log2d(path: str | Path, laser_topic: str | None = None, gnss_topic: str | None = None,
               imu_topic: str | None = None) -> Log2D:
    """Open a ROS 1 ``.bag``, a ROS 2 bag folder or a CSV folder (``laser.csv`` [+ ``gnss.csv``,
    ``imu.csv``]). Bag topics are found by message type (the busiest of each) unless named;
    LaserScan is required, NavSatFix and Imu are optional."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_file() and path.name == "laser.csv":
        path = path.parent
    if path.is_file() and path.suffix.lower() == ".bag":
        return _open_bag(path, "ros1", laser_topic, gnss_topic, imu_topic)
    if path.is_dir() and (path / "metadata.yaml").exists():
        return _open_bag(path, "ros2", laser_topic, gnss_topic, imu_topic)
    if path.is_dir() and (path / "laser.csv").exists():
        return _open_csv(path)
    hint = ""
    if path.is_dir():
        inside = [OUT_NAMES[f] for f in FORMATS if (path / OUT_NAMES[f]).exists()]
        if inside:
            hint = f"; it holds {', '.join(inside)}: open one of them"
    elif path.suffix.lower() in (".db3", ".mcap"):
        hint = "; open the ROS 2 bag folder that holds it"
    raise InputError(path, "not a 2D-laser log: expected a ROS 1 .bag file, a ROS 2 bag folder "
                           f"(metadata.yaml) or a CSV folder (laser.csv){hint}")


# bags

def _open_bag(path: Path, kind: str, laser_topic, gnss_topic, imu_topic) -> Log2D:
    reader = _reader(path)
    try:
        lasers = _pick(reader, path, LASERSCAN, laser_topic, True)
        fixes = _pick(reader, path, NAVSATFIX, gnss_topic, False)
        imus = _pick(reader, path, IMU, imu_topic, False)
        n = sum(c.msgcount for c in lasers)
        listing = _topic_list(reader)
        frames = frames_from_reader(reader, path)
        frame_ids = first_frame_ids(reader, {"scan": lasers, "fix": fixes, "imu": imus})
    finally:
        reader.close()
    if n == 0:
        raise InputError(path, f"the LaserScan topic {lasers[0].topic} has no messages "
                               f"(topics: {listing})")

    def found(conns, named):  # an optional topic without messages counts only when named
        return conns[0].topic if conns and (named or sum(c.msgcount for c in conns)) else None

    topics = {"scan": lasers[0].topic, "fix": found(fixes, gnss_topic), "imu": found(imus, imu_topic)}
    return Log2D(path, kind, topics["scan"], n, topics["fix"], topics["imu"], frames,
                 {k: v for k, v in frame_ids.items() if topics[k]}, _events=lambda kinds: _bag_events(path, {topics[k]: k for k in kinds if topics[k]}))


def _scan_msg(m) -> Scan:
    inten = np.array(m.intensities, np.float32) if len(m.intensities) else None
    return Scan(_stamp(m.header), float(m.angle_min), float(m.angle_increment),
                np.array(m.ranges, np.float32), float(m.range_min), float(m.range_max),
                float(m.scan_time), float(m.time_increment), inten)


def _fix_msg(m) -> Fix:
    cov = np.array(m.position_covariance, np.float64).reshape(3, 3)
    if m.position_covariance_type == COV_UNKNOWN:
        cov = np.full((3, 3), np.nan)
    return Fix(_stamp(m.header), float(m.latitude), float(m.longitude), float(m.altitude),
               int(m.status.status), cov)


def _imu_msg(m):
    w, a = m.angular_velocity, m.linear_acceleration
    return _stamp(m.header), np.array([w.x, w.y, w.z]), np.array([a.x, a.y, a.z])


_DECODE = {"scan": _scan_msg, "fix": _fix_msg, "imu": _imu_msg}


def _bag_events(path: Path, kinds_by_topic: dict[str, str]) -> Iterator[Event]:
    reader = _reader(path)
    n = 0
    try:
        conns = [c for c in reader.connections if c.topic in kinds_by_topic]
        messages = reader.messages(connections=conns)
        while True:
            try:
                conn, _, raw = next(messages)
                kind = kinds_by_topic[conn.topic]
                obj = _DECODE[kind](reader.deserialize(raw, conn.msgtype))
            except StopIteration:
                return
            except Exception as exc:  # a damaged chunk / record deep inside the bag
                raise InputError(path, f"corrupt bag after {n} messages "
                                       f"({exc.__class__.__name__}: {exc})") from None
            n += 1
            yield kind, obj
    finally:
        reader.close()


# the CSV folder

_BLOCK = 256  # laser rows parsed per block (warnings are caught per block, not across yields)


def _header(path: Path, required: tuple[str, ...]) -> list[str]:
    with open(path, encoding="utf-8", newline="") as f:
        head = f.readline().strip().lstrip("\ufeff")
    cols = [c.strip() for c in head.split(",")] if head else []
    missing = [c for c in required if c not in cols]
    if missing:
        shown = ", ".join(cols[:8]) + (", …" if len(cols) > 8 else "")
        raise InputError(path, f"missing column(s) {', '.join(missing)} (header: {shown or 'empty'})")
    return cols


def _open_csv(folder: Path) -> Log2D:
    laser = folder / "laser.csv"
    cols = _header(laser, LASER_COLUMNS)
    k = next((i for i, c in enumerate(cols) if c.startswith("r_")), len(cols))
    if any(c not in (f"r_{i - k}",) for i, c in enumerate(cols[k:], k)):
        raise InputError(laser, f"range columns must be r_0 … r_{len(cols) - k - 1} after the others")
    meta = [cols.index(c) for c in LASER_COLUMNS]
    if max(meta) >= k:
        raise InputError(laser, "the columns " + ", ".join(LASER_COLUMNS) + " must come before r_0")
    with open(laser, "rb") as f:
        next(f, None)
        n = sum(1 for line in f if line.strip())
    if n == 0:
        raise InputError(laser, "no scans (only a header)")
    gnss, imu = folder / "gnss.csv", folder / "imu.csv"
    gcols = _header(gnss, GNSS_COLUMNS) if gnss.exists() else None
    icols = _header(imu, IMU_COLUMNS) if imu.exists() else None
    amax = cols.index("angle_max_deg") if "angle_max_deg" in cols[:k] else None  # optional check
    spec = (meta, amax, k, len(cols) - k)

    def events(kinds):
        its = []  # equal times: scan, then fix, then imu
        if "scan" in kinds:
            its.append(("scan", s.t, s) for s in _iter_laser(laser, spec))
        if "fix" in kinds and gcols:
            its.append(("fix", f.t, f) for f in _read_fixes(gnss, gcols))
        if "imu" in kinds and icols:
            its.append(("imu", row[0], (row[0], np.radians(row[1:4]), row[4:7]))
                       for row in _read_table(imu, icols, IMU_COLUMNS))
        merged = its[0] if len(its) == 1 else heapq.merge(*its, key=lambda e: e[1])
        return ((kind, obj) for kind, _, obj in merged)

    frames = _read_frames_csv(folder / "frames.csv") if (folder / "frames.csv").exists() else Frames()
    ids = {k: CSV_FRAME_IDS[k] for k, present in (("scan", True), ("fix", gcols), ("imu", icols)) if present}
    return Log2D(folder, "csv", "laser.csv", n, "gnss.csv" if gcols else None,
                 "imu.csv" if icols else None, frames, ids, _events=events)


def _read_frames_csv(path: Path) -> Frames:
    """frames.csv (module docstring) as a frame tree."""
    from scipy.spatial.transform import Rotation
    cols = _header(path, FRAMES_COLUMNS)
    frames = Frames()
    with open(path, encoding="utf-8", newline="") as f:
        f.readline()
        for lineno, line in enumerate(f, 2):
            if not line.strip():
                continue
            cells = [c.strip() for c in line.rstrip("\r\n").split(",")]
            if len(cells) != len(cols):
                raise InputError(path, f"line {lineno}: {len(cells)} cells, the header has {len(cols)}")
            row = dict(zip(cols, cells))
            try:
                v = [float(row[c]) for c in FRAMES_COLUMNS[2:]]
            except ValueError:
                raise _bad_cell(path, lineno, cols, cells) from None
            q = Rotation.from_euler("ZYX", v[5:2:-1], degrees=True).as_quat()
            frames.add(row["parent_frame"], row["child_frame"], transform(v[:3], q), "frames.csv")
    return frames


def _bad_cell(path: Path, lineno: int, names: list[str], cells: list[str]) -> InputError:
    for name, c in zip(names, cells):
        try:
            float(c) if c.strip() else None
        except ValueError:
            return InputError(path, f"line {lineno}: {name} = {c.strip()[:20]!r} is not a number")
    return InputError(path, f"line {lineno}: malformed row")


def _iter_laser(path: Path, spec) -> Iterator[Scan]:
    """laser.csv row by row: the meta cells by name, the ranges by numpy (empty cell → inf)."""
    meta, amax, k, n_max = spec
    names_r = [f"r_{i}" for i in range(n_max)]
    with open(path, encoding="utf-8", newline="") as f:
        f.readline()
        lineno = 1
        while True:
            lines = [f.readline() for _ in range(_BLOCK)]
            lines = [x for x in lines if x]
            if not lines:
                return
            block, error = [], None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                try:
                    for line in lines:
                        lineno += 1
                        if line.strip():
                            block.append(_laser_row(path, lineno, line.rstrip("\r\n"), meta, amax,
                                                    k, n_max, names_r))
                except InputError as exc:
                    error = exc
            yield from block  # the good rows before a bad one are not lost
            if error is not None:
                raise error


def _laser_row(path, lineno, line, meta, amax, k, n_max, names_r) -> Scan:
    parts = line.split(",", k)
    if len(parts) < k:
        raise InputError(path, f"line {lineno}: {len(parts)} cells, expected at least {k}")
    try:
        t, amin, ainc, rmin, rmax = (float(parts[i]) if parts[i].strip() else np.nan for i in meta)
    except ValueError:
        raise _bad_cell(path, lineno, list(LASER_COLUMNS), [parts[i] for i in meta]) from None
    if len(parts) == k:
        ranges = np.zeros(0, np.float32)
    else:
        rest = parts[k]
        n = rest.count(",") + 1
        if n > n_max:
            raise InputError(path, f"line {lineno}: {n} ranges, but the header has {n_max} "
                                   f"(r_0 … r_{n_max - 1})")
        text = ("," + rest + ",").replace(",,", ",inf,").replace(",,", ",inf,")[1:-1]
        try:
            ranges = np.fromstring(text, sep=",").astype(np.float32)
        except ValueError:  # numpy raises or (deprecated) stops early at a bad cell
            ranges = None
        if ranges is None or len(ranges) != n:
            raise _bad_cell(path, lineno, names_r, rest.split(","))
    if amax is not None and parts[amax].strip():  # angle_max_deg given: the beam count must fit
        try:
            want = int(round((float(parts[amax]) - amin) / ainc)) + 1 if ainc else 1
        except (ValueError, OverflowError):
            raise InputError(path, f"line {lineno}: angle_max_deg = {parts[amax][:20]!r} "
                                   "is not a number") from None
        if want != len(ranges):
            raise InputError(path, f"line {lineno}: {len(ranges)} ranges, but angle_min/max/increment "
                                   f"say {want}")
    return Scan(t, np.radians(amin), np.radians(ainc), ranges, rmin, rmax)


def _read_table(path: Path, cols: list[str], want: tuple[str, ...]) -> np.ndarray:
    """A small numeric CSV as an (n, len(want)) array, columns by name; empty cell → NaN."""
    with open(path, encoding="utf-8", newline="") as f:
        f.readline()
        rows = [(i, line.rstrip("\r\n")) for i, line in enumerate(f, 2) if line.strip()]
    filled = "\n".join(("," + line + ",").replace(",,", ",nan,").replace(",,", ",nan,")[1:-1]
                        for _, line in rows)
    idx = [cols.index(c) for c in want]
    if not rows:
        return np.zeros((0, len(want)))
    try:
        arr = np.loadtxt(io.StringIO(filled), delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError:
        for lineno, line in rows:
            cells = line.split(",")
            if len(cells) != len(cols):
                raise InputError(path, f"line {lineno}: {len(cells)} cells, "
                                       f"the header has {len(cols)}") from None
            bad = _bad_cell(path, lineno, cols, cells)
            if "not a number" in bad.problem:
                raise bad from None
        raise InputError(path, "malformed rows") from None
    if arr.shape[1] != len(cols):
        raise InputError(path, f"line 2: {arr.shape[1]} cells, the header has {len(cols)}")
    return arr[:, idx]


def _read_fixes(path: Path, cols: list[str]) -> list[Fix]:
    arr = _read_table(path, cols, GNSS_COLUMNS)
    return [Fix(float(r[0]), float(r[1]), float(r[2]), float(r[3]), int(r[4]) if r[4] == r[4] else -1,
                np.diag(r[5:8])) for r in arr]
