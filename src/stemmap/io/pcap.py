"""Velodyne VLP-16 PCAP captures: one sweep per revolution with per-point time (velodyne-decoder).

The file: libpcap (µs or ns stamps, either byte order) or pcapng; link layers Ethernet (with
VLAN tags), Linux cooked capture, raw IPv4 and BSD loopback; IPv4/UDP. Data packets are the
UDP payloads of 1206 bytes whose first block starts with the flag bytes ``FF EE``; the first
of a 16-beam sensor (product ID, byte 1205: ``0x22`` VLP-16 / Puck LITE or ``0x24`` Puck Hi-Res;
a capture of other sensors only is refused) fixes the stream (source address and port: another
sensor on the same network is skipped). Every other packet (position packets, other traffic) is
skipped.

Decoding (velodyne-decoder's StreamDecoder): a revolution ends where the azimuth passes the
one it started at; points x, y, z (the ROS driver's frame: x forward, y left, z up; each with
its laser's vertical offset, ±11.2 mm, as the driver places them), intensity (calibrated
reflectivity), time (from the sensor's firing timing), ring (0 = the lowest beam).
A trailing partial revolution (the capture stopped mid-turn: under half the span of the one
before) is dropped.

Clock: a sweep's stamp is the time of its first point. The device's clock (the packets' µs past
the hour, placed in the hour by the capture's clock) is used when it agrees with the capture's
clock within a second (a sensor synchronised by GPS/PPS or PTP); otherwise the sweeps are put on
the capture's clock by the offset of the first revolution (its last packet's capture time −
the device time of that packet's last firing: to within the network latency). A PCAP has no IMU.

Bad input — not a capture, an empty or truncated one, no VLP-16 data packets (another sensor,
wrong packet sizes) — raises :class:`~stemmap.errors.InputError` with one line that says which
and what was found, at ``open_pcap`` (the file's records are walked once, headers only).
"""
from __future__ import annotations

import struct
from collections import Counter
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError
from .rosbag import Log, Sweep

PACKET_BYTES = 1206
BLOCK_FLAG = b"\xff\xee"
#: product ID (packet byte 1205) → name; the 16-beam ones are read
PRODUCTS = {0x21: "HDL-32E", 0x22: "VLP-16", 0x24: "Puck Hi-Res", 0x28: "VLP-32C", 0x31: "Velarray",
            0xA1: "VLS-128"}
READ_PRODUCTS = {0x22: "VLP16", 0x24: "PuckHiRes"}
SYNC_TOLERANCE_S = 1.0  # device and capture clocks this close: the device's is the log's clock
SEQUENCE_S = 55.296e-6  # one firing sequence of the 16 lasers
DUAL_RETURN = 0x39      # return mode byte 1204: 12 sequences per packet instead of 24

#: libpcap magic → byte order (µs and ns stamps; dpkt reads both)
_PCAP_MAGIC = {b"\xd4\xc3\xb2\xa1": "<", b"\xa1\xb2\xc3\xd4": ">", b"\x4d\x3c\xb2\xa1": "<", b"\xa1\xb2\x3c\x4d": ">"}
_PCAPNG_MAGIC = b"\x0a\x0d\x0d\x0a"


# ------------------------------------------------------------------ the file

