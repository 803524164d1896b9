"""Every tunable with its default, unit and validation; loadable from TOML (``--config``).

A TOML file holds any subset of the sections below, e.g.::

    [measure]
    breast_height_m = 1.3
    [registration]
    pair_tolerance_m = 0.10

Defaults adapt to the data where a fixed number would not generalise: a value of ``0`` for a
size marked "auto" means "derive from the point spacing of the cloud".
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import StemmapError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class TerrainConfig(_Section):
    """Slope ground: grid minima, robust filtering, Delaunay surface (terrain.py); or the
    handheld-MLS reference's single RANSAC plane."""
    method: Literal["model", "ransac-plane"] = Field("model", description="ground: 'model' (the terrain model: TIN of robust grid minima, for uneven and sloped ground) or 'ransac-plane' (one RANSAC plane through the grid minima, the handheld-MLS reference's ground removal)")
    plane_threshold_m: float = Field(0.15, gt=0, description="ransac-plane: grid minima within this distance of a plane hypothesis are its inliers, m")
    cell_size_m: float = Field(0.0, ge=0, description="grid cell for ground minima, m (0 = auto from density)")
    max_slope_deg: float = Field(50.0, gt=0, lt=90, description="steepest ground accepted between neighbouring cells, degrees")
    outlier_m: float = Field(0.3, gt=0, description="a cell minimum this far off the local ground surface is rejected, m")
    fit_points: int = Field(2_000_000, ge=1000, description="the ground is fitted to a random subset of at most this many points (count; the heights of all points are computed)")
    refine_band_m: float = Field(0.06, ge=0, description="ground vertices move to the mean of the returns within this band of the surface, m (0 = keep the minima)")


class StemsConfig(_Section):
    """Trunk detection (stems/detect.py)."""
    min_dbh_cm: float = Field(7.0, ge=0, description="smallest stem diameter reported, cm")
    max_dbh_cm: float = Field(150.0, gt=0, description="largest stem diameter accepted, cm")
    slice_low_m: float = Field(1.0, ge=0, description="bottom of the detection slice above ground, m")
    slice_high_m: float = Field(1.6, gt=0, description="top of the detection slice above ground, m")
    upper_slices_top_m: float = Field(4.6, ge=0, description="stems hidden at breast height (shrubs, neighbours) are looked for in slices of the detection slice's thickness every 1 m above it, up to this height above ground, m (0 = off)")
    cluster_distance_m: float = Field(0.0, ge=0, description="Euclidean clustering distance, m (0 = auto from density)")
    min_points: int = Field(0, ge=0, description="fewest points of a stem in the slice (0 = auto from density)")
    polar_bins_per_deg: float = Field(2.0, gt=0, description="station map: angular bins per degree of the (log R, θ) histogram")
    polar_log_bin: float = Field(0.01, gt=0, description="station map: bin width in ln(R) of the (log R, θ) histogram")


class MeasureConfig(_Section):
    """Stem measurement (stems/measure.py)."""
    breast_height_m: float = Field(1.3, gt=0, description="height of the DBH measurement above the local ground, m")
    dbh_slice_m: float = Field(0.1, gt=0, description="half-thickness of the slice for the DBH circle fit, m")
    outlier_sigma: float = Field(2.5, gt=0, description="circle-fit outlier rejection threshold, multiples of σ")
    taper_step_m: float = Field(0.5, gt=0, description="vertical spacing of the diameters that define the taper, m")
    track_step_m: float = Field(0.25, gt=0, description="vertical spacing of the thin slices that follow the stem axis, m")
    crown_gap_m: float = Field(0.15, gt=0, description="crown base: points farther than this beyond the stem surface count as branches/crown, m")
    crown_fraction: float = Field(0.5, gt=0, lt=1, description="crown base: the branch fraction of a slice's points that marks the crown, 0..1")
    reference_slices_m: list[list[float]] = Field(  # (lists, not tuples: `stemmap config` prints TOML)
        [[1.0, 1.1], [1.1, 1.2], [1.2, 1.4]],
        description="reference (handheld-MLS) method: pass-through slices (from, to) above the local ground, m; each tree's DBH from the slice with the highest credibility (stems/reference.py)")
    reference_threshold_m: float = Field(0.0, ge=0, description="reference method: RANSAC circle inlier distance, m (0 = auto: 2.5 × the stem's DBH fit residual, from 0.01 m up to the stem's inlier band from the point spacing)")
    divergence_mrad: float = Field(0.0, ge=0, description="full beam divergence of the scanner for the reference DBH's footprint correction, mrad (VLP-16: 3; 0 = no correction; needs the trajectory)")
    divergence_model: Literal["fringe", "nearest"] = Field("fringe", description="footprint correction model (stems/footprint.py): 'fringe' (only beams whose centre misses the stem but whose footprint touches it return the stem: the outer k × range × divergence / 2 of every view's silhouette is left out) or 'nearest' (every return is the nearest surface in the footprint: each point moved back radially)")
    divergence_k: float = Field(1.0, ge=0, description="footprint correction: the footprint's half-width as k × range × divergence / 2 (1 = the 1/e² half-width), dimensionless")

    @field_validator("reference_slices_m")
    @classmethod
    def _slices(cls, v):
        for q in v:
            if len(q) != 2 or not 0 <= q[0] < q[1]:
                raise ValueError(f"slice {q}: needs [from, to] with 0 <= from < to (m)")
        return v


