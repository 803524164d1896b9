"""Live sensors over TCP (issue 5): SICK CoLa A and NMEA 0183 clients against their loopback
emulators, replayed faster than real time."""
from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from stemmap.errors import StemmapError
from stemmap.io.live import LiveLog, open_live, parse_sensor_url
from stemmap.io.log2d import Fix, Scan
from stemmap.io.nmea import NmeaDecoder, NmeaGnss, checksum, sentence
from stemmap.io.sick import Framer, SickLaser, format_scandata, frame, parse_scandata
from stemmap.sim.emulators import J2000_UNIX, NmeaEmulator, SickEmulator, format_fix

N_SCANS, N_FIXES = 40, 20
GIVE_UP = 0.3  # s without a link before a client ends (the emulators stop after the replay)


def make_scans(n: int = N_SCANS) -> list[Scan]:
    """A fan of 361 beams over 180° (0.5°), ranges 2–12 m with inf gaps; beam 0 encodes i."""
    angles = np.arange(361)
    scans = []
    for i in range(n):
        r = (7.0 + 5.0 * np.sin(angles / 17.0 + i / 5.0)).astype(np.float32)
        r[(angles + 3 * i) % 29 < 3] = np.inf  # gaps: no return
        r[0] = 1.0 + i / 1000.0  # an index readable at mm resolution
        scans.append(Scan(t=1000.0 + 0.04 * i, angle_min=-math.pi / 2,
                          angle_increment=math.radians(0.5), ranges=r, range_max=40.0,
                          scan_time=0.04))
    return scans


def make_fixes(n: int = N_FIXES) -> list[Fix]:
    statuses = [-1, 0, 1, 2]
    fixes = []
    for i in range(n):
        cov = np.diag([0.8 + 0.01 * i, 1.5, 4.0])
        cov[0, 1] = cov[1, 0] = 0.3
        fixes.append(Fix(t=1000.0 + 0.2 * i, lat=60.1234567 + 1e-5 * i, lon=-24.7654321 + 2e-5 * i,
                         alt=120.25 + 0.1 * i, status=statuses[i % 4], cov_enu=cov))
    return fixes


def scan_index(scan: Scan) -> int:
    return int(round((float(scan.ranges[0]) - 1.0) * 1000))


@pytest.fixture(autouse=True)
def no_threads_left():
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        left = [t for t in threading.enumerate() if t not in before and t.name.startswith("stemmap-")]
        if not left:
            return
        time.sleep(0.02)
    pytest.fail(f"threads left running: {[t.name for t in left]}")


# -- SICK CoLa A ------------------------------------------------------------------------------

def test_parse_scandata_listing_example():
    """A telegram as the listing shows one (LMS1xx, 270° from −45°, signed start angle)."""
    body = ("sSN LMDscandata 1 1 89A27F 0 0 343 347 27477BA9 2747813B 0 0 7 0 0 1388 168 0 1 "
            "DIST1 3F800000 00000000 FFF92230 1388 5 0 3E8 FFFF 1F4 0 0 0 0 0 0 0")
    tel = parse_scandata(body)
    assert tel.start_angle_deg == -45.0 and tel.angle_step_deg == 0.5
    assert tel.scan_frequency_hz == 50.0 and tel.scale == 1.0 and tel.scan_counter == 0x347
    assert tel.time_startup_us == 0x27477BA9 and tel.time_transmission_us == 0x2747813B
    assert list(tel.values) == [0, 1000, 0xFFFF, 500, 0]


def test_framer_drops_garbage_and_cut_telegrams():
    f = Framer()
    out = list(f.feed(b"junk\x02sEA LMDscandata 1\x03\x02sSN cut") )
    out += list(f.feed(b"\x02sFA 2\x03tail"))
    assert out == ["sEA LMDscandata 1", "sFA 2"]
    assert f.dropped == 2  # the junk before the first STX, the cut telegram


