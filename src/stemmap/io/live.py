"""Live sensors (issue 5): a SICK laser and an NMEA GNSS over TCP as one stream of events.

``open_live(laser="sick://HOST:2111", gnss="nmea://HOST:PORT")`` returns a :class:`LiveLog`
whose ``events()`` yields ``("scan", Scan)`` and ``("fix", Fix)`` like ``Log2D.events()``, so
the slam2d pipeline consumes a log file and the live sensors alike:

1. each sensor runs in its own daemon thread (:class:`~stemmap.io.sick.SickLaser`,
   :class:`~stemmap.io.nmea.NmeaGnss`), reading its :class:`TcpLink`, which reconnects with
   exponential backoff when the link drops (a warning each time);
2. the threads put what they decode on one queue: the events come in the order they were
   received (both sensors stamp with the same host clock, ``time.time()``);
3. the stream ends on ``close()``, on Ctrl-C while it waits for the sensors (the
   KeyboardInterrupt ends it cleanly; raised in the consumer's own code it propagates there,
   and leaving ``with open_live(...) as live:`` or closing the generator stops the sensors), after
   ``duration`` s or ``max_scans`` scans, or when every sensor has given up (``give_up_after``
   s without a link; the default ``None`` retries for ever, as a machine in the forest should).

The URL checks and the reconnecting link live here; the protocols in :mod:`.sick` and :mod:`.nmea`.
"""
from __future__ import annotations

import logging
import queue
import socket
import threading
import time
from collections.abc import Callable, Iterator
from urllib.parse import urlsplit

from ..errors import StemmapError

LOGGER = logging.getLogger("stemmap.io.live")
SCHEMES = {"sick": 2111, "nmea": 10110}  # default ports: SICK CoLa A; NMEA-0183 over TCP (IANA)


def parse_sensor_url(url: str, scheme: str) -> tuple[str, int]:
    """``scheme://HOST[:PORT]`` → (host, port), the port defaulting to the scheme's; a clear
    :class:`StemmapError` for a wrong scheme, a missing host or a bad port."""
    default_port = SCHEMES[scheme]
    if not isinstance(url, str) or "://" not in url:
        raise StemmapError(f"sensor URL {url!r}: expected {scheme}://HOST[:PORT], "
                           f"e.g. {scheme}://192.168.0.1:{default_port}")
    parts = urlsplit(url)
    if parts.scheme.lower() != scheme:
        raise StemmapError(f"sensor URL {url!r}: the scheme must be {scheme}:// "
                           f"(got {parts.scheme or 'none'}://)")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise StemmapError(f"sensor URL {url!r}: only {scheme}://HOST[:PORT] is understood")
    try:
        port = parts.port
    except ValueError:
        raise StemmapError(f"sensor URL {url!r}: the port must be a number 1–65535") from None
    host = parts.hostname
    if not host:
        raise StemmapError(f"sensor URL {url!r}: no host (expected {scheme}://HOST[:PORT])")
    if port is None:
        if parts.netloc.endswith(":"):
            raise StemmapError(f"sensor URL {url!r}: the port is empty")
        port = default_port
    if not 1 <= port <= 65535:
        raise StemmapError(f"sensor URL {url!r}: the port must be a number 1–65535")
    return host, port


class TcpLink:
    """A TCP connection to a sensor that comes back after a drop.

    ``chunks()`` yields the bytes as received, and ``b""`` right after each (re)connection so
    a parser drops the half message of the lost link. On a drop it reconnects with a delay
    doubling from ``backoff[0]`` to ``backoff[1]`` s (a warning each attempt), until ``close()``
    or ``give_up_after`` s without a link (``None``: never give up). ``on_connect(sock)`` runs
    after each connection (e.g. to subscribe to the scan data again).
    """

    def __init__(self, host: str, port: int, name: str, on_connect: Callable | None = None,
                 give_up_after: float | None = None, backoff: tuple[float, float] = (0.05, 2.0),
                 read_timeout: float = 0.2, connect_timeout: float = 2.0):
        self.host, self.port, self.name = host, port, name
        self.on_connect = on_connect
        self.give_up_after = give_up_after
        self.backoff = backoff
        self.read_timeout = read_timeout
        self.connect_timeout = connect_timeout
        self.connections = 0        # successful connections so far
        self.reconnects = 0         # connections after the first
        self._sock: socket.socket | None = None
        self._closed = threading.Event()
        self._lock = threading.Lock()

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def send(self, data: bytes) -> None:
        with self._lock:
            sock = self._sock
        if sock is not None:
            try:
                sock.sendall(data)
            except OSError:
                pass  # the reader sees the drop and reconnects

    def _connect(self) -> bool:
        """Connect, retrying with backoff; False when closed or given up."""
        delay, lost_at = self.backoff[0], time.monotonic()
        while not self._closed.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
            except OSError as e:
                waited = time.monotonic() - lost_at
                if self.give_up_after is not None and waited >= self.give_up_after:
                    LOGGER.warning("%s %s:%d: no link for %.1f s (%s); giving up",
                                   self.name, self.host, self.port, waited, e)
                    return False
                LOGGER.warning("%s %s:%d: cannot connect (%s); retrying in %.2f s",
                               self.name, self.host, self.port, e, delay)
                self._closed.wait(delay)
                delay = min(2 * delay, self.backoff[1])
                continue
            sock.settimeout(self.read_timeout)
            with self._lock:
                if self._closed.is_set():
                    sock.close()
                    return False
                self._sock = sock
            self.connections += 1
            self.reconnects = self.connections - 1
            if self.on_connect is not None:
                self.on_connect(sock)
            return True
        return False

    def _drop(self) -> None:
        with self._lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def chunks(self) -> Iterator[bytes]:
        while not self._closed.is_set():
            if self._sock is None:
                if not self._connect():
                    break
                yield b""
            try:
                data = self._sock.recv(65536)
            except socket.timeout:
                continue
            except (OSError, AttributeError):  # closed under us
                data = b""
            if not data:
                self._drop()
                if not self._closed.is_set():
                    LOGGER.warning("%s %s:%d: connection lost; reconnecting",
                                   self.name, self.host, self.port)
                continue
            yield data
        self._drop()

    def close(self) -> None:
        self._closed.set()
        with self._lock:
            sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes a blocked recv at once
            except OSError:
                pass


