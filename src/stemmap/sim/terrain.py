"""Simulated ground: a sloped plane, low-frequency undulation, micro-relief and litter.

The ground is a height field ``z = g(x, y)`` in the world frame (x rises up the slope).
It is the sum of

1. the plane ``z = tan(slope) * x``,
2. an undulation: a few low-frequency sinusoids (wavelengths 6–25 m), amplitude 0.1–0.3 m,
3. micro-relief: Gaussian-correlated noise, σ ≈ 2 cm, correlation length ≈ 15 cm,
4. litter: sparse lumps (moss hummocks, needle and cone heaps) 3–10 cm high.

Parts 1+2 are the *smooth* ground (what a DTM should recover); 1–4 the *surface* the laser
hits. Both are rasterised on a fine grid and read back by bilinear interpolation, so the ray
caster and the truth files use the very same surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter


@dataclass
class Terrain:
    """A rasterised ground surface (world frame, metres)."""
    slope_deg: float
    x0: float
    y0: float
    dx: float
    z: np.ndarray         # (ny, nx) surface heights incl. micro-relief and litter
    z_smooth: np.ndarray  # (ny, nx) plane + undulation
    bound_m: float        # max |surface - plane|, for the ray caster's slab test
    waves: np.ndarray     # (k, 4) undulation sinusoids: amplitude, kx, ky, phase

    @property
    def tan_slope(self) -> float:
        return float(np.tan(np.radians(self.slope_deg)))

    def plane_z(self, xy: np.ndarray) -> np.ndarray:
        return self.tan_slope * np.asarray(xy)[..., 0]

    def _bilinear(self, grid: np.ndarray, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        ny, nx = grid.shape
        fx = np.clip((xy[..., 0] - self.x0) / self.dx, 0, nx - 1.000001)
        fy = np.clip((xy[..., 1] - self.y0) / self.dx, 0, ny - 1.000001)
        ix = fx.astype(np.intp)
        iy = fy.astype(np.intp)
        ax = fx - ix
        ay = fy - iy
        z00 = grid[iy, ix]
        z01 = grid[iy, ix + 1]
        z10 = grid[iy + 1, ix]
        z11 = grid[iy + 1, ix + 1]
        return (z00 * (1 - ax) + z01 * ax) * (1 - ay) + (z10 * (1 - ax) + z11 * ax) * ay

    def z_at(self, xy: np.ndarray) -> np.ndarray:
        """Surface height (what the laser hits) at horizontal positions ``xy`` (..., 2)."""
        return self._bilinear(self.z, xy)

    def z_smooth_at(self, xy: np.ndarray) -> np.ndarray:
        """Smooth ground height (plane + undulation) at ``xy``."""
        return self._bilinear(self.z_smooth, xy)

    def normal_at(self, xy: np.ndarray, h: float | None = None) -> np.ndarray:
        """Unit surface normals from central differences of the surface."""
        h = self.dx if h is None else h
        xy = np.asarray(xy, dtype=float)
        ex = np.array([h, 0.0])
        ey = np.array([0.0, h])
        gx = (self.z_at(xy + ex) - self.z_at(xy - ex)) / (2 * h)
        gy = (self.z_at(xy + ey) - self.z_at(xy - ey)) / (2 * h)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def undulation(xy: np.ndarray, waves: np.ndarray) -> np.ndarray:
    """Step 2: sum of sinusoids; ``waves`` rows are (amplitude, kx, ky, phase)."""
    z = np.zeros(xy.shape[:-1])
    for a, kx, ky, ph in waves:
        z += a * np.sin(kx * xy[..., 0] + ky * xy[..., 1] + ph)
    return z


def smooth_raster(slope_deg: float, waves: np.ndarray, x0: float, y0: float, dx: float,
                  shape: tuple[int, int]) -> np.ndarray:
    """Steps 1+2 on the raster: plane + undulation at the grid nodes."""
    ny, nx = shape
    X, Y = np.meshgrid(x0 + dx * np.arange(nx), y0 + dx * np.arange(ny))
    return np.tan(np.radians(slope_deg)) * X + undulation(np.stack([X, Y], axis=-1), waves)


def make_terrain(rng: np.random.Generator, extent: tuple[float, float, float, float],
                 slope_deg: float = 30.0, undulation_m: float | None = None,
                 micro_m: float = 0.02, litter: bool = True, dx: float = 0.05) -> Terrain:
    """Build the ground over ``extent`` = (xmin, xmax, ymin, ymax) (world frame).

    ``undulation_m``: total amplitude of the low-frequency sinusoids (default random 0.1–0.3 m);
    ``micro_m``: σ of the micro-relief; ``litter``: add litter lumps.
    """
    xmin, xmax, ymin, ymax = extent
    nx = int(np.ceil((xmax - xmin) / dx)) + 1
    ny = int(np.ceil((ymax - ymin) / dx)) + 1
    xs = xmin + dx * np.arange(nx)
    ys = ymin + dx * np.arange(ny)
    X, Y = np.meshgrid(xs, ys)

    amp = rng.uniform(0.1, 0.3) if undulation_m is None else float(undulation_m)
    k = 4
    lam = rng.uniform(6.0, 25.0, k)
    ang = rng.uniform(0, 2 * np.pi, k)
    share = rng.dirichlet(np.ones(k))
    waves = np.column_stack([amp * share, 2 * np.pi / lam * np.cos(ang),
                             2 * np.pi / lam * np.sin(ang), rng.uniform(0, 2 * np.pi, k)])
    z_smooth = smooth_raster(slope_deg, waves, xmin, ymin, dx, X.shape)

    # Step 3: micro-relief, σ = micro_m, correlation ≈ 3 cells
    micro = np.zeros_like(X)
    if micro_m > 0:
        micro = gaussian_filter(rng.standard_normal(X.shape), 3.0 / (dx / 0.05), mode="wrap")
        micro *= micro_m / (micro.std() + 1e-12)
    # Step 4: litter lumps (Gaussian bumps), ~0.3 per m²
    lumps = np.zeros_like(X)
    if litter:
        area = (xmax - xmin) * (ymax - ymin)
        n = rng.poisson(0.3 * area)
        cx = rng.uniform(xmin, xmax, n)
        cy = rng.uniform(ymin, ymax, n)
        hgt = rng.uniform(0.03, 0.10, n)
        rad = rng.uniform(0.08, 0.25, n)
        for x, y, h, r in zip(cx, cy, hgt, rad):  # loop over lumps, each touches a small window
            i0, i1 = np.searchsorted(xs, [x - 3 * r, x + 3 * r])
            j0, j1 = np.searchsorted(ys, [y - 3 * r, y + 3 * r])
            if i1 <= i0 or j1 <= j0:
                continue
            d2 = (X[j0:j1, i0:i1] - x) ** 2 + (Y[j0:j1, i0:i1] - y) ** 2
            lumps[j0:j1, i0:i1] = np.maximum(lumps[j0:j1, i0:i1], h * np.exp(-d2 / (2 * (r / 2) ** 2)))
    z = z_smooth + micro + lumps
    plane = np.tan(np.radians(slope_deg)) * X
    bound = float(np.abs(z - plane).max()) + 0.01
    return Terrain(float(slope_deg), float(xmin), float(ymin), float(dx), z, z_smooth, bound, waves)
