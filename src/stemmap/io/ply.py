"""PLY clouds (ascii and binary, float64 or float32 vertices) with numpy only."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cloud import Cloud
from ..errors import InputError
from .atomic import atomic_path

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply(path: str | Path) -> Cloud:
    """Read the vertex element of a PLY file (x, y, z plus any scalar properties)."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise InputError(path, "not a PLY file (no 'ply' magic)")
        fmt, props, n, elem = None, [], 0, None
        for raw in f:
            line = raw.decode("ascii", "replace").split()
            if not line:
                continue
            if line[0] == "format":
                fmt = line[1]
            elif line[0] == "element":
                elem = line[1]
                if elem == "vertex":
                    n = int(line[2])
            elif line[0] == "property" and elem == "vertex":
                if line[1] == "list":
                    raise InputError(path, "list properties on vertices are not supported")
                props.append((line[2], _TYPES.get(line[1])))
            elif line[0] == "end_header":
                break
        else:
            raise InputError(path, "PLY header has no end_header")
        names = [p[0] for p in props]
        if not {"x", "y", "z"} <= set(names):
            raise InputError(path, "PLY vertices lack x, y, z")
        if fmt == "ascii":
            data = np.loadtxt(f, max_rows=n, ndmin=2)
            cols = {nm: data[:, i] for i, nm in enumerate(names)}
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            end = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(nm, end + t) for nm, t in props])
            buf = f.read(n * dt.itemsize)
            if len(buf) < n * dt.itemsize:
                raise InputError(path, "PLY file is truncated")
            arr = np.frombuffer(buf, dtype=dt, count=n)
            cols = {nm: arr[nm] for nm in names}
        else:
            raise InputError(path, f"unknown PLY format {fmt!r}")
    xyz = np.column_stack([cols["x"], cols["y"], cols["z"]]).astype(np.float64)
    attrs = {k: np.asarray(v).copy() for k, v in cols.items() if k not in ("x", "y", "z")}
    return Cloud(xyz, np.zeros(3), attrs, None, str(path))


def write_ply(path: str | Path, cloud: Cloud) -> None:
    """Binary little-endian PLY with float64 absolute coordinates and scalar attributes."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    fields += [(k, np.asarray(v).dtype.newbyteorder("<").str) for k, v in cloud.attrs.items()]
    arr = np.empty(len(cloud), dtype=fields)
    a = cloud.absolute
    arr["x"], arr["y"], arr["z"] = a[:, 0], a[:, 1], a[:, 2]
    for k, v in cloud.attrs.items():
        arr[k] = v
    rev = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
           "f4": "float", "f8": "double", "i8": "double", "u8": "double"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(cloud)}"]
    for nm, t in fields:
        header.append(f"property {rev[np.dtype(t).str[1:]]} {nm}")
    header.append("end_header")
    out = arr
    if any(np.dtype(t).str[1:] in ("i8", "u8") for _, t in fields):
        out = arr.astype([(nm, "<f8" if np.dtype(t).str[1:] in ("i8", "u8") else t) for nm, t in fields])
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(out.tobytes())
