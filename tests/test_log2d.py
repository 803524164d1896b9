"""The 2D-laser sensor log (io/log2d.py): writer and reader through ROS 1, ROS 2 and CSV."""
from pathlib import Path

import numpy as np
import pytest

from stemmap.errors import InputError
from stemmap.io.log2d import (IMU, LASERSCAN, NAVSATFIX, Fix, LogWriter2D, Scan, _BagOut, open_log2d)

FORMATS = ("ros1", "ros2", "csv")
NAMES = {"ros1": "log.bag", "ros2": "log_ros2", "csv": "csv"}
INC = np.radians(0.5)


def _scans():
    r0 = np.linspace(1.0, 40.0, 361).astype(np.float32)
    r0[[3, 10]] = np.inf          # no return
    r0[7] = np.nan                # invalid measurement
    r0[8] = -np.inf               # too close
    r1 = np.full(181, 12.3456, np.float32)   # another beam count (its own angle fields)
    r1[0] = np.inf
    r1[-1] = np.inf               # a trailing empty cell is still a beam
    return [Scan(1000.0, -np.pi / 2, INC, r0, 0.05, 40.0, 0.04),
            Scan(1000.04, -np.pi / 4, np.radians(0.5), r1, 0.1, 30.0, 0.04),
            Scan(1000.08, -np.pi / 2, INC, np.zeros(0, np.float32), 0.05, 40.0, 0.04)]  # empty scan


COV = np.array([[0.8, 0.1, 0.0], [0.1, 1.2, 0.0], [0.0, 0.0, 3.0]])
FIXES = [Fix(1000.01, 60.123456789, 24.987654321, 35.25, 2, COV),
         Fix(1000.05, 60.1234568, 24.9876544, float("nan"), -1, np.diag([4.0, 4.0, 9.0])),
         Fix(1000.09, 60.1234569, 24.9876545, 36.0, 1, np.diag([0.5, 0.6, 0.7]))]
IMU_SAMPLES = [(1000.0 + 0.02 * k, np.array([0.01 * k, -0.02, 0.3]), np.array([0.1, -0.2, 9.81 + 0.01 * k]))
               for k in range(5)]


def _write(out, formats=FORMATS):
    """Scans, fixes and IMU samples interleaved in time order."""
    events = ([(s.t, "scan", s) for s in _scans()] + [(f.t, "fix", f) for f in FIXES]
              + [(s[0], "imu", s) for s in IMU_SAMPLES])
    events.sort(key=lambda e: e[0])
    with LogWriter2D(out, formats=formats) as w:
        for _, kind, obj in events:
            w.imu(*obj) if kind == "imu" else getattr(w, kind)(obj)
    return [(kind, obj) for _, kind, obj in events]


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("log2d")
    _write(out)
    return out


