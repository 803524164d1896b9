"""The raw log of the handheld scanner as a Velodyne PCAP: what a laptop records from a VLP-16's
Ethernet port (libpcap, link type Ethernet), as the VLP-16 user manual lays out the packets.

- data packets: UDP 2368 → 2368 from 192.168.1.201 to 255.255.255.255, 1206 bytes: 12 data
  blocks of 100 bytes (flag bytes ``FF EE``, azimuth uint16 in 0.01°, 32 channel records
  = two firing sequences of the 16 lasers in id order (elevations −15, 1, −13, 3, …, −1, 15°),
  each distance uint16 in 2 mm units (0: no return) + calibrated reflectivity uint8), then the
  timestamp (uint32, µs past the hour, of the first firing of the packet) and the two factory
  bytes (return mode ``0x37`` strongest, product ID ``0x22`` VLP-16); a distance is measured
  from its laser's origin, ``VERTICAL_OFFSET_M`` above the sensor's (the manual's vertical
  correction, ±11.2 mm, which decoders add to z),
- position packets (optional): UDP 8308 → 8308, 512 bytes, once a second: the timestamp at byte
  198, the PPS status at 202 (2: locked), a ``$GPRMC`` sentence at 206 (UTC time and date;
  status V: the simulated stand has no geographic position).

Clocks: the sensor is synchronised to the simulator's clock (PPS), so the device time is the
log's clock modulo the hour (``device_offset_s``: a sensor without GPS, off by that much); the
capture (pcap record) time is the log's clock when the packet arrives: after its last firing
plus ``latency_s``.

The simulator's firings to firing sequences: the real VLP-16 fires a sequence every 55.296 µs
(0.199° at 10 Hz) and decoders interpolate the azimuth of every laser in a packet from that
timing. A simulated azimuth step of about ``k`` times that (e.g. 0.4° for tests) is written as
the real sensor would see it with ``k − 1`` of every ``k`` sequences returning nothing, so a
decoder's per-laser azimuths and times stay right (to < 0.001°, 6 µs). The sequences run on
without a break from sweep to sweep; a packet may hold the end of one sweep and the start of
the next, as in a real capture.
"""
from __future__ import annotations

import contextlib
import struct
import time as _time
from pathlib import Path

import numpy as np

from ..errors import StemmapError
from ..io.atomic import atomic_path
from .velodyne import LASER_OF_RING, VLP16

DATA_PORT = 2368
POSITION_PORT = 8308
PACKET_BYTES = 1206
POSITION_BYTES = 512
SEQUENCE_S = 55.296e-6     # one firing sequence of the 16 lasers (2.304 µs each + recharge)
SEQUENCES_PER_PACKET = 24  # 12 blocks × 2
RETURN_STRONGEST = 0x37
PRODUCT_VLP16 = 0x22
DISTANCE_UNIT_M = 0.002
#: the lasers' vertical offsets from the sensor's origin by laser id (the manual's "vertical
#: correction", m): a decoder adds them to z, so a distance is measured from the laser's origin
VERTICAL_OFFSET_M = np.array([11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7,
                              -11.2]) * 1e-3

CHANNEL_DTYPE = np.dtype([("distance", "<u2"), ("reflectivity", "u1")])
BLOCK_DTYPE = np.dtype([("flag", ">u2"), ("azimuth", "<u2"), ("channel", CHANNEL_DTYPE, (32,))])
DATA_DTYPE = np.dtype([("block", BLOCK_DTYPE, (12,)), ("timestamp", "<u4"), ("return_mode", "u1"),
                       ("product_id", "u1")])
assert BLOCK_DTYPE.itemsize == 100 and DATA_DTYPE.itemsize == PACKET_BYTES

_RECORD_HEAD = [("ts_sec", "<u4"), ("ts_usec", "<u4"), ("incl_len", "<u4"), ("orig_len", "<u4"),
                ("frame", "u1", (42,))]  # pcap record header, Ethernet + IPv4 + UDP headers
DATA_RECORD = np.dtype(_RECORD_HEAD + [("payload", DATA_DTYPE)])
POSITION_RECORD = np.dtype(_RECORD_HEAD + [("payload", "u1", (POSITION_BYTES,))])

SENSOR_MAC = bytes.fromhex("607688000001")  # Velodyne's OUI
SENSOR_IP = bytes([192, 168, 1, 201])
BROADCAST_IP = bytes([255, 255, 255, 255])


def pcap_header(snaplen: int = 65535) -> bytes:
    """The libpcap global header: µs timestamps, version 2.4, link type 1 (Ethernet)."""
    return struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, snaplen, 1)


def _ipv4_checksum(header: bytes) -> int:
    s = sum(struct.unpack(f">{len(header) // 2}H", header))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return ~s & 0xFFFF


