"""A GNSS receiver's NMEA 0183 sentences over TCP (``nmea://HOST:PORT``, issue 5).

The protocol (NMEA 0183; stdlib parsing, no dependency):

1. a sentence is one line ``$TTSSS,f1,f2,…*HH`` (``TT`` the talker, GP/GN/GL/GA/…, ``SSS`` the
   type) ending in CR LF; ``HH`` is the XOR of the characters between ``$`` and ``*`` in hex.
   A line with a wrong or missing checksum, or a known sentence whose fields cannot be read, is
   skipped with a warning and counted (``stats["malformed"]``); unknown types are ignored;
2. **GGA** (time, position, quality, satellites, HDOP, altitude above the geoid, geoid
   separation): the position, the altitude above the WGS84 ellipsoid (= altitude + separation,
   as ``NavSatFix`` wants it) and the status from the quality: 0 → −1 (no fix), 1 → 0 (fix),
   2 → 1 (SBAS/DGPS), 4/5 (RTK fixed/float) → 2, 6 (dead reckoning) → −1, 3/7/8 → 0;
3. **RMC** (time, A/V, position, date): the date (for ``stamp="utc"``), and the position
   when an epoch has no GGA;
4. **GST** (time, RMS, error ellipse σ major, σ minor, orientation of the major axis from true
   north, σ lat, σ lon, σ alt, m) → ``cov_enu``: the horizontal 2×2 from the ellipse when it is
   given (else diag(σ lon², σ lat²)), σ alt² up. **Without GST** the covariance is from the
   HDOP and a user equivalent range error ``uere`` (3 m by default), as ROS's nmea_navsat_driver
   does: σ east = σ north = HDOP · UERE, σ up = 2 · HDOP · UERE;
5. **epochs**: the sentences with the same UTC time field make one :class:`Fix`, emitted as
   soon as the types seen in the previous epoch have all come (or when the next epoch starts,
   or the link drops). ``Fix.t`` is the host clock ``time.time()`` when the epoch's first
   sentence arrived (the clock the laser also uses; ``stamp="host"``, default), or the
   receiver's UTC time (RMC date + time of day, ``stamp="utc"``).
"""
from __future__ import annotations

import datetime as _dt
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .live import TcpLink, parse_sensor_url
from .log2d import Fix

LOGGER = logging.getLogger("stemmap.io.nmea")
UERE_M = 3.0
MAX_LINE = 1024  # bytes; NMEA allows 82, receivers' proprietary sentences a bit more
STATUS_FROM_QUALITY = {0: -1, 1: 0, 2: 1, 3: 0, 4: 2, 5: 2, 6: -1, 7: 0, 8: 0}
QUALITY_FROM_STATUS = {-1: 0, 0: 1, 1: 2, 2: 4}


class SentenceError(ValueError):
    """An NMEA sentence that cannot be read."""


def checksum(payload: str) -> str:
    """Step 1: the XOR of the characters between ``$`` and ``*``, two hex digits."""
    c = 0
    for ch in payload.encode("ascii", errors="replace"):
        c ^= ch
    return f"{c:02X}"


def sentence(payload: str) -> bytes:
    """``$payload*HH\\r\\n``."""
    return f"${payload}*{checksum(payload)}\r\n".encode("ascii")


def split_sentence(line: str) -> tuple[str, list[str]]:
    """Step 1: a line → (type, fields) after the checksum check; raises SentenceError."""
    line = line.strip()
    if not line.startswith("$"):
        raise SentenceError(f"no '$': {line[:40]!r}")
    star = line.rfind("*")
    if star < 0 or len(line) - star != 3:
        raise SentenceError(f"no checksum: {line[:40]!r}")
    payload, given = line[1:star], line[star + 1:].upper()
    if checksum(payload) != given:
        raise SentenceError(f"checksum {given} ≠ {checksum(payload)}: {line[:40]!r}")
    fields = payload.split(",")
    if len(fields[0]) < 5:
        raise SentenceError(f"bad address {fields[0]!r}")
    return fields[0][-3:], fields[1:]


