"""Live view of the 2D-laser SLAM (issue 5, item 4): a page on localhost with the latest scan,
the growing tree map, the path and the pose, pushed over a WebSocket while they are computed.

    with LiveView() as view:              # http://127.0.0.1:8766/ (or the next free port)
        for scan in scans:
            ...                           # one SLAM step
            view.publish(scan_xy=world_xy, pose=(x, y, yaw), trees=tree_rows, path=path_xy)

``publish`` only stores the latest state (thread-safe, cheap at 25-75 Hz); a server thread
(asyncio + websockets) pushes what changed to every client at most ``rate_hz`` times a second.

Messages (JSON text frames on ``/ws``); a key is present only when it changed, and a client's
first message is the full state (``"full": true``, every key):

    {"full": false, "t": 12.3,                         # seconds since start()
     "scan": [[x, y], ...],                            # latest scan, world frame, m
     "pose": [x, y, yaw] | null,                       # m, m, rad
     "trees": [[id, x, y, diameter_cm, status], ...],  # status: tentative | confirmed | removed
     "path": {"start": k, "points": [[x, y], ...]},    # replaces the client's path from index k
     "stats": {"n_scans": .., "rate_hz": .., "distance_m": .., ...}}

The path goes incrementally (``start`` = the points the client already has); when the path was
relaxed (a loop closed) its earlier points moved, and it is sent again from ``start = 0``.
"""
from __future__ import annotations

import asyncio
import errno
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np
from websockets.asyncio.server import ServerConnection, broadcast, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

log = logging.getLogger(__name__)

PORT_TRIES = 100  # ports tried upwards from the requested one
RELAX_TOL_M = 1e-3  # an already sent path point that moved more than this -> send the path again
SLOW_CLIENT_BYTES = 4 << 20  # a client with more unsent bytes gets one full state when it drains
OPEN_TIMEOUT_S = 2.0  # an idle (browser pre-)connection is dropped after this; bounds close()


