"""Loopback emulators of the forest machine's live sensors (issue 5): a drive replayed through
the real protocols, so the live clients are tested end to end without the hardware.

- :class:`SickEmulator` — a SICK LMS1xx/LMS5xx on TCP speaking CoLa A (see
  :mod:`stemmap.io.sick`): ``sEN LMDscandata 1`` → ``sEA LMDscandata 1``, then one
  ``sSN LMDscandata`` telegram per scan at the scans' own rate ÷ ``speed``; ``sEN LMDscandata 0``
  stops, ``sRN LMDscandata`` → one ``sRA LMDscandata``, anything else → ``sFA 2``. Its µs
  counters run on the wall clock from a boot offset, like a device's.
- :class:`NmeaEmulator` — a GNSS receiver on TCP streaming GGA + RMC + GST per fix (see
  :mod:`stemmap.io.nmea`), with correct checksums, at the fixes' rate ÷ ``speed``.

Both replay their items once: ``disconnect_after=N`` drops the connection once, after N items,
in the middle of the next one (that one is lost, as a telegram in flight; ``lost`` lists it),
then accepts a new connection and goes on; ``garbage_every=K`` sends a malformed telegram /
sentence after every K-th item (``garbage`` counts them). After the last item the emulator
closes the connection and stops listening (``done``). ``.port`` (0 picks a free one),
``.start()``, ``.stop()``, ``.wait()``, context managers; every thread is a daemon and joined.

``serve_log(path, laser_port=2111, gnss_port=10110, speed=1.0)`` replays a log file (for a CLI
command); ``log_emulators(...)`` builds its two emulators without starting them.
"""
from __future__ import annotations

import datetime as _dt
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Iterable

import numpy as np

from ..io.log2d import Fix, Scan
from ..io.nmea import QUALITY_FROM_STATUS, UERE_M, sentence
from ..io.sick import ETX, STX, format_scandata, frame

LOGGER = logging.getLogger("stemmap.sim.emulators")
J2000_UNIX = 946684800.0  # stamps below 1e8 s are taken as seconds since 2000-01-01 UTC


def _schedule(times: list[float], fallback_dt: float) -> np.ndarray:
    """Item times relative to the first, never going back (a log's backward stamps are held)."""
    t = np.asarray(times, dtype=float)
    if len(t) == 0:
        return t
    if not np.all(np.isfinite(t)) or np.all(np.diff(t) <= 0) and len(t) > 1:
        t = np.arange(len(t)) * fallback_dt
    return np.maximum.accumulate(t - t[0])


