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


def _fail(msg: str, code: int = 1):
    Console(stderr=True, soft_wrap=True).print(f"[bold red]error:[/] {msg}", highlight=False, markup=True)
    raise typer.Exit(code)


def _run(fn):
    """Run a command body: user errors become one line on stderr and exit code 1."""
    from .allocator import keep_freed_memory

    keep_freed_memory()
    try:
        return fn()
    except StemmapError as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        _fail("interrupted", 130)
    except MemoryError:
        _fail("out of memory: try the tiled processing or a smaller plot crop")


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
    names = ", ".join(sorted(p.name for p in paths))
    out.print(f"wrote {len(paths)} file(s) to {outdir}: {names}", highlight=False, soft_wrap=True)


@app.command()
def inventory(
    paths: list[Path] = typer.Argument(..., help="LAS/LAZ/PLY clouds; several files are stations of one plot, registered into the frame of the first"),
    out_dir: Path = OutOpt,
    config: Optional[Path] = ConfigOpt,
    plot_radius: Optional[float] = typer.Option(None, "--plot-radius", help="crop to a circular plot of this radius, m (default: no crop; area = scanned ground)"),
    plot_centre: Optional[str] = typer.Option(None, "--plot-centre", help="plot centre X,Y in the output frame, m (default: median of the points)"),
    reference: Optional[Path] = typer.Option(None, "--reference", help="field tally CSV to evaluate against (adds the evaluation to the report)"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
):
    """Measure every tree of a plot: trees.csv, summary.json, cloud.laz, report.html (and stations.csv for several stations)."""
    def body():
        from .pipeline import Plot, inventory as run
        cfg = _config(config)
        plot = Plot(_centre(plot_centre), plot_radius) if plot_radius is not None else None
        if plot_radius is not None and plot_radius <= 0:
            raise StemmapError("--plot-radius must be positive (metres)")
        res = run(list(paths), out_dir, cfg, force=force, quiet=quiet, plot=plot, reference=reference)
        p = res.summary["plot"]
        out.print(f"{res.summary['n_trees']} trees, {p['stems_per_ha']:.0f} stems/ha, "
                  f"basal area {p['basal_area_m2_per_ha']:.1f} m²/ha", highlight=False)
        _written(res.written, out_dir)
    _run(body)


@app.command()
def register(
    paths: list[Path] = typer.Argument(..., help="two or more station clouds (LAS/LAZ/PLY), each in its own levelled frame"),
    out_dir: Path = OutOpt,
    config: Optional[Path] = ConfigOpt,
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
):
    """Register stations from their trees into the frame of the first file: stations.csv, merged.laz."""
    def body():
        from .pipeline import register_only
        res = register_only(list(paths), out_dir, _config(config), force=force, quiet=quiet)
        _written(res.written, out_dir)
    _run(body)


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
):
    """Compare a stem map with a field tally: matching, detection, commission, DBH and position errors."""
    def body():
        from .evaluate import run_evaluate_command
        res = run_evaluate_command(trees, reference, out_dir, plot=plot, gate_m=gate, min_dbh_cm=min_dbh,
                                   stations=stations, max_distance_m=max_distance, align=align, force=force)
        s = res["summary"]
        out.print(f"detection {s['detection_rate']:.1%}, commission {s['commission_rate']:.1%}, "
                  f"DBH RMSE {s['dbh_rmse_cm']:.2f} cm" if s.get('dbh_rmse_cm') is not None else
                  f"detection {s['detection_rate']:.1%}", highlight=False)
        _written(res["written"], out_dir)
    _run(body)


@app.command()
def simulate(
    scenario: str = typer.Argument(..., help="tls-slope or tls-flat"),
    out_dir: Path = OutOpt,
    seed: int = typer.Option(0, "--seed", help="random seed: the same seed gives the same scans"),
    plot: Optional[int] = typer.Option(None, "--plot", help="field plot (1–8 of the shared tally) that drives the stand (default: chosen by the seed)"),
    stations: int = typer.Option(5, "--stations", min=1, max=20, help="number of scanner stations"),
    spacing: float = typer.Option(5.0, "--spacing", min=0.5, max=50.0, help="distance between stations along the baseline, m"),
    slope: Optional[float] = typer.Option(None, "--slope", min=0.0, max=60.0, help="ground slope, degrees (default: 30 for tls-slope, 2 for tls-flat)"),
    step: Optional[float] = typer.Option(None, "--step", min=0.05, max=5.0, help="angular step of the scanner, degrees (0.05–5; 0.25–0.6 realistic, default 0.25; larger is faster and sparser)"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
):
    """Simulate realistic scans of a stand with known truth (station files + truth_*.csv)."""
    def body():
        from .sim import SCENARIOS, simulate as run
        if scenario not in SCENARIOS:
            raise StemmapError(f"unknown scenario {scenario!r}; choose one of: {', '.join(SCENARIOS)}")
        opts = {"n_stations": stations, "spacing_m": spacing}
        if slope is not None:
            opts["slope_deg"] = slope
        if step is not None:
            opts["angular_step_deg"] = step
        from .io.atomic import OutputDir
        od = OutputDir(out_dir, force)
        try:
            run(scenario, od.staging, seed=seed, plot=plot, **opts)
        except BaseException:
            od.abort()
            raise
        _written(od.commit(), out_dir)
    _run(body)


@app.command()
def demo(
    out_dir: Path = typer.Option(Path("demo_out"), "-o", "--out", help="output folder"),
    seed: int = typer.Option(1, "--seed", help="random seed of the simulated plot"),
    force: bool = ForceOpt,
    quiet: bool = QuietOpt,
):
    """Simulate a 30° slope plot with 5 stations, register, measure, evaluate against the truth, report."""
    def body():
        from .demo import run_demo
        run_demo(out_dir, seed=seed, force=force, quiet=quiet, console=out)
    _run(body)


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
            val = str(v).lower() if isinstance(v, bool) else (list(v) if isinstance(v, tuple) else v)
            typer.echo(f"{fname} = {val!r}  # {f.description}".replace("'", '"'))


def main():  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