class _Capture:
    """The records of a libpcap or pcapng file: checked once (headers only), then iterated as
    (capture time s, link type, frame bytes)."""

    def __init__(self, path: Path):
        self.path = path
        try:
            with open(path, "rb") as f:
                head = f.read(24)
        except OSError as exc:
            raise InputError(path, f"cannot read the file ({exc.strerror or exc})") from None
        if head[:4] in _PCAP_MAGIC:
            self.kind = "pcap"
            if len(head) < 24:
                raise InputError(path, f"truncated PCAP: the file ends inside its 24-byte header ({len(head)} bytes)")
            self.order = _PCAP_MAGIC[head[:4]]
            self.n_records = self._walk_pcap()
        elif head[:4] == _PCAPNG_MAGIC:
            self.kind = "pcapng"
            self.n_records = self._walk_pcapng()
        else:
            raise InputError(path, "not a readable PCAP: no libpcap or pcapng header ("
                                   + (f"the file starts with {head[:8].hex(' ')})" if head else "the file is empty)"))
        if self.n_records == 0:
            raise InputError(path, "an empty capture: no packets")

    def _walk_pcap(self) -> int:
        size = self.path.stat().st_size
        n, pos = 0, 24
        with open(self.path, "rb") as f:
            f.seek(24)
            while pos < size:
                rec = f.read(16)
                if len(rec) < 16:
                    self._truncated(n, pos, size)
                caplen = struct.unpack(self.order + "I", rec[8:12])[0]
                pos += 16 + caplen
                if pos > size:
                    self._truncated(n, pos - 16 - caplen, size)
                f.seek(pos)
                n += 1
        return n

    def _walk_pcapng(self) -> int:
        size = self.path.stat().st_size
        n, pos, order = 0, 0, "<"
        with open(self.path, "rb") as f:
            while pos < size:
                f.seek(pos)
                head = f.read(12)
                if len(head) < 12:
                    self._truncated(n, pos, size)
                if head[:4] == _PCAPNG_MAGIC:  # a section: its byte order
                    order = "<" if head[8:12] == b"\x4d\x3c\x2b\x1a" else ">"
                btype, blen = struct.unpack(order + "II", head[:8])
                if blen < 12 or pos + blen > size:
                    self._truncated(n, pos, size)
                n += btype in (3, 6)  # simple / enhanced packet blocks
                pos += blen
        return n

    def _truncated(self, n: int, pos: int, size: int):
        raise InputError(self.path, f"truncated PCAP: the file ends inside packet record {n + 1} (at byte "
                                    f"{pos:,} of {size:,}; {n:,} complete packets before it): an interrupted "
                                    "capture or copy")

    def records(self) -> Iterator[tuple[float, int, bytes]]:
        """(capture time s, link type, frame) of every packet, read by dpkt (libpcap or pcapng)."""
        import dpkt

        with open(self.path, "rb") as f:
            try:
                reader = dpkt.pcapng.Reader(f) if self.kind == "pcapng" else dpkt.pcap.Reader(f)
                link = reader.datalink()
                for ts, buf in reader:
                    yield float(ts), link, bytes(buf)
            except (ValueError, dpkt.dpkt.UnpackError) as exc:
                raise InputError(self.path, f"not a readable {self.kind} capture ({exc})") from None


def udp_payload(frame: bytes, link: int) -> tuple[bytes, int, bytes] | None:
    """(source IPv4 address + port, destination port, payload) of a UDP datagram, or None."""
    if link == 1:  # Ethernet, VLAN tags
        off, etype = 14, frame[12:14]
        while etype in (b"\x81\x00", b"\x88\xa8") and len(frame) >= off + 4:
            etype, off = frame[off + 2:off + 4], off + 4
        if etype != b"\x08\x00":
            return None
    elif link == 113:  # Linux cooked capture
        if frame[14:16] != b"\x08\x00":
            return None
        off = 16
    elif link in (0, 108):  # BSD loopback: the address family first
        off = 4
    elif link in (12, 14, 101, 228):  # raw IP
        off = 0
    else:
        return None
    ip = frame[off:]
    if len(ip) < 28 or ip[0] >> 4 != 4 or ip[9] != 17:
        return None
    ihl = (ip[0] & 0x0F) * 4
    if len(ip) < ihl + 8 or struct.unpack(">H", ip[6:8])[0] & 0x3FFF:  # a fragment: not a whole datagram
        return None
    _, dport, ulen = struct.unpack(">HHH", ip[ihl:ihl + 6])
    return ip[12:16] + ip[ihl:ihl + 2], dport, ip[ihl + 8:ihl + ulen]


def is_data_packet(payload: bytes) -> bool:
    return len(payload) == PACKET_BYTES and payload[:2] == BLOCK_FLAG


# ------------------------------------------------------------------ the sensor