def test_writer_lays_out_three_formats(log_dir):
    assert sorted(p.name for p in log_dir.iterdir()) == ["csv", "log.bag", "log_ros2"]
    assert (log_dir / "log_ros2" / "metadata.yaml").exists()
    assert sorted(p.name for p in (log_dir / "csv").iterdir()) == ["gnss.csv", "imu.csv", "laser.csv"]
    lines = (log_dir / "csv" / "laser.csv").read_text().splitlines()
    assert lines[0].split(",")[:6] == ["t", "angle_min_deg", "angle_increment_deg", "range_min_m",
                                       "range_max_m", "r_0"]
    assert lines[0].split(",")[-1] == "r_360"
    row = lines[1].split(",")
    assert row[:5] == ["1000.0", "-90.0", "0.5", "0.05", "40.0"]
    assert row[5:14] == ["1.000", "1.108", "1.217", "", "1.433", "1.542", "1.650", "nan", "-inf"]
    assert len(lines[2].split(",")) == 5 + 181 and lines[2].endswith(",")
    assert lines[3].count(",") == 4  # the empty scan: no range cells
    assert (log_dir / "csv" / "gnss.csv").read_text().splitlines()[2] == \
        "1000.05,60.1234568,24.9876544,,-1,4.0,4.0,9.0"  # NaN altitude: an empty cell
    imu = (log_dir / "csv" / "imu.csv").read_text().splitlines()
    assert imu[0] == "t,gyro_x_deg_s,gyro_y_deg_s,gyro_z_deg_s,acc_x_m_s2,acc_y_m_s2,acc_z_m_s2"
    assert float(imu[1].split(",")[3]) == pytest.approx(np.degrees(0.3))


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip(log_dir, fmt):
    log = open_log2d(log_dir / NAMES[fmt])
    assert log.kind == fmt and log.n_scans == 3
    bag = fmt != "csv"
    assert (log.laser_topic, log.gnss_topic, log.imu_topic) == \
        (("/scan", "/gnss/fix", "/imu/data") if bag else ("laser.csv", "gnss.csv", "imu.csv"))
    got = list(log.scans())
    assert len(got) == 3
    ang = 1e-7 if bag else 1e-12  # LaserScan's angles are float32
    for a, b in zip(_scans(), got):
        assert b.t == pytest.approx(a.t, abs=1e-9)
        assert b.angle_min == pytest.approx(a.angle_min, abs=ang)
        assert b.angle_increment == pytest.approx(a.angle_increment, abs=ang)
        assert (b.range_min, b.range_max) == pytest.approx((a.range_min, a.range_max), rel=1e-7)
        assert b.ranges.dtype == np.float32 and b.ranges.shape == a.ranges.shape
        np.testing.assert_array_equal(np.isnan(b.ranges), np.isnan(a.ranges))
        np.testing.assert_array_equal(np.isposinf(b.ranges), np.isposinf(a.ranges))
        np.testing.assert_array_equal(np.isneginf(b.ranges), np.isneginf(a.ranges))
        fin = np.isfinite(a.ranges)
        np.testing.assert_allclose(b.ranges[fin], a.ranges[fin], atol=0 if bag else 5e-4 + 1e-6)
        assert b.scan_time == pytest.approx(a.scan_time if bag else 0.0)
    fixes = log.fixes()
    assert len(fixes) == 3
    for a, b in zip(FIXES, fixes):
        assert b.t == pytest.approx(a.t, abs=1e-9)
        assert (b.lat, b.lon) == (a.lat, a.lon)  # exact
        assert b.status == a.status
        assert (np.isnan(b.alt) and np.isnan(a.alt)) or b.alt == a.alt
        want = a.cov_enu if bag else np.diag(np.diag(a.cov_enu))  # CSV: the diagonal only
        np.testing.assert_array_equal(b.cov_enu, want)
    imu = log.imu()
    assert len(imu) == 5
    np.testing.assert_allclose(imu.t, [s[0] for s in IMU_SAMPLES], atol=1e-9)
    np.testing.assert_allclose(imu.gyro, [s[1] for s in IMU_SAMPLES], rtol=1e-12)
    np.testing.assert_allclose(imu.acc, [s[2] for s in IMU_SAMPLES], rtol=1e-12)


def test_ros_messages_follow_the_conventions(log_dir):
    from rosbags.highlevel import AnyReader
    with AnyReader([log_dir / "log.bag"]) as reader:
        msgs = {}
        for conn, _, raw in reader.messages():
            msgs.setdefault(conn.msgtype, []).append(reader.deserialize(raw, conn.msgtype))
    scan, fix, imu = msgs[LASERSCAN][0], msgs[NAVSATFIX], msgs[IMU][0]
    assert scan.header.frame_id == "laser"
    assert scan.angle_max == pytest.approx(np.pi / 2, abs=1e-6)
    assert [f.position_covariance_type for f in fix] == [3, 2, 2]  # KNOWN, DIAGONAL_KNOWN
    assert [f.status.status for f in fix] == [2, -1, 1]
    assert imu.orientation_covariance[0] == -1


@pytest.mark.parametrize("fmt", FORMATS)
def test_events_in_record_order(tmp_path, fmt):
    expected = _write(tmp_path, formats=(fmt,))
    got = list(open_log2d(tmp_path / NAMES[fmt]).events())
    assert [k for k, _ in got] == [k for k, _ in expected]
    times = [o.t if k != "imu" else o[0] for k, o in got]
    assert times == pytest.approx([o.t if k != "imu" else o[0] for k, o in expected], abs=1e-9)