def test_sick_round_trip_keeps_ranges_angles_order():
    scans = make_scans()
    with SickEmulator(scans, speed=20.0) as emu:
        laser = SickLaser(f"sick://127.0.0.1:{emu.port}", give_up_after=GIVE_UP)
        got = list(laser.scans())
        laser.close()
    assert emu.commands[0] == "sEN LMDscandata 1" and laser.subscribed
    assert len(got) == N_SCANS and [scan_index(s) for s in got] == list(range(N_SCANS))
    for a, b in zip(scans, got):
        assert b.angle_min == pytest.approx(a.angle_min, abs=1e-9)  # SICK −90°…+90° ↔ 0°…180°
        assert b.angle_increment == pytest.approx(a.angle_increment, abs=1e-9)
        assert b.scan_time == pytest.approx(0.04)
        assert np.array_equal(np.isinf(a.ranges), np.isinf(b.ranges))
        ok = np.isfinite(a.ranges)
        assert np.max(np.abs(a.ranges[ok] - b.ranges[ok])) <= 0.0005 + 1e-6  # mm resolution
    t = np.array([s.t for s in got])
    assert np.all(np.diff(t) > 0)
    assert abs(t[0] - time.time()) < 5.0  # on the host clock
    assert np.median(np.diff(t)) == pytest.approx(0.04 / 20.0, abs=0.001)  # the replay rate
    assert laser.stats == {"scans": N_SCANS, "malformed": 0, "errors": 0, "reconnects": 0}


def test_sick_host_stamps_and_request_answers():
    scans = make_scans(3)
    with SickEmulator(scans, speed=50.0) as emu:
        with socket.create_connection(("127.0.0.1", emu.port), timeout=2.0) as sock:
            f = Framer()

            def ask(cmd: str) -> str:
                sock.sendall(frame(cmd))
                while True:
                    bodies = list(f.feed(sock.recv(65536)))
                    if bodies:
                        return bodies[0]
            assert ask("sRN LMDscandata").startswith("sRA LMDscandata 1 ")
            assert ask("sMN SetAccessMode 03 F4724744") == "sFA 2"
            tel = parse_scandata(ask("sRN LMDscandata"))
            assert tel.values[0] == 1000  # scan 0 at 1.000 m
        laser = SickLaser(f"sick://127.0.0.1:{emu.port}", stamp="host", give_up_after=GIVE_UP)
        t0 = time.time()
        got = list(laser.scans())
    assert len(got) == 3 and all(t0 <= s.t <= time.time() for s in got)


def test_sick_disconnect_mid_run_is_survived():
    scans = make_scans()
    with SickEmulator(scans, speed=20.0, disconnect_after=15) as emu:
        laser = SickLaser(f"sick://127.0.0.1:{emu.port}", give_up_after=GIVE_UP)
        got = [scan_index(s) for s in laser.scans()]
    assert emu.lost == [15] and emu.connections == 2
    assert got == [i for i in range(N_SCANS) if i != 15]  # only the telegram in flight is lost
    assert laser.stats["reconnects"] == 1 and laser.stats["malformed"] == 0


def test_sick_malformed_telegrams_are_skipped_and_counted():
    with SickEmulator(make_scans(), speed=20.0, garbage_every=10) as emu:
        laser = SickLaser(f"sick://127.0.0.1:{emu.port}", give_up_after=GIVE_UP)
        got = list(laser.scans())
    assert emu.garbage == 4
    assert len(got) == N_SCANS and laser.stats["malformed"] == 4


def test_format_scandata_long_ranges_use_scale_2():
    scan = make_scans(1)[0]
    scan.ranges[10] = 70.0
    tel = parse_scandata(format_scandata(scan))
    assert tel.scale == 2.0 and tel.values[10] * 2 == 70000


# -- NMEA 0183 --------------------------------------------------------------------------------

def test_nmea_checksum():
    assert checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == "47"
    assert sentence("GPGLL,1") .endswith(b"*" + checksum("GPGLL,1").encode() + b"\r\n")


