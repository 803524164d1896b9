"""Raw mobile-scanner logs: ROS 1 ``.bag`` files and ROS 2 bag folders (rosbags), sweeps read lazily.

Topics are found by message TYPE (``sensor_msgs/msg/PointCloud2``, ``sensor_msgs/msg/Imu``), a name
given by the user overrides. A PointCloud2 is decoded from its own ``fields`` (names, offsets,
datatypes, endianness): x, y, z are required; a per-point time (``time``, ``t``, ``timestamp``, ...,
relative or absolute, s/ms/µs/ns: detected on the first sweep), ``intensity`` and ``ring`` are optional.
Sweeps are yielded one at a time, so a long walk is never held by the reader. The sensor mounts
come from the bag's ``/tf_static`` and ``/tf`` (:mod:`.tf`), the sensors' frames from the first
messages' ``header.frame_id``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..errors import InputError

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
IMU_TYPE = "sensor_msgs/msg/Imu"
#: names of the per-point time field in the drivers' layouts (velodyne, ouster, hesai/robosense, livox)
TIME_FIELDS = ("time", "t", "timestamp", "time_stamp", "offset_time")
#: sensor_msgs/PointField datatypes → numpy
_DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass
class Sweep:
    """One full revolution: points in the SENSOR frame at their own time (not de-skewed)."""
    stamp: float                          # s, the header stamp (the clock of the log)
    xyz: np.ndarray                       # (N, 3) float64
    time: np.ndarray | None = None        # (N,) float64 s after ``stamp`` (None: no per-point time)
    intensity: np.ndarray | None = None   # (N,) float32
    ring: np.ndarray | None = None        # (N,) uint16

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass
class ImuSamples:
    """Gyro and accelerometer samples (sensor frame, SI units), sorted by time."""
    t: np.ndarray      # (M,) s
    gyro: np.ndarray   # (M, 3) rad/s
    acc: np.ndarray    # (M, 3) m/s², gravity included (+g up at rest)

    def __len__(self) -> int:
        return len(self.t)

    def covers(self, t0: float, t1: float, slack: float = 0.5) -> bool:
        """Whether the samples span [t0, t1] (within ``slack`` s): the same clock as the clouds."""
        return len(self.t) > 1 and self.t[0] <= t0 + slack and self.t[-1] >= t1 - slack


@dataclass
class Log:
    """A raw log opened for reading: its sweeps (lazy) and its IMU (small, read at once)."""
    path: Path
    kind: str                        # "ros1", "ros2", "pcap"
    cloud_topic: str
    n_sweeps: int | None             # None: not known before reading (PCAP)
    imu_topic: str | None = None
    frames: "Frames" = field(default_factory=lambda: _no_frames())  # the sensor mounts (/tf_static, /tf)
    frame_ids: dict = field(default_factory=dict)  # "cloud"/"imu" → the messages' frame_id
    _sweeps: Callable[[], Iterator[Sweep]] | None = field(default=None, repr=False)
    _imu: Callable[[], ImuSamples | None] | None = field(default=None, repr=False)

    def sweeps(self) -> Iterator[Sweep]:
        return self._sweeps()

    def imu(self) -> ImuSamples | None:
        return self._imu() if self._imu is not None else None


def _no_frames():
    from .tf import Frames
    return Frames()


def is_bag(path: Path) -> bool:
    path = Path(path)
    return path.suffix.lower() == ".bag" or (path.is_dir() and (path / "metadata.yaml").exists())


def open_log(path: str | Path, topic: str | None = None, imu_topic: str | None = None) -> Log:
    """A ROS 1 bag, a ROS 2 bag folder or a Velodyne PCAP, by its name."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.suffix.lower() in (".pcap", ".pcapng"):
        from .pcap import open_pcap
        return open_pcap(path)
    return open_bag(path, topic, imu_topic)


def _reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own kinds for a corrupt/unknown file
        raise InputError(path, f"not a readable ROS bag ({exc.__class__.__name__}: {exc})") from None
    return reader


def _pick(reader, path: Path, msgtype: str, topic: str | None, required: bool):
    conns = [c for c in reader.connections if c.msgtype == msgtype]
    if topic is not None:
        named = [c for c in reader.connections if c.topic == topic]
        if not named:
            raise InputError(path, f"no topic {topic!r} (topics: {_topic_list(reader)})")
        if named[0].msgtype != msgtype:
            raise InputError(path, f"topic {topic!r} is {named[0].msgtype}, not {msgtype}")
        return named
    if not conns:
        if required:
            raise InputError(path, f"no {msgtype} topic (topics: {_topic_list(reader)})")
        return []
    # the busiest topic of that type (several lidars: the user names one with a topic override)
    counts: dict[str, int] = {}
    for c in conns:
        counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
    best = max(counts, key=counts.get)
    return [c for c in conns if c.topic == best]


def time_msg(ts, t: float):
    """A builtin_interfaces/Time of ``t`` seconds (typestore ``ts``), nanoseconds rounded."""
    sec = int(np.floor(t))
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def open_writer(path: Path, ros2: bool):
    """A rosbags writer for a ROS 2 bag folder (sqlite3, CDR) or a ROS 1 bag, opened, with its
    typestore and serializer: (writer, typestore, serialize)."""
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    if ros2:
        from rosbags.rosbag2 import Writer
        writer, serialize = Writer(path, version=8), ts.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer
        writer, serialize = Writer(path), ts.serialize_ros1
    writer.open()
    return writer, ts, serialize