@pytest.mark.parametrize("fmt", ("ros1", "ros2"))
def test_bags_replay_in_call_order_with_stamps_going_backwards(tmp_path, fmt):
    r = np.ones(3, np.float32)
    with LogWriter2D(tmp_path, formats=(fmt,)) as w:
        w.scan(Scan(10.0, 0.0, 0.1, r))
        w.imu(10.01, [0, 0, 0], [0, 0, 9.8])
        w.scan(Scan(9.5, 0.0, 0.1, r))        # the clock jumps back
        w.fix(Fix(9.6, 60.0, 25.0))
        w.scan(Scan(10.1, 0.0, 0.1, r))
    got = list(open_log2d(tmp_path / NAMES[fmt]).events())
    assert [k for k, _ in got] == ["scan", "imu", "scan", "fix", "scan"]
    assert [o.t if k != "imu" else o[0] for k, o in got] == pytest.approx([10.0, 10.01, 9.5, 9.6, 10.1])


def _bag(path, ros2, lasers: dict, extra=("fix", "imu")):
    """A bag with LaserScan topics ``{topic: n_messages}`` (and one fix/imu each)."""
    b = _BagOut(path, ros2, {"scan": "/unused", "fix": "/gps", "imu": "/imu"},
                {"scan": "laser", "fix": "gnss", "imu": "imu"})
    ns = 1
    for topic, n in lasers.items():
        b.conns["scan"] = b.writer.add_connection(topic, LASERSCAN, typestore=b.ts)
        for i in range(n):
            b.scan(ns, Scan(1.0 + i, 0.0, 0.1, np.full(4, float(len(topic)), np.float32)))
            ns += 1
    if "fix" in extra:
        b.fix(ns, Fix(2.0, 60.0, 25.0))
    if "imu" in extra:
        b.imu(ns + 1, 2.0, np.zeros(3), np.zeros(3))
    b.close()
    return path


@pytest.mark.parametrize("ros2", (False, True))
def test_topics_by_type_busiest_wins_or_named(tmp_path, ros2):
    p = _bag(tmp_path / ("b" if ros2 else "b.bag"), ros2, {"/front": 3, "/rear/scan": 5})
    log = open_log2d(p)
    assert (log.laser_topic, log.n_scans, log.gnss_topic, log.imu_topic) == ("/rear/scan", 5, "/gps", "/imu")
    log = open_log2d(p, laser_topic="/front")
    assert (log.laser_topic, log.n_scans) == ("/front", 3)
    assert [s.ranges[0] for s in log.scans()] == [6.0] * 3
    with pytest.raises(InputError, match=r"no topic '/nope' \(topics: /front \[sensor_msgs/msg/LaserScan\]"):
        open_log2d(p, laser_topic="/nope")
    with pytest.raises(InputError, match="topic '/imu' is sensor_msgs/msg/Imu, not sensor_msgs/msg/LaserScan"):
        open_log2d(p, laser_topic="/imu")
    with pytest.raises(InputError, match="topic '/front' is sensor_msgs/msg/LaserScan, not sensor_msgs/msg/NavSatFix"):
        open_log2d(p, gnss_topic="/front")


def test_optional_streams_may_be_missing(tmp_path):
    log = open_log2d(_bag(tmp_path / "a.bag", False, {"/scan": 2}, extra=()))
    assert log.gnss_topic is None and log.imu_topic is None
    assert log.fixes() == [] and log.imu() is None
    assert [k for k, _ in log.events()] == ["scan", "scan"]
    csv = tmp_path / "csv"
    _write(tmp_path / "w", formats=("csv",))
    csv.mkdir()
    (csv / "laser.csv").write_text((tmp_path / "w" / "csv" / "laser.csv").read_text())
    log = open_log2d(csv / "laser.csv")  # the file names its folder
    assert (log.kind, log.n_scans, log.gnss_topic, log.imu_topic) == ("csv", 3, None, None)
    assert log.fixes() == [] and log.imu() is None
    assert [k for k, _ in log.events()] == ["scan"] * 3


