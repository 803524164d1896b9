"""The stemmap command line: one function per subcommand, no algorithms (see pipeline.py)."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import StemmapError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="stemmap — stem maps (tree positions, DBH, heights, crown base, plot figures) from forest laser scans.")


class _Out:
    """Consoles made on use, so that they write to the streams of the moment (tests, pipes)."""

    def print(self, *a, **k):
        Console(soft_wrap=True).print(*a, **k)


out = _Out()

OutOpt = typer.Option(..., "-o", "--out", help="output folder (created; must be empty unless --force)")
ForceOpt = typer.Option(False, "--force", help="allow writing into a non-empty output folder")
QuietOpt = typer.Option(False, "--quiet", "-q", help="no progress display")
ConfigOpt = typer.Option(None, "--config", help="TOML file with settings (see `stemmap config`); units as in each setting's description")
LogOpt = typer.Option(None, "--log-json", help="append machine-readable logs to this file: one JSON object per line "
                      "(start, each step with its seconds, warnings, files written, the end or the error)")


def _fail(msg: str, code: int = 1):
    Console(stderr=True, soft_wrap=True).print(f"[bold red]error:[/] {msg}", highlight=False, markup=True)
    raise typer.Exit(code)


def _run(fn, log_json: Optional[Path] = None):
    """Run a command body: user errors become one line on stderr and exit code 1; with
    ``log_json`` the run is logged there as JSON lines (see ``logs``)."""
    import time

    from . import logs
    from .allocator import keep_freed_memory

    keep_freed_memory()
    t0 = time.perf_counter()
    if log_json is not None:
        try:
            logs.open_json_log(log_json)
        except OSError as exc:
            _fail(f"{log_json}: cannot write the JSON log ({exc.strerror or exc})")
        command = sys._getframe(1).f_code.co_name  # the subcommand's function
        argv = sys.argv[1:] if Path(sys.argv[0]).name == "stemmap" else None  # (None when called as a library)
        logs.event("start", f"stemmap {command}", command=command, argv=argv)

    def end(code: int, error: str | None = None):
        logs.event("end", "failed" if code else "done", exit_code=code, error=error,
                   seconds=round(time.perf_counter() - t0, 3))
        logs.close_json_log()

    try:
        res = fn()
    except StemmapError as exc:
        end(1, str(exc))
        _fail(str(exc))
    except KeyboardInterrupt:
        end(130, "interrupted")
        _fail("interrupted", 130)
    except MemoryError:
        end(1, "out of memory")
        _fail("out of memory: try the tiled processing or a smaller plot crop")
    except BaseException as exc:  # a bug: logged, then the traceback as usual
        end(1, f"{type(exc).__name__}: {exc}")
        raise
    end(0)
    return res


def _config(path):
    from .config import load_config
    return load_config(path)


def _centre(text: Optional[str]):
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise StemmapError(f"--plot-centre {text!r}: expected X,Y in metres, e.g. 12.5,-3") from None
    return (x, y)


def _written(paths, outdir):
    """The final line of a command: what was written where."""
    from . import logs

    names = ", ".join(sorted(str(Path(p).relative_to(outdir)) if Path(p).is_relative_to(outdir) else Path(p).name
                             for p in paths))
    logs.event("written", f"wrote {len(paths)} file(s) to {outdir}", outdir=str(outdir),
               files=sorted(str(p) for p in paths))
    out.print(f"wrote {len(paths)} file(s) to {outdir}: {names}", highlight=False, soft_wrap=True)


@app.command()
def inventory(
    paths: list[Path] = typer.Argument(..., help="LAS/LAZ/PLY clouds; several files are stations of one plot, registered into the frame of the first"),
    out_dir: Path = OutOpt,
    config: Optional[Path] = ConfigOpt,
    plot_radius: Optional[float] = typer.Option(None, "--plot-radius", help="crop to a circular plot of this radius, m (default: no crop; area = scanned ground)"),
    plot_centre: Optional[str] = typer.Option(None, "--plot-centre", help="plot centre X,Y in the output frame, m (default: median of the points)"),
    plot_polygon: Optional[Path] = typer.Option(None, "--plot", help="crop to a plot polygon: a CSV of x,y vertices or a GeoJSON Polygon, in the output frame, m (instead of --plot-radius)"),
    trajectory: Optional[Path] = typer.Option(None, "--trajectory", help="TUM trajectory of a mobile map's sensor (t x y z qx qy qz qw; the map's gps_time on the same clock): the range to each stem for the beam-divergence correction"),
    divergence_mrad: Optional[float] = typer.Option(None, "--divergence-mrad", min=0.0, max=50.0, help="beam divergence of the sensor, mrad (VLP-16: 3; default: the config's, 0 = no correction); needs --trajectory"),
    reference: Optional[Path] = typer.Option(None, "--reference", help="field tally CSV to evaluate against (adds the evaluation to the report)"),
    crs: Optional[str] = typer.Option(None, "--crs", help="CRS of the input coordinates, e.g. EPSG:32632 (default: the files' own, if any; else a local frame in metres); written into trees.gpkg, trees.geojson and cloud.laz"),
    tile_size: Optional[float] = typer.Option(None, "--tile-size", min=5.0, max=10000.0, help="process in square tiles of this side on Dask, m (for surveys larger than memory; the files are then parts of one survey in one frame, not stations; a worker needs about 0.2 GB + 0.14 GB per million points of its tile with the buffer: 20 m tiles of a 200 M-point hectare used 1.7 GB); a stopped run resumes when run again with the same -o"),
    buffer: float = typer.Option(3.0, "--buffer", min=0.0, max=100.0, help="with --tile-size: the margin each tile reads beyond its own square, m (≥ 2; a stem belongs to the tile holding its centre)"),
    workers: int = typer.Option(0, "--workers", min=0, max=512, help="with --tile-size: Dask worker processes on this machine (0 = one per CPU core)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="with --tile-size: address of a running Dask scheduler, e.g. tcp://HOST:8786 (instead of --workers; the workers must see the input files and -o OUT at the same paths: they read the tiles' parts from OUT/tiles)"),
    memory_limit: Optional[str] = typer.Option(None, "--memory-limit", help="with --tile-size: memory of each local worker, e.g. 3GB (default: the machine's memory shared among the workers); a worker above it is restarted and its tile tried again, up to 3 times"),
    write_cloud: bool = typer.Option(True, "--cloud/--no-cloud", help="with --tile-size: write the classified cloud, one LAZ per tile in OUT/cloud/ (a third pass over the points)"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Measure every tree of a plot: trees.csv, trees.gpkg, trees.geojson, summary.json, cloud.laz, report.html (and stations.csv for several stations). With --tile-size: a survey of any size, tile by tile on Dask."""
    def body():
        from .pipeline import Plot, inventory as run
        cfg = _config(config)
        if tile_size is None and (scheduler or workers or memory_limit or not write_cloud):
            raise StemmapError("--workers, --scheduler, --memory-limit and --no-cloud are options of a tiled run: give --tile-size too")
        if tile_size is not None:
            if plot_radius is not None or plot_polygon is not None or trajectory is not None:
                raise StemmapError("--plot-radius, --plot and --trajectory are not available with --tile-size")
            if scheduler and workers:
                raise StemmapError("--workers starts a local cluster, --scheduler uses a running one: give one of them")
            from .tiles import inventory_tiled
            res = inventory_tiled(list(paths), out_dir, cfg, tile_size=tile_size, buffer=buffer, workers=workers,
                                  scheduler=scheduler, force=force, quiet=quiet, reference=reference,
                                  cloud=write_cloud, memory_limit=memory_limit, crs=crs)
            p, t = res.summary["plot"], res.summary["tiles"]
            out.print(f"{res.summary['n_trees']} trees, {p['stems_per_ha']:.0f} stems/ha, basal area "
                      f"{p['basal_area_m2_per_ha']:.1f} m²/ha; {t['tiles_computed']} tile(s) computed, "
                      f"{t['tiles_reused']} kept from before", highlight=False)
            _written(res.written, out_dir)
            return
        if plot_radius is not None and plot_radius <= 0:
            raise StemmapError("--plot-radius must be positive (metres)")
        if plot_polygon is not None and plot_radius is not None:
            raise StemmapError("--plot (a polygon) and --plot-radius (a circle): give one of them")
        plot = None
        if plot_polygon is not None:
            from .plot import read_polygon
            plot = Plot(polygon=read_polygon(plot_polygon))
        elif plot_radius is not None:
            plot = Plot(_centre(plot_centre), plot_radius)
        if divergence_mrad is not None:
            cfg.measure.divergence_mrad = divergence_mrad
        res = run(list(paths), out_dir, cfg, force=force, quiet=quiet, plot=plot, reference=reference, crs=crs,
                  trajectory=trajectory)
        p = res.summary["plot"]
        out.print(f"{res.summary['n_trees']} trees, {p['stems_per_ha']:.0f} stems/ha, "
                  f"basal area {p['basal_area_m2_per_ha']:.1f} m²/ha", highlight=False)
        _written(res.written, out_dir)
    _run(body, log_json)


