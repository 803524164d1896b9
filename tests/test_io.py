"""LAS/LAZ/PLY round trips keep float64 precision at UTM size; bad files give clear errors."""
import laspy
import numpy as np
import pytest

from stemmap.cloud import Cloud
from stemmap.errors import InputError
from stemmap.io import read_cloud, write_cloud
from conftest import REAL_LAZ


def utm_cloud(n=5000, seed=0):
    rng = np.random.default_rng(seed)
    off = np.array([512_345.0, 5_123_456.0, 812.0])
    xyz = rng.uniform(0, 30, (n, 3))
    xyz = np.round(xyz, 4)
    return Cloud(xyz, off, {"intensity": rng.integers(0, 65535, n).astype(np.uint16),
                            "tree_id": rng.integers(0, 50, n).astype(np.uint32)}, "EPSG:32633")


@pytest.mark.parametrize("suffix", [".las", ".laz", ".ply"])
def test_roundtrip_keeps_utm_precision(tmp_path, suffix):
    c = utm_cloud()
    p = tmp_path / f"c{suffix}"
    write_cloud(p, c)
    r = read_cloud(p)
    assert len(r) == len(c)
    err = np.abs(r.absolute - c.absolute).max()
    assert err < 1e-4 + 1e-9  # 0.1 mm scale in LAS, exact float64 in PLY
    assert np.array_equal(r.attrs["tree_id"].astype(int), c.attrs["tree_id"].astype(int))
    if suffix != ".ply":
        assert r.crs is not None and "32633" in r.crs or "UTM zone 33N" in r.crs


def test_reads_las_12_real_file():
    c = read_cloud(REAL_LAZ)
    assert len(c) == 114024
    a = c.absolute
    assert 49.0 < a[:, 2].min() < 49.1 and 69.3 < a[:, 2].max() < 69.4
    assert 0 <= a[:, 0].min() and a[:, 0].max() <= 10.0


def test_reads_las_13(tmp_path):
    hdr = laspy.LasHeader(point_format=3, version="1.3")
    hdr.scales = [0.001] * 3
    las = laspy.LasData(hdr)
    las.x = np.array([1.0, 2.0, 3.0])
    las.y = np.array([1.0, 2.0, 3.0])
    las.z = np.array([1.0, 2.0, 3.5])
    p = tmp_path / "v13.las"
    las.write(str(p))
    assert np.allclose(read_cloud(p).absolute[:, 2], [1, 2, 3.5])


@pytest.mark.parametrize("content,msg", [
    (None, "file not found"), (b"", "file is empty"), (b"hello world, not a cloud" * 10, "not a LAS/LAZ"),
    (b"LASF" + b"\0" * 50, "not a readable LAS/LAZ"),
])
def test_bad_files_name_file_and_problem(tmp_path, content, msg):
    p = tmp_path / "bad.laz"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(InputError) as e:
        read_cloud(p)
    assert str(p) in str(e.value) and msg in str(e.value)


def test_empty_las_and_nan_ply(tmp_path):
    p = tmp_path / "empty.laz"
    write_cloud(p, Cloud(np.zeros((0, 3))))
    with pytest.raises(InputError, match="no points"):
        read_cloud(p)
    c = Cloud(np.array([[0, 0, 0], [np.nan, 1, 1], [1, 1, 1.0]]))
    q = tmp_path / "nan.ply"
    write_cloud(q, c)
    with pytest.raises(InputError, match="1 of 3 points have NaN"):
        read_cloud(q)


def test_ascii_ply(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                 "property float z\nproperty uchar red\nend_header\n1 2 3 255\n4 5 6 0\n")
    c = read_cloud(p)
    assert np.allclose(c.xyz, [[1, 2, 3], [4, 5, 6]]) and list(c.attrs["red"]) == [255, 0]
