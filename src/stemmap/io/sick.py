"""A SICK LMS1xx / LMS5xx laser over TCP: CoLa A telegrams of continuous scan data (issue 5).

The protocol, after SICK's "Telegram Listing" (LMS1xx, LMS5xx, TiM…; CoLa A = ASCII):

1. a telegram is framed ``STX`` (0x02) … ``ETX`` (0x03); its fields are ASCII separated by a
   space; numbers are hex (``FFF92230``), or decimal when they carry a sign (``+1``, ``-5``);
   signed fields (the start angle, ``Int_32``) in hex are two's complement;
2. ``sEN LMDscandata 1`` subscribes to the scan data, the device answers ``sEA LMDscandata 1``
   and then sends one ``sSN LMDscandata …`` per scan (``sRN LMDscandata`` asks for one scan,
   answered by ``sRA LMDscandata …``); an error is ``sFA <code>``;
3. a scan data telegram holds: version, device number, serial number, device status (2),
   telegram counter, scan counter, time since start-up (µs, at the scan's first beam), time of
   transmission (µs), digital inputs (2), digital outputs (2), reserved, scan frequency
   (1/100 Hz), measurement frequency (100 Hz), the encoders (a count, then position and speed
   each), then the 16-bit channels (a count, then each: content ``DIST1``…, scale factor (an
   IEEE 754 float in hex), scale offset (float), start angle (1/10000°), angular step
   (1/10000°), number of data, the data); the rest (8-bit channels, position, name, comment,
   time, event info) is not needed here.

Conversions to :class:`~stemmap.io.log2d.Scan`:

- **range** (m) = (value · scale factor + offset) / 1000 for ``DIST1`` (mm at scale 1, the
  LMS5xx's long-range mode sends scale 2); a value 0 is no return → ``inf``;
- **angles**: SICK measures 90° straight ahead (the LMS1xx's 270° field runs −45° … 225°, the
  LMS5xx's 190° field −5° … 185°) and the data run counter-clockwise seen from above, so the
  laser frame's bearing (x ahead, y left, counter-clockwise) is the SICK angle − 90°;
- **time** ``Scan.t`` (the first beam, s, on the host clock ``time.time()`` that the GNSS also
  uses): ``stamp="device"`` (default) maps the device's µs counter to the host clock with an
  offset = host reception time − time of transmission, kept at its minimum (the least-delayed
  telegram) and allowed to grow by 100 ppm for clock drift; the 32-bit counter's wrap (71.6 min)
  is unwrapped and a reconnection starts a new offset (a host clock that is stepped forward,
  not slewed, is followed only at that rate). ``stamp="host"`` stamps each scan with
  its reception time (late by the transmission delay, with the network's jitter);
- ``scan_time`` = 1 / scan frequency; ``time_increment`` = scan_time · angular step / 360°.

Malformed telegrams are skipped with a warning and counted (``stats["malformed"]``).
"""
from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .live import TcpLink, parse_sensor_url
from .log2d import Scan

LOGGER = logging.getLogger("stemmap.io.sick")
STX, ETX = b"\x02", b"\x03"
MAX_TELEGRAM = 1 << 16  # bytes; a longer run without ETX is garbage
SUBSCRIBE = b"\x02sEN LMDscandata 1\x03"
UNSUBSCRIBE = b"\x02sEN LMDscandata 0\x03"
WRAP = 1 << 32  # the µs counters are Uint_32


class TelegramError(ValueError):
    """A CoLa A telegram that cannot be read."""


@dataclass
class ScanTelegram:
    """The fields of one ``sSN``/``sRA LMDscandata`` telegram that a scan needs."""
    version: int
    device: int
    serial: int
    status: int                 # 0 ok
    telegram_counter: int
    scan_counter: int
    time_startup_us: int        # device clock at the scan's first beam
    time_transmission_us: int   # device clock when the scan went to the output buffer
    scan_frequency_hz: float
    scale: float                # DIST1 scale factor
    offset: float               # DIST1 scale offset
    start_angle_deg: float      # SICK angle (90° straight ahead)
    angle_step_deg: float
    values: np.ndarray          # (n,) DIST1 raw values (mm at scale 1), 0 = no return


