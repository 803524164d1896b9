"""Tiles: a square grid over the survey, each tile a core and a buffer around it.

A tile's work reads its core plus ``buffer`` metres on every side, so that a stem near the
core's edge is seen whole; a result belongs to the tile whose core holds it (the stem's
centre at breast height), so every stem is counted exactly once (lidR's LAScatalog rule).
Cores are half-open, ``[x0, x1) × [y0, y1)``, and anchored on multiples of the tile size in
the survey's frame: the same grid whatever the files. The outer tiles own everything beyond
their outer edges too (a stem's centre may lie outside the points' bounds, behind its bark).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tile:
    """One tile: ``row``, ``col`` on the grid, its core box and buffer (m, survey frame)."""
    row: int
    col: int
    x0: float
    y0: float
    x1: float
    y1: float
    buffer: float
    outer: tuple[bool, bool, bool, bool] = (False, False, False, False)  # own beyond x0, y0, x1, y1

    @property
    def name(self) -> str:
        return f"tile_{self.row:+04d}_{self.col:+04d}"

    @property
    def box(self) -> tuple[float, float, float, float]:
        """The buffered box the tile reads: (xmin, ymin, xmax, ymax)."""
        b = self.buffer
        return self.x0 - b, self.y0 - b, self.x1 + b, self.y1 + b

    @property
    def core(self) -> tuple[float, float, float, float]:
        return self.x0, self.y0, self.x1, self.y1

    def owns(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Which of the points (x, y) the tile owns: those in its core (half-open), and beyond
        the core's edges that are the survey's."""
        lx, ly, hx, hy = self.outer
        return (((x >= self.x0) | lx) & ((x < self.x1) | hx) & ((y >= self.y0) | ly) & ((y < self.y1) | hy))


def make_tiles(bounds: tuple[float, float, float, float], size: float, buffer: float) -> list[Tile]:
    """The tiles of ``size`` m whose cores cover ``bounds`` (xmin, ymin, xmax, ymax), row by row."""
    if size <= 0:
        raise ValueError("the tile size must be positive")
    xmin, ymin, xmax, ymax = bounds
    c0, c1 = int(np.floor(xmin / size)), int(np.floor(xmax / size))
    r0, r1 = int(np.floor(ymin / size)), int(np.floor(ymax / size))
    return [Tile(r, c, c * size, r * size, (c + 1) * size, (r + 1) * size, buffer,
                 (c == c0, r == r0, c == c1, r == r1))
            for r in range(r0, r1 + 1) for c in range(c0, c1 + 1)]


def boxes_overlap(a, b) -> bool:
    """Whether two boxes (xmin, ymin, xmax, ymax) share any area (or an edge)."""
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]
