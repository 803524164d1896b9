"""Velodyne PCAP: the simulator's capture (sim/pcap_out.py) read back by io/pcap.py, the
odometry on it, and bad captures."""
from __future__ import annotations

import json
import re
import struct

import dpkt
import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.errors import InputError
from stemmap.io.pcap import open_pcap
from stemmap.io.rosbag import open_log
from stemmap.sim import simulate
from stemmap.sim.pcap_out import (DATA_DTYPE, PACKET_BYTES, VERTICAL_OFFSET_M, PcapWriter,
                                  sequences_per_firing)
from stemmap.sim.velodyne import ELEVATION_DEG, LASER_OF_RING, VLP16, firing_pattern

runner = CliRunner()
CLOCK = 1_700_000_000.0


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A 1 s handheld log (10 sweeps) with its bags and log.pcap."""
    out = tmp_path_factory.mktemp("pcap_walk")
    s = simulate("mls-loop", out, seed=3, plot=2, duration_s=1.0, azimuth_step_deg=0.8, surround_m=16.0,
                 plot_radius_m=12.0, pcap=True, write_point_truth=False)
    return out, s


def _flat(sweeps):
    t = np.concatenate([s.stamp + s.time for s in sweeps])
    return (t, np.vstack([s.xyz for s in sweeps]), np.concatenate([s.intensity for s in sweeps]),
            np.concatenate([s.ring for s in sweeps]))


def _match(a, b):
    """Indices (ia, ib) pairing every point of ``a`` with the point of ``b`` of the same ring
    nearest in time; and their time differences."""
    ta, _, _, ra = a
    tb, _, _, rb = b
    ia, ib = [], []
    for r in range(16):
        i = np.nonzero(ra == r)[0]
        j = np.nonzero(rb == r)[0]
        i, j = i[np.argsort(ta[i])], j[np.argsort(tb[j])]
        k = np.clip(np.searchsorted(tb[j], ta[i]), 1, len(j) - 1)
        k = np.where(np.abs(tb[j][k - 1] - ta[i]) < np.abs(tb[j][k] - ta[i]), k - 1, k)
        ia.append(i)
        ib.append(j[k])
    ia, ib = np.concatenate(ia), np.concatenate(ib)
    return ia, ib, tb[ib] - ta[ia]


def _offset_effect(xyz, ring):
    """Where the lasers' vertical offsets move a point (sensor frame, from the origin): the
    decoder adds the offset to z, the distance from the laser's origin keeps the range."""
    vo = VERTICAL_OFFSET_M[LASER_OF_RING[ring]]
    u = xyz / np.linalg.norm(xyz, axis=1)[:, None]
    return vo[:, None] * (np.array([0.0, 0.0, 1.0]) - u[:, 2:3] * u)


def test_round_trip_matches_the_simulator(walk):
    out, s = walk
    assert s["messages"]["pcap"]["returns"] == sum(len(sw) for sw in open_log(out / "log.bag").sweeps())
    bag = list(open_log(out / "log.bag").sweeps())
    log = open_log(out / "log.pcap")
    assert log.kind == "pcap" and log.imu() is None
    cap = list(log.sweeps())
    a, b = _flat(bag), _flat(cap)
    assert len(a[0]) == len(b[0])                        # every return, none twice, none lost
    ia, ib, dt = _match(a, b)
    assert np.unique(ib).size == len(ib)
    assert np.abs(dt).max() < 8e-6                       # per-point time (firing timing of the real sensor)
    assert np.array_equal(a[2][ia], b[2][ib])            # reflectivity
    xa, xb = a[1][ia], b[1][ib]
    r = np.linalg.norm(xa, axis=1)
    err = np.linalg.norm(xb - xa - _offset_effect(xa, a[3][ia]), axis=1)
    # 2 mm range units, 0.01° azimuths: 1 mm + the azimuth's half step at the range
    tol = 1.5e-3 + r * np.radians(0.007)
    assert np.median(err) < 1.5e-3 and np.mean(err <= tol) > 0.995, (np.median(err), np.mean(err <= tol))
    raw = np.linalg.norm(xb - xa, axis=1)
    assert np.percentile(raw, 99) < 0.0112 + 0.003       # with the offsets (≤ 11.2 mm) as a decoder places them
    # the stamps are on the log's clock: the capture's revolutions start within one packet of the sweeps
    sb, sc = np.array([sw.stamp for sw in bag]), np.array([sw.stamp for sw in cap])
    assert len(sc) == len(sb) and abs(sc[0] - sb[0]) < 1e-5
    assert np.all(np.abs(sc - sb) < 24 * 55.6e-6 + 1e-5)