class RegisterConfig(_Section):
    """Station registration (register/*)."""
    pair_tolerance_m: float = Field(0.10, gt=0, description="two stem centres pair when closer than this, m")
    congruence_tolerance_m: float = Field(0.15, gt=0, description="triangle side lengths agree within this, m")
    triangles: int = Field(4000, gt=0, description="random triangle trials per station pair")
    min_pairs: int = Field(4, ge=3, description="fewest paired stems for a consistent match")
    icp_subset: int = Field(60, ge=10, description="current trunk points per ICP restart")
    icp_restarts: int = Field(30, ge=1, description="ICP restarts from random subsets")
    icp_heights_m: tuple[float, float] = Field((0.5, 2.5), description="trunk points between these heights above ground are used by ICP, m")
    joint: bool = Field(True, description="adjust all stations jointly after the pairwise registration")


class OutputConfig(_Section):
    cloud_max_points: int = Field(0, ge=0, description="decimate cloud.laz to at most this many points (0 = keep all)")


class OdometryConfig(_Section):
    """Handheld 16-beam lidar odometry (odometry/*)."""
    min_range_m: float = Field(1.0, ge=0, description="returns closer than this are dropped (the operator carrying the sensor), m")
    max_range_m: float = Field(80.0, gt=0, description="returns farther than this are dropped, m")
    icp_range_m: float = Field(30.0, gt=0, description="the ICP uses returns up to this range and keeps its local map within it (a forest seen by a 16-beam sensor: few useful returns beyond), m")
    voxel_m: float = Field(0.0, ge=0, description="KISS-ICP map voxel, m (0 = auto: from the ranges of the first sweeps)")
    deskew: bool = Field(True, description="correct each sweep for the motion during the revolution (needs per-point times)")
    use_imu: bool = Field(True, description="use the gyro's rotation as the initial guess and for de-skewing, and gravity to level the map")
    map_voxel_m: float = Field(0.01, gt=0, description="map.laz keeps one point per voxel of this size, m")
    loop_closure: bool = Field(True, description="close loops with stems as landmarks and a pose graph")
    loop_submap_m: float = Field(3.0, gt=0, description="loop closure: the walk is cut into submaps of this length walked, each giving a stem map at breast height, m")
    loop_search_m: float = Field(8.0, gt=0, description="loop closure: submaps the odometry puts closer than this, and walked far apart, are matched, m")
    loop_min_pairs: int = Field(5, ge=3, description="loop closure: fewest paired stems for a loop constraint")
    loop_max_drift: float = Field(0.05, gt=0, description="loop closure: a match is rejected when it departs from the odometry by more than this fraction of the distance walked between the submaps (+ a submap length)")


