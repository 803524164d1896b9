"""The handheld simulator's spinning lidars: the datasheet table and the Ouster OS scan pattern.

``SENSORS`` gives each model's figures (the VLP-16's are :class:`.velodyne.VLP16`'s defaults);
values marked approximately are a datasheet's typical figure, read from memory, to be checked:

============  =====  ==============  =======  ==========  =======  ===========  ==========
model         beams  vertical FOV    columns  noise σ     diverg.  max range    resolution
============  =====  ==============  =======  ==========  =======  ===========  ==========
vlp16         16     ±15° (2° step)  1800     1.5 cm      3.0 mrad 100 m        2 mm
os0-64        64     ±45° (uniform)  1024     ~1.5 cm     ~3.1     ~50 m        1 mm
os1-128       128    ±22.5°          1024     ~1 cm       ~2.3     ~120 m       1 mm
============  =====  ==============  =======  ==========  =======  ===========  ==========

(Ouster OS0/OS1 datasheets: precision approximately ±1.5–3 cm (OS0) and ±0.7–3 cm (OS1),
divergence approximately 0.18° and 0.13° FWHM, 512/1024/2048 columns at 10 Hz, minimum range
approximately 0.5 m; the same beams and noises as :mod:`stemmap.sensors.table`.)

The Ouster model (sensor frame = ``os_sensor``: x forward, y left, z up): all beams of a column
fire at once, a column every ``period / columns``; the head turns clockwise seen from above
from ``start_azimuth_deg`` (180°: the connector side, behind). Beam ``ring`` 0 is the TOP beam
(elevations descend evenly over the FOV, as the sensor's ``beam_altitude_angles``); each beam
looks ``beam_azimuth_deg`` off its column's azimuth in a four-beam stagger (approximately the
published metadata of OS0/OS1 units: ±4.2°/±1.4° for the OS0, ±2.1°/±0.7° for the OS1).
Left out: the 36 mm lidar-to-sensor offset and the ~16–28 mm beam-origin offset (beams leave
the frame's origin), dual returns, the range-dependent precision.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import StemmapError
from .velodyne import VLP16, Spinning

SENSORS: dict[str, dict] = {
    "vlp16": dict(columns=1800, max_range_m=100.0, noise_m=0.015, divergence_mrad=3.0),
    "os0-64": dict(n_beams=64, fov_deg=90.0, columns=1024, max_range_m=50.0, noise_m=0.015,
                   divergence_mrad=3.1, stagger_deg=(4.2, 1.4, -1.4, -4.2)),
    "os1-128": dict(n_beams=128, fov_deg=45.0, columns=1024, max_range_m=120.0, noise_m=0.01,
                    divergence_mrad=2.3, stagger_deg=(2.1, 0.7, -0.7, -2.1)),
}


@dataclass
class Ouster(Spinning):
    """Settings of an Ouster OS model (:data:`SENSORS` gives the models' values); units in the
    names. ``azimuth_step_deg`` sets the columns (360 / step; the real sensor: 512, 1024, 2048)."""
    model: str = "os0-64"
    n_beams: int = 64
    fov_deg: float = 90.0              # vertical field of view, symmetric about the horizon, degrees
    azimuth_step_deg: float = 360.0 / 1024
    rate_hz: float = 10.0
    max_range_m: float = 50.0
    min_range_m: float = 0.5
    noise_m: float = 0.015
    resolution_m: float = 0.001        # the range field is in mm
    divergence_mrad: float = 3.1
    sub_rays: int = 8
    mix_span_m: float = 1.0
    min_fraction: float = 0.2
    block_deg: float = 10.0
    start_azimuth_deg: float = 180.0
    stagger_deg: tuple = (4.2, 1.4, -1.4, -4.2)  # beam azimuth offsets, repeating by ring, degrees

    def __post_init__(self):
        super().__post_init__()
        self.stagger_deg = tuple(float(v) for v in self.stagger_deg)

    @property
    def elevation_deg(self) -> np.ndarray:
        """Elevation by ring (ring 0 the top beam)."""
        return np.linspace(self.fov_deg / 2, -self.fov_deg / 2, self.n_beams)

    @property
    def beam_azimuth_deg(self) -> np.ndarray:
        return np.resize(np.asarray(self.stagger_deg, float), self.n_beams)

    def pattern(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Beam directions (columns, beams, 3) in the sensor frame, their times (s from the
        first column: a column's beams fire together) and the columns' times."""
        n = self.n_firings
        t_col = np.arange(n) * (self.period_s / n)
        tau = np.repeat(t_col[:, None], self.n_beams, axis=1)
        az = (np.radians(self.start_azimuth_deg) - 2 * np.pi * self.rate_hz * tau
              + np.radians(self.beam_azimuth_deg)[None, :])
        el = np.radians(self.elevation_deg)[None, :]
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), az.shape)], -1)
        return dirs, tau, t_col

    def emission_order(self) -> np.ndarray:
        """Column by column, the beams by ring."""
        return np.arange(self.n_firings * self.n_beams)


AMBIENT_STREAM = 0xA3B1E  # the ambient's random stream (per sweep), apart from the scan's


def ouster_signal(reflectivity: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """The ``intensity`` (signal photons) of returns: falls with range² (1000 × reflectivity at
    ≤ 2 m), saturating at 65535."""
    return np.minimum(4000.0 * reflectivity / np.maximum(range_m, 2.0) ** 2, 65535.0).astype(np.float32)


def ouster_ambient(sensor: Ouster, ring: np.ndarray, column: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The ``ambient`` (near-infrared background, photons) of every pixel (beams × columns): dim
    where a beam met something, the sky bright where an upward beam met nothing."""
    hit = np.zeros((sensor.n_beams, sensor.n_firings), bool)
    hit[ring, column] = True
    up = (sensor.elevation_deg > 0)[:, None]
    return rng.poisson(np.where(~hit & up, 400.0, 30.0)).astype(np.uint16)


def sensor_names() -> list[str]:
    return list(SENSORS)


def make_sensor(name: str, azimuth_step_deg: float | None = None, **settings):
    """The model ``name`` of :data:`SENSORS` with ``settings`` over its datasheet values (None:
    the datasheet's); ``azimuth_step_deg`` None: the model's column count."""
    if name not in SENSORS:
        raise StemmapError(f"unknown sensor {name!r}: choose one of {', '.join(SENSORS)}")
    spec = dict(SENSORS[name])
    cols = spec.pop("columns")
    spec.update({k: v for k, v in settings.items() if v is not None})
    step = 360.0 / cols if azimuth_step_deg is None else float(azimuth_step_deg)
    if name == "vlp16":
        return VLP16(azimuth_step_deg=step, **spec)
    return Ouster(model=name, azimuth_step_deg=step, **spec)


__all__ = ["SENSORS", "Ouster", "make_sensor", "sensor_names", "ouster_signal", "ouster_ambient"]
