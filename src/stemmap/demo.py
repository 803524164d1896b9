"""`stemmap demo`: simulate a slope plot, run the whole path, evaluate it against the truth."""
from __future__ import annotations

from pathlib import Path

from .config import Config
from .errors import StemmapError


def run_demo(out: Path, seed: int = 1, force: bool = False, quiet: bool = False, console=None) -> dict:
    from .evaluate import run_evaluate_command
    from .io.atomic import OutputDir
    from .pipeline import inventory
    from .progress import Steps
    from .sim import simulate

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not force:
        raise StemmapError(f"{out}: output folder is not empty (use --force to overwrite)")
    say = console.print if console is not None else (lambda *a, **k: None)
    scans = out / "scans"
    od = OutputDir(scans, force=True)
    try:
        with Steps(quiet) as steps:
            simulate("tls-slope", od.staging, seed=seed, steps=steps)
    except BaseException:
        od.abort()
        raise
    od.commit()
    stations = sorted(scans.glob("station_*.laz"))
    say(f"simulated {len(stations)} stations of a 30° slope plot in {scans}", highlight=False)
    res = inventory(stations, out / "inventory", Config(), force=True, quiet=quiet)
    ev = run_evaluate_command(out / "inventory" / "trees.csv", scans / "truth_trees.csv", out / "evaluation",
                              stations=scans / "truth_stations.csv", max_distance_m=15.0, min_dbh_cm=10.0, force=True,
                              quiet=quiet)
    s = ev["summary"]
    say(f"{res.summary['n_trees']} trees measured; detection {s['detection_rate']:.1%}, commission "
        f"{s['commission_rate']:.1%}, DBH RMSE {s['dbh_rmse_cm']:.2f} cm", highlight=False)
    say(f"wrote the scans to {scans}, the inventory to {out / 'inventory'} and the evaluation to "
        f"{out / 'evaluation'}; open {out / 'evaluation' / 'report.html'} or run `stemmap view {out}`",
        highlight=False)
    return {"inventory": res, "evaluation": ev}
