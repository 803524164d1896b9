"""Cloud: float64 xyz relative to an origin offset, named per-point attributes and a CRS.

Coordinates of UTM size (millions of metres) keep their precision because the points are
stored relative to ``offset``; ``xyz + offset`` are the file's coordinates.
"""
from __future__ import annotations

import datetime
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Cloud:
    xyz: np.ndarray  # (N, 3) float64, relative to offset
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    attrs: dict[str, np.ndarray] = field(default_factory=dict)
    crs: str | None = None  # WKT or "EPSG:xxxx"
    source: str = ""
    date: "datetime.date | None" = None  # the survey date (LAS header creation date), when known

    def __post_init__(self):
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        self.offset = np.asarray(self.offset, dtype=np.float64).reshape(3)
        for k, v in self.attrs.items():
            if len(v) != len(self.xyz):
                raise ValueError(f"attribute {k!r} has {len(v)} values for {len(self.xyz)} points")

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def absolute(self) -> np.ndarray:
        """Coordinates in the file's frame (float64)."""
        return self.xyz + self.offset

    def subset(self, mask_or_index) -> "Cloud":
        """A new cloud with the selected points (boolean mask or index array)."""
        return Cloud(self.xyz[mask_or_index], self.offset.copy(),
                     {k: v[mask_or_index] for k, v in self.attrs.items()}, self.crs, self.source, self.date)

    def transformed(self, T: np.ndarray) -> "Cloud":
        """Apply a 4x4 rigid transform to the local coordinates (offset unchanged)."""
        xyz = self.xyz @ T[:3, :3].T + T[:3, 3]
        return Cloud(xyz, self.offset.copy(), dict(self.attrs), self.crs, self.source, self.date)

    @staticmethod
    def concat(clouds: list["Cloud"]) -> "Cloud":
        """Concatenate clouds that share an offset; attributes present in all are kept."""
        if not clouds:
            return Cloud(np.zeros((0, 3)))
        off = clouds[0].offset
        keys = set(clouds[0].attrs)
        for c in clouds[1:]:
            keys &= set(c.attrs)
        xyz = np.vstack([c.xyz + (c.offset - off) for c in clouds])
        attrs = {k: np.concatenate([c.attrs[k] for c in clouds]) for k in sorted(keys)}
        dates = [c.date for c in clouds if c.date is not None]
        return Cloud(xyz, off.copy(), attrs, clouds[0].crs, clouds[0].source, max(dates) if dates else None)