def test_nmea_round_trip_position_status_sigma():
    fixes = make_fixes()
    with NmeaEmulator(fixes, speed=20.0) as emu:
        gnss = NmeaGnss(f"nmea://127.0.0.1:{emu.port}", stamp="utc", give_up_after=GIVE_UP)
        got = list(gnss.fixes())
    assert len(got) == N_FIXES
    for a, b in zip(fixes, got):
        assert b.lat == pytest.approx(a.lat, abs=1e-8) and b.lon == pytest.approx(a.lon, abs=1e-8)
        assert b.alt == pytest.approx(a.alt, abs=1e-3)
        assert b.status == a.status
        assert b.t == pytest.approx(J2000_UNIX + a.t, abs=0.006)  # hhmmss.ss
        np.testing.assert_allclose(b.cov_enu, a.cov_enu, atol=2e-3)
    assert gnss.stats == {"fixes": N_FIXES, "malformed": 0, "reconnects": 0}


def test_nmea_without_gst_uses_hdop_times_uere():
    fixes = make_fixes(5)
    with NmeaEmulator(fixes, speed=20.0, gst=False) as emu:
        gnss = NmeaGnss(f"nmea://127.0.0.1:{emu.port}", uere=3.0, give_up_after=GIVE_UP)
        got = list(gnss.fixes())
    assert len(got) == 5
    for a, b in zip(fixes, got):
        hdop = round(math.sqrt((a.cov_enu[0, 0] + a.cov_enu[1, 1]) / 2) / 3.0, 2)
        assert b.cov_enu[0, 0] == pytest.approx((3.0 * hdop) ** 2)
        assert b.cov_enu[2, 2] == pytest.approx((6.0 * hdop) ** 2)


def test_nmea_disconnect_and_malformed():
    with NmeaEmulator(make_fixes(), speed=20.0, disconnect_after=8, garbage_every=5) as emu:
        gnss = NmeaGnss(f"nmea://127.0.0.1:{emu.port}", give_up_after=GIVE_UP)
        got = list(gnss.fixes())
    assert emu.lost == [8] and emu.garbage == 3  # after fixes 5, 10, 15 sent
    lat = [round((f.lat - 60.1234567) / 1e-5) for f in got]
    assert lat == [i for i in range(N_FIXES) if i != 8]
    assert gnss.stats["malformed"] == 3 and gnss.stats["reconnects"] == 1


def test_nmea_decoder_skips_bad_lines():
    dec = NmeaDecoder()
    lines = format_fix(make_fixes(1)[0]).decode().splitlines()
    bad = ["$GNGGA,1,2,3*00", "GNGGA,no dollar", "$GNGGA,120000.00,ab,N,1,E,1,8,1,1,M,0,M,,"]
    bad[2] = f"{bad[2]}*{checksum(bad[2][1:])}"
    out = [f for ln in bad + lines for f in dec.line(ln, 0.0)] + list(dec.flush())
    assert len(out) == 1 and dec.stats["malformed"] == 3


# -- URLs and the merged stream ---------------------------------------------------------------

@pytest.mark.parametrize("url, problem", [
    ("tcp://10.0.0.1:2111", "scheme must be sick://"),
    ("10.0.0.1:2111", "expected sick://HOST"),
    ("sick://:2111", "no host"),
    ("sick://10.0.0.1:abc", "port must be a number"),
    ("sick://10.0.0.1:70000", "port must be a number"),
    ("sick://10.0.0.1:0", "port must be a number"),
    ("sick://10.0.0.1:", "port is empty"),
    ("sick://10.0.0.1:2111/scan", "only sick://HOST"),
])
def test_bad_urls_give_clear_errors(url, problem):
    with pytest.raises(StemmapError, match=problem):
        open_live(laser=url)


def test_url_defaults_and_gnss_checked():
    assert parse_sensor_url("sick://lms511.local", "sick") == ("lms511.local", 2111)
    assert parse_sensor_url("NMEA://10.0.0.2", "nmea") == ("10.0.0.2", 10110)
    with pytest.raises(StemmapError, match="scheme must be nmea://"):
        open_live(laser="sick://127.0.0.1:2111", gnss="sick://127.0.0.1:10110")


