"""The sensor mounts of a log: its frame tree from ``/tf_static`` and ``/tf`` (``tf2_msgs/TFMessage``).

tf2's conventions: a ``geometry_msgs/TransformStamped`` with ``header.frame_id`` = parent and
``child_frame_id`` = child is the child's pose in the parent (it maps points in the child's frame
into the parent's); every frame has one parent, so the frames form a tree. A leading ``/`` of a
ROS 1 frame id is dropped. Static transforms come first; a ``/tf`` edge that is not static counts
with its time-median sample (the mounts are what matters here, not the moving odometry frames).

:func:`read_frames` reads them from a ROS 1 ``.bag`` or a ROS 2 bag folder; :meth:`Frames.lookup`
composes the transforms along the tree (through the frames' lowest common ancestor).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError, StemmapError

TFMESSAGE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = {"/tf_static": "tf_static", "tf_static": "tf_static", "/tf": "tf", "tf": "tf"}
#: the message definition of tf2_msgs/TFMessage (ROS 1 Noetic's typestore has no tf2_msgs)
TFMESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms"


def transform(translation, quaternion_xyzw) -> np.ndarray:
    """The 4×4 of a translation (3,) and a rotation quaternion (x, y, z, w)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, float)).as_matrix()
    T[:3, 3] = np.asarray(translation, float)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4×4."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def rpy_deg(R: np.ndarray) -> list[float]:
    """Roll, pitch, yaw (degrees, R = Rz(yaw) Ry(pitch) Rx(roll), REP 103) of a rotation."""
    yaw, pitch, roll = Rotation.from_matrix(np.asarray(R)[:3, :3]).as_euler("ZYX", degrees=True)
    return [float(roll), float(pitch), float(yaw)]


def _frame(name: str) -> str:
    return str(name).lstrip("/")


@dataclass
class Frames:
    """A frame tree: for each child frame its parent, the parent ← child 4×4 and where it came from."""
    parent: dict[str, str] = field(default_factory=dict)
    T: dict[str, np.ndarray] = field(default_factory=dict)      # child → 4×4 (maps child into parent)
    origin: dict[str, str] = field(default_factory=dict)        # child → "/tf_static" or "/tf"

    @property
    def source(self) -> str:
        """Where the tree came from: "tf_static", "tf", "tf_static+tf" or "none"."""
        kinds = sorted(set(self.origin.values()), reverse=True)
        return "+".join(k.lstrip("/") for k in kinds) or "none"

    def add(self, parent: str, child: str, T: np.ndarray, origin: str) -> None:
        """An edge; a frame that already has a parent keeps it (static first, tf2's single parent)."""
        parent, child = _frame(parent), _frame(child)
        if child in self.parent or not child or parent == child:
            return
        self.parent[child], self.T[child], self.origin[child] = parent, np.asarray(T, float), origin

    def has(self, frame: str) -> bool:
        frame = _frame(frame)
        return frame in self.parent or frame in self.parent.values()

    def _chain(self, frame: str) -> list[str]:
        """The frame and its ancestors up to the root."""
        out, seen = [frame], {frame}
        while out[-1] in self.parent:
            p = self.parent[out[-1]]
            if p in seen:  # a cycle (a broken log): stop there
                break
            out.append(p)
            seen.add(p)
        return out

    def _path(self, target: str, source: str) -> tuple[list[str], list[str]]:
        target, source = _frame(target), _frame(source)
        for f in (target, source):
            if not self.has(f):
                known = ", ".join(sorted(set(self.parent) | set(self.parent.values()))) or "none"
                raise StemmapError(f"no frame {f!r} in the log's transforms (frames: {known})")
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise StemmapError(f"frames {source!r} and {target!r} are not connected in the log's transforms "
                               f"(roots {up_s[-1]!r} and {up_t[-1]!r})")
        return up_s[:up_s.index(common)], up_t[:up_t.index(common)]

    def lookup(self, target: str, source: str) -> np.ndarray:
        """The 4×4 that maps points in ``source`` into ``target`` (tf2's lookupTransform(target,
        source)): up from the source to the common ancestor, down to the target."""
        if _frame(target) == _frame(source):
            return np.eye(4)
        up_s, up_t = self._path(target, source)
        A = np.eye(4)  # common ← source
        for f in up_s:
            A = self.T[f] @ A
        B = np.eye(4)  # common ← target
        for f in up_t:
            B = self.T[f] @ B
        return invert(B) @ A

    def origin_of(self, target: str, source: str) -> str:
        """Where a lookup's transforms came from: "/tf_static" (all static), "/tf" (any from /tf)
        or "frames.csv" (the CSV folder's)."""
        if _frame(target) == _frame(source):
            return "/tf_static"
        up_s, up_t = self._path(target, source)
        kinds = {self.origin[f] for f in up_s + up_t}
        return "/tf" if "/tf" in kinds else min(kinds)

    def connected(self, target: str, source: str) -> bool:
        try:
            self._path(target, source)
        except StemmapError:
            return False
        return True

    def mount(self, target: str | None, source: str | None) -> tuple[np.ndarray | None, str]:
        """``lookup(target, source)`` and its origin, or (None, "none") when the log does not say
        (a frame id missing or not in the tree)."""
        if not target or not source or not self.connected(target, source):
            return None, "none"
        return self.lookup(target, source), self.origin_of(target, source)

    def rotation(self, target: str | None, source: str | None) -> tuple[np.ndarray, str]:
        """R target ← source (3×3) of ``mount`` and its origin; the identity and "none" when the
        log does not say (the sensor taken as aligned)."""
        M, src = self.mount(target, source)
        return (np.eye(3), "none") if M is None else (M[:3, :3].copy(), src)