def _topic_list(reader) -> str:
    items = sorted({(c.topic, c.msgtype) for c in reader.connections})
    return ", ".join(f"{t} [{m}]" for t, m in items) or "none"


def open_bag(path: Path, topic: str | None = None, imu_topic: str | None = None) -> Log:
    """Open a bag: the point-cloud topic (required) and the IMU topic (optional), by type."""
    path = Path(path)
    reader = _reader(path)
    try:
        clouds = _pick(reader, path, CLOUD_TYPE, topic, True)
        imus = _pick(reader, path, IMU_TYPE, imu_topic, imu_topic is not None)
        n = sum(c.msgcount for c in clouds)
        kind = "ros1" if path.suffix.lower() == ".bag" else "ros2"
        from .tf import first_frame_ids, frames_from_reader
        frames = frames_from_reader(reader, path)
        frame_ids = first_frame_ids(reader, {"cloud": clouds, "imu": imus})
    finally:
        reader.close()
    if n == 0:
        raise InputError(path, f"the point-cloud topic {clouds[0].topic} has no messages")
    cloud_topic = clouds[0].topic
    imu_name = imus[0].topic if imus else None
    return Log(path, kind, cloud_topic, n, imu_name, frames, frame_ids,
               _sweeps=lambda: _iter_sweeps(path, cloud_topic),
               _imu=(lambda: _read_imu(path, imu_name)) if imu_name else None)


def _stamp(header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def _iter_sweeps(path: Path, topic: str) -> Iterator[Sweep]:
    reader = _reader(path)
    decoder = CloudDecoder(path)
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            yield decoder.decode(msg)
    finally:
        reader.close()


def _read_imu(path: Path, topic: str) -> ImuSamples | None:
    reader = _reader(path)
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        rows = []
        for conn, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            w, a = m.angular_velocity, m.linear_acceleration
            rows.append((_stamp(m.header), w.x, w.y, w.z, a.x, a.y, a.z))
    finally:
        reader.close()
    if len(rows) < 2:
        return None
    arr = np.array(rows, dtype=np.float64)
    arr = arr[np.argsort(arr[:, 0], kind="stable")]
    return ImuSamples(arr[:, 0], arr[:, 1:4], arr[:, 4:7])


class CloudDecoder:
    """PointCloud2 → Sweep by the message's own field layout; the time unit is fixed on the first
    sweep with a usable time field."""

    def __init__(self, source: Path):
        self.source = source
        self.time_scale: float | None = None   # seconds per unit of the time field
        self.time_absolute: bool | None = None

    def dtype(self, msg) -> np.dtype:
        names, formats, offsets = [], [], []
        order = ">" if msg.is_bigendian else "<"
        for f in msg.fields:
            if f.datatype not in _DATATYPES:
                raise InputError(self.source, f"point field {f.name!r} has unknown datatype {f.datatype}")
            if f.name in names or not f.name:
                continue
            fmt = order + _DATATYPES[f.datatype]
            names.append(f.name)
            formats.append(fmt if f.count <= 1 else (fmt, (f.count,)))
            offsets.append(f.offset)
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": int(msg.point_step)})

    def decode(self, msg) -> Sweep:
        stamp = _stamp(msg.header)
        dt = self.dtype(msg)
        missing = [k for k in "xyz" if k not in dt.names]
        if missing:
            raise InputError(self.source, f"point clouds have no {'/'.join(missing)} field "
                                          f"(fields: {', '.join(dt.names)})")
        data = np.asarray(msg.data, dtype=np.uint8)
        h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
        if h * w == 0:
            return Sweep(stamp, np.zeros((0, 3)))
        if row != w * step:  # padded rows
            data = data[:h * row].reshape(h, row)[:, :w * step]
        pts = np.frombuffer(np.ascontiguousarray(data[:h * w * step]).data, dtype=dt)
        xyz = np.empty((len(pts), 3))
        for k, name in enumerate("xyz"):
            xyz[:, k] = pts[name]
        ok = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)  # NaN / zero = no return
        keep = None if ok.all() else ok
        sel = (lambda a: a) if keep is None else (lambda a: a[keep])
        time = self._time(pts, stamp)
        intensity = next((pts[n] for n in ("intensity", "reflectivity", "i") if n in dt.names), None)
        ring = next((pts[n] for n in ("ring", "channel", "line") if n in dt.names), None)
        return Sweep(stamp, sel(xyz),
                     None if time is None else sel(time),
                     None if intensity is None else sel(np.asarray(intensity, np.float32)),
                     None if ring is None else sel(np.asarray(ring, np.uint16)))

    def _time(self, pts, stamp: float) -> np.ndarray | None:
        name = next((n for n in TIME_FIELDS if n in pts.dtype.names), None)
        if name is None:
            return None
        v = np.array(pts[name], dtype=np.float64)  # a copy: the buffer is read-only
        if self.time_scale is None:
            span = float(np.ptp(v)) if len(v) else 0.0
            if span == 0.0:
                return None  # a constant time field carries no motion information
            mid = float(np.median(np.abs(v)))
            self.time_absolute = mid > 1e8  # an epoch (s, µs or ns): relative times are small
            if self.time_absolute:
                self.time_scale = 1.0 if mid < 1e11 else (1e-6 if mid < 1e17 else 1e-9)
            else:  # relative: the power of 1000 that puts a sweep's span below a second
                self.time_scale = 1.0
                while span * self.time_scale > 1.0 and self.time_scale > 1e-9:
                    self.time_scale *= 1e-3
        v *= self.time_scale
        if self.time_absolute:
            v -= stamp
        return v
