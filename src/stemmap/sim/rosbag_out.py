"""The raw log of the handheld scanner as ROS bags: the same messages into a ROS 2 bag (sqlite3,
CDR) and a ROS 1 bag (rosbags' writers).

- ``sensor_msgs/msg/PointCloud2`` on ``/velodyne_points`` (frame ``velodyne``): one message per
  sweep, laid out like the velodyne driver's PointXYZIRT (point_step 32: x 0, y 4, z 8,
  intensity 16 as FLOAT32, ring 20 as UINT16, time 24 as FLOAT32 = seconds after the stamp),
  returns only (``height`` 1, dense); or, for an Ouster, on ``/ouster/points`` (frame
  ``os_sensor``) as ouster-ros writes its original point type: organized (``height`` = beams =
  rings, ``width`` = columns, row by row; no return = all zero but ``t``), point_step 48: x 0,
  y 4, z 8 FLOAT32, intensity 16 FLOAT32 (signal, photons), t 20 UINT32 (ns after the stamp),
  reflectivity 24 UINT16, ring 26 UINT16, ambient 28 UINT16, range 32 UINT32 (mm),
- ``sensor_msgs/msg/Imu`` on ``/imu/data`` (frame ``imu``), orientation unknown
  (``orientation_covariance[0] = -1``),
- ``tf2_msgs/msg/TFMessage`` on ``/tf_static``: the mounts (the cloud frame → each mounted frame),
  once at the start.

Record (bag) times: a sweep is published when it is complete (stamp + sweep period), an IMU
sample at its stamp; messages are written in record-time order by the caller.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from ..io.rosbag import open_writer, time_msg
from ..io.tf import write_tf_static

#: the velodyne driver's PointXYZIRT record (bytes 12–15, 22–23, 28–31 padding)
POINT_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                        "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})
#: ouster-ros' original point record (bytes 12–15, 30–31, 36–47 padding)
OUSTER_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                         "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
                         "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})
#: PointField datatypes of the records' fields
_PF = {"<f4": "FLOAT32", "<u4": "UINT32", "<u2": "UINT16"}
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"


def pack_points(xyz: np.ndarray, intensity: np.ndarray, ring: np.ndarray, time: np.ndarray) -> np.ndarray:
    """Points as the PointCloud2 data bytes (uint8, little endian, padding zero)."""
    rec = np.zeros(len(xyz), POINT_DTYPE)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["intensity"], rec["ring"], rec["time"] = intensity, ring, time
    return rec.view(np.uint8).reshape(-1)


def pack_ouster(n_beams: int, n_columns: int, column: np.ndarray, ring: np.ndarray, xyz: np.ndarray,
                signal: np.ndarray, reflectivity: np.ndarray, range_m: np.ndarray, t_column_ns: np.ndarray,
                ambient: np.ndarray) -> np.ndarray:
    """An organized Ouster cloud's data bytes: the returns at (ring, column); every pixel has its
    row's ``ring``, its column's ``t`` (``t_column_ns``) and its own ``ambient`` (beams × columns)."""
    rec = np.zeros((n_beams, n_columns), OUSTER_DTYPE)
    rec["t"] = t_column_ns[None, :]
    rec["ring"] = np.arange(n_beams)[:, None]
    rec["ambient"] = ambient
    px = rec[ring, column]
    px["x"], px["y"], px["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    px["intensity"], px["reflectivity"] = signal, reflectivity
    px["range"] = np.round(range_m * 1000.0)
    rec[ring, column] = px
    return rec.view(np.uint8).reshape(-1)


class _Bag:
    """One bag (ROS 1 or ROS 2) with the two connections and a message factory; ``record``: the
    points' layout (:data:`POINT_DTYPE` or :data:`OUSTER_DTYPE`)."""

    def __init__(self, path: Path, ros2: bool, cloud_topic: str, imu_topic: str, record: np.dtype = POINT_DTYPE):
        self.ros2 = ros2
        self.writer, self.ts, self.serialize = open_writer(path, ros2)
        self.c_cloud = self.writer.add_connection(cloud_topic, POINTCLOUD2, typestore=self.ts)
        self.c_imu = self.writer.add_connection(imu_topic, IMU, typestore=self.ts)
        PF = self.ts.types["sensor_msgs/msg/PointField"]
        self.record = record
        self.fields = [PF(name=n, offset=record.fields[n][1], datatype=getattr(PF, _PF[record.fields[n][0].str]),
                          count=1) for n in record.names]
        self.seq = {"cloud": 0, "imu": 0}

    def header(self, stamp: float, frame: str, kind: str):
        H = self.ts.types["std_msgs/msg/Header"]
        if self.ros2:
            h = H(stamp=time_msg(self.ts, stamp), frame_id=frame)
        else:
            h = H(seq=self.seq[kind], stamp=time_msg(self.ts, stamp), frame_id=frame)
        self.seq[kind] += 1
        return h

    def cloud(self, t_record: float, stamp: float, data: np.ndarray, frame: str, height: int = 1) -> None:
        step = self.record.itemsize
        n = len(data) // step // height
        msg = self.ts.types[POINTCLOUD2](
            header=self.header(stamp, frame, "cloud"), height=height, width=n, fields=self.fields,
            is_bigendian=False, point_step=step, row_step=step * n, data=data, is_dense=height == 1)
        self.writer.write(self.c_cloud, int(round(t_record * 1e9)), self.serialize(msg, POINTCLOUD2))

    def imu(self, stamp: float, gyro: np.ndarray, acc: np.ndarray, gyro_var: float, acc_var: float,
            frame: str) -> None:
        T = self.ts.types
        V = T["geometry_msgs/msg/Vector3"]
        ocov = np.zeros(9)
        ocov[0] = -1.0
        msg = T[IMU](header=self.header(stamp, frame, "imu"),
                     orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                     orientation_covariance=ocov,
                     angular_velocity=V(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
                     angular_velocity_covariance=np.diag([gyro_var] * 3).ravel(),
                     linear_acceleration=V(x=float(acc[0]), y=float(acc[1]), z=float(acc[2])),
                     linear_acceleration_covariance=np.diag([acc_var] * 3).ravel())
        self.writer.write(self.c_imu, int(round(stamp * 1e9)), self.serialize(msg, IMU))

    def tf_static(self, edges, t: float) -> None:
        write_tf_static(self.writer, self.ts, self.serialize, edges, t, not self.ros2)

    def close(self) -> None:
        self.writer.close()


class LogWriter:
    """Write the same messages into ``ros2_dir`` (a ROS 2 bag folder) and ``ros1_path`` (a .bag);
    both are written into a staging folder beside them and moved into place on a clean close (an
    aborted run leaves no half-written bag under the final names). ``mounts``: frame → 4×4 pose in
    the cloud's frame, written to ``/tf_static`` at ``t_start``. ``record``: the points' layout
    (:data:`OUSTER_DTYPE`: write organized clouds with :meth:`cloud_data`)."""

    def __init__(self, ros2_dir: str | Path, ros1_path: str | Path, cloud_topic: str = "/velodyne_points",
                 imu_topic: str = "/imu/data", cloud_frame: str = "velodyne", imu_frame: str = "imu",
                 mounts: dict | None = None, t_start: float = 0.0, record: np.dtype = POINT_DTYPE):
        self.final = (Path(ros2_dir), Path(ros1_path))
        self.staging = self.final[0].parent / f".log.tmp{os.getpid()}"
        _remove(self.staging)
        self.staging.mkdir(parents=True)
        self.tmp = (self.staging / self.final[0].name, self.staging / self.final[1].name)
        self.frames = (cloud_frame, imu_frame)
        self.bags = [_Bag(self.tmp[0], True, cloud_topic, imu_topic, record),
                     _Bag(self.tmp[1], False, cloud_topic, imu_topic, record)]
        self.counts = {"cloud": 0, "imu": 0}
        if mounts:
            for b in self.bags:
                b.tf_static([(cloud_frame, name, M) for name, M in mounts.items()], t_start)

    def cloud(self, t_record: float, stamp: float, xyz, intensity, ring, time) -> None:
        self.cloud_data(t_record, stamp, pack_points(xyz, intensity, ring, time))

    def cloud_data(self, t_record: float, stamp: float, data: np.ndarray, height: int = 1) -> None:
        """A cloud already packed in the writer's record layout, ``height`` rows."""
        for b in self.bags:
            b.cloud(t_record, stamp, data, self.frames[0], height)
        self.counts["cloud"] += 1

    def imu(self, stamp: float, gyro, acc, gyro_var: float, acc_var: float) -> None:
        for b in self.bags:
            b.imu(stamp, gyro, acc, gyro_var, acc_var, self.frames[1])
        self.counts["imu"] += 1

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        for b in self.bags:
            try:
                b.close()
            except Exception:
                if exc_type is None:
                    raise
        if exc_type is None:
            for tmp, final in zip(self.tmp, self.final):
                _remove(final)
                os.replace(tmp, final)
        _remove(self.staging)
        return False


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p)
    elif p.exists():
        p.unlink()