def test_input_errors(tmp_path):
    def err(path, **kw):
        with pytest.raises(InputError) as e:
            open_log2d(path, **kw)
        assert str(path) in str(e.value)
        return e.value.problem

    assert err(tmp_path / "missing.bag") == "no such file or folder"
    (tmp_path / "empty").mkdir()
    assert "not a 2D-laser log: expected a ROS 1 .bag file, a ROS 2 bag folder" in err(tmp_path / "empty")
    (tmp_path / "x.txt").write_text("hello")
    assert "not a 2D-laser log" in err(tmp_path / "x.txt")
    (tmp_path / "x.db3").write_text("")
    assert "open the ROS 2 bag folder that holds it" in err(tmp_path / "x.db3")
    out = tmp_path / "out"
    _write(out, formats=("ros1", "csv"))
    assert "it holds log.bag, csv: open one of them" in err(out)
    # corrupt bags: garbage, a truncated recording, a damaged ROS 2 folder
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    assert "not a readable ROS bag" in err(tmp_path / "junk.bag")
    data = (out / "log.bag").read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[:len(data) // 2])
    assert "not a readable ROS bag" in err(tmp_path / "cut.bag")
    (tmp_path / "r2").mkdir()
    (tmp_path / "r2" / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    assert "not a readable ROS bag" in err(tmp_path / "r2")
    _write(tmp_path / "r2ok", formats=("ros2",))
    db = tmp_path / "r2ok" / "log_ros2" / "log_ros2.db3"
    db.write_bytes(db.read_bytes()[:4096] + b"\xff" * 4096)
    assert "database disk image is malformed" in err(tmp_path / "r2ok" / "log_ros2")
    # no LaserScan topic: the topics found are listed
    b = _BagOut(tmp_path / "nolaser.bag", False, {"scan": "/s", "fix": "/gps", "imu": "/imu"},
                {"scan": "laser", "fix": "gnss", "imu": "imu"})
    b.fix(1, Fix(1.0, 60.0, 25.0))
    b.writer.close()
    assert err(tmp_path / "nolaser.bag") == ("the LaserScan topic /s has no messages (topics: /gps "
                                             "[sensor_msgs/msg/NavSatFix], /imu [sensor_msgs/msg/Imu], "
                                             "/s [sensor_msgs/msg/LaserScan])")
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(tmp_path / "imuonly.bag") as w:
        w.add_connection("/imu", IMU, typestore=ts)
    assert err(tmp_path / "imuonly.bag") == ("no sensor_msgs/msg/LaserScan topic "
                                             "(topics: /imu [sensor_msgs/msg/Imu])")


def test_corrupt_bag_body_is_an_input_error(tmp_path):
    _write(tmp_path, formats=("ros1",))
    data = bytearray((tmp_path / "log.bag").read_bytes())
    start = data.index(b"laser", 200) + 40   # inside the first messages
    data[start:start + 3000] = b"\xff" * 3000
    (tmp_path / "bad.bag").write_bytes(bytes(data))
    with pytest.raises(InputError, match="bad.bag: (corrupt bag after|not a readable ROS bag)"):
        list(open_log2d(tmp_path / "bad.bag").events())


@pytest.fixture
def csv_dir(tmp_path):
    _write(tmp_path, formats=("csv",))
    return tmp_path / "csv"


def _edit(path: Path, lineno: int, fn):
    lines = path.read_text().split("\n")
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines))


@pytest.mark.parametrize("name,column", [("laser.csv", "range_max_m"), ("gnss.csv", "lat_deg"),
                                         ("imu.csv", "acc_z_m_s2")])
def test_csv_missing_column(csv_dir, name, column):
    _edit(csv_dir / name, 1, lambda h: h.replace(column, "oops"))
    with pytest.raises(InputError, match=f"{name}: missing column\\(s\\) {column} \\(header: t,"):
        open_log2d(csv_dir)