def test_packets_as_the_manual_lays_them_out(walk):
    out, s = walk
    with open(out / "log.pcap", "rb") as f:
        head = f.read(24)
        assert struct.unpack("<IHHiIII", head) == (0xA1B2C3D4, 2, 4, 0, 0, 65535, 1)
        f.seek(0)
        recs = list(dpkt.pcap.Reader(f))
    data = [(ts, dpkt.ethernet.Ethernet(buf)) for ts, buf in recs]
    ports = {(e.data.data.sport, e.data.data.dport, len(e.data.data.data)) for _, e in data}
    assert ports == {(2368, 2368, PACKET_BYTES), (8308, 8308, 512)}
    ip = data[0][1].data
    assert ip.src == bytes([192, 168, 1, 201]) and ip.dst == b"\xff" * 4
    raw_ip = bytes(ip)[:20]
    assert sum(struct.unpack(">10H", raw_ip)) % 0xFFFF == 0                  # a valid header checksum
    pk = [e.data.data.data for _, e in data if e.data.data.dport == 2368]
    assert len(pk) == s["messages"]["pcap"]["data"] == 75 * s["n_sweeps"]
    p = np.frombuffer(b"".join(pk), DATA_DTYPE)
    assert np.all(p["block"]["flag"] == 0xFFEE) and bytes(pk[0][:2]) == b"\xff\xee"
    assert np.all(p["return_mode"] == 0x37) and np.all(p["product_id"] == 0x22)
    az = p["block"]["azimuth"].astype(int)
    assert az[0, 0] == 18000                                                  # the seam behind (sensor frame)
    assert set(np.unique((np.diff(az.ravel()) + 36000) % 36000)) == {40}      # 2 sequences of 0.2°
    # µs past the hour of the first firing: 24 sequences of 55.56 µs (the simulated 0.2°) per packet
    t_pk = (CLOCK + np.arange(len(p)) * 0.1 / 75) % 3600
    assert np.abs(p["timestamp"] * 1e-6 - t_pk).max() < 1e-6
    # the returns sit in the first of each 4 sequences (0.8° step) and lasers come in id order
    d = p["block"]["channel"]["distance"].reshape(-1, 16)
    assert sequences_per_firing(VLP16(azimuth_step_deg=0.8)) == 4
    assert d[1::4].max() == 0 and d[2::4].max() == 0 and d[3::4].max() == 0 and d[0::4].max() > 0
    low = d[0::4].astype(float)
    assert np.median(low[:, 0][low[:, 0] > 0]) < np.median(low[:, 1][low[:, 1] > 0])  # −15° meets the ground first
    pos = [e.data.data.data for _, e in data if e.data.data.dport == 8308]
    nmea = bytes(pos[0][206:278]).split(b"\r\n")[0].decode()
    body, cs = nmea[1:].split("*")
    x = 0
    for ch in body.encode():
        x ^= ch
    assert nmea.startswith("$GPRMC,") and int(cs, 16) == x and pos[0][202] == 2


def _room_capture(path, n_sweeps=4, clock=CLOCK, step=0.4, **kw):
    """A still sensor in a round room: every beam returns, ring r at 5 + r/2 m."""
    sensor = VLP16(azimuth_step_deg=step)
    dirs, tau, _ = firing_pattern(sensor)
    rng = 5.0 + np.arange(16) / 2
    xyz = (dirs * rng[None, :, None]).reshape(-1, 3)
    ring = np.tile(np.arange(16), len(dirs))
    firing = np.repeat(np.arange(len(dirs)), 16)
    with PcapWriter(path, sensor, clock, **kw) as w:
        for k in range(n_sweeps):
            w.sweep(k, xyz, np.full(len(xyz), 40.0), ring, firing)
    return sensor, xyz, ring, tau.ravel()


