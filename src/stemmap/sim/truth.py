"""Reading a simulation's truth back (for evaluation and tests; never for the algorithms)."""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .terrain import Terrain, smooth_raster


@dataclass
class Truth:
    """The truth of one simulated scenario, in the output frame (station_01's)."""
    trees: list[dict]
    saplings: list[dict]
    stations: list[dict]
    matrices: list[np.ndarray]      # station k -> output frame (4x4)
    terrain: Terrain                # the world raster
    T_world_to_out: np.ndarray

    def _to_world(self, xy: np.ndarray) -> tuple[np.ndarray, float]:
        """World xy of output-frame ``xy`` and the z shift world -> output (the frames differ by
        a heading and a translation only: both are levelled)."""
        T = np.linalg.inv(self.T_world_to_out)
        xy = np.asarray(xy, float).reshape(-1, 2)
        w = xy @ T[:2, :2].T + T[:2, 3]
        return w, float(self.T_world_to_out[2, 3])

    def ground_z(self, xy: np.ndarray, smooth: bool = True) -> np.ndarray:
        """True ground height at output-frame ``xy`` (smooth: plane + undulation; else the
        surface the laser hits, with micro-relief and litter)."""
        w, dz = self._to_world(xy)
        z = self.terrain.z_smooth_at(w) if smooth else self.terrain.z_at(w)
        return z + dz


def _read(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = []
        for r in csv.DictReader(f):
            d = {}
            for k, v in r.items():
                try:
                    d[k] = float(v) if v != "" else None
                except ValueError:
                    d[k] = v
            rows.append(d)
    return rows


def load_truth(out_dir: str | Path) -> Truth:
    """Load truth_trees.csv, truth_saplings.csv, truth_stations.csv and truth_ground.npz."""
    out = Path(out_dir)
    stations = _read(out / "truth_stations.csv")
    mats = [np.array([[s[f"m{r}{c}"] for c in range(4)] for r in range(4)]) for s in stations]
    g = np.load(out / "truth_ground.npz")
    x0, y0, dx, slope = float(g["x0"]), float(g["y0"]), float(g["dx"]), float(g["slope_deg"])
    zs = smooth_raster(slope, g["waves"], x0, y0, dx, g["relief_mm"].shape)
    ter = Terrain(slope, x0, y0, dx, zs + g["relief_mm"] / 1000.0, zs, 0.0, g["waves"])
    return Truth(_read(out / "truth_trees.csv"), _read(out / "truth_saplings.csv"), stations, mats, ter,
                 g["T_world_to_out"])


def shared_trees(out_dir: str | Path, station_a: str, station_b: str, min_points_bh: int = 10) -> list[int]:
    """Tree ids that both stations saw with at least ``min_points_bh`` stem points 1.0–1.6 m
    above the ground (from truth_visibility.csv)."""
    seen: dict[str, set[int]] = {station_a: set(), station_b: set()}
    for r in _read(Path(out_dir) / "truth_visibility.csv"):
        if r["station"] in seen and (r["n_points_bh"] or 0) >= min_points_bh:
            seen[r["station"]].add(int(r["tree_id"]))
    return sorted(seen[station_a] & seen[station_b])