def _survey(cap: _Capture):
    """The stream, product ID and return mode of the first data packet of a 16-beam sensor, or an
    InputError saying what the capture holds instead."""
    sizes: Counter = Counter()
    n_udp = 0
    other = None  # the product ID of the first data packet of another sensor
    for _, link, frame in cap.records():
        udp = udp_payload(frame, link)
        if udp is None:
            continue
        n_udp += 1
        src, _, payload = udp
        if is_data_packet(payload):
            if payload[1205] in READ_PRODUCTS:
                return src, payload[1205], payload[1204]
            other = payload[1205] if other is None else other
        sizes[len(payload)] += 1
    if other is not None:
        raise InputError(cap.path, f"the data packets are from another sensor (product ID 0x{other:02X}: "
                                   f"{PRODUCTS.get(other, 'unknown')}), not a VLP-16 (0x22): stemmap reads "
                                   "VLP-16 captures")
    if n_udp == 0:
        raise InputError(cap.path, f"no UDP packets among the capture's {cap.n_records:,} packets (link type "
                                   f"{cap.link if cap.kind == 'pcap' else cap.kind}): not a Velodyne capture")
    common = ", ".join(f"{s} B ×{c:,}" for s, c in sizes.most_common(4))
    raise InputError(cap.path, f"no Velodyne data packets (UDP payloads of {PACKET_BYTES} bytes starting "
                               f"FF EE) among {n_udp:,} UDP packets (payloads: {common}): not a VLP-16 capture")


def _config(model: str):
    import velodyne_decoder as vd

    cfg = vd.Config()
    cfg.model = getattr(vd.Model, model)
    return cfg


def _iter_sweeps(cap: _Capture, stream: bytes, model: str, packet_s: float) -> Iterator[Sweep]:
    """Sweeps of the data packets of ``stream`` (source address + port); ``packet_s``: from a
    packet's first firing to its last."""
    import velodyne_decoder as vd

    fields = vd.PointField
    decoder = vd.StreamDecoder(_config(model))
    offset: float | None = None  # log clock − device clock
    last_span = None

    def sweep(result, partial: bool = False):
        nonlocal offset, last_span
        stamp, pts = result
        pts = np.asarray(pts)
        if len(pts) == 0:
            return None
        t = pts[:, fields.time].astype(np.float64)
        t0, span = float(t.min()), float(np.ptp(t))
        if partial and last_span is not None and span < 0.5 * last_span:
            return None
        last_span = span
        if offset is None:
            lag = stamp.host - stamp.device - packet_s
            offset = 0.0 if abs(lag) <= SYNC_TOLERANCE_S else lag
        return Sweep(float(stamp.device) + offset + t0, pts[:, :3].astype(np.float64), t - t0,
                     pts[:, fields.intensity].astype(np.float32), pts[:, fields.ring].astype(np.uint16))

    try:
        for host, link, frame in cap.records():
            udp = udp_payload(frame, link)
            if udp is None or udp[0] != stream or not is_data_packet(udp[2]):
                continue
            res = decoder.decode(host, udp[2])
            if res is not None and (sw := sweep(res)) is not None:
                yield sw
        res = decoder.finish()
        if res is not None and (sw := sweep(res, partial=True)) is not None:
            yield sw
    except (ValueError, RuntimeError) as exc:
        raise InputError(cap.path, f"not a decodable VLP-16 capture (velodyne-decoder: {exc})") from None


def open_pcap(path: str | Path) -> Log:
    """Open a Velodyne capture: the file is checked (see the module docstring) and its first
    sweep decoded; the sweeps are then read lazily (their number is not known before)."""
    path = Path(path)
    cap = _Capture(path)
    stream, product, mode = _survey(cap)
    model = READ_PRODUCTS[product]
    packet_s = (11 if mode == DUAL_RETURN else 23) * SEQUENCE_S
    if next(_iter_sweeps(cap, stream, model, packet_s), None) is None:
        raise InputError(path, "the VLP-16 data packets hold no points (every distance is 0)")
    return Log(path, "pcap", f"{PRODUCTS[product]} {_address(stream)}", None, None,
               _sweeps=lambda: _iter_sweeps(cap, stream, model, packet_s), _imu=None)


def _address(stream: bytes) -> str:
    return ".".join(str(b) for b in stream[:4]) + f":{struct.unpack('>H', stream[4:6])[0]}"


__all__ = ["open_pcap", "udp_payload", "is_data_packet", "PRODUCTS"]
