"""The raw log of the handheld scanner as ROS bags: the same messages into a ROS 2 bag (sqlite3,
CDR) and a ROS 1 bag (rosbags' writers).

- ``sensor_msgs/msg/PointCloud2`` on ``/velodyne_points`` (frame ``velodyne``): one message per
  sweep, laid out like the velodyne driver's PointXYZIRT (point_step 32: x 0, y 4, z 8,
  intensity 16 as FLOAT32, ring 20 as UINT16, time 24 as FLOAT32 = seconds after the stamp),
- ``sensor_msgs/msg/Imu`` on ``/imu/data`` (frame ``imu``), orientation unknown
  (``orientation_covariance[0] = -1``).

Record (bag) times: a sweep is published when it is complete (stamp + sweep period), an IMU
sample at its stamp; messages are written in record-time order by the caller.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from ..io.rosbag import open_writer, time_msg

#: the velodyne driver's PointXYZIRT record (bytes 12–15, 22–23, 28–31 padding)
POINT_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                        "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"


def pack_points(xyz: np.ndarray, intensity: np.ndarray, ring: np.ndarray, time: np.ndarray) -> np.ndarray:
    """Points as the PointCloud2 data bytes (uint8, little endian, padding zero)."""
    rec = np.zeros(len(xyz), POINT_DTYPE)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["intensity"], rec["ring"], rec["time"] = intensity, ring, time
    return rec.view(np.uint8).reshape(-1)


class _Bag:
    """One bag (ROS 1 or ROS 2) with the two connections and a message factory."""

    def __init__(self, path: Path, ros2: bool, cloud_topic: str, imu_topic: str):
        self.ros2 = ros2
        self.writer, self.ts, self.serialize = open_writer(path, ros2)
        self.c_cloud = self.writer.add_connection(cloud_topic, POINTCLOUD2, typestore=self.ts)
        self.c_imu = self.writer.add_connection(imu_topic, IMU, typestore=self.ts)
        PF = self.ts.types["sensor_msgs/msg/PointField"]
        self.fields = [PF(name=n, offset=o, datatype=d, count=1) for n, o, d in
                       (("x", 0, PF.FLOAT32), ("y", 4, PF.FLOAT32), ("z", 8, PF.FLOAT32),
                        ("intensity", 16, PF.FLOAT32), ("ring", 20, PF.UINT16), ("time", 24, PF.FLOAT32))]
        self.seq = {"cloud": 0, "imu": 0}

    def header(self, stamp: float, frame: str, kind: str):
        H = self.ts.types["std_msgs/msg/Header"]
        if self.ros2:
            h = H(stamp=time_msg(self.ts, stamp), frame_id=frame)
        else:
            h = H(seq=self.seq[kind], stamp=time_msg(self.ts, stamp), frame_id=frame)
        self.seq[kind] += 1
        return h

    def cloud(self, t_record: float, stamp: float, data: np.ndarray, frame: str) -> None:
        n = len(data) // POINT_DTYPE.itemsize
        msg = self.ts.types[POINTCLOUD2](
            header=self.header(stamp, frame, "cloud"), height=1, width=n, fields=self.fields,
            is_bigendian=False, point_step=POINT_DTYPE.itemsize, row_step=POINT_DTYPE.itemsize * n,
            data=data, is_dense=True)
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

    def close(self) -> None:
        self.writer.close()


class LogWriter:
    """Write the same messages into ``ros2_dir`` (a ROS 2 bag folder) and ``ros1_path`` (a .bag);
    both are written into a staging folder beside them and moved into place on a clean close (an
    aborted run leaves no half-written bag under the final names)."""

    def __init__(self, ros2_dir: str | Path, ros1_path: str | Path, cloud_topic: str = "/velodyne_points",
                 imu_topic: str = "/imu/data", cloud_frame: str = "velodyne", imu_frame: str = "imu"):
        self.final = (Path(ros2_dir), Path(ros1_path))
        self.staging = self.final[0].parent / f".log.tmp{os.getpid()}"
        _remove(self.staging)
        self.staging.mkdir(parents=True)
        self.tmp = (self.staging / self.final[0].name, self.staging / self.final[1].name)
        self.frames = (cloud_frame, imu_frame)
        self.bags = [_Bag(self.tmp[0], True, cloud_topic, imu_topic), _Bag(self.tmp[1], False, cloud_topic, imu_topic)]
        self.counts = {"cloud": 0, "imu": 0}

    def cloud(self, t_record: float, stamp: float, xyz, intensity, ring, time) -> None:
        data = pack_points(xyz, intensity, ring, time)
        for b in self.bags:
            b.cloud(t_record, stamp, data, self.frames[0])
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