def frames_from_reader(reader, path: Path) -> Frames:
    """The frame tree of an open rosbags ``AnyReader``: /tf_static, then /tf's median samples."""
    frames = Frames()
    conns = [c for c in reader.connections if c.msgtype == TFMESSAGE and c.topic in TF_TOPICS]
    if not conns:
        return frames
    dynamic: dict[tuple[str, str], list] = {}
    try:
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            static = TF_TOPICS[conn.topic] == "tf_static"
            for ts in msg.transforms:
                tr, q = ts.transform.translation, ts.transform.rotation
                T = transform((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w))
                if static:
                    frames.add(ts.header.frame_id, ts.child_frame_id, T, "/tf_static")
                else:
                    t = ts.header.stamp.sec + 1e-9 * ts.header.stamp.nanosec
                    dynamic.setdefault((_frame(ts.header.frame_id), _frame(ts.child_frame_id)), []).append((t, T))
    except Exception as exc:  # a damaged chunk, a zero quaternion
        raise InputError(path, f"unreadable /tf or /tf_static ({exc.__class__.__name__}: {exc})") from None
    for (parent, child), samples in dynamic.items():
        samples.sort(key=lambda s: s[0])
        frames.add(parent, child, samples[len(samples) // 2][1], "/tf")
    return frames


def read_frames(path: str | Path) -> Frames:
    """The frame tree of a ROS 1 ``.bag`` or a ROS 2 bag folder (empty when it has no transforms)."""
    from .rosbag import _reader
    path = Path(path)
    reader = _reader(path)
    try:
        return frames_from_reader(reader, path)
    finally:
        reader.close()


def first_frame_ids(reader, conns_by_kind: dict) -> dict[str, str]:
    """The ``header.frame_id`` of the first message of each kind's connections (empty → skipped)."""
    out = {}
    for kind, conns in conns_by_kind.items():
        if not conns:
            continue
        try:
            for conn, _, raw in reader.messages(connections=conns):
                fid = _frame(reader.deserialize(raw, conn.msgtype).header.frame_id)
                if fid:
                    out[kind] = fid
                break
        except Exception:  # a damaged first message: the events say so when they are read
            pass
    return out


def tf_message(ts, edges: list[tuple[str, str, np.ndarray]], stamp: float, ros1: bool):
    """A tf2_msgs/TFMessage of (parent, child, parent ← child 4×4) edges in typestore ``ts``."""
    from .rosbag import time_msg
    T = ts.types
    H, V, Q = T["std_msgs/msg/Header"], T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    out = []
    for k, (parent, child, M) in enumerate(edges):
        q = Rotation.from_matrix(np.asarray(M)[:3, :3]).as_quat()
        kw = {"seq": k} if ros1 else {}
        out.append(T["geometry_msgs/msg/TransformStamped"](
            header=H(stamp=time_msg(ts, stamp), frame_id=parent, **kw), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=V(x=float(M[0, 3]), y=float(M[1, 3]), z=float(M[2, 3])),
                rotation=Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))))
    return T[TFMESSAGE](transforms=out)


def register_tf(ts) -> None:
    """Make ``tf2_msgs/msg/TFMessage`` known to a typestore (ROS 1 Noetic's lacks it)."""
    if TFMESSAGE not in ts.types:
        from rosbags.typesys import get_types_from_msg
        ts.register(get_types_from_msg(TFMESSAGE_MSG, TFMESSAGE))


def write_tf_static(writer, ts, serialize, edges, stamp: float, ros1: bool, ns: int | None = None) -> None:
    """One /tf_static message (all ``edges``) stamped ``stamp`` into an open rosbags writer,
    recorded at ``ns`` (default the stamp)."""
    register_tf(ts)
    conn = writer.add_connection("/tf_static", TFMESSAGE, typestore=ts)
    ns = int(round(stamp * 1e9)) if ns is None else int(ns)
    writer.write(conn, ns, serialize(tf_message(ts, edges, stamp, ros1), TFMESSAGE))


def pose(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A 4×4 from a translation and roll, pitch, yaw in degrees (R = Rz Ry Rx)."""
    T = np.eye(4)
    r, p, y = rpy
    T[:3, :3] = Rotation.from_euler("ZYX", [y, p, r], degrees=True).as_matrix()
    T[:3, 3] = np.asarray(xyz, float)
    return T