class _Emulator:
    """A one-client-at-a-time TCP server replaying ``items`` once (see the module docstring)."""

    name = "emulator"

    def __init__(self, items: list, times: np.ndarray, host: str, port: int, speed: float,
                 disconnect_after: int | None, garbage_every: int):
        if not speed > 0:
            raise ValueError(f"speed must be > 0 (got {speed})")
        self.items, self.times = items, times
        self.host, self.speed = host, float(speed)
        self.disconnect_after, self.garbage_every = disconnect_after, garbage_every
        self.sent = 0              # items sent whole
        self.lost: list[int] = []  # items cut by the disconnect
        self.garbage = 0           # malformed messages sent
        self.connections = 0
        self.next = 0              # the next item
        self._dropped = False
        self._stop = threading.Event()
        self.done = threading.Event()
        self._thread: threading.Thread | None = None
        self._server = socket.create_server((host, port))
        self._server.settimeout(0.05)
        self.port = self._server.getsockname()[1]

    # -- the server ------------------------------------------------------------------------
    def start(self):
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, daemon=True,
                                            name=f"stemmap-{self.name}-{self.port}")
            self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._server.close()

    def wait(self, timeout: float | None = None) -> bool:
        """Until the replay is done (True) or ``timeout`` s passed (False)."""
        return self.done.wait(timeout)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            while not self._stop.is_set() and self.next < len(self.items):
                try:
                    conn, _ = self._server.accept()
                except (socket.timeout, TimeoutError):
                    continue
                except OSError:
                    break
                self.connections += 1
                with conn:
                    try:
                        self._serve(conn)
                    except OSError as e:  # the client went away
                        LOGGER.info("%s: connection ended (%s)", self.name, e)
                    if self.next >= len(self.items):
                        self._server.close()  # before the last link drops: no reconnect lands
        finally:
            self.done.set()
            self._server.close()

    def _due(self, anchor_wall: float, anchor_idx: int) -> float:
        return anchor_wall + (self.times[self.next] - self.times[anchor_idx]) / self.speed

    def _after_item(self, conn: socket.socket) -> bool:
        """Garbage and the planned disconnect after an item; False when the link was dropped."""
        if self.garbage_every and self.sent % self.garbage_every == 0:
            conn.sendall(self.malformed())
            self.garbage += 1
        if (self.disconnect_after is not None and not self._dropped
                and self.sent == self.disconnect_after and self.next < len(self.items)):
            conn.sendall(self.cut(self.encode(self.next)))  # the item in flight, cut
            self.lost.append(self.next)
            self.next += 1
            self._dropped = True
            conn.shutdown(socket.SHUT_RDWR)
            return False
        return True

    def _send_item(self, conn: socket.socket) -> None:
        conn.sendall(self.encode(self.next))
        self.next += 1
        self.sent += 1

    def encode(self, i: int) -> bytes:
        raise NotImplementedError

    def cut(self, whole: bytes) -> bytes:
        """What of an item gets out before the planned disconnect."""
        return whole[:len(whole) // 2]

    def malformed(self) -> bytes:
        raise NotImplementedError

    def _serve(self, conn: socket.socket) -> None:
        raise NotImplementedError


class SickEmulator(_Emulator):
    """A SICK LMS1xx/LMS5xx replaying ``scans`` over CoLa A (module docstring)."""

    name = "sick-emulator"

    def __init__(self, scans: Iterable[Scan], host: str = "127.0.0.1", port: int = 0,
                 speed: float = 1.0, disconnect_after: int | None = None, garbage_every: int = 0,
                 boot_us: int = 123_456_789):
        scans = list(scans)
        dt = next((s.scan_time for s in scans if s.scan_time > 0), 0.04)
        super().__init__(scans, _schedule([s.t for s in scans], dt), host, port, speed,
                         disconnect_after, garbage_every)
        self.boot_us = boot_us
        self._t_boot = time.monotonic()
        self.commands: list[str] = []  # every command received, for the tests

    def _device_us(self) -> int:
        return self.boot_us + int((time.monotonic() - self._t_boot) * 1e6)

    def encode(self, i: int, command: str = "sSN") -> bytes:
        scan = self.items[min(i, len(self.items) - 1)]
        fov = abs(scan.angle_increment) * max(len(scan.ranges) - 1, 0)
        sweep_us = int(scan.scan_time * fov / (2 * math.pi) / self.speed * 1e6)
        tx = self._device_us()
        return frame(format_scandata(scan, telegram_counter=self.sent + len(self.lost) + 1,
                                     scan_counter=i + 1, time_startup_us=tx - sweep_us,
                                     time_transmission_us=tx, command=command))

    def malformed(self) -> bytes:
        return frame("sSN LMDscandata 1 1 89A27F 0 0 ZZ")  # cut short, not hex

    def _answer(self, conn: socket.socket, body: str) -> bool | None:
        """One command → its answer; True/False to switch the stream on/off, else None."""
        self.commands.append(body)
        tok = body.split()
        if tok[:2] == ["sEN", "LMDscandata"] and tok[2:] in (["1"], ["0"]):
            conn.sendall(frame(f"sEA LMDscandata {tok[2]}"))
            return tok[2] == "1"
        if tok == ["sRN", "LMDscandata"]:
            conn.sendall(self.encode(self.next, command="sRA"))
            return None
        conn.sendall(frame("sFA 2"))
        return None

    def _serve(self, conn: socket.socket) -> None:
        buffer, streaming, anchor = bytearray(), False, (0.0, 0)
        while not self._stop.is_set() and self.next < len(self.items):
            now = time.monotonic()
            wait = max(0.0, self._due(*anchor) - now) if streaming else 0.05
            if select.select([conn], [], [], min(wait, 0.05))[0]:
                data = conn.recv(4096)
                if not data:
                    return
                buffer += data
                while (end := buffer.find(ETX)) >= 0:
                    start = buffer.rfind(STX, 0, end)
                    body = bytes(buffer[start + 1:end]).decode("ascii", "replace") if start >= 0 else ""
                    del buffer[:end + 1]
                    on = self._answer(conn, body) if body else None
                    if on is not None and on != streaming:
                        streaming, anchor = on, (time.monotonic(), self.next)
                continue
            if streaming and time.monotonic() >= self._due(*anchor):
                self._send_item(conn)
                if not self._after_item(conn):
                    return


def _utc(t: float) -> _dt.datetime:
    return _dt.datetime.fromtimestamp(t if t > 1e8 else J2000_UNIX + t, _dt.timezone.utc)


def _ddmm(value: float, deg_digits: int, hemis: str) -> tuple[str, str]:
    if not math.isfinite(value):
        return "", ""
    a = abs(value)
    d = int(a)
    minutes = (a - d) * 60.0
    if round(minutes, 7) >= 60.0:
        d, minutes = d + 1, 0.0
    return f"{d:0{deg_digits}d}{minutes:010.7f}", hemis[0] if value >= 0 else hemis[1]


def format_fix(fix: Fix, talker: str = "GN", uere: float = UERE_M, gst: bool = True) -> bytes:
    """GGA + RMC (+ GST) of one fix (step 2–4 of :mod:`stemmap.io.nmea` in reverse): positions
    to 1e-7 arc minutes, the altitude as height above the geoid with a geoid separation of 0,
    σ to mm; HDOP = horizontal σ / ``uere``."""
    u = _utc(fix.t)
    tod = u.strftime("%H%M%S") + f".{u.microsecond // 10000:02d}"
    lat, ns = _ddmm(fix.lat, 2, "NS")
    lon, ew = _ddmm(fix.lon, 3, "EW")
    q = QUALITY_FROM_STATUS.get(int(fix.status), 1)
    cov = np.asarray(fix.cov_enu, dtype=float).reshape(3, 3)
    h = math.sqrt(max((cov[0, 0] + cov[1, 1]) / 2, 0.0))
    hdop = h / uere
    alt = f"{fix.alt:.3f}" if math.isfinite(fix.alt) else ""
    out = sentence(f"{talker}GGA,{tod},{lat},{ns},{lon},{ew},{q},12,{hdop:.2f},{alt},M,0.000,M,,")
    mode = {0: "N", 1: "A", 2: "D"}.get(min(q, 2), "D")
    valid = "A" if q > 0 else "V"
    out += sentence(f"{talker}RMC,{tod},{valid},{lat},{ns},{lon},{ew},,,{u:%d%m%y},,,{mode}")
    if gst:
        w, v = np.linalg.eigh(cov[:2, :2])  # ascending: the major axis last, (east, north)
        major, minor = math.sqrt(max(w[1], 0.0)), math.sqrt(max(w[0], 0.0))
        orient = math.degrees(math.atan2(v[0, 1], v[1, 1])) % 180.0
        s_lat, s_lon, s_alt = (math.sqrt(max(cov[i, i], 0.0)) for i in (1, 0, 2))
        out += sentence(f"{talker}GST,{tod},{h:.3f},{major:.4f},{minor:.4f},{orient:.3f},"
                        f"{s_lat:.4f},{s_lon:.4f},{s_alt:.4f}")
    return out


class NmeaEmulator(_Emulator):
    """A GNSS receiver replaying ``fixes`` as NMEA 0183 over TCP (module docstring); ``gst``:
    send GST (else the client falls back to HDOP × UERE)."""

    name = "nmea-emulator"

    def __init__(self, fixes: Iterable[Fix], host: str = "127.0.0.1", port: int = 0,
                 speed: float = 1.0, disconnect_after: int | None = None, garbage_every: int = 0,
                 talker: str = "GN", gst: bool = True, uere: float = UERE_M):
        fixes = list(fixes)
        super().__init__(fixes, _schedule([f.t for f in fixes], 0.2), host, port, speed,
                         disconnect_after, garbage_every)
        self.talker, self.gst, self.uere = talker, gst, uere

    def encode(self, i: int) -> bytes:
        return format_fix(self.items[i], self.talker, self.uere, self.gst)

    def cut(self, whole: bytes) -> bytes:
        return whole[:whole.index(b"\n") // 2]  # half the epoch's first sentence

    def malformed(self) -> bytes:
        good = sentence(f"{self.talker}GGA,000000.00,4807.0380000,N,01131.0000000,E,1,08,0.9,"
                        "545.4,M,46.9,M,,")
        return good[:-4] + (b"00" if good[-4:-2] != b"00" else b"11") + b"\r\n"  # bad checksum

    def _serve(self, conn: socket.socket) -> None:
        anchor = (time.monotonic(), self.next)
        conn.setblocking(True)
        while not self._stop.is_set() and self.next < len(self.items):
            wait = self._due(*anchor) - time.monotonic()
            if wait > 0:
                if select.select([conn], [], [], min(wait, 0.05))[0] and not conn.recv(4096):
                    return  # the client closed
                continue
            self._send_item(conn)
            if not self._after_item(conn):
                return


def log_emulators(path, laser_port: int = 2111, gnss_port: int | None = 10110,
                  speed: float = 1.0, host: str = "127.0.0.1"):
    """The emulators of a forest-machine log (``stemmap.io.log2d.open_log2d``), not started:
    ``(SickEmulator, NmeaEmulator or None)`` (None without fixes or with ``gnss_port=None``)."""
    from ..errors import StemmapError
    from ..io.log2d import open_log2d
    log = open_log2d(path)
    scans = list(log.scans())
    if not scans:
        raise StemmapError(f"{path}: the log has no laser scans to replay")
    fixes = log.fixes() if gnss_port is not None else []
    sick = SickEmulator(scans, host=host, port=laser_port, speed=speed)
    try:
        nmea = NmeaEmulator(fixes, host=host, port=gnss_port, speed=speed) if fixes else None
    except BaseException:
        sick.stop()
        raise
    return sick, nmea


def serve_log(path, laser_port: int = 2111, gnss_port: int | None = 10110, speed: float = 1.0,
              host: str = "127.0.0.1") -> dict:
    """Replay a forest-machine log through a :class:`SickEmulator` on ``laser_port`` and an
    :class:`NmeaEmulator` on ``gnss_port`` (``None``: no GNSS) until both are done or Ctrl-C;
    returns what each sent. Each clock starts at its first client's connection (so the two are
    in step when the clients connect together, as ``open_live`` does)."""
    servers = [s for s in log_emulators(path, laser_port, gnss_port, speed, host) if s is not None]
    for s in servers:
        s.start()
        LOGGER.info("%s: serving %d items on %s:%d", s.name, len(s.items), host, s.port)
    try:
        while not all(s.wait(0.2) for s in servers):
            pass
    except KeyboardInterrupt:
        LOGGER.warning("serve_log: stopped by the user")
    finally:
        for s in servers:
            s.stop()
    return {s.name: {"items": len(s.items), "sent": s.sent, "lost": len(s.lost), "port": s.port}
            for s in servers}