def test_open_live_merges_scans_and_fixes_until_exhausted():
    with SickEmulator(make_scans(), speed=10.0) as sick, NmeaEmulator(make_fixes(), speed=10.0) as nmea:
        live = open_live(laser=f"sick://127.0.0.1:{sick.port}", gnss=f"nmea://127.0.0.1:{nmea.port}",
                         give_up_after=GIVE_UP)
        assert isinstance(live, LiveLog) and live.has_gnss
        events = list(live.events())
    kinds = [k for k, _ in events]
    assert kinds.count("scan") == N_SCANS and kinds.count("fix") == N_FIXES
    assert [scan_index(s) for k, s in events if k == "scan"] == list(range(N_SCANS))
    assert kinds.index("fix") < len(kinds) - 1 - kinds[::-1].index("scan")  # interleaved
    assert live.stats["laser"]["scans"] == N_SCANS and live.stats["gnss"]["fixes"] == N_FIXES


def test_open_live_bounds_and_close():
    with SickEmulator(make_scans(), speed=2.0) as sick:
        url = f"sick://127.0.0.1:{sick.port}"
        live = open_live(laser=url, max_scans=5)
        assert [k for k, _ in live.events()] == ["scan"] * 5
        t0 = time.monotonic()
        with open_live(laser=url, duration=0.15) as live:
            n = sum(1 for _ in live.events())
        assert time.monotonic() - t0 < 1.5 and n < N_SCANS


def test_log_emulators_replay_a_log_file(tmp_path):
    from stemmap.io.log2d import LogWriter2D
    from stemmap.sim.emulators import log_emulators

    scans, fixes = make_scans(10), make_fixes(5)
    with LogWriter2D(tmp_path, formats=("csv",)) as w:
        for s in scans:
            w.scan(s)
        for f in fixes:
            w.fix(f)
    sick, nmea = log_emulators(tmp_path / "csv", laser_port=0, gnss_port=0, speed=20.0)
    with sick, nmea:
        live = open_live(laser=f"sick://127.0.0.1:{sick.port}", gnss=f"nmea://127.0.0.1:{nmea.port}",
                         give_up_after=GIVE_UP)
        events = list(live.events())
    got = [s for k, s in events if k == "scan"]
    assert [scan_index(s) for s in got] == list(range(10))
    assert sum(k == "fix" for k, _ in events) == 5
    assert live.gnss_topic.startswith("nmea://") and live.kind == "live"


def test_ctrl_c_while_waiting_ends_the_stream_cleanly():
    with SickEmulator(make_scans(), speed=1.0) as sick:
        live = open_live(laser=f"sick://127.0.0.1:{sick.port}")
        events = live.events()
        assert next(events)[0] == "scan"

        def interrupted(*args, **kwargs):
            raise KeyboardInterrupt
        live._queue.get = interrupted
        assert list(events) == []  # ends, no exception; the sensor is closed
        assert live.laser.link.closed


def test_device_clock_stamps_a_read_of_several_scans_in_order():
    """Telegrams that arrive in one read share the host time; the later were delayed less. The
    offset is taken from all of them before any is stamped, so the scans keep the device's
    spacing (stamped one by one, the first two of a read came out at the same time)."""
    from types import SimpleNamespace

    from stemmap.io.sick import DeviceClock

    def tel(tx_us):
        return SimpleNamespace(time_transmission_us=tx_us, time_startup_us=tx_us - 10_000)

    clock = DeviceClock()
    first = clock.stamp_all([tel(1_000_000), tel(1_040_000), tel(1_080_000)], t_host=500.0)
    assert np.diff(first) == pytest.approx([0.04, 0.04], abs=1e-9)
    assert first[-1] == pytest.approx(500.0 - 0.01)  # the last one: the least delay, its sweep before
    later = clock.stamp_all([tel(1_120_000)], t_host=500.05)  # delayed 10 ms more: the offset stays
    assert later[0] - first[-1] == pytest.approx(0.04, abs=1e-5)  # (+ its 100 ppm drift allowance)