class LiveView:
    """The live page and its WebSocket, served from a background thread.

    Args:
        host: interface to listen on.
        port: first port to try; when taken, the next free one is used (0: any free port).
        rate_hz: at most this many pushes per second to each client.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8766, rate_hz: float = 10.0):
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port}")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.host, self.port, self.rate_hz = host, port, rate_hz
        self._lock = threading.Lock()
        self._latest: dict = {}  # what publish() stored, by key
        self._changed: set[str] = set()
        self._n_scans = 0
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._t0 = time.monotonic()
        # the state as broadcast (touched only in the server thread)
        self._sent = {"scan": [], "pose": None, "trees": [], "stats": {}}
        self._sent_path = np.empty((0, 2))
        self._distance_m = 0.0
        self._scan_counts: deque[tuple[float, int]] = deque()
        self._clients: set[ServerConnection] = set()
        self._stale: set[ServerConnection] = set()

    # -- the SLAM side ---------------------------------------------------------------------------
    def publish(self, scan_xy=None, pose=None, trees=None, path=None, stats=None) -> None:
        """Store the latest state; ``None`` keeps what was published before.

        Args:
            scan_xy: the latest scan's points in the world frame, (n, 2) m.
            pose: the current pose (x, y, yaw), m and rad.
            trees: the tree map, rows (id, x, y, diameter_cm, status).
            path: the path so far, (n, 2) m; may be the caller's growing list (only new points
                are read at each push).
            stats: extra figures for the panel, {name: number}.
        """
        with self._lock:
            if scan_xy is not None:
                self._latest["scan"] = scan_xy
                self._n_scans += 1
                self._changed.add("scan")
            if pose is not None:
                self._latest["pose"] = tuple(pose)
                self._changed.add("pose")
            if trees is not None:
                self._latest["trees"] = list(trees)
                self._changed.add("trees")
            if path is not None:
                self._latest["path"] = path
                self._changed.add("path")
            if stats is not None:
                self._latest["stats"] = dict(stats)

    # -- lifecycle -------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The page's address (the bound port once started)."""
        return f"http://{self.host}:{self.port}/"

    def start(self) -> LiveView:
        """Bind the port and serve from a background thread; returns when it listens."""
        if self._thread is not None:
            return self
        self._ready.clear()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="stemmap-live-view", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._thread.join()
            self._thread = None
            raise self._error
        log.info("live view at %s", self.url)
        return self

    def close(self) -> None:
        """Close every connection, stop the thread and free the port."""
        if self._thread is None:
            return
        if self._loop is not None and self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # the loop has already ended
                pass
        self._thread.join()
        self._thread = None

    def __enter__(self) -> LiveView:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the server thread -----------------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as e:  # noqa: BLE001 - handed to start() or logged
            if not self._ready.is_set():
                self._error = e
            else:
                log.exception("live view stopped")
        finally:
            self._ready.set()

    async def _serve(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        server = await self._bind()
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        try:
            while not self._stop.is_set():
                try:
                    await asyncio.wait_for(self._stop.wait(), 1.0 / self.rate_hz)
                except TimeoutError:
                    self._push()
        finally:
            server.close()  # closes every connection (1001 going away)
            await server.wait_closed()

    async def _bind(self):
        ports = [0] if self.port == 0 else range(self.port, min(self.port + PORT_TRIES, 65536))
        for port in ports:
            try:
                return await serve(self._client, self.host, port, process_request=self._http,
                                   open_timeout=OPEN_TIMEOUT_S, close_timeout=1,
                                   ping_interval=10, ping_timeout=10,
                                   logger=log)
            except OSError as e:
                if e.errno != errno.EADDRINUSE:
                    raise
        raise OSError(errno.EADDRINUSE, f"no free port in {self.port}..{ports[-1]} on {self.host}")

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        """Plain HTTP: the page at ``/``; ``/ws`` goes on to the WebSocket handshake."""
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            return None
        if path in ("/", "/index.html"):
            return _response(200, "OK", PAGE.encode(), "text/html; charset=utf-8")
        if path == "/favicon.ico":
            return _response(204, "No Content", b"", "image/x-icon")
        return _response(404, "Not Found", b"not found\n", "text/plain; charset=utf-8")

    async def _client(self, ws: ServerConnection) -> None:
        """One browser: the full state first, then every push, until it leaves."""
        self._push()  # what was published since the last push goes to everyone else first
        broadcast([ws], self._full_message())
        self._clients.add(ws)
        try:
            async for _ in ws:  # nothing is expected from the page; just drain
                pass
        finally:
            self._clients.discard(ws)
            self._stale.discard(ws)

    def _push(self) -> None:
        """Broadcast what changed since the last push; a slow client gets a full state later."""
        message = self._delta()
        if message is not None and self._clients:
            fresh = set()
            for ws in self._clients - self._stale:
                if ws.transport.get_write_buffer_size() > SLOW_CLIENT_BYTES:
                    self._stale.add(ws)
                else:
                    fresh.add(ws)
            broadcast(fresh, message)
        for ws in list(self._stale):
            if ws.transport.get_write_buffer_size() == 0:
                self._stale.discard(ws)
                broadcast([ws], self._full_message())

    def _delta(self) -> str | None:
        """What changed, as a message, and the broadcast state updated to it."""
        with self._lock:
            changed, self._changed = self._changed, set()
            latest, n_scans = dict(self._latest), self._n_scans
        msg: dict = {}
        if "scan" in changed:
            msg["scan"] = self._sent["scan"] = _points(latest["scan"], finite=True)
        if "pose" in changed:
            pose = [_num(v, 4) for v in latest["pose"][:3]]
            if pose != self._sent["pose"]:
                msg["pose"] = self._sent["pose"] = pose
        if "trees" in changed:
            trees = [_tree(row) for row in latest["trees"]]
            if trees != self._sent["trees"]:
                msg["trees"] = self._sent["trees"] = trees
        if "path" in changed:
            start, points = self._path_update(latest["path"])
            if start is not None:
                msg["path"] = {"start": start, "points": _points(points)}
        stats = {"n_scans": n_scans, "rate_hz": self._scan_rate(n_scans),
                 "distance_m": round(self._distance_m, 2)}
        stats.update({k: _plain(v) for k, v in latest.get("stats", {}).items()})
        if stats != self._sent["stats"]:
            msg["stats"] = self._sent["stats"] = stats
        if not msg:
            return None
        msg = {"full": False, "t": round(time.monotonic() - self._t0, 3), **msg}
        return json.dumps(msg, separators=(",", ":"), allow_nan=False)

    def _path_update(self, path) -> tuple[int | None, np.ndarray]:
        """(start, new points) of the path against what was sent; start 0 when it was relaxed."""
        n, k = len(path), len(self._sent_path)
        start = k
        if n < k:
            start = 0
        elif k:
            probe = np.unique(np.linspace(0, k - 1, min(k, 32)).astype(int))
            now = _xy([path[i] for i in probe])
            moved = np.abs(now - self._sent_path[probe])
            if not np.all(np.isnan(moved) | (moved <= RELAX_TOL_M)):
                start = 0
        if start == n and n == k:
            return None, self._sent_path[:0]
        new = np.round(_xy(path[start:n]), 3)
        old = self._sent_path[:start]
        self._sent_path = np.vstack([old, new])
        step = np.diff(self._sent_path[max(start - 1, 0):], axis=0)
        d = float(np.nansum(np.hypot(step[:, 0], step[:, 1])))
        self._distance_m = d if start == 0 else self._distance_m + d
        return start, new

    def _scan_rate(self, n_scans: int, window_s: float = 2.0) -> float:
        """Scans per second over the last ``window_s``."""
        now = time.monotonic()
        q = self._scan_counts
        q.append((now, n_scans))
        while len(q) > 2 and now - q[0][0] > window_s:
            q.popleft()
        (t0, n0), (t1, n1) = q[0], q[-1]
        return round((n1 - n0) / (t1 - t0), 1) if t1 > t0 else 0.0

    def _full_message(self) -> str:
        msg = {"full": True, "t": round(time.monotonic() - self._t0, 3), **self._sent,
               "path": {"start": 0, "points": _points(self._sent_path)}}
        return json.dumps(msg, separators=(",", ":"), allow_nan=False)


def _response(status: int, reason: str, body: bytes, content_type: str) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-store"), ("Connection", "close")])
    return Response(status, reason, headers, body)


def _plain(v):
    """A JSON-safe value: numpy scalars as Python numbers, non-finite numbers as null."""
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _num(v, nd: int) -> float | None:
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def _tree(row: Sequence) -> list:
    tree_id, x, y, d_cm, status = row
    tree_id = _plain(tree_id)
    return [tree_id, _num(x, 3), _num(y, 3), None if d_cm is None else _num(d_cm, 1), str(status)]


def _xy(points) -> np.ndarray:
    """Rows of (x, y[, ...]) as an (n, 2) float array."""
    a = np.asarray(points, dtype=float)
    return a.reshape(0, 2) if a.size == 0 else a.reshape(len(a), -1)[:, :2]


def _points(xy: Iterable, finite: bool = False) -> list:
    """(n, 2) points as [[x, y], ...] in mm; non-finite rows dropped (``finite``) or null."""
    a = np.round(_xy(xy), 3)
    ok = np.isfinite(a).all(axis=1)
    if ok.all():
        return a.tolist()
    if finite:
        return a[ok].tolist()
    return [p if good else [_plain(p[0]), _plain(p[1])] for p, good in zip(a.tolist(), ok)]


PAGE = r"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>stemmap live</title>
<link rel="icon" href="data:,">
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
  html, body { margin: 0; height: 100%; overflow: hidden; font: 13px system-ui, sans-serif; }
  #map { position: fixed; inset: 0; width: 100vw; height: 100vh; cursor: grab; }
  #panel { position: fixed; top: 10px; left: 10px; background: rgba(255,255,255,.88);
           border: 1px solid #ccc; border-radius: 6px; padding: 8px 12px; min-width: 170px; }
  #panel h1 { font-size: 14px; margin: 0 0 6px; }
  #panel table { border-collapse: collapse; } #panel td { padding: 1px 6px 1px 0; }
  #panel td:last-child { text-align: right; font-variant-numeric: tabular-nums; }
  #status.live { color: #2ca02c; } #status.down { color: #d62728; }
  .sw { display: inline-block; width: 10px; height: 10px; border-radius: 50%; margin-right: 4px; }
  #hint { color: #777; font-size: 11px; margin-top: 4px; }
</style></head>
<body>
<canvas id="map"></canvas>
<div id="panel">
  <h1>stemmap live <span id="status" class="down">connecting</span></h1>
  <table>
    <tr><td>trees</td><td><span id="n-trees">0</span></td></tr>
    <tr><td>scans</td><td><span id="n-scans">0</span></td></tr>
    <tr><td>distance</td><td><span id="distance">0.0</span> m</td></tr>
    <tr><td>rate</td><td><span id="rate">0.0</span> Hz</td></tr>
    <tbody id="stats-extra"></tbody>
  </table>
  <div><span class="sw" style="background:#2ca02c"></span>confirmed <span id="n-confirmed">0</span>
    &nbsp;<span class="sw" style="background:#ff7f0e"></span>tentative <span id="n-tentative">0</span>
    &nbsp;<span class="sw" style="background:#999"></span>removed <span id="n-removed">0</span></div>
  <div id="hint">drag: pan, wheel: zoom, double-click: fit</div>
</div>
<script>
"use strict";
const COLORS = {background: "#fbfbf8", grid: "#ebebe6", scan: "#d62728", path: "#1f77b4",
  pose: "#111111", confirmed: "#2ca02c", tentative: "#ff7f0e", removed: "#999999", text: "#333"};
const S = window.stemmapLive = {scan: [], pose: null, trees: [], path: [], stats: {},
  connected: false, messages: 0, frames: 0, reconnects: 0, colors: COLORS, treeScale: 3,
  view: {auto: true, cx: 0, cy: 0, scale: 10}};
const canvas = document.getElementById("map"), ctx = canvas.getContext("2d");
let dirty = true;

function apply(m) {
  if (m.full) { S.scan = []; S.pose = null; S.trees = []; S.path = []; S.stats = {}; }
  if ("scan" in m) S.scan = m.scan || [];
  if ("pose" in m) S.pose = m.pose;
  if ("trees" in m) S.trees = m.trees || [];
  if ("path" in m) {
    S.path.length = Math.min(S.path.length, m.path.start);
    for (const p of m.path.points) S.path.push(p);
  }
  if ("stats" in m) S.stats = m.stats || {};
  S.t = m.t; S.messages++;
  panel(); dirty = true;
}

function text(id, v) { const e = document.getElementById(id); if (e.textContent !== String(v)) e.textContent = v; }
function fixed(v, nd) { return (typeof v === "number" && isFinite(v)) ? v.toFixed(nd) : "–"; }
function panel() {
  const n = {confirmed: 0, tentative: 0, removed: 0};
  for (const t of S.trees) n[t[4]] = (n[t[4]] || 0) + 1;
  text("n-trees", S.trees.length - n.removed);
  text("n-confirmed", n.confirmed); text("n-tentative", n.tentative); text("n-removed", n.removed);
  text("n-scans", S.stats.n_scans ?? 0);
  text("distance", fixed(S.stats.distance_m ?? 0, 1));
  text("rate", fixed(S.stats.rate_hz ?? 0, 1));
  const extra = Object.entries(S.stats).filter(([k]) => !["n_scans", "distance_m", "rate_hz"].includes(k));
  const body = document.getElementById("stats-extra");
  const html = extra.map(([k, v]) => "<tr><td>" + k.replace(/[<&]/g, "") + "</td><td>" +
    (typeof v === "number" ? (Number.isInteger(v) ? v : v.toFixed(2)) : String(v).replace(/[<&]/g, "")) + "</td></tr>").join("");
  if (body.innerHTML !== html) body.innerHTML = html;
}

// -- the view: equal aspect, auto-fit until the user pans or zooms ------------------------------
function bounds() {
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  const add = (x, y) => { if (x == null || y == null) return;
    if (x < x0) x0 = x; if (x > x1) x1 = x; if (y < y0) y0 = y; if (y > y1) y1 = y; };
  for (const p of S.path) add(p[0], p[1]);
  for (const t of S.trees) if (t[4] !== "removed") add(t[1], t[2]);
  for (const p of S.scan) add(p[0], p[1]);
  if (S.pose) add(S.pose[0], S.pose[1]);
  if (x0 > x1) return [-10, -10, 10, 10];
  const pad = Math.max(2, 0.05 * Math.max(x1 - x0, y1 - y0));
  return [x0 - pad, y0 - pad, x1 + pad, y1 + pad];
}
function fit(W, H) {
  const [x0, y0, x1, y1] = bounds(), v = S.view;
  v.cx = (x0 + x1) / 2; v.cy = (y0 + y1) / 2;
  v.scale = Math.min(W / Math.max(x1 - x0, 10), H / Math.max(y1 - y0, 10));
}
function niceStep(target) {
  const p = Math.pow(10, Math.floor(Math.log10(target))), f = target / p;
  return (f < 1.5 ? 1 : f < 3.5 ? 2 : f < 7.5 ? 5 : 10) * p;
}

function draw() {
  const dpr = window.devicePixelRatio || 1, W = canvas.clientWidth, H = canvas.clientHeight;
  if (canvas.width !== Math.round(W * dpr) || canvas.height !== Math.round(H * dpr)) {
    canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr);
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const v = S.view;
  if (v.auto) fit(W, H);
  const s = v.scale, X = x => W / 2 + (x - v.cx) * s, Y = y => H / 2 - (y - v.cy) * s;
  ctx.fillStyle = COLORS.background; ctx.fillRect(0, 0, W, H);
  // grid
  const g = niceStep(80 / s);
  ctx.strokeStyle = COLORS.grid; ctx.lineWidth = 1; ctx.beginPath();
  for (let x = Math.ceil((v.cx - W / 2 / s) / g) * g; x < v.cx + W / 2 / s; x += g) { ctx.moveTo(X(x), 0); ctx.lineTo(X(x), H); }
  for (let y = Math.ceil((v.cy - H / 2 / s) / g) * g; y < v.cy + H / 2 / s; y += g) { ctx.moveTo(0, Y(y)); ctx.lineTo(W, Y(y)); }
  ctx.stroke();
  // path
  ctx.strokeStyle = COLORS.path; ctx.lineWidth = 2; ctx.lineJoin = "round"; ctx.beginPath();
  let pen = false;
  for (const p of S.path) {
    if (p[0] == null || p[1] == null) { pen = false; continue; }
    if (pen) ctx.lineTo(X(p[0]), Y(p[1])); else { ctx.moveTo(X(p[0]), Y(p[1])); pen = true; }
  }
  ctx.stroke();
  // trees: circles by diameter (scaled up), coloured by status
  for (const t of S.trees) {
    const [id, x, y, d, status] = t;
    if (x == null || y == null) continue;
    const r = Math.max(3, (d || 20) / 200 * S.treeScale * s), col = COLORS[status] || COLORS.tentative;
    ctx.beginPath(); ctx.arc(X(x), Y(y), r, 0, 2 * Math.PI);
    ctx.lineWidth = 1.5; ctx.strokeStyle = col;
    if (status === "removed") { ctx.setLineDash([3, 3]); ctx.stroke(); ctx.setLineDash([]); }
    else { ctx.globalAlpha = 0.45; ctx.fillStyle = col; ctx.fill(); ctx.globalAlpha = 1; ctx.stroke(); }
    if (s > 12) { ctx.fillStyle = COLORS.text; ctx.font = "10px system-ui"; ctx.fillText(id, X(x) + r + 2, Y(y) - r); }
  }
  // latest scan
  ctx.fillStyle = COLORS.scan;
  for (const p of S.scan) ctx.fillRect(X(p[0]) - 1.5, Y(p[1]) - 1.5, 3, 3);
  // pose arrow
  if (S.pose && S.pose[0] != null && S.pose[1] != null) {
    const [x, y, yaw] = S.pose, L = Math.max(18, 1.5 * s), c = Math.cos(yaw || 0), sn = Math.sin(yaw || 0);
    const px = X(x), py = Y(y), pt = (a, b) => [px + a * c - b * sn, py - (a * sn + b * c)];
    ctx.beginPath(); ctx.fillStyle = COLORS.pose;
    for (const [a, b] of [[L, 0], [-L * 0.4, L * 0.45], [-L * 0.15, 0], [-L * 0.4, -L * 0.45]]) ctx.lineTo(...pt(a, b));
    ctx.closePath(); ctx.fill();
  }
  // scale bar
  const bar = niceStep(100 / s);
  ctx.strokeStyle = COLORS.text; ctx.lineWidth = 2; ctx.beginPath();
  ctx.moveTo(20, H - 20); ctx.lineTo(20 + bar * s, H - 20); ctx.stroke();
  ctx.fillStyle = COLORS.text; ctx.font = "11px system-ui"; ctx.fillText(bar + " m", 20, H - 26);
  S.frames++; document.documentElement.dataset.frames = S.frames;
}
function frame() { if (dirty) { dirty = false; draw(); } requestAnimationFrame(frame); }
requestAnimationFrame(frame);
window.addEventListener("resize", () => { dirty = true; });

// -- pan and zoom ------------------------------------------------------------------------------
let drag = null;
canvas.addEventListener("mousedown", e => { drag = [e.clientX, e.clientY]; canvas.style.cursor = "grabbing"; });
window.addEventListener("mouseup", () => { drag = null; canvas.style.cursor = "grab"; });
window.addEventListener("mousemove", e => {
  if (!drag) return;
  const v = S.view; v.auto = false;
  v.cx -= (e.clientX - drag[0]) / v.scale; v.cy += (e.clientY - drag[1]) / v.scale;
  drag = [e.clientX, e.clientY]; dirty = true;
});
canvas.addEventListener("wheel", e => {
  e.preventDefault();
  const v = S.view, W = canvas.clientWidth, H = canvas.clientHeight, k = Math.exp(-e.deltaY * 0.0015);
  const mx = v.cx + (e.clientX - W / 2) / v.scale, my = v.cy - (e.clientY - H / 2) / v.scale;
  v.auto = false; v.scale *= k;
  v.cx = mx - (e.clientX - W / 2) / v.scale; v.cy = my + (e.clientY - H / 2) / v.scale;
  dirty = true;
}, {passive: false});
canvas.addEventListener("dblclick", () => { S.view.auto = true; dirty = true; });

// -- the socket, reconnecting by itself ----------------------------------------------------------
let delay = 500;
function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
  ws.onopen = () => { S.connected = true; delay = 500; const e = document.getElementById("status"); e.textContent = "live"; e.className = "live"; };
  ws.onmessage = e => apply(JSON.parse(e.data));
  ws.onclose = () => {
    if (S.connected) S.reconnects++;
    S.connected = false;
    const e = document.getElementById("status"); e.textContent = "reconnecting"; e.className = "down";
    setTimeout(connect, delay); delay = Math.min(5000, delay * 1.5);
  };
}
connect();
</script>
</body></html>
"""