def frame(body: str) -> bytes:
    """Step 1: one CoLa A telegram ``STX body ETX``."""
    return STX + body.encode("ascii") + ETX


def _uint(tok: str) -> int:
    if tok[:1] in "+-":
        return int(tok, 10)
    return int(tok, 16)


def _sint32(tok: str) -> int:
    if tok[:1] in "+-":
        return int(tok, 10)
    v = int(tok, 16)
    return v - WRAP if v >= 1 << 31 else v


def _real(tok: str) -> float:
    return struct.unpack(">f", int(tok, 16).to_bytes(4, "big"))[0]


def _hex_real(x: float) -> str:
    return f"{int.from_bytes(struct.pack('>f', x), 'big'):X}"


def _hex_sint32(v: int) -> str:
    return f"{v % WRAP:X}"


def parse_scandata(body: str) -> ScanTelegram:
    """Step 3: the fields of a ``sSN``/``sRA LMDscandata`` telegram body (without STX/ETX).
    Raises :class:`TelegramError` when it is not one or is cut short."""
    tok = body.split()
    if len(tok) < 2 or tok[0] not in ("sSN", "sRA") or tok[1] != "LMDscandata":
        raise TelegramError(f"not a scan data telegram: {body[:40]!r}")
    try:
        f = tok[2:]
        n_enc = _uint(f[16])
        i = 17 + 2 * n_enc
        n16 = _uint(f[i])
        i += 1
        for _ in range(n16):
            content, n = f[i], _uint(f[i + 5])
            if content == "DIST1":
                values = np.array([int(v, 16) for v in f[i + 6:i + 6 + n]], dtype=np.uint32)
                if len(values) != n:
                    raise TelegramError(f"DIST1 cut short: {len(values)} of {n} values")
                if values.size and values.max() > 0xFFFF:
                    raise TelegramError("DIST1 value out of the 16-bit range")
                return ScanTelegram(
                    version=_uint(f[0]), device=_uint(f[1]), serial=_uint(f[2]),
                    status=_uint(f[3]) << 8 | _uint(f[4]),
                    telegram_counter=_uint(f[5]), scan_counter=_uint(f[6]),
                    time_startup_us=_uint(f[7]), time_transmission_us=_uint(f[8]),
                    scan_frequency_hz=_uint(f[14]) / 100.0,
                    scale=_real(f[i + 1]), offset=_real(f[i + 2]),
                    start_angle_deg=_sint32(f[i + 3]) / 1e4, angle_step_deg=_uint(f[i + 4]) / 1e4,
                    values=values)
            i += 6 + n
    except (IndexError, ValueError, OverflowError, struct.error) as e:
        if isinstance(e, TelegramError):
            raise
        raise TelegramError(f"malformed scan data telegram ({e})") from None
    raise TelegramError("no DIST1 channel in the scan data telegram")


def telegram_to_scan(tel: ScanTelegram, t: float, range_min: float = 0.0,
                     range_max: float | None = None) -> Scan:
    """The conversions of the module docstring: mm → m (0 → inf), SICK angle − 90° → bearing."""
    ranges = (tel.values * tel.scale + tel.offset).astype(np.float32) / np.float32(1000.0)
    ranges[tel.values == 0] = np.inf
    if range_max is None:
        range_max = (0xFFFF * tel.scale + tel.offset) / 1000.0
    scan_time = 1.0 / tel.scan_frequency_hz if tel.scan_frequency_hz > 0 else 0.0
    return Scan(t=t, angle_min=math.radians(tel.start_angle_deg - 90.0),
                angle_increment=math.radians(tel.angle_step_deg), ranges=ranges,
                range_min=range_min, range_max=float(range_max), scan_time=scan_time,
                time_increment=scan_time * tel.angle_step_deg / 360.0)