def test_csv_malformed_rows_name_the_line(csv_dir):
    laser = csv_dir / "laser.csv"
    _edit(laser, 3, lambda row: row.replace("12.346", "12.3x6", 1))
    log = open_log2d(csv_dir)
    with pytest.raises(InputError, match=r"laser.csv: line 3: r_1 = '12.3x6' is not a number"):
        list(log.scans())
    _edit(laser, 3, lambda row: row.replace("12.3x6", "12.346"))
    _edit(laser, 2, lambda row: row + ",1.0")
    with pytest.raises(InputError, match=r"laser.csv: line 2: 362 ranges, but the header has 361"):
        list(open_log2d(csv_dir).scans())
    _edit(laser, 2, lambda row: row[:-4])
    _edit(laser, 3, lambda row: "1000.04,abc" + row[row.index(",", 8):])
    with pytest.raises(InputError, match=r"laser.csv: line 3: angle_min_deg = 'abc' is not a number"):
        list(open_log2d(csv_dir).events())
    _edit(laser, 3, lambda row: "1000.04,1")
    with pytest.raises(InputError, match=r"laser.csv: line 3: 2 cells, expected at least 5"):
        list(open_log2d(csv_dir).scans())
    _edit(csv_dir / "gnss.csv", 3, lambda row: row.replace("60.1234568", "N60.1"))
    with pytest.raises(InputError, match=r"gnss.csv: line 3: lat_deg = 'N60.1' is not a number"):
        open_log2d(csv_dir).fixes()
    _edit(csv_dir / "imu.csv", 4, lambda row: row + ",7")
    with pytest.raises(InputError, match=r"imu.csv: line 4: 8 cells, the header has 7"):
        open_log2d(csv_dir).imu()
    (csv_dir / "laser.csv").write_text(laser.read_text().split("\n")[0] + "\n")
    with pytest.raises(InputError, match="laser.csv: no scans"):
        open_log2d(csv_dir)


def test_csv_beam_counts_per_row_and_angle_max(tmp_path):
    (tmp_path / "laser.csv").write_text(
        "t,angle_min_deg,angle_max_deg,angle_increment_deg,range_min_m,range_max_m,r_0,r_1,r_2,r_3,r_4\n"
        "0.5,-1.0,1.0,0.5,0.1,30,1,2,,4,5\n"
        "\n"                                           # a blank line is skipped
        "0.6,-1.0,0.0,0.5,0.1,30,1,2,3\n"
        "0.7,-1.0,,1.0,0.1,30,1\n"                     # no angle_max: the cells count
        "0.8,-1.0,1.0,0.5,0.1,30,1,2,3\n")
    log = open_log2d(tmp_path)
    assert log.n_scans == 4
    it = log.scans()
    got = [next(it) for _ in range(3)]
    assert [len(s.ranges) for s in got] == [5, 3, 1]
    np.testing.assert_allclose(got[0].angles()[[0, -1]], np.radians([-1.0, 1.0]))
    assert np.isposinf(got[0].ranges[2])
    with pytest.raises(InputError, match=r"laser.csv: line 6: 3 ranges, but angle_min/max/increment say 5"):
        next(it)


def test_a_failed_run_leaves_no_partial_outputs(tmp_path):
    (tmp_path / "truth.csv").write_text("kept")
    with pytest.raises(RuntimeError):
        with LogWriter2D(tmp_path) as w:
            w.scan(_scans()[0])
            raise RuntimeError("simulator crashed")
    assert [p.name for p in tmp_path.iterdir()] == ["truth.csv"]


def test_a_long_log_streams_through_every_format(tmp_path):
    rng = np.random.default_rng(5)
    n, beams = 2000, 361
    first = last = None
    with LogWriter2D(tmp_path) as w:
        for i in range(n):
            r = rng.uniform(0.5, 40.0, beams).astype(np.float32)
            r[rng.random(beams) < 0.2] = np.inf
            s = Scan(i / 25, -np.pi / 2, INC, r, 0.05, 40.0, 0.04)
            w.scan(s)
            w.imu(i / 25 + 0.02, rng.normal(size=3), rng.normal(size=3))
            if i % 5 == 0:
                w.fix(Fix(i / 25 + 0.01, 60 + 1e-6 * i, 25.0, 100.0, 2))
            first = first or s
            last = s
    for fmt in FORMATS:
        log = open_log2d(tmp_path / NAMES[fmt])
        assert log.n_scans == n
        k = c = 0
        for kind, obj in log.events():
            c += 1
            if kind == "scan":
                ref = first if k == 0 else last if k == n - 1 else None
                if ref is not None:
                    np.testing.assert_allclose(obj.ranges, ref.ranges, atol=5e-4 + 1e-6)
                assert obj.t == pytest.approx(k / 25, abs=1e-9)
                k += 1
        assert (k, c) == (n, n + n + n // 5)
        assert len(log.fixes()) == n // 5 and len(log.imu()) == n