def test_geometry_and_clock_of_a_still_sensor(tmp_path):
    clock = 3600.0 * 472223 - 0.25  # the device's µs-past-the-hour wraps in the third sweep
    sensor, xyz, ring, tau = _room_capture(tmp_path / "room.pcap", 6, clock)
    sweeps = list(open_pcap(tmp_path / "room.pcap").sweeps())
    stamps = np.array([s.stamp for s in sweeps])
    # six revolutions, the first cut where the capture starts (one packet more), the last whole
    assert len(sweeps) == 6 and np.all(np.diff(stamps) > 0.09)
    assert abs(stamps[0] - clock) < 1e-5 and np.abs(np.diff(stamps)[1:] - 0.1).max() < 1e-5
    s = sweeps[2]
    assert set(np.unique(s.ring)) == set(range(16)) and np.all(s.intensity == 40)
    vo = VERTICAL_OFFSET_M[LASER_OF_RING[s.ring]]
    z0 = s.xyz[:, 2] - vo                                   # from the laser's origin
    d = np.hypot(np.linalg.norm(s.xyz[:, :2], axis=1), z0)
    el = np.sort(ELEVATION_DEG)[s.ring]
    assert np.abs(np.degrees(np.arcsin(z0 / d)) - el).max() < 0.01
    rng = 5 + s.ring / 2                                    # the wall from the sensor's origin
    assert np.abs(d - np.sqrt(rng ** 2 - 2 * rng * vo * np.sin(np.radians(el)) + vo ** 2)).max() < 1.1e-3
    assert s.time.min() == 0 and 0.099 < s.time.max() < 0.101
    # the seam: the azimuth turns clockwise from 180° − one packet (the revolution's first packet)
    az = np.degrees(np.arctan2(s.xyz[:, 1], s.xyz[:, 0]))
    first = np.argmin(s.time)
    assert abs(((az[first] - (180 - 24 * 0.2)) + 180) % 360 - 180) < 0.02


def test_a_sensor_without_gps_is_put_on_the_capture_clock(tmp_path):
    _room_capture(tmp_path / "free.pcap", 3, device_offset_s=1234.5, position=False)
    stamps = np.array([s.stamp for s in open_pcap(tmp_path / "free.pcap").sweeps()])
    truth = CLOCK + np.array([0.0, 0.1, 0.2]) + np.array([0, 1, 1]) * 24 * 0.1 / 1800
    assert np.abs(stamps - truth).max() < 1e-3  # within the network latency (0.2 ms)


def test_pcapng_reads_like_pcap(tmp_path):
    _room_capture(tmp_path / "a.pcap", 2)
    with open(tmp_path / "a.pcap", "rb") as f, open(tmp_path / "a.pcapng", "wb") as g:
        w = dpkt.pcapng.Writer(g)
        for ts, buf in dpkt.pcap.Reader(f):
            w.writepkt(buf, ts)
    a = list(open_log(tmp_path / "a.pcap").sweeps())
    b = list(open_log(tmp_path / "a.pcapng").sweeps())
    assert len(a) == len(b) == 2 and all(np.array_equal(x.xyz, y.xyz) for x, y in zip(a, b))
    assert all(abs(x.stamp - y.stamp) < 1e-6 for x, y in zip(a, b))


def test_a_second_sensor_on_the_network_is_skipped(tmp_path):
    _room_capture(tmp_path / "a.pcap", 3)

    def twice(b):  # each data packet also from a VLP-32C at .202
        if len(b) != 42 + PACKET_BYTES:
            return [b]
        eth = dpkt.ethernet.Ethernet(b)
        eth.data.src = bytes([192, 168, 1, 202])
        eth.data.sum = 0
        other = bytes(eth)
        return [other[:-1] + b"\x28", b]

    with open(tmp_path / "a.pcap", "rb") as f, open(tmp_path / "b.pcap", "wb") as g:
        w = dpkt.pcap.Writer(g)
        for ts, buf in dpkt.pcap.Reader(f):
            for b in twice(bytes(buf)):
                w.writepkt(b, ts)
    log = open_pcap(tmp_path / "b.pcap")
    assert log.cloud_topic == "VLP-16 192.168.1.201:2368"
    a = list(open_pcap(tmp_path / "a.pcap").sweeps())
    b = list(log.sweeps())
    assert len(a) == len(b) == 3 and all(np.array_equal(x.xyz, y.xyz) for x, y in zip(a, b))