def _latlon(value: str, hemi: str, deg_digits: int) -> float:
    if not value:
        return math.nan
    deg = int(value[:deg_digits]) + float(value[deg_digits:]) / 60.0
    if hemi not in ("N", "S", "E", "W"):
        raise SentenceError(f"hemisphere {hemi!r}")
    return -deg if hemi in ("S", "W") else deg


def _float(value: str) -> float:
    return float(value) if value else math.nan


def _tod(value: str) -> float:
    """hhmmss.ss → seconds of the day."""
    return int(value[0:2]) * 3600 + int(value[2:4]) * 60 + float(value[4:])


@dataclass
class Epoch:
    """The sentences of one UTC time of day, gathered into one fix."""
    time: str
    t_host: float
    types: set = field(default_factory=set)
    lat: float = math.nan
    lon: float = math.nan
    alt: float = math.nan
    quality: int | None = None
    hdop: float = math.nan
    rmc_valid: bool | None = None
    date: str = ""
    sigma: tuple | None = None      # (major, minor, orientation_deg, lat, lon, alt)

    def add(self, kind: str, f: list[str]) -> None:
        """Steps 2–4 for one sentence of this epoch."""
        if kind == "GGA":
            self.lat, self.lon = _latlon(f[1], f[2], 2), _latlon(f[3], f[4], 3)
            self.quality = int(f[5]) if f[5] else 0
            self.hdop = _float(f[7])
            alt, sep = _float(f[8]), _float(f[10]) if len(f) > 10 else math.nan
            self.alt = alt + (sep if math.isfinite(sep) else 0.0)
        elif kind == "RMC":
            self.rmc_valid = f[1] == "A"
            self.date = f[8]
            if "GGA" not in self.types:
                self.lat, self.lon = _latlon(f[2], f[3], 2), _latlon(f[4], f[5], 3)
        elif kind == "GST":
            self.sigma = tuple(_float(v) for v in f[2:8])
        self.types.add(kind)

    def fix(self, uere: float, stamp: str, last_date: str) -> Fix:
        if self.quality is not None:
            status = STATUS_FROM_QUALITY.get(self.quality, 0)
        else:
            status = 0 if self.rmc_valid else -1
        cov = np.zeros((3, 3))
        s = self.sigma
        if s is not None and all(math.isfinite(v) for v in s[:3]):
            a, b, th = s[0], s[1], math.radians(s[2])
            u = np.array([math.sin(th), math.cos(th)])  # the major axis in (east, north)
            v = np.array([u[1], -u[0]])
            cov[:2, :2] = a * a * np.outer(u, u) + b * b * np.outer(v, v)
            cov[2, 2] = s[5] ** 2
        elif s is not None and all(math.isfinite(v) for v in s[3:]):
            cov[0, 0], cov[1, 1], cov[2, 2] = s[4] ** 2, s[3] ** 2, s[5] ** 2
        else:
            h = (self.hdop if math.isfinite(self.hdop) else 99.0) * uere
            cov[0, 0] = cov[1, 1] = h * h
            cov[2, 2] = (2 * h) ** 2
        if stamp == "utc":
            t = utc_seconds(self.date or last_date, self.time, self.t_host)
        else:
            t = self.t_host
        return Fix(t=t, lat=self.lat, lon=self.lon, alt=self.alt, status=status, cov_enu=cov)


def utc_seconds(date: str, tod: str, t_host: float) -> float:
    """RMC ``ddmmyy`` + ``hhmmss.ss`` → Unix time (the host's date when no RMC came yet)."""
    if len(date) == 6:
        day = _dt.datetime(2000 + int(date[4:6]), int(date[2:4]), int(date[0:2]),
                           tzinfo=_dt.timezone.utc)
    else:
        day = _dt.datetime.fromtimestamp(t_host, _dt.timezone.utc).replace(
            hour=0, minute=0, second=0, microsecond=0)
    return day.timestamp() + _tod(tod)


