"""The live view of the 2D-laser SLAM (slam2d/live.py): a WebSocket client gets the full state,
then the growing map and the path incrementally; a headless Chromium sees the map grow.

The browser test skips only when chromium / chromedriver (or selenium) are absent; its
screenshot goes to $STEMMAP_ARTIFACTS (default tests/artifacts/) as live_view.png.
"""
from __future__ import annotations

import json
import math
import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from websockets.sync.client import connect

from conftest import artifacts_dir
from stemmap.slam2d.live import LiveView



class Drive:
    """A machine driving a circle of 15 m through a jittered 5 m grid of trees: each tree is
    tentative when first within 10 m, confirmed after 5 scans; one false tree is removed."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        g = np.arange(-20.0, 20.1, 5.0)
        self.trees_xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + rng.normal(0, 0.8, (len(g) ** 2, 2))
        self.dbh_cm = rng.uniform(15, 45, len(self.trees_xy))
        self.seen = np.zeros(len(self.trees_xy), int)
        self.path: list[tuple[float, float]] = []  # the caller's growing list
        self.step = 0

    def next(self, steps: int = 60) -> dict:
        a = 2 * math.pi * self.step / steps
        x, y, yaw = 15 * math.cos(a), 15 * math.sin(a), a + math.pi / 2
        self.path.append((x, y))
        near = np.hypot(*(self.trees_xy - (x, y)).T) < 10
        self.seen[near] += 1
        trees = [(i, *self.trees_xy[i], self.dbh_cm[i], "confirmed" if self.seen[i] >= 5 else "tentative")
                 for i in np.flatnonzero(self.seen)]
        if self.step > 10:
            trees.append((999, 0.5, 0.5, 60.0, "removed"))
        scan = np.concatenate([self.trees_xy[near] + 0.01 * k for k in range(-3, 4)])
        self.step += 1
        return dict(scan_xy=scan, pose=(x, y, yaw), trees=trees, path=self.path, stats={"loops": 0})

    def run(self, view: LiveView, n: int, hz: float) -> None:
        for _ in range(n):
            view.publish(**self.next())
            time.sleep(1.0 / hz)

    def n_trees(self) -> int:
        return int(np.count_nonzero(self.seen))


def ws_url(view: LiveView) -> str:
    return view.url.replace("http://", "ws://") + "ws"


def messages(ws, until, timeout_s: float = 10.0) -> list[dict]:
    """Messages until ``until(messages)`` holds."""
    got, deadline = [], time.monotonic() + timeout_s
    while not (got and until(got)):
        got.append(json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic()))))
    return got


def test_client_gets_the_full_state_then_the_growing_map_and_the_path_incrementally():
    drive = Drive()
    with LiveView(port=0) as view:
        view.publish(**drive.next())
        with connect(ws_url(view)) as ws:
            first = json.loads(ws.recv(timeout=5))
            assert first["full"] and set(first) >= {"scan", "pose", "trees", "path", "stats"}
            assert len(first["trees"]) == drive.n_trees() > 0
            assert first["path"] == {"start": 0, "points": [list(np.round(drive.path[0], 3))]}

            t0 = time.monotonic()
            pub = threading.Thread(target=drive.run, args=(view, 40, 50.0))
            pub.start()
            pub.join()
            elapsed = time.monotonic() - t0
            got = messages(ws, lambda g: "path" in g[-1] and g[-1]["path"]["start"]
                           + len(g[-1]["path"]["points"]) == len(drive.path))

            # at most ~10 pushes a second, each only what changed
            assert not any(m["full"] for m in got)
            assert len(got) <= elapsed * view.rate_hz + 3
            n_trees = [len(first["trees"])] + [len(m["trees"]) for m in got if "trees" in m]
            assert n_trees == sorted(n_trees) and n_trees[-1] == drive.n_trees() + 1 > n_trees[0]
            # the path incrementally: each push continues where the client is, nothing twice
            path = list(first["path"]["points"])
            for m in (m for m in got if "path" in m):
                assert m["path"]["start"] == len(path)
                path += m["path"]["points"]
            assert np.allclose(path, drive.path, atol=1e-3)
            assert got[-1]["stats"]["n_scans"] == 41 and got[-1]["stats"]["loops"] == 0
            length = np.hypot(*np.diff(np.asarray(drive.path), axis=0).T).sum()
            assert got[-1]["stats"]["distance_m"] == pytest.approx(length, abs=0.01)

            # a late client gets everything in its first message
            with connect(ws_url(view)) as late:
                full = json.loads(late.recv(timeout=5))
            assert full["full"] and len(full["path"]["points"]) == len(drive.path)
            assert full["trees"] == got_trees(got)

            # relaxation (earlier points moved): the path is sent again from the start
            relaxed = [(x + 0.05, y) for x, y in drive.path]
            view.publish(path=relaxed)
            m = messages(ws, lambda g: "path" in g[-1])[-1]
            assert m["path"]["start"] == 0 and np.allclose(m["path"]["points"], relaxed, atol=1e-3)


def got_trees(got: list[dict]) -> list:
    return [m["trees"] for m in got if "trees" in m][-1]


def test_page_port_and_shutdown():
    with LiveView(port=0) as view:
        page = urllib.request.urlopen(view.url, timeout=5)
        html = page.read().decode()
        assert page.headers["Content-Type"].startswith("text/html")
        assert 'id="n-trees"' in html and 'id="n-scans"' in html and "window.stemmapLive" in html
        assert "http://" not in html and "https://" not in html  # offline: no CDN
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(view.url + "nothing", timeout=5)
        # the port is taken: the next free one
        with LiveView(port=view.port) as other:
            assert other.port != view.port and other.url != view.url
        # NaN never reaches the JSON (which JavaScript would not parse)
        view.publish(scan_xy=[[1, 2], [np.nan, 0]], pose=(1, 2, np.nan),
                     trees=[(np.int64(1), 1.0, 2.0, np.nan, "tentative")], stats={"x": np.float32(np.inf)})
        with connect(ws_url(view)) as ws:
            text = ws.recv(timeout=5)
        full = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
        assert full["scan"] == [[1.0, 2.0]] and full["pose"] == [1.0, 2.0, None]
        assert full["trees"] == [[1, 1.0, 2.0, None, "tentative"]] and full["stats"]["x"] is None
        port, thread = view.port, view._thread
    assert not thread.is_alive()
    with socket.socket() as s:  # freed (for a server: its closed connections may linger in TIME_WAIT)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()


# -- headless Chromium ---------------------------------------------------------------------------



PIXELS = """
const S = window.stemmapLive, c = document.getElementById('map');
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
const rgb = h => [1, 3, 5].map(i => parseInt(h.substr(i, 2), 16));
const near = (i, col) => Math.abs(d[i] - col[0]) + Math.abs(d[i + 1] - col[1]) + Math.abs(d[i + 2] - col[2]) < 40;
const n = {background: 0, confirmed: 0, tentative: 0, path: 0, scan: 0, pose: 0};
const cols = Object.fromEntries(Object.keys(n).map(k => [k, rgb(S.colors[k])]));
for (let i = 0; i < d.length; i += 4) for (const k in n) if (near(i, cols[k])) { n[k]++; break; }
n.total = d.length / 4;
return n;
"""


def test_chromium_sees_the_map_grow(browser):
    from selenium.webdriver.support.ui import WebDriverWait

    drive = Drive(seed=1)
    with LiveView(port=0) as view:
        browser.get_log("browser")  # drop what an earlier page logged
        browser.get(view.url)
        WebDriverWait(browser, 10).until(lambda d: d.execute_script("return window.stemmapLive.connected"))
        t0 = time.monotonic()
        n_trees = lambda: int(browser.find_element("id", "n-trees").text)  # noqa: E731
        seen = [n_trees()]
        pub = threading.Thread(target=drive.run, args=(view, 60, 25.0))
        pub.start()
        while pub.is_alive():
            seen.append(n_trees())
            time.sleep(0.2)
        pub.join()
        final = drive.n_trees()  # the removed false tree is not counted
        WebDriverWait(browser, 10).until(lambda d: n_trees() == final)
        WebDriverWait(browser, 10).until(
            lambda d: d.execute_script("return window.stemmapLive.path.length") == len(drive.path))
        seen.append(n_trees())

        assert seen == sorted(seen) and len(set(seen)) >= 3 and seen[0] == 0
        assert browser.find_element("id", "n-scans").text == "60"
        state = browser.execute_script("return window.stemmapLive")
        assert len(state["trees"]) == final + 1 and state["pose"] is not None
        assert 0 < state["messages"] <= (time.monotonic() - t0) * view.rate_hz + 3  # not one per scan
        time.sleep(0.3)  # the last frame
        px = browser.execute_script(PIXELS)
        assert px["confirmed"] > 500 and px["path"] > 200 and px["scan"] > 50 and px["pose"] > 50, px
        assert px["background"] > 0.5 * px["total"], px
        log = browser.get_log("browser")
        assert not [e for e in log if e["level"] == "SEVERE"], log
        remote = browser.execute_script(
            "return performance.getEntriesByType('resource').map(e => e.name).filter(n => /^https?:/.test(n))")
        assert remote == []
        shot = artifacts_dir() / "live_view.png"
        shot.write_bytes(browser.get_screenshot_as_png())
        assert shot.stat().st_size > 10_000
        port = view.port

    # the socket drops and a server comes back on the same port: the page reconnects by itself
    with LiveView(port=port) as again:
        assert again.port == port
        again.publish(trees=[(1, 0.0, 0.0, 30.0, "confirmed")], path=[(0, 0), (1, 1)])
        WebDriverWait(browser, 15).until(lambda d: n_trees() == 1)
        state = browser.execute_script("return window.stemmapLive")
        assert state["connected"] and state["reconnects"] >= 1 and len(state["path"]) == 2
