"""Randomised simulations: every sensor, mount, timing and stand parameter drawn per run.

A method tuned on one simulated sensor fits that sensor. ``simulate(..., randomize=True)``
draws the scenario's options from the ranges real hardware and stands span (datasheets of
2D lasers, multi-beam lidars and TLS scanners; GNSS receivers under canopy; forest-machine and
handheld mounts; managed stands from sparse to dense, flat to steep), keyed by the seed on a
stream of its own, so the same seed draws the same run. Options given explicitly win over the
draw. The draw is written beside the truth (``truth_draw.json``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import StemmapError
from ..io.atomic import write_text

DRAW_STREAM = 0x5EED_D2A3  # the draw's random stream, apart from the scene's (same seed, other numbers)


@dataclass(frozen=True)
class Uniform:
    lo: float
    hi: float

    def __call__(self, rng: np.random.Generator):
        return float(rng.uniform(self.lo, self.hi))


@dataclass(frozen=True)
class LogUniform:
    """Scale parameters (a divergence, a noise) spread evenly over their orders of magnitude."""
    lo: float
    hi: float

    def __call__(self, rng: np.random.Generator):
        return float(np.exp(rng.uniform(np.log(self.lo), np.log(self.hi))))


@dataclass(frozen=True)
class Choice:
    values: tuple

    def __call__(self, rng: np.random.Generator):
        return self.values[int(rng.integers(len(self.values)))]


@dataclass(frozen=True)
class Mount:
    """A sensor offset in the carrier's frame: ``reach`` m at most horizontally in any
    direction, ``z`` (lo, hi) m vertically."""
    reach: float
    z: tuple[float, float]

    def __call__(self, rng: np.random.Generator):
        d, a = self.reach * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        return (round(float(d * np.cos(a)), 3), round(float(d * np.sin(a)), 3),
                round(float(rng.uniform(*self.z)), 3))


@dataclass(frozen=True)
class Rotated:
    """An IMU mounted at any multiple of 90° in yaw, tilted a few degrees in roll and pitch."""
    tilt_deg: float

    def __call__(self, rng: np.random.Generator):
        return (round(float(rng.uniform(-self.tilt_deg, self.tilt_deg)), 2),
                round(float(rng.uniform(-self.tilt_deg, self.tilt_deg)), 2),
                round(float(90.0 * rng.integers(-1, 3) + rng.uniform(-self.tilt_deg, self.tilt_deg)), 2))


_STAND = {  # undergrowth of managed stands from clean to overgrown, per ha
    "shrubs_per_ha": Uniform(50.0, 600.0),
    "saplings_per_ha": Uniform(30.0, 500.0),
}
_STEMS = {  # butt swell from a slight flare to a spruce's buttress reaching past breast height
    "swell_max": Uniform(0.15, 0.4),
    "swell_m": Uniform(0.3, 1.0),
    "max_lean_deg": Uniform(2.0, 8.0),
}

RANGES: dict[str, dict] = {
    "atv-2d": {
        # the 2D laser: SICK LMS1xx/5xx, Hokuyo, and their likes
        "beam_exit_mm": Uniform(0.0, 15.0),
        "beam_width_mrad": LogUniform(1.0, 20.0),
        "resolution_deg": Choice((0.25, 0.333, 0.5, 0.5, 0.667, 1.0)),
        "noise_m": Uniform(0.005, 0.03),
        "dropout": Uniform(0.0, 0.05),
        # mounts on the machine and the sensors' clocks
        "antenna_offset_m": Mount(3.0, (0.3, 2.5)),
        "imu_rpy_deg": Rotated(5.0),
        "gnss_latency_s": Uniform(0.0, 0.2),
        "scan_stamp_offset_s": Uniform(0.0, 0.03),
        "imu_time_offset_s": Uniform(-0.05, 0.05),
        # a GNSS receiver under canopy, from a good to a poor one
        "gnss_bias_m": Uniform(0.3, 1.5),
        "gnss_white_m": Uniform(0.1, 0.6),
        "gnss_jumps_per_min": Uniform(0.0, 4.0),
        "gnss_outages_per_min": Uniform(0.0, 0.6),
        "gyro_bias_rad_s": LogUniform(0.0005, 0.01),
        "slope_deg": Uniform(0.0, 20.0),
        "stumps_per_ha": Uniform(20.0, 150.0),
        **_STAND,
    },
    "mls-loop": {
        "sensor": Choice(("vlp16", "vlp16", "os0-64", "os1-128")),  # 16, 64 and 128 beams
        "noise_m": Uniform(0.005, 0.03),
        "divergence_mrad": Uniform(1.0, 5.0),
        "imu_rpy_deg": Rotated(5.0),
        "gyro_bias_rad_s": LogUniform(0.001, 0.01),
        "walk_speed_mps": Uniform(0.8, 1.5),
        "sway_deg": Uniform(2.0, 8.0),
        "drift_m": Uniform(0.01, 0.06),
        "drift_deg": Uniform(0.05, 0.3),
        "slope_deg": Uniform(0.0, 29.0),
        "near_stem_shrub_fraction": Uniform(0.1, 0.5),
        **_STAND,
        **_STEMS,
    },
    "tls-slope": {
        "noise_m": LogUniform(0.002, 0.015),
        "divergence_mrad": LogUniform(0.3, 5.0),
        "slope_deg": Uniform(0.0, 40.0),
        "undulation_m": Uniform(0.05, 0.4),
        "near_stem_shrub_fraction": Uniform(0.1, 0.5),
        "pole_height_m": Uniform(0.8, 1.8),
        **_STAND,
        **_STEMS,
    },
}
RANGES["tls-flat"] = {**RANGES["tls-slope"], "slope_deg": Uniform(0.0, 8.0)}


def draw_options(scenario: str, seed: int) -> dict:
    """The scenario's options drawn for ``seed`` (the same seed, the same draw)."""
    if scenario not in RANGES:
        raise StemmapError(f"--randomize is not available for {scenario}; scenarios with drawn sensors and "
                           f"stands: {', '.join(RANGES)}")
    rng = np.random.default_rng([int(seed), DRAW_STREAM])
    out = {}
    for name, dist in RANGES[scenario].items():
        v = dist(rng)
        out[name] = round(v, 6) if isinstance(v, float) else v
    return out


def write_draw(out_dir: str | Path, scenario: str, seed: int, drawn: dict, given: dict) -> Path:
    """``truth_draw.json``: what was drawn, what the user set over it, and what ran."""
    path = Path(out_dir) / "truth_draw.json"
    used = {**drawn, **{k: v for k, v in given.items() if k in drawn}}
    write_text(path, json.dumps({"scenario": scenario, "seed": seed, "drawn": drawn,
                                 "overridden": sorted(k for k in given if k in drawn), "used": used},
                                indent=2, default=str))
    return path


__all__ = ["RANGES", "draw_options", "write_draw"]