def format_scandata(scan: Scan, telegram_counter: int = 0, scan_counter: int = 0,
                    time_startup_us: int = 0, time_transmission_us: int = 0,
                    command: str = "sSN", serial: int = 0x89A27F) -> str:
    """The inverse (for the emulator): a ``sSN``/``sRA LMDscandata`` body of one scan, ranges
    rounded to mm (scale 1, or 2 when a range exceeds 65.535 m), no return → 0."""
    r = np.asarray(scan.ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0)
    scale = 2.0 if ok.any() and r[ok].max() > 65.535 else 1.0
    mm = np.zeros(len(r), dtype=np.int64)
    mm[ok] = np.clip(np.rint(r[ok] * 1000.0 / scale), 1, 0xFFFF)
    start = int(round((math.degrees(scan.angle_min) + 90.0) * 1e4))
    step = int(round(math.degrees(scan.angle_increment) * 1e4))
    freq = int(round(100.0 / scan.scan_time)) if scan.scan_time > 0 else 2500
    head = [command, "LMDscandata", "1", "1", f"{serial:X}", "0", "0",
            f"{telegram_counter % 0x10000:X}", f"{scan_counter % 0x10000:X}",
            f"{time_startup_us % WRAP:X}", f"{time_transmission_us % WRAP:X}",
            "0", "0", "0", "0", "0", f"{freq:X}", f"{int(round(freq / 100 * 360e4 / max(step, 1) / 100)):X}",
            "0", "1", "DIST1", _hex_real(scale), _hex_real(0.0), _hex_sint32(start), f"{step:X}",
            f"{len(mm):X}"]
    tail = ["0", "0", "0", "0", "0", "0"]  # 8-bit channels, position, name, comment, time, event
    return " ".join(head + [f"{v:X}" for v in mm] + tail)


class Framer:
    """Step 1: bytes in, telegram bodies out; bytes outside STX … ETX are dropped."""

    def __init__(self):
        self.buffer = bytearray()
        self.dropped = 0    # runs of garbage or over-long telegrams dropped

    def reset(self) -> None:
        self.buffer.clear()

    def feed(self, data: bytes) -> Iterator[str]:
        self.buffer += data
        while True:
            end = self.buffer.find(ETX)
            if end < 0:
                if len(self.buffer) > MAX_TELEGRAM:
                    self.dropped += 1
                    self.buffer.clear()
                return
            start = self.buffer.rfind(STX, 0, end)  # the last STX: a cut telegram before it is lost
            raw = bytes(self.buffer[start + 1:end]) if start >= 0 else None
            if start != 0:
                self.dropped += 1
            del self.buffer[:end + 1]
            if raw is not None:
                yield raw.decode("ascii", errors="replace")


class DeviceClock:
    """The device's µs counter on the host clock (the ``stamp="device"`` rule of the module
    docstring): offset = min(host reception − transmission), growing ≤ 100 ppm for drift."""

    DRIFT = 1e-4

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.offset = None      # host s − device s
        self.last_tx = None     # last raw counter
        self.tx_s = 0.0         # unwrapped transmission time, s
        self.last_host = None

    def stamp_all(self, tels: list[ScanTelegram], t_host: float) -> list[float]:
        """The host times of the telegrams received together at ``t_host`` (one read): the offset
        is updated with all of them before any is stamped, since the later ones were delayed
        less (stamped one by one, the first would take a larger offset and the scans' times
        could tie or run backwards)."""
        if not tels:
            return []
        tx = []
        for tel in tels:
            if self.last_tx is None:
                self.tx_s = tel.time_transmission_us * 1e-6
            else:
                self.tx_s += ((tel.time_transmission_us - self.last_tx) % WRAP) * 1e-6
            self.last_tx = tel.time_transmission_us
            tx.append(self.tx_s)
        measured = t_host - max(tx)
        if self.offset is None:
            self.offset = measured
        else:
            self.offset = min(self.offset + self.DRIFT * (t_host - self.last_host), measured)
        self.last_host = t_host
        return [t - ((tel.time_transmission_us - tel.time_startup_us) % WRAP) * 1e-6 + self.offset
                for t, tel in zip(tx, tels)]