@app.command()
def register(
    paths: list[Path] = typer.Argument(..., help="two or more station clouds (LAS/LAZ/PLY), each in its own levelled frame"),
    out_dir: Path = OutOpt,
    config: Optional[Path] = ConfigOpt,
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Register stations from their trees into the frame of the first file: stations.csv, merged.laz."""
    def body():
        from .pipeline import register_only
        res = register_only(list(paths), out_dir, _config(config), force=force, quiet=quiet)
        _written(res.written, out_dir)
    _run(body, log_json)


@app.command()
def odometry(
    log: Path = typer.Argument(..., help="the raw sensor log: a ROS 2 bag folder, a ROS 1 .bag or a Velodyne .pcap"),
    out_dir: Path = OutOpt,
    config: Optional[Path] = ConfigOpt,
    topic: Optional[str] = typer.Option(None, "--topic", help="the PointCloud2 topic (default: found by message type)"),
    imu_topic: Optional[str] = typer.Option(None, "--imu-topic", help="the Imu topic (default: found by message type; none = no IMU)"),
    run_inventory: bool = typer.Option(False, "--inventory", help="continue into the inventory of the map: trees.csv, trees.gpkg, report.html, ... in the same folder"),
    divergence_mrad: float = typer.Option(3.0, "--divergence-mrad", min=0.0, max=50.0, help="with --inventory: the sensor's beam divergence for the reference slices' correction, mrad (VLP-16: 3; 0 = none)"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Lidar odometry of a handheld scan (VLP-16 + IMU): de-skew, KISS-ICP with the gyro as initial guess; trajectory.tum and map.laz (and with --inventory the inventory of the map)."""
    def body():
        from .odometry import run_odometry
        cfg = _config(config)
        res = run_odometry(log, out_dir, cfg, force=force, quiet=quiet, topic=topic, imu_topic=imu_topic)
        out.print(f"{len(res.times)} sweeps, {res.n_map_points:,} map points"
                  + ("" if res.imu_used else " (no IMU)") + ("" if res.deskewed else " (not de-skewed)")
                  + (f" (IMU mount roll/pitch/yaw {', '.join(f'{v:g}' for v in res.imu_rpy_deg)}° from "
                     f"{res.imu_rotation_source})" if res.imu_used and res.imu_rotation_source != "none" else ""),
                  highlight=False)
        written = list(res.written)
        if run_inventory:
            from .pipeline import inventory as run
            cfg.measure.divergence_mrad = divergence_mrad
            try:
                inv = run([out_dir / "map.laz"], out_dir, cfg, force=True, quiet=quiet,
                          trajectory=out_dir / "trajectory.tum")
            except StemmapError as exc:  # the odometry's files stay: say so
                _written(written, out_dir)
                raise StemmapError(f"the inventory of the map failed ({exc}); the odometry's "
                                   f"{', '.join(p.name for p in written)} are kept in {out_dir}") from None
            p = inv.summary["plot"]
            out.print(f"{inv.summary['n_trees']} trees, {p['stems_per_ha']:.0f} stems/ha, "
                      f"basal area {p['basal_area_m2_per_ha']:.1f} m²/ha", highlight=False)
            written += [w for w in inv.written if w not in written]
        _written(written, out_dir)
    _run(body, log_json)


@app.command()
def slam2d(
    log: Optional[Path] = typer.Argument(None, help="the forest machine's log: a ROS 1 .bag, a ROS 2 bag folder or a CSV folder (laser.csv, gnss.csv, imu.csv); leave out with --laser"),
    out_dir: Path = OutOpt,
    config: Optional[Path] = ConfigOpt,
    laser: Optional[str] = typer.Option(None, "--laser", help="a live SICK LMS1xx/LMS5xx instead of a log: sick://HOST[:PORT] (CoLa A over TCP, port 2111 by default)"),
    gnss: Optional[str] = typer.Option(None, "--gnss", help="with --laser: a live GNSS receiver sending NMEA 0183 over TCP: nmea://HOST[:PORT]"),
    duration: Optional[float] = typer.Option(None, "--duration", min=0.1, help="with --laser: stop after this long, s (default: until Ctrl-C)"),
    laser_topic: Optional[str] = typer.Option(None, "--laser-topic", help="the LaserScan topic (default: found by message type)"),
    gnss_topic: Optional[str] = typer.Option(None, "--gnss-topic", help="the NavSatFix topic (default: found by message type; none = a local map)"),
    imu_topic: Optional[str] = typer.Option(None, "--imu-topic", help="the Imu topic (default: found by message type; its gyro guides the odometry)"),
    odometry_method: Optional[str] = typer.Option(None, "--odometry", help="laser odometry: icp (point-to-line ICP; the default), sog (Sum-of-Gaussians correlation) or both (SoG for the basin, then ICP)"),
    sensor: Optional[str] = typer.Option(None, "--sensor", help="the laser, for its beam and noise from the datasheet: sick-lms1xx, sick-lms5xx, hokuyo-utm-30lx, velodyne-vlp16, ouster-os0, ouster-os1 or unknown (the default: the beam is estimated from the drive)"),
    divergence_mrad: Optional[float] = typer.Option(None, "--divergence-mrad", min=0.0, max=50.0, help="the laser beam's full divergence, which makes trunks look wider, mrad (default: the sensor's)"),
    crs: Optional[str] = typer.Option(None, "--crs", help="output CRS for the GNSS frame, e.g. EPSG:32635 (default: the UTM zone of the fixes)"),
    batch_gating: Optional[bool] = typer.Option(None, "--batch-gating/--no-batch-gating", help="associate groups of echoes by their mutual distances where statistical gating fails (default on)"),
    ray_casting: Optional[bool] = typer.Option(None, "--ray-casting/--no-ray-casting", help="remove mapped trees that more beams pass through than hit (default on)"),
    relaxation: Optional[bool] = typer.Option(None, "--relaxation/--no-relaxation", help="relax the map graph when a loop closes and at the end (default on)"),
    use_gnss: Optional[bool] = typer.Option(None, "--use-gnss/--no-gnss", help="match the path to the GNSS fixes for UTM coordinates (default on when the log has fixes)"),
    time_offset: Optional[list[str]] = typer.Option(None, "--time-offset", metavar="SENSOR=SECONDS", help="a sensor's stamps are this much later than the laser's, s, within ±0.2: gnss=0.07 (the receiver's latency), imu=-0.01; 'auto' = estimated from the data (the default for both); repeat for both"),
    live: bool = typer.Option(False, "--live", help="serve a live view of the scan, the tree map and the path on localhost while they are computed"),
    port: int = typer.Option(8766, "--port", min=0, max=65535, help="with --live: local port (the next free one if taken; 0: any)"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Tree-landmark SLAM of a forest machine's 2D laser (+ DGPS, IMU): trajectory.csv, trees.csv (local and UTM), trees.gpkg, report.html."""
    def body():
        from .slam2d.pipeline import run
        cfg = _config(config)
        s2 = cfg.slam2d
        if sensor is not None:
            from .sensors import sensor as lookup
            s2.sensor = lookup(sensor).name
        for name, value in (("odometry", odometry_method), ("divergence_mrad", divergence_mrad),
                            ("batch_gating", batch_gating), ("ray_casting", ray_casting),
                            ("relaxation", relaxation), ("gnss", use_gnss)):
            if value is not None:
                if name == "odometry" and value not in ("icp", "sog", "both"):
                    raise StemmapError(f"--odometry {value!r}: choose icp, sog or both")
                setattr(s2, name, value)
        for name, value in parse_time_offsets(time_offset or []).items():
            setattr(s2, f"{name}_time_offset_s", value)
        if crs is not None:
            from .slam2d.gnss import parse_crs
            parse_crs(crs)
        if (log is None) == (laser is None):
            raise StemmapError("give either a LOG (bag, ROS 2 folder or CSV folder) or --laser sick://HOST for live sensors")
        if laser is not None:
            from .io.live import open_live
            source = open_live(laser, gnss, duration=duration)
        else:
            if gnss is not None or duration is not None:
                raise StemmapError("--gnss and --duration go with --laser (live sensors); a log brings its own GNSS")
            from .io.log2d import open_log2d
            source = open_log2d(log, laser_topic, gnss_topic, imu_topic)
        view = None
        try:
            if live:
                from .slam2d.live import LiveView
                view = LiveView(port=port).start()
                out.print(f"live view: {view.url}", highlight=False)
            res = run(source, out_dir, cfg, force=force, quiet=quiet, crs=crs, live_view=view)
        finally:
            if view is not None:
                view.close()
            if hasattr(source, "close"):
                source.close()
        d, m = res["drive"], res["map"]
        g = res["gnss"]
        out.print(f"{d['scans']} scans, {d['distance_m']:.0f} m driven, {res['n_trees']} trees "
                  f"({m['removed_by_ray_casting']} removed by ray casting, {m['loop_closures']} loop closures); "
                  + (f"UTM {g['crs']}" if g else "local frame") + f"; {d['real_time_factor']}× real time", highlight=False)
        _written([Path(p) for p in res["written"]], out_dir)
    _run(body, log_json)


TIME_OFFSET_SENSORS = ("gnss", "imu")


def parse_time_offsets(values: list[str]) -> dict[str, float | None]:
    """``--time-offset SENSOR=SECONDS`` values → {sensor: seconds, or None for 'auto'}."""
    out: dict[str, float | None] = {}
    for v in values:
        name, eq, num = v.partition("=")
        name = name.strip().lower()
        if not eq or name not in TIME_OFFSET_SENSORS:
            raise StemmapError(f"--time-offset {v!r}: give SENSOR=SECONDS with SENSOR one of "
                               f"{', '.join(TIME_OFFSET_SENSORS)}, e.g. gnss=0.07")
        num = num.strip().lower()
        if num == "auto":
            out[name] = None
            continue
        try:
            sec = float(num.removesuffix("s"))
        except ValueError:
            raise StemmapError(f"--time-offset {v!r}: {num!r} is not a number of seconds (or 'auto')") from None
        if not abs(sec) <= 0.2:
            raise StemmapError(f"--time-offset {v!r}: {sec:g} s is beyond ±0.2 s")
        out[name] = sec
    return out


@app.command()
def emulate(
    log: Path = typer.Argument(..., help="a forest machine's log (ROS 1 .bag, ROS 2 bag folder or CSV folder) to replay"),
    laser_port: int = typer.Option(2111, "--laser-port", min=1, max=65535, help="TCP port of the emulated SICK laser (CoLa A)"),
    gnss_port: int = typer.Option(10110, "--gnss-port", min=1, max=65535, help="TCP port of the emulated NMEA 0183 receiver"),
    no_gnss: bool = typer.Option(False, "--no-gnss", help="replay the laser only"),
    speed: float = typer.Option(1.0, "--speed", min=0.1, max=20.0, help="replay speed, × real time"),
    host: str = typer.Option("127.0.0.1", "--host", help="address to listen on (127.0.0.1: this machine only)"),
    log_json: Optional[Path] = LogOpt,
):
    """Replay a log as live sensors: a SICK LMS (CoLa A over TCP) and an NMEA GNSS receiver, for `stemmap slam2d --laser … --gnss …` (Ctrl-C stops)."""
    def body():
        from .sim.emulators import serve_log
        out.print(f"serving {log} as sick://{host}:{laser_port}" + ("" if no_gnss else f" and nmea://{host}:{gnss_port}")
                  + f" at {speed:g}× real time (Ctrl-C stops)", highlight=False)
        sent = serve_log(log, laser_port=laser_port, gnss_port=None if no_gnss else gnss_port, speed=speed, host=host)
        out.print(f"done: {sent}", highlight=False)
    _run(body, log_json)


@app.command()
def evaluate(
    trees: Path = typer.Argument(..., help="trees.csv written by stemmap"),
    reference: Path = typer.Option(..., "--reference", help="field tally or truth CSV (id, x, y, dbh_cm[, height_m, crown_base_m])"),
    out_dir: Path = OutOpt,
    plot: Optional[int] = typer.Option(None, "--plot", help="plot number to select in a multi-plot tally (column 'plot')"),
    gate: float = typer.Option(0.5, "--gate", help="largest distance between a tree and its reference match, m"),
    min_dbh: float = typer.Option(7.0, "--min-dbh", help="reference trees below this DBH are ignored, cm"),
    stations: Optional[Path] = typer.Option(None, "--stations", help="stations.csv: only reference trees within --max-distance of a station count"),
    max_distance: Optional[float] = typer.Option(None, "--max-distance", help="with --stations: distance limit to the nearest station, m"),
    align: bool = typer.Option(False, "--align", help="first estimate a rigid 2D transform between the tally's frame and the trees' frame"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Compare a stem map with a field tally: matching, detection, commission, DBH and position errors."""
    def body():
        from .evaluate import run_evaluate_command
        res = run_evaluate_command(trees, reference, out_dir, plot=plot, gate_m=gate, min_dbh_cm=min_dbh,
                                   stations=stations, max_distance_m=max_distance, align=align, force=force,
                                   quiet=quiet)
        s = res["summary"]
        out.print(f"detection {s['detection_rate']:.1%}, commission {s['commission_rate']:.1%}, "
                  f"DBH RMSE {s['dbh_rmse_cm']:.2f} cm" if s.get('dbh_rmse_cm') is not None else
                  f"detection {s['detection_rate']:.1%}", highlight=False)
        _written(res["written"], out_dir)
    _run(body, log_json)


@app.command()
def simulate(
    scenario: str = typer.Argument(..., help="tls-slope, tls-flat (stations of a levelled scanner), mls-loop (a handheld VLP-16 + IMU walked around a plot: ROS 2 bag, ROS 1 bag, map.laz), atv-2d (a forest machine with a 2D laser, DGPS and IMU driving a strip-road loop twice through a 1 ha stand: ROS 1 bag, ROS 2 bag, CSV folder) or mls-hectare (a backpack VLP-16 walked in lanes over a whole hectare, up to hundreds of millions of points written tile by tile: map.laz in UTM 33N, or one LAZ per walk tile with --split)"),
    out_dir: Path = OutOpt,
    seed: int = typer.Option(0, "--seed", help="random seed: the same seed gives the same scans"),
    plot: Optional[int] = typer.Option(None, "--plot", help="field plot (1–8 of the shared tally) that drives the stand (default: chosen by the seed)"),
    stations: int = typer.Option(5, "--stations", min=1, max=20, help="number of scanner stations"),
    spacing: float = typer.Option(5.0, "--spacing", min=0.5, max=50.0, help="distance between stations along the baseline, m"),
    slope: Optional[float] = typer.Option(None, "--slope", min=0.0, max=60.0, help="ground slope, degrees (default: 30 for tls-slope, 2 for tls-flat, random 5–10 for mls-loop, random 2–5 for atv-2d (at most 20), random 5–15 for mls-hectare (at most 30))"),
    step: Optional[float] = typer.Option(None, "--step", min=0.05, max=5.0, help="angular step of the scanner, degrees (0.05–5; 0.25–0.6 realistic, default 0.25; larger is faster and sparser)"),
    duration: Optional[float] = typer.Option(None, "--duration", min=1.0, max=3600.0, help="mls-loop: length of the walk, s (default: the whole loop, about 90 s); atv-2d: length of the drive, s (default: the whole double loop, about 5 minutes)"),
    azimuth_step: Optional[float] = typer.Option(None, "--azimuth-step", min=0.1, max=5.0, help="mls-loop: VLP-16 azimuth step, degrees (0.2 = the real sensor at 10 Hz; larger is faster and sparser)"),
    pcap: bool = typer.Option(False, "--pcap", help="mls-loop: also write log.pcap, the same sweeps as the VLP-16's own packets (a Velodyne capture for `stemmap odometry`; about 1 MB per second of log)"),
    points: Optional[str] = typer.Option(None, "--points", help="mls-hectare: target number of points of the map, a count with an optional K, M or G suffix (thousand, million, billion), e.g. 200M (default 20M; reached within ±10 % by the sensor's azimuth step, not by copying points)"),
    size: Optional[float] = typer.Option(None, "--size", min=20.0, max=400.0, help="mls-hectare: side of the square scanned area, m (default 100 = 1 ha)"),
    split: bool = typer.Option(False, "--split", help="mls-hectare: write one LAZ per walk tile (map_<row>_<col>.laz, overlapping like the files of a survey) instead of one map.laz"),
    grow: Optional[float] = typer.Option(None, "--grow", help="tls-slope, tls-flat: scan the same stand again this many years later (years, > 0, at most 50): campaign_1/ and campaign_2/ (grown stand, stations placed afresh, new headings) + truth_growth.csv/.json"),
    mortality: Optional[float] = typer.Option(None, "--mortality", help="with --grow: fraction of the trees (plot and surround) that die between the campaigns, 0–0.9 (default 0.2; small trees die first)"),
    ingrowth: Optional[float] = typer.Option(None, "--ingrowth", help="with --grow: new trees (DBH 8–11 cm) between the campaigns as a fraction of the first campaign's trees, 0–1 (default 0.1)"),
    date: Optional[str] = typer.Option(None, "--date", help="tls-slope, tls-flat: survey date YYYY-MM-DD of the (first) campaign, written as the stations' LAS creation date (default with --grow: 2020-06-15; without: today); the second campaign is dated --grow years later"),
    randomize: bool = typer.Option(False, "--randomize", help="tls-slope, tls-flat, mls-loop, atv-2d: draw the sensor (beam exit width and divergence, spacing, range noise, dropouts), its mounts and clocks (GNSS antenna offset and latency, IMU rotation) and the stand (undergrowth, slope, lean) from realistic ranges, by the seed; options given here win; the draw is written to truth_draw.json"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Simulate realistic scans of a stand with known truth (station files or sensor logs + truth_*.csv)."""
    def body():
        from .sim import SCENARIOS, simulate as run
        if scenario not in SCENARIOS:
            raise StemmapError(f"unknown scenario {scenario!r}; choose one of: {', '.join(SCENARIOS)}")
        if scenario != "mls-hectare" and (points is not None or size is not None or split):
            raise StemmapError(f"--points, --size and --split are options of the mls-hectare scenario, not of {scenario}")
        if scenario == "mls-hectare":
            given = [n for n, v in (("--pcap", pcap), ("--azimuth-step", azimuth_step), ("--duration", duration),
                                    ("--step", step)) if v not in (None, False)]
            if given:
                raise StemmapError(f"{', '.join(given)}: not an option of mls-hectare (its density is set by --points)")
            from .sim.hectare import parse_points
            opts = {"points": parse_points(points)} if points is not None else {}
            if size is not None:
                opts["size_m"] = size
            if split:
                opts["split"] = True
        elif scenario == "mls-loop":
            opts = {k: v for k, v in (("duration_s", duration), ("azimuth_step_deg", azimuth_step)) if v is not None}
            if pcap:
                opts["pcap"] = True
        elif scenario == "atv-2d":
            if pcap or azimuth_step is not None:
                raise StemmapError("--pcap and --azimuth-step are options of the mls-loop scenario, not of atv-2d")
            opts = {} if duration is None else {"duration_s": duration}
        elif pcap:
            raise StemmapError("--pcap is an option of the mls-loop scenario (a Velodyne capture of the handheld log)")
        else:
            opts = {"n_stations": stations, "spacing_m": spacing}
            if step is not None:
                opts["angular_step_deg"] = step
        if scenario not in ("tls-slope", "tls-flat"):
            given = [n for n, v in (("--grow", grow), ("--mortality", mortality), ("--ingrowth", ingrowth),
                                    ("--date", date)) if v is not None]
            if given:
                raise StemmapError(f"{', '.join(given)}: options of tls-slope and tls-flat, not of {scenario}")
        if grow is None and (mortality is not None or ingrowth is not None):
            raise StemmapError("--mortality and --ingrowth go with --grow YEARS (a second campaign years later)")
        if grow is not None and not 0 < grow <= 50:
            raise StemmapError(f"--grow {grow:g}: years between the campaigns must be > 0 and at most 50")
        if mortality is not None and not 0 <= mortality <= 0.9:
            raise StemmapError(f"--mortality {mortality:g}: a fraction within 0–0.9")
        if ingrowth is not None and not 0 <= ingrowth <= 1:
            raise StemmapError(f"--ingrowth {ingrowth:g}: a fraction within 0–1")
        if date is not None:
            import datetime
            try:
                opts["date"] = datetime.date.fromisoformat(date.strip()).isoformat()
            except ValueError:
                raise StemmapError(f"--date {date!r}: expected a date YYYY-MM-DD, e.g. 2020-06-15") from None
        if grow is not None:
            opts["grow_years"] = grow
            opts.update({k: v for k, v in (("mortality", mortality), ("ingrowth", ingrowth)) if v is not None})
        if slope is not None:
            opts["slope_deg"] = slope
        from .io.atomic import OutputDir
        from .progress import Steps
        od = OutputDir(out_dir, force)
        try:
            with Steps(quiet) as steps:
                run(scenario, od.staging, seed=seed, plot=plot, steps=steps, randomize=randomize, **opts)
        except BaseException:
            od.abort()
            raise
        _written(od.commit(), out_dir)
    _run(body, log_json)


@app.command()
def georeference(
    inventory_dir: Path = typer.Argument(..., help="an inventory output folder (stemmap inventory, or stemmap odometry --inventory for --bag)"),
    stations_gnss: Optional[Path] = typer.Option(None, "--stations-gnss", help="CSV of the stations' GNSS positions: station (number, file name or stem of stations.csv) and lat,lon (WGS84 degrees; alt m optional, not used) or easting,northing (m, in --crs); ≥ 2 stations ≥ 2 m apart"),
    bag: Optional[Path] = typer.Option(None, "--bag", help="a ROS 1 .bag or ROS 2 bag folder with sensor_msgs/NavSatFix (lat/lon degrees, stamps s on the clock of the folder's trajectory.tum); for the inventory of a mobile scan"),
    topic: Optional[str] = typer.Option(None, "--topic", help="with --bag: the NavSatFix topic (default: found by message type)"),
    centre: Optional[str] = typer.Option(None, "--centre", help="the plot centre E,N in --crs, m (with --bearing)"),
    centre_latlon: Optional[str] = typer.Option(None, "--centre-latlon", help="the plot centre LAT,LON, WGS84 degrees (with --bearing; instead of --centre)"),
    bearing: Optional[float] = typer.Option(None, "--bearing", help="with --centre/--centre-latlon: the grid bearing of the local +y axis, degrees clockwise from grid north"),
    local_centre: str = typer.Option("0,0", "--local-centre", help="with --centre/--centre-latlon: the local point X,Y that sits on the centre, m (default 0,0)"),
    crs: Optional[str] = typer.Option(None, "--crs", help="the projected CRS (metres) of the output and of easting/northing or --centre input, e.g. EPSG:32633 (default for lat/lon input: the WGS84 UTM zone of their mean)"),
    force: bool = typer.Option(False, "--force", help="replace an existing georeference.json and trees_georef.* (the inventory's own files are never changed)"),
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Place an inventory in a projected CRS by a rigid 2D transform (station GNSS, NavSatFix of a bag, or centre + bearing): georeference.json, trees_georef.csv/.gpkg/.geojson."""
    def body():
        from . import georef

        def pair(text, opt, what):
            try:
                a, b = (float(v) for v in text.split(","))
            except ValueError:
                raise StemmapError(f"{opt} {text!r}: expected {what}") from None
            return a, b

        sources = [n for n, v in (("--stations-gnss", stations_gnss), ("--bag", bag),
                                  ("--centre", centre), ("--centre-latlon", centre_latlon)) if v is not None]
        if len(sources) != 1:
            raise StemmapError(("give one source of the georeference: " if not sources else
                                f"{' and '.join(sources)}: give only one of ")
                               + "--stations-gnss CSV, --bag BAG, or --centre E,N / --centre-latlon LAT,LON with --bearing DEG")
        if topic is not None and bag is None:
            raise StemmapError("--topic is an option of --bag")
        if bearing is not None and centre is None and centre_latlon is None:
            raise StemmapError("--bearing goes with --centre E,N or --centre-latlon LAT,LON")
        if stations_gnss is not None:
            geo = georef.from_station_fixes(stations_gnss, inventory_dir, crs=crs)
        elif bag is not None:
            geo = georef.from_navsatfix(bag, inventory_dir, topic=topic, crs=crs)
        else:
            if bearing is None:
                raise StemmapError(f"{sources[0]} needs --bearing DEG (the grid bearing of the local +y axis)")
            latlon = centre_latlon is not None
            c = pair(centre_latlon, "--centre-latlon", "LAT,LON in degrees, e.g. 60.5,24.2") if latlon \
                else pair(centre, "--centre", "E,N in metres, e.g. 385000,6710000")
            lc = pair(local_centre, "--local-centre", "X,Y in metres, e.g. 0,0")
            geo = georef.from_centre_bearing(c, bearing, crs, local_centre=lc, latlon=latlon)
        written = georef.write_georeference(inventory_dir, geo, force=force)
        rmse = "—" if geo.rmse_m is None else f"{geo.rmse_m:.3f} m"
        out.print(f"{geo.crs if geo.crs.startswith('EPSG:') else 'CRS (WKT)'}, {geo.method}: {geo.n_fixes} fix(es), "
                  f"RMSE {rmse}, local +y at bearing {geo.rotation_deg:.3f}°, "
                  f"local 0,0 at E {geo.origin[0]:.3f} N {geo.origin[1]:.3f}", highlight=False)
        _written(written, inventory_dir)
    _run(body, log_json)


@app.command()
def demo(
    out_dir: Path = typer.Option(Path("demo_out"), "-o", "--out", help="output folder"),
    seed: int = typer.Option(1, "--seed", help="random seed of the simulated plot"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Simulate a 30° slope plot with 5 stations, register, measure, evaluate against the truth, report."""
    def body():
        from .demo import run_demo
        run_demo(out_dir, seed=seed, force=force, quiet=quiet, console=out)
    _run(body, log_json)


@app.command()
def view(
    out_dir: Path = typer.Argument(..., help="an output folder of stemmap (inventory, evaluate or demo)"),
    port: int = typer.Option(8765, "--port", min=0, max=65535, help="local port to serve on (the next free one if taken; 0: any)"),
    browser: bool = typer.Option(True, "--browser/--no-browser", help="open the report in the default browser"),
):
    """Serve an output folder on localhost (127.0.0.1 only) and open its report.html; Ctrl+C stops."""
    def body():
        import time

        from .view import open_in_browser, serve
        server, url = serve(out_dir, port)
        opened = browser and open_in_browser(url)
        out.print(f"serving {out_dir} at {url}" + ("" if opened else " (open it in a browser)")
                  + " — Ctrl+C to stop", highlight=False, soft_wrap=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            server.shutdown()
            out.print("stopped", highlight=False)
    _run(body)


@app.command()
def remeasure(
    old: Path = typer.Argument(..., help="the earlier campaign: an inventory output folder (trees.csv, summary.json) or a trees table (our trees.csv, a field tally, any CSV with tree id, x, y and DBH)"),
    new: Path = typer.Argument(..., help="the later campaign, in any frame (the same kinds as OLD)"),
    out_dir: Path = OutOpt,
    old_date: Optional[str] = typer.Option(None, "--old-date", help="date of the old campaign, YYYY-MM-DD (default: the survey date in its summary.json, from the scans' LAS headers)"),
    new_date: Optional[str] = typer.Option(None, "--new-date", help="date of the new campaign, YYYY-MM-DD (default: from its summary.json)"),
    old_plot: Optional[str] = typer.Option(None, "--old-plot", help="the plot to take from a multi-plot tally given as OLD (its 'plot' column)"),
    new_plot: Optional[str] = typer.Option(None, "--new-plot", help="the plot to take from a multi-plot tally given as NEW"),
    plot_radius: Optional[float] = typer.Option(None, "--plot-radius", min=1.0, max=1000.0, help="radius of the permanent plot, m: the figures refer to this circle (within both campaigns' areas); default: all the area both campaigns cover"),
    plot_centre: Optional[str] = typer.Option(None, "--plot-centre", help="centre X,Y of the permanent plot in the OLD campaign's frame, m (default 0,0; with --plot-radius)"),
    gate: Optional[float] = typer.Option(None, "--gate", min=0.05, max=5.0, help="largest distance between the two positions of one tree after the frames are linked, m (default: from the data, 3.7 σ of the matched trees' position differences, within 0.25–1.5 m; a taped tally needs more than a scan)"),
    dbh_error: float = typer.Option(1.0, "--dbh-error", min=0.05, max=10.0, help="σ of one DBH measurement, cm: a DBH that shrinks by more than 2.5 × √2 × this is flagged"),
    max_growth: float = typer.Option(1.5, "--max-growth", min=0.1, max=10.0, help="fastest plausible DBH growth, cm/year: bounds which pairs can be one tree and which new trees count as ingrowth"),
    height_loss: float = typer.Option(3.0, "--height-loss", min=0.5, max=50.0, help="a height loss above this is flagged (a broken top), m"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
    log_json: Optional[Path] = LogOpt,
):
    """Remeasure a plot: find the same trees in two campaigns (any frames), classify survivors, dead and ingrowth, and report growth: remeasure_trees.csv, remeasure.json, report.html."""
    def body():
        from .remeasure import Settings, run_remeasure
        if plot_centre is not None and plot_radius is None:
            raise StemmapError("--plot-centre needs --plot-radius (the permanent plot's circle)")
        centre = _centre(plot_centre)
        settings = Settings(gate_m=gate, dbh_error_cm=dbh_error, max_growth_cm_per_year=max_growth,
                            height_loss_m=height_loss)
        res = run_remeasure(old, new, out_dir, old_date=old_date, new_date=new_date, old_plot=old_plot,
                            new_plot=new_plot, plot_centre=centre, plot_radius=plot_radius, settings=settings,
                            force=force, quiet=quiet)
        st = res.summary["stand"]
        pai = st.get("pai_volume_m3_per_ha_per_year")
        out.print(f"{res.years:.1f} years: {st['n_survivors']} survivors, {st['n_dead']} dead, {st['n_ingrowth']} "
                  f"ingrowth; mean DBH increment {st['survivors']['mean_dbh_increment_cm_per_year']:.2f} cm/yr"
                  + (f", PAI {pai:.1f} m³/ha/yr" if pai is not None else ""), highlight=False)
        _written(res.written, out_dir)
    _run(body, log_json)


@app.command("config")
def show_config():
    """Print every setting with its default and unit, as TOML to copy into a --config file."""
    from pydantic import BaseModel

    from .config import Config
    cfg = Config()
    items = sorted(cfg, key=lambda kv: isinstance(kv[1], BaseModel))  # top-level keys first (TOML)
    for name, section in items:
        if not isinstance(section, BaseModel):
            f = Config.model_fields[name]
            typer.echo(f"{name} = {section!r}  # {f.description}")
            continue
        typer.echo(f"\n[{name}]")
        for fname, f in type(section).model_fields.items():
            v = getattr(section, fname)
            if v is None:  # unset (TOML has no null): shown commented out
                typer.echo(f"# {fname} =   # {f.description}".replace("'", '"'))
                continue
            val = str(v).lower() if isinstance(v, bool) else (list(v) if isinstance(v, tuple) else v)
            typer.echo(f"{fname} = {val!r}  # {f.description}".replace("'", '"'))


def main():  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