class Slam2DConfig(_Section):
    """The forest machine's 2D-laser tree-landmark SLAM (slam2d/*)."""
    odometry: Literal["icp", "sog", "both"] = Field("icp", description="laser odometry by scan correlation: 'icp' (point-to-line ICP: the least drift on the simulated drives, and the fastest), 'sog' (Sum-of-Gaussians correlation) or 'both' (SoG for the basin, ICP to refine)")
    min_range_m: float = Field(0.5, ge=0, description="returns nearer than this are dropped (the machine itself), m")
    max_range_m: float = Field(40.0, gt=0, description="returns farther than this are dropped (and the scan's own range_max when smaller), m")
    sensor: str = Field("unknown", description="the laser, for its beam and noise from the datasheet (stemmap.sensors: sick-lms1xx, sick-lms5xx, hokuyo-utm-30lx, velodyne-vlp16, ouster-os0, ouster-os1); 'unknown': the beam's exit width and divergence are estimated from the drive")
    divergence_mrad: float | None = Field(None, ge=0, description="the laser beam's full divergence, which makes trunks look wider (default: the sensor's; SICK LMS1xx 15, LMS5xx ≈ 4.7), mrad")
    beam_exit_mm: float | None = Field(None, ge=0, description="the laser beam's width at the window, which makes trunks look wider by about as much (default: the sensor's; SICK LMS1xx ≈ 8), mm")
    noise_m: float | None = Field(None, gt=0, description="range noise σ of the laser (default: the sensor's, 0.01 for 'unknown'), m")
    jump_m: float = Field(0.15, gt=0, description="a range step beyond this (plus the beam spacing's share) separates two objects, m")
    min_dbh_cm: float = Field(5.0, ge=0, description="smallest trunk diameter taken as a tree, cm")
    max_dbh_cm: float = Field(120.0, gt=0, description="largest trunk diameter taken as a tree, cm")
    map_range_m: float = Field(25.0, gt=0, description="new trees are mapped from echoes nearer than this (far echoes are few beams wide), m")
    level_with_imu: bool = Field(True, description="project each scan onto the horizontal with the roll and pitch from the IMU (gyro + accelerometer), when the log has one; off: the scan plane is taken as level")
    diameter_range_m: float = Field(15.0, gt=0, description="a tree's diameter comes from its echoes nearer than this (all of them for a tree never seen that close): far trunks are a few beams wide, m")
    confirm_sightings: int = Field(3, ge=1, description="a tree is confirmed after echoes in this many scans, count")
    keyframe_m: float = Field(0.5, gt=0, description="a keyframe of the map graph every this far driven, m")
    keyframe_deg: float = Field(10.0, gt=0, description="… or turned, degrees")
    batch_gating: bool = Field(True, description="where statistical gating fails, associate groups of echoes by their mutual distances (joint compatibility)")
    ray_casting: bool = Field(True, description="remove mapped trees that more beams pass through than hit")
    max_miss_fraction: float = Field(0.0, ge=0, le=0.5, description="ray casting: a tree is removed when more than this share of the beams through it pass through (0 = auto: four times the laser's own dropout rate, measured on the scans, and at least 0.1; 0.5 = only when more pass through than hit), 0..0.5")
    min_misses: int = Field(4, ge=1, description="ray casting: a tree is removed only after at least this many beams passed through it, count")
    thicket_radius_m: float = Field(1.0, gt=0, description="a mapped tree with many other tree candidates this close, and seen in few scans, is a shrub's twig, m")
    thicket_candidates: int = Field(3, ge=0, description="… this many other candidates (0 = keep every confirmed tree), count")
    max_gap_s: float = Field(0.5, gt=0, description="a longer pause between scans (a sensor that dropped out and came back) makes the SLAM relocalise on its map, s")
    max_speed_m_s: float = Field(3.0, gt=0, description="after such a gap: the fastest the machine may have driven meanwhile, m/s")
    max_turn_deg_s: float = Field(30.0, gt=0, description="… and turned, degrees/s")
    max_gate_m: float = Field(15.0, gt=0, description="batch gating's widest gate (how far a tree may be from where the pose predicts it), m")
    relaxation: bool = Field(True, description="relax the map graph (all keyframe poses and trees, least squares) when a loop closes and at the end")
    loop_age_s: float = Field(30.0, gt=0, description="a loop closes when trees last seen longer ago than this are seen again, s")
    gnss: bool = Field(True, description="match the path to the GNSS fixes for absolute (UTM) coordinates")
    gnss_lever_arm_m: tuple[float, float] | tuple[float, float, float] | None = Field(None, description="the GNSS antenna in the laser's frame (x ahead, y left[, z up]; with a height it is tilted with the machine's roll and pitch), m (unset: from the log's /tf_static or /tf, the NavSatFix's frame in the LaserScan's; 0, 0 when the log has none)")
    gnss_time_offset_s: float | None = Field(None, ge=-0.2, le=0.2, description="the GNSS fixes are stamped this much later than the laser's scans (a receiver's latency: 60–80 ms typically), s; unset = estimated in the fit of the path to the fixes (0 when the drive cannot tell)")
    imu_time_offset_s: float | None = Field(None, ge=-0.2, le=0.2, description="the IMU's samples are stamped this much later than the laser's scans, s; unset = estimated online by correlating the gyro's yaw rate with the laser odometry's")


    @field_validator("sensor")
    @classmethod
    def _known_sensor(cls, v: str) -> str:
        from .errors import StemmapError
        from .sensors import sensor
        try:
            return sensor(v).name
        except StemmapError as exc:
            raise ValueError(str(exc)) from None

    def beam(self) -> dict:
        """The laser's beam and noise: the sensor's datasheet values, overridden by those set
        here (``divergence_mrad``, ``beam_exit_mm``, ``noise_m``)."""
        from .sensors import sensor
        b = sensor(self.sensor)
        return {"sensor": b.name, "exit_mm": b.exit_mm if self.beam_exit_mm is None else self.beam_exit_mm,
                "divergence_mrad": b.divergence_mrad if self.divergence_mrad is None else self.divergence_mrad,
                "noise_m": b.noise_m if self.noise_m is None else self.noise_m,
                "datasheet": {"exit_mm": b.exit_mm, "divergence_mrad": b.divergence_mrad, "noise_m": b.noise_m,
                              "spacing_deg": b.spacing_deg, "source": b.source}}


class Config(_Section):
    terrain: TerrainConfig = TerrainConfig()
    stems: StemsConfig = StemsConfig()
    measure: MeasureConfig = MeasureConfig()
    registration: RegisterConfig = RegisterConfig()
    output: OutputConfig = OutputConfig()
    odometry: OdometryConfig = OdometryConfig()
    slam2d: Slam2DConfig = Slam2DConfig()
    seed: int = Field(0, description="random seed for RANSAC and ICP restarts")
    workers: int = Field(0, ge=0, description="processes for stem detection and measurement (0: one per CPU core, 1: this process only)")


def load_config(path: str | Path | None) -> Config:
    """Defaults, overridden by the TOML file at ``path`` (validated; errors name the file)."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StemmapError(f"{path}: config file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise StemmapError(f"{path}: not valid TOML ({exc})") from None
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise StemmapError(f"{path}: {where}: {first['msg']}") from None