class SickLaser:
    """A SICK LMS1xx/LMS5xx at ``url`` (``sick://HOST[:2111]``): ``scans()`` subscribes to the
    continuous scan data and yields :class:`Scan` s until ``close()``; a lost link is
    reconnected with backoff and subscribed again (see :class:`~stemmap.io.live.TcpLink`).

    ``stamp``: ``"device"`` or ``"host"`` (module docstring); ``range_min``/``range_max`` (m)
    for the scans (``None``: the largest range the telegram can hold); ``give_up_after``: s
    without a link before ``scans()`` ends (``None``: never). ``stats`` counts ``scans``,
    ``malformed`` (skipped telegrams), ``errors`` (``sFA`` answers) and ``reconnects``.
    """

    def __init__(self, url: str = "sick://192.168.0.1:2111", *, stamp: str = "device",
                 range_min: float = 0.0, range_max: float | None = None,
                 give_up_after: float | None = None, backoff: tuple[float, float] = (0.05, 2.0)):
        if stamp not in ("device", "host"):
            from ..errors import StemmapError
            raise StemmapError(f"SICK laser: stamp must be 'device' or 'host' (got {stamp!r})")
        self.url = url
        self.host, self.port = parse_sensor_url(url, "sick")
        self.stamp, self.range_min, self.range_max = stamp, range_min, range_max
        self.link = TcpLink(self.host, self.port, "SICK laser", on_connect=self._subscribe,
                            give_up_after=give_up_after, backoff=backoff)
        self.subscribed = False
        self.stats = {"scans": 0, "malformed": 0, "errors": 0, "reconnects": 0}

    def _subscribe(self, sock) -> None:
        """Step 2: ask for the continuous scan data."""
        self.subscribed = False
        sock.sendall(SUBSCRIBE)

    def _malformed(self, why: str) -> None:
        self.stats["malformed"] += 1
        LOGGER.warning("SICK laser %s: skipped a malformed telegram (%d so far): %s",
                       self.url, self.stats["malformed"], why)

    def scans(self) -> Iterator[Scan]:
        framer, clock = Framer(), DeviceClock()
        for data in self.link.chunks():
            if not data:  # a new connection: drop the half telegram, restart the clock offset
                framer.reset()
                clock.reset()
                self.stats["reconnects"] = self.link.reconnects
                continue
            t_host = time.time()
            dropped = framer.dropped
            tels = []  # the scans of this read, stamped together
            for body in framer.feed(data):
                kind = body[:3]
                if kind in ("sSN", "sRA") and body[4:15] == "LMDscandata":
                    try:
                        tels.append(parse_scandata(body))
                    except TelegramError as e:
                        self._malformed(str(e))
                elif body.startswith("sEA LMDscandata"):
                    self.subscribed = body.split()[-1:] == ["1"]
                elif kind == "sFA":
                    self.stats["errors"] += 1
                    LOGGER.warning("SICK laser %s: the device answered an error: %s", self.url, body)
                elif kind[:1] != "s":
                    self._malformed(f"unknown telegram {body[:40]!r}")
            if framer.dropped > dropped:
                self._malformed(f"{framer.dropped - dropped} run(s) of bytes outside STX … ETX")
            stamps = clock.stamp_all(tels, t_host) if self.stamp == "device" else [t_host] * len(tels)
            for tel, t in zip(tels, stamps):
                self.stats["scans"] += 1
                yield telegram_to_scan(tel, t, self.range_min, self.range_max)

    def close(self) -> None:
        """Unsubscribe (best effort), close the socket; ``scans()`` ends."""
        self.link.send(UNSUBSCRIBE)
        self.link.close()

    def __enter__(self) -> SickLaser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