_END = object()


class LiveLog:
    """Live sensors as a log: ``events()`` yields ``("scan", Scan)`` / ``("fix", Fix)`` as
    received (see the module docstring); ``close()`` stops the sensors and joins their threads."""

    def __init__(self, laser, gnss=None, duration: float | None = None,
                 max_scans: int | None = None, join_timeout: float = 2.0):
        self.laser, self.gnss = laser, gnss
        self.duration, self.max_scans = duration, max_scans
        self.join_timeout = join_timeout
        self._queue: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._closed = threading.Event()
        self._backlog_warned = False

    # what a Log2D tells about itself: kind, the sources, the number of scans (0: not known)
    kind = "live"
    imu_topic = None

    @property
    def has_gnss(self) -> bool:
        return self.gnss is not None

    @property
    def laser_topic(self) -> str:
        return self.laser.url

    @property
    def gnss_topic(self) -> str | None:
        return None if self.gnss is None else self.gnss.url

    @property
    def n_scans(self) -> int:
        return self.max_scans or 0

    @property
    def stats(self) -> dict:
        """Counts per sensor: scans/fixes decoded, malformed messages skipped, reconnections."""
        out = {"laser": dict(self.laser.stats)}
        if self.gnss is not None:
            out["gnss"] = dict(self.gnss.stats)
        return out

    def _pump(self, kind: str, items: Iterator) -> None:
        try:
            for item in items:
                self._queue.put((kind, item))
        except Exception as e:  # a bug, not a sensor problem: re-raised by events()
            self._queue.put(("error", e))
        finally:
            self._queue.put((kind, _END))

    def _start(self) -> None:
        sources = [("scan", self.laser.scans())]
        if self.gnss is not None:
            sources.append(("fix", self.gnss.fixes()))
        for kind, items in sources:
            th = threading.Thread(target=self._pump, args=(kind, items), daemon=True,
                                  name=f"stemmap-live-{kind}")
            th.start()
            self._threads.append(th)

    def events(self) -> Iterator[tuple[str, object]]:
        """The merged stream; ends on close(), Ctrl-C, the bounds, or when all sensors gave up."""
        if self._threads:
            raise RuntimeError("LiveLog.events() can be iterated only once")
        self._start()
        running, n_scans = len(self._threads), 0
        t_end = None if self.duration is None else time.monotonic() + self.duration
        try:
            while running and not self._closed.is_set():
                if t_end is not None and time.monotonic() >= t_end:
                    break
                try:
                    kind, item = self._queue.get(timeout=0.1)
                except queue.Empty:
                    continue
                if item is _END:
                    running -= 1
                    continue
                if kind == "error":
                    raise item
                if not self._backlog_warned and self._queue.qsize() > 1000:
                    self._backlog_warned = True
                    LOGGER.warning("live sensors: %d events waiting; the consumer is slower "
                                   "than the sensors", self._queue.qsize())
                yield kind, item
                if kind == "scan":
                    n_scans += 1
                    if self.max_scans is not None and n_scans >= self.max_scans:
                        break
        except KeyboardInterrupt:
            LOGGER.warning("live sensors: stopped by the user")
        finally:
            self.close()

    def close(self) -> None:
        """Stop the sensors, close their sockets and join their threads (with a timeout)."""
        self._closed.set()
        self.laser.close()
        if self.gnss is not None:
            self.gnss.close()
        for th in self._threads:
            th.join(self.join_timeout)

    def __enter__(self) -> LiveLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_live(laser: str = "sick://192.168.0.1:2111", gnss: str | None = None, *,
              duration: float | None = None, max_scans: int | None = None,
              give_up_after: float | None = None, **laser_options) -> LiveLog:
    """Open the live sensors: ``laser`` a ``sick://HOST[:PORT]`` URL (port 2111 by default),
    ``gnss`` an ``nmea://HOST[:PORT]`` URL (port 10110 by default) or ``None`` (no GNSS);
    ``duration`` (s) and ``max_scans`` bound the run; ``give_up_after`` (s without a link)
    lets a sensor end instead of retrying for ever; ``laser_options`` go to ``SickLaser``.
    The URLs are checked before anything connects."""
    from .nmea import NmeaGnss
    from .sick import SickLaser

    parse_sensor_url(laser, "sick")
    if gnss is not None:
        parse_sensor_url(gnss, "nmea")
    if duration is not None and not duration > 0:
        raise StemmapError(f"live sensors: duration must be > 0 s (got {duration})")
    if max_scans is not None and max_scans < 1:
        raise StemmapError(f"live sensors: max_scans must be ≥ 1 (got {max_scans})")
    sick = SickLaser(laser, give_up_after=give_up_after, **laser_options)
    nmea = None if gnss is None else NmeaGnss(gnss, give_up_after=give_up_after)
    return LiveLog(sick, nmea, duration=duration, max_scans=max_scans)