def udp_frame_header(port: int, payload_len: int, src_ip: bytes = SENSOR_IP, dst_ip: bytes = BROADCAST_IP) -> bytes:
    """Ethernet (broadcast, IPv4), IPv4 (no options, DF, TTL 255, UDP) and UDP headers (source and
    destination ``port``, checksum 0 = none) of one datagram: 42 bytes."""
    eth = b"\xff" * 6 + SENSOR_MAC + struct.pack(">H", 0x0800)
    total = 20 + 8 + payload_len
    ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, total, 0, 0x4000, 255, 17, 0, src_ip, dst_ip)
    ip = ip[:10] + struct.pack(">H", _ipv4_checksum(ip)) + ip[12:]
    udp = struct.pack(">HHHH", port, port, 8 + payload_len, 0)
    return eth + ip + udp


def sequences_per_firing(sensor: VLP16) -> int:
    """Firing sequences of the real sensor per simulated firing (see the module docstring)."""
    real_step = 360.0 * sensor.rate_hz * SEQUENCE_S
    return max(1, int(round(sensor.azimuth_step_deg / real_step)))


def _gprmc(t: float) -> bytes:
    tm = _time.gmtime(t)
    body = (f"GPRMC,{tm.tm_hour:02d}{tm.tm_min:02d}{tm.tm_sec:02d}.00,V,,,,,,,"
            f"{tm.tm_mday:02d}{tm.tm_mon:02d}{tm.tm_year % 100:02d},,,N")
    cs = 0
    for ch in body.encode():
        cs ^= ch
    return f"${body}*{cs:02X}\r\n".encode()


