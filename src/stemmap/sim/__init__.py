"""Simulated terrestrial laser scans of real stands with known truth.

``simulate(scenario, out_dir, seed=0, plot=None, **options)`` writes, into ``out_dir``:

- ``station_01.laz`` … — one file per station, each in its own levelled frame (origin at the
  scanner centre, z up, a random heading); attributes ``intensity`` (uint16), ``gps_time`` (s),
- ``truth_trees.csv`` — tree_id, x, y (stem centre at 1.3 m above the local ground), z_ground,
  dbh_cm, height_m, crown_base_m, volume_m3, lean_deg, top_visible, then in_plot (the tally
  plot, radius 20 m), in_belt (the 30 × 10 m belt transect), field_tree (tally tree number),
  height_measured, axis_ratio, bark_mm, crown_radius_m, x_world, y_world; in station_01's frame,
- ``truth_saplings.csv`` (stems below the 7 cm threshold), ``truth_stations.csv`` (station,
  file, x, y, z, yaw_deg, roll_deg, pitch_deg, m00..m33: station → station_01 frame),
- ``truth_ground.npz`` (``slope_deg`` and undulation ``waves`` of the smooth ground, the raster
  ``relief_mm`` (surface − smooth, int8 mm) on ``x0, y0, dx``, ``T_world_to_out``,
  and ``xyz_smooth`` sample points of the smooth ground in the output frame; see
  :func:`load_truth` → ``Truth.ground_z(xy)``),
- ``truth_visibility.csv`` (tree_id, station, distance_m, n_stem_points, n_points_bh,
  arc_deg_bh), ``station_XX_truth.npz`` (per point: kind, obj, range_true, mixed),
  ``truth.json`` (summary).

``date`` (``YYYY-MM-DD``) dates the stations (the LAS creation date, read back as ``Cloud.date``).

The same stand scanned again years later (tls-slope, tls-flat): ``simulate(scenario, out,
grow_years=10, mortality=0.2, ingrowth=0.1, date="2020-06-15")`` writes ``campaign_1/`` (exactly
the plain simulation of the seed and options), ``campaign_2/`` (the stand ``grow_years`` later:
trees grown, a share died (half lie as logs), ingrowth, new undergrowth; as many stations, placed
afresh (``station_shift_m``, ±2 m) with new headings, its own output frame, dated ``date`` +
``grow_years``), ``truth_growth.csv`` (tree_id, status survivor | dead | ingrowth, x_1, y_1, x_2,
y_2 in each campaign's output frame, dbh, height and volume at both dates, in_plot, in_belt,
broken_top) and ``truth_growth.json`` (counts, dates, ``T_2_to_1``: campaign-2 output-frame xy →
campaign-1 output-frame xy, 3 × 3 homogeneous); see :mod:`.growth`.

Scenarios: ``"tls-slope"`` (30°) and ``"tls-flat"`` (2°); ``"mls-loop"``: a handheld VLP-16 +
IMU walked around a plot, written as a ROS 2 bag, a ROS 1 bag, a SLAM-quality map.laz and
the truth (see :mod:`.mls`, options :class:`.mls.MLSOptions`, e.g. ``duration_s``,
``azimuth_step_deg``); ``"atv-2d"``: a forest machine (2D laser, DGPS, IMU) driving a strip-road
loop twice through a 1 ha stand, written as a ROS 1 bag, a ROS 2 bag and a CSV folder with the
truth (see :mod:`.atv`, options :class:`.atv.ATVOptions`, e.g. ``duration_s``); ``"mls-hectare"``: a
backpack/handheld VLP-16 walked in lanes over a whole hectare (``size_m``), up to hundreds of millions
of points (``points``, the target count) written tile by tile into map.laz (or one LAZ per walk tile
with ``split``) in UTM 33N, never holding the whole scene (see :mod:`.hectare`, options
:class:`.hectare.HectareOptions`). ``plot``: tally plot id 1–8,
``None`` (chosen by the seed) or ``"synthetic"``. Options: see :class:`ScenarioOptions`, e.g.
``n_stations``, ``spacing_m``, ``slope_deg``, ``angular_step_deg`` (1.0 = coarse, fast),
``noise_m``, ``max_range_m``, ``station_xy`` (explicit positions, world x up the slope).

What a method must cope with: occlusion (stems, branches, porous crowns, shrubs 0.3–1 m from
a third of the stems, saplings), 30° ground with undulation, micro-relief and litter, stems
leaning up to 5° with elliptic (q 0.9–1) bark-furrowed sections (a perfect circle fit reads
≈ 0.2–0.4 cm under the tally DBH: the furrows are cut into the tape envelope), 1 cm range
noise, a beam footprint growing with range and mixed pixels at stem edges.

A pair of stations sharing only a few trees: place two stations and shorten the range, e.g.
``simulate("tls-flat", out, seed=0, plot=1, station_xy=[(-4, 0), (4, 0)], max_range_m=10,
angular_step_deg=0.5)`` — five trees are seen by both stations (≥ 10 stem points at breast
height each); ``shared_trees(out, "station_01", "station_02")`` lists them (from
``truth_visibility.csv``), so a test can assert the count it relies on.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import StemmapError
from .scenarios import SCENARIOS, ScenarioOptions, run_tls
from .truth import Truth, load_truth, shared_trees

__all__ = ["simulate", "SCENARIOS", "ScenarioOptions", "load_truth", "Truth", "shared_trees"]


def simulate(scenario: str, out_dir: str | Path, seed: int = 0, plot=None, steps=None, grow_years=None,
             mortality=None, ingrowth=None, station_shift_m=None, randomize: bool = False, **options) -> dict:
    """Simulate ``scenario`` into ``out_dir`` (deterministic from ``seed``); returns the summary
    with ``paths`` (stations or the log, truth files), points per station or sweep and the run
    time. ``steps``: a ``progress.Steps`` that shows the progress. ``grow_years`` (TLS scenarios):
    two campaigns that many years apart (``mortality``, ``ingrowth``: fractions of the trees;
    ``station_shift_m``; see :func:`.growth.run_tls_growth`). ``randomize``: the sensor, mount,
    timing and stand options drawn for the seed (:mod:`.randomize`; ``options`` override the
    draw), written to ``truth_draw.json``."""
    if randomize:
        from .randomize import draw_options, write_draw
        drawn = draw_options(scenario, seed)
        summary = simulate(scenario, out_dir, seed=seed, plot=plot, steps=steps, grow_years=grow_years,
                           mortality=mortality, ingrowth=ingrowth, station_shift_m=station_shift_m,
                           **{**drawn, **options})
        summary.setdefault("paths", {})["truth_draw"] = str(write_draw(out_dir, scenario, seed, drawn, options))
        summary["draw"] = {**drawn, **{k: v for k, v in options.items() if k in drawn}}
        return summary
    growth = {k: v for k, v in (("mortality", mortality), ("ingrowth", ingrowth),
                                ("station_shift_m", station_shift_m)) if v is not None}
    if grow_years is not None:
        if scenario in SCENARIOS and SCENARIOS[scenario] is None:  # not a TLS scenario
            raise StemmapError(f"grow_years (a second campaign years later) is an option of tls-slope and "
                               f"tls-flat, not of {scenario}")
        from .growth import DEFAULT_DATE, run_tls_growth
        date = options.pop("date", None)
        return run_tls_growth(scenario, out_dir, seed=seed, plot=plot, steps=steps, years=grow_years,
                              date=DEFAULT_DATE if date is None else date, **growth, **options)
    if growth:
        raise StemmapError(f"{', '.join(sorted(growth))}: options of a growth simulation (give grow_years too)")
    if scenario == "atv-2d":
        from .atv import run_atv
        return run_atv(scenario, out_dir, seed=seed, plot=plot, steps=steps, **options)
    if scenario == "mls-hectare":
        from .hectare import run_hectare
        return run_hectare(scenario, out_dir, seed=seed, plot=plot, steps=steps, **options)
    if scenario == "mls-loop":
        from .mls import run_mls
        return run_mls(scenario, out_dir, seed=seed, plot=plot, steps=steps, **options)
    return run_tls(scenario, out_dir, seed=seed, plot=plot, steps=steps, **options)