def test_odometry_of_the_capture(walk, tmp_path):
    from stemmap.odometry.poses import ate_rmse, read_tum

    out, _ = walk
    r = runner.invoke(app, ["odometry", str(out / "log.pcap"), "-o", str(tmp_path / "odo"), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "(no IMU)" in r.output
    t, P = read_tum(tmp_path / "odo" / "trajectory.tum")
    rt, R = read_tum(out / "truth_trajectory.tum")
    assert len(t) == 10 and (tmp_path / "odo" / "map.laz").exists()
    assert abs(t[0] - rt[0]) < 1e-5
    assert ate_rmse(t, P, rt, R, align="se3") < 0.02  # measured 3 mm (the bag: 2–4 mm)


def _rewrite(src, dst, fn):
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = dpkt.pcap.Writer(g)
        for ts, buf in dpkt.pcap.Reader(f):
            b = fn(bytes(buf))
            if b is not None:
                w.writepkt(b, ts)


def _other_sensor(pid):
    return lambda b: b[:-1] + bytes([pid]) if len(b) == 42 + PACKET_BYTES else b


def _cut_payload(b):
    if len(b) != 42 + PACKET_BYTES:
        return b
    eth = dpkt.ethernet.Ethernet(b)
    eth.data.data.data = eth.data.data.data[:1000]
    eth.data.data.ulen = 8 + 1000
    eth.data.len = 28 + 1000
    eth.data.sum = 0
    return bytes(eth)


BAD = {
    "vlp32c": (lambda src, dst: _rewrite(src, dst, _other_sensor(0x28)), "another sensor (product ID 0x28: VLP-32C)"),
    "hdl32e": (lambda src, dst: _rewrite(src, dst, _other_sensor(0x21)), "another sensor (product ID 0x21: HDL-32E)"),
    "wrong_size": (lambda src, dst: _rewrite(src, dst, _cut_payload), "no Velodyne data packets"),
    "position_only": (lambda src, dst: _rewrite(src, dst, lambda b: None if len(b) > 600 else b), "512 B ×1"),
    "empty": (lambda src, dst: dst.write_bytes(src.read_bytes()[:24]), "an empty capture"),
    "truncated": (lambda src, dst: dst.write_bytes(src.read_bytes()[:24 + 1264 * 100 + 500]),
                  "truncated PCAP: the file ends inside packet record 101"),
    "cut_header": (lambda src, dst: dst.write_bytes(src.read_bytes()[:12]), "truncated PCAP"),
    "not_a_pcap": (lambda src, dst: dst.write_text("x,y,z\n1,2,3\n"), "not a readable PCAP"),
    "zero_bytes": (lambda src, dst: dst.write_bytes(b""), "the file is empty"),
    "no_returns": (None, "hold no points"),
}


@pytest.mark.parametrize("kind", list(BAD))
def test_bad_captures_one_line_and_nothing_written(tmp_path, kind):
    make, needle = BAD[kind]
    src = tmp_path / "good.pcap"
    bad = tmp_path / f"{kind}.pcap"
    if make is None:  # every distance 0: a sensor in the open air
        sensor = VLP16(azimuth_step_deg=0.4)
        with PcapWriter(bad, sensor, CLOCK) as w:
            for k in range(3):
                w.sweep(k, np.zeros((0, 3)), np.zeros(0), np.zeros(0, int), np.zeros(0, int))
    else:
        _room_capture(src, 11)  # 1.1 s: one position packet
        make(src, bad)
    with pytest.raises(InputError, match="^" + re.escape(str(bad))):
        open_pcap(bad)
    r = runner.invoke(app, ["odometry", str(bad), "-o", str(tmp_path / "o")])
    assert r.exit_code == 1
    text = r.output.strip()
    assert text.startswith("error:") and needle in text.replace("\n", "") and "Traceback" not in text, text
    assert len(text.replace(str(tmp_path), "").splitlines()) == 1, text
    assert not (tmp_path / "o").exists()


def test_simulate_pcap_option(tmp_path):
    r = runner.invoke(app, ["simulate", "--help"])
    assert "--pcap" in r.output
    r = runner.invoke(app, ["simulate", "tls-flat", "-o", str(tmp_path / "s"), "--pcap"])
    assert r.exit_code == 1 and "mls-loop" in r.output and not (tmp_path / "s").exists()


def test_summary_lists_the_pcap(walk):
    out, s = walk
    assert s["paths"]["log_pcap"] == str(out / "log.pcap")
    assert json.loads((out / "truth.json").read_text())["options"]["pcap"] is True