class PcapWriter:
    """Stream a simulated VLP-16 log into a .pcap, sweep by sweep (in order, no gaps); written
    under a temporary name and renamed on a clean close (an aborted run leaves no half file).

    ``clock_start``: the log's clock at the first firing of sweep 0 (s); ``position``: also
    write the position packets; ``latency_s``: from a packet's last firing to its capture;
    ``device_offset_s``: the sensor's clock minus the log's (0: synchronised by PPS; else a
    sensor without GPS, whose packets' times are off by that much)."""

    def __init__(self, path: str | Path, sensor: VLP16, clock_start: float, position: bool = True,
                 latency_s: float = 2e-4, device_offset_s: float = 0.0):
        if getattr(sensor, "model", None) != "vlp16":
            raise StemmapError(f"pcap writes a Velodyne VLP-16 capture, not one of a {getattr(sensor, 'model', sensor)}")
        self.path = Path(path)
        self.sensor, self.clock_start, self.latency_s = sensor, float(clock_start), float(latency_s)
        self.device_offset_s = float(device_offset_s)
        self.k_seq = sequences_per_firing(sensor)
        self.seq_per_sweep = sensor.n_firings * self.k_seq
        self.dt_seq = sensor.period_s / self.seq_per_sweep
        self.start_az = (-sensor.start_azimuth_deg) % 360.0  # sensor azimuth: clockwise from x
        self.az_step = 360.0 / self.seq_per_sweep
        self.next_sweep = 0
        self.next_seq = 0          # global index of the first pending sequence
        self.pending = []          # (distance (m, 16) uint16, reflectivity (m, 16) uint8) per sweep
        self.n_pending = 0
        self.position = position
        self.next_position_s = 1.0 if position else np.inf  # log time of the next position packet
        self.counts = {"data": 0, "position": 0, "returns": 0}
        self._data_head = np.frombuffer(udp_frame_header(DATA_PORT, PACKET_BYTES), np.uint8)
        self._pos_head = np.frombuffer(udp_frame_header(POSITION_PORT, POSITION_BYTES), np.uint8)
        self._stack = contextlib.ExitStack()  # the project's atomic write: renamed on a clean close
        self.tmp = self._stack.enter_context(atomic_path(self.path))
        self.f = self._stack.enter_context(open(self.tmp, "wb"))
        self.f.write(pcap_header())

    # ------------------------------------------------------------ input
    def sweep(self, k: int, xyz: np.ndarray, intensity: np.ndarray, ring: np.ndarray, firing: np.ndarray) -> None:
        """Sweep ``k``'s returns (sensor frame, any order): each is the range along its beam of
        firing ``firing`` and laser ``ring`` (ring 0 = −15°); its reflectivity ``intensity``."""
        if k != self.next_sweep:
            raise StemmapError(f"pcap: sweep {k} written after sweep {self.next_sweep - 1} (sweeps must come in order)")
        self.next_sweep += 1
        dist = np.zeros((self.seq_per_sweep, 16), np.uint16)
        refl = np.zeros((self.seq_per_sweep, 16), np.uint8)
        laser = LASER_OF_RING[np.asarray(ring, np.intp)]
        p = np.array(xyz, np.float64)
        p[:, 2] -= VERTICAL_OFFSET_M[laser]  # from the laser's origin
        d = np.round(np.linalg.norm(p, axis=1) / DISTANCE_UNIT_M)
        ok = (d >= 1) & (d <= 0xFFFF)  # beyond 131 m: no return
        seq = np.asarray(firing, np.int64)[ok] * self.k_seq
        laser = laser[ok]
        dist[seq, laser] = d[ok].astype(np.uint16)
        refl[seq, laser] = np.clip(np.round(np.asarray(intensity, np.float64)[ok]), 0, 255).astype(np.uint8)
        self.counts["returns"] += int(ok.sum())
        self.pending.append((dist, refl))
        self.n_pending += self.seq_per_sweep
        self._flush(whole_only=True)

    # ------------------------------------------------------------ output
    def _flush(self, whole_only: bool) -> None:
        n_pk = self.n_pending // SEQUENCES_PER_PACKET if whole_only else -(-self.n_pending // SEQUENCES_PER_PACKET)
        if n_pk == 0:
            return
        dist = np.concatenate([p[0] for p in self.pending])
        refl = np.concatenate([p[1] for p in self.pending])
        n_seq = n_pk * SEQUENCES_PER_PACKET
        if n_seq > len(dist):  # the end of the log: pad the last packet with sequences without returns
            pad = n_seq - len(dist)
            dist = np.vstack([dist, np.zeros((pad, 16), np.uint16)])
            refl = np.vstack([refl, np.zeros((pad, 16), np.uint8)])
        rest = (dist[n_seq:], refl[n_seq:])
        g = self.next_seq + np.arange(n_seq)                      # global sequence index
        rec = np.zeros(n_pk, DATA_RECORD)
        p = rec["payload"]
        b = p["block"]
        b["flag"] = 0xFFEE
        az = (self.start_az + g[::2] * self.az_step) % 360.0     # the first sequence of each block
        b["azimuth"] = (np.round(az * 100).astype(np.int64) % 36000).reshape(n_pk, 12)
        ch = b["channel"].reshape(n_pk, 12, 2, 16)
        ch["distance"] = dist[:n_seq].reshape(n_pk, 12, 2, 16)
        ch["reflectivity"] = refl[:n_seq].reshape(n_pk, 12, 2, 16)
        t_first = g[::SEQUENCES_PER_PACKET] * self.dt_seq        # log time of each packet's first firing
        abs_first = self.clock_start + t_first
        dev = np.mod(abs_first + self.device_offset_s, 3600.0)
        p["timestamp"] = np.round(dev * 1e6).astype(np.int64) % 3_600_000_000
        p["return_mode"], p["product_id"] = RETURN_STRONGEST, PRODUCT_VLP16
        host = abs_first + (SEQUENCES_PER_PACKET - 1) * SEQUENCE_S + self.latency_s
        us = np.round(host * 1e6).astype(np.int64)
        rec["ts_sec"], rec["ts_usec"] = us // 1_000_000, us % 1_000_000
        rec["incl_len"] = rec["orig_len"] = 42 + PACKET_BYTES
        rec["frame"] = self._data_head
        # position packets in capture order between the data packets
        t_host = host - self.clock_start
        start = 0
        while self.next_position_s <= t_host[-1]:
            cut = int(np.searchsorted(t_host, self.next_position_s))
            self.f.write(rec[start:cut].tobytes())
            self._position(self.clock_start + self.next_position_s)
            start = cut
            self.next_position_s += 1.0
        self.f.write(rec[start:].tobytes())
        self.counts["data"] += n_pk
        self.next_seq += n_seq
        self.pending = [rest] if len(rest[0]) else []
        self.n_pending = len(rest[0])

    def _position(self, t: float) -> None:
        rec = np.zeros(1, POSITION_RECORD)
        pay = bytearray(POSITION_BYTES)
        pay[198:202] = struct.pack("<I", int(round(((t + self.device_offset_s) % 3600.0) * 1e6)) % 3_600_000_000)
        pay[202] = 2  # PPS locked
        nmea = _gprmc(t)[:72]
        pay[206:206 + len(nmea)] = nmea
        us = int(round(t * 1e6))
        rec["ts_sec"], rec["ts_usec"] = us // 1_000_000, us % 1_000_000
        rec["incl_len"] = rec["orig_len"] = 42 + POSITION_BYTES
        rec["frame"] = self._pos_head
        rec["payload"] = np.frombuffer(bytes(pay), np.uint8)
        self.f.write(rec.tobytes())
        self.counts["position"] += 1

    def close(self) -> None:
        self._flush(whole_only=False)
        self._stack.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._stack.__exit__(exc_type, exc, tb)  # the partial file is removed
        return False


__all__ = ["PcapWriter", "pcap_header", "udp_frame_header", "sequences_per_firing", "DATA_DTYPE",
           "DATA_PORT", "POSITION_PORT", "PACKET_BYTES", "PRODUCT_VLP16", "RETURN_STRONGEST"]