class NmeaDecoder:
    """Lines in, fixes out (steps 1–5), independent of the link (the emulator's tests use it)."""

    KNOWN = ("GGA", "RMC", "GST")

    def __init__(self, uere: float = UERE_M, stamp: str = "host", name: str = "GNSS"):
        self.uere, self.stamp, self.name = uere, stamp, name
        self.epoch: Epoch | None = None
        self.expected: set = set()     # the types of the previous epoch
        self.last_time = None          # the time field of the last emitted epoch
        self.last_date = ""
        self.stats = {"fixes": 0, "malformed": 0}

    def _malformed(self, why: str) -> None:
        self.stats["malformed"] += 1
        LOGGER.warning("%s: skipped a malformed sentence (%d so far): %s",
                       self.name, self.stats["malformed"], why)

    def flush(self) -> Iterator[Fix]:
        ep, self.epoch = self.epoch, None
        if ep is not None and ep.types & {"GGA", "RMC"}:
            self.expected, self.last_time = set(ep.types), ep.time
            if ep.date:
                self.last_date = ep.date
            self.stats["fixes"] += 1
            yield ep.fix(self.uere, self.stamp, self.last_date)

    def line(self, text: str, t_host: float) -> Iterator[Fix]:
        if not text.strip():
            return
        try:
            kind, f = split_sentence(text)
            if kind not in self.KNOWN:
                return
            tod = f[0]
            if not tod:
                return  # a receiver without time yet (no fix): nothing to gather
            _tod(tod)
            if tod == self.last_time:
                return  # a late sentence of an epoch already emitted
            if self.epoch is not None and self.epoch.time != tod:
                yield from self.flush()
            if self.epoch is None:
                self.epoch = Epoch(time=tod, t_host=t_host)
            self.epoch.add(kind, f)
        except (SentenceError, ValueError, IndexError) as e:
            self._malformed(str(e))
            return
        if self.expected and self.expected <= self.epoch.types:
            yield from self.flush()


class NmeaGnss:
    """A GNSS receiver at ``url`` (``nmea://HOST[:10110]``): ``fixes()`` yields a :class:`Fix`
    per epoch until ``close()``; a lost link is reconnected with backoff. ``uere`` (m) for
    the covariance without GST; ``stamp`` ``"host"`` or ``"utc"``; ``give_up_after`` s without
    a link before ``fixes()`` ends (``None``: never). ``stats``: ``fixes``, ``malformed``,
    ``reconnects``."""

    def __init__(self, url: str, *, uere: float = UERE_M, stamp: str = "host",
                 give_up_after: float | None = None, backoff: tuple[float, float] = (0.05, 2.0)):
        if stamp not in ("host", "utc"):
            from ..errors import StemmapError
            raise StemmapError(f"NMEA GNSS: stamp must be 'host' or 'utc' (got {stamp!r})")
        self.url = url
        self.host, self.port = parse_sensor_url(url, "nmea")
        self.decoder = NmeaDecoder(uere=uere, stamp=stamp, name=f"NMEA GNSS {url}")
        self.link = TcpLink(self.host, self.port, "NMEA GNSS", give_up_after=give_up_after,
                            backoff=backoff)

    @property
    def stats(self) -> dict:
        return {**self.decoder.stats, "reconnects": self.link.reconnects}

    def fixes(self) -> Iterator[Fix]:
        buffer = bytearray()
        for data in self.link.chunks():
            if not data:  # a new connection: the half line is lost, the open epoch emitted
                buffer.clear()
                yield from self.decoder.flush()
                continue
            t_host = time.time()
            buffer += data
            *lines, rest = buffer.split(b"\n")
            buffer = bytearray(rest)
            if len(buffer) > MAX_LINE:
                buffer.clear()
                self.decoder._malformed("a line longer than 1 KiB")
            for raw in lines:
                yield from self.decoder.line(raw.decode("ascii", errors="replace"), t_host)
        yield from self.decoder.flush()

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> NmeaGnss:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
