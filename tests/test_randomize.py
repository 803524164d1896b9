"""Randomised simulations: the draw is reproducible, within its ranges, made of real options of
the scenario, applied to the simulation and written beside the truth."""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from stemmap.cli import app
from stemmap.errors import StemmapError
from stemmap.sim import simulate
from stemmap.sim.randomize import RANGES, Choice, LogUniform, Mount, Rotated, Uniform, draw_options


def _options(scenario):
    if scenario == "atv-2d":
        from stemmap.sim.atv import option_names
    elif scenario == "mls-loop":
        from stemmap.sim.mls import option_names
    else:
        from stemmap.sim.scenarios import option_names
    return set(option_names())


@pytest.mark.parametrize("scenario", sorted(RANGES))
def test_every_drawn_parameter_is_an_option_of_the_scenario(scenario):
    missing = set(RANGES[scenario]) - _options(scenario)
    assert not missing, f"{scenario} has no option(s) {sorted(missing)}"


@pytest.mark.parametrize("scenario", sorted(RANGES))
def test_draws_are_reproducible_differ_by_seed_and_stay_in_range(scenario):
    a, b = draw_options(scenario, 7), draw_options(scenario, 7)
    assert a == b
    draws = [draw_options(scenario, s) for s in range(40)]
    for name, dist in RANGES[scenario].items():
        vals = [d[name] for d in draws]
        if isinstance(dist, (Uniform, LogUniform)):
            v = np.array(vals)
            assert v.min() >= dist.lo - 1e-9 and v.max() <= dist.hi + 1e-9
            assert v.std() > 0.1 * (dist.hi - dist.lo) / np.sqrt(12), name  # it does vary
        elif isinstance(dist, Choice):
            assert set(vals) <= set(dist.values) and len(set(vals)) > 1
        elif isinstance(dist, Mount):
            v = np.array(vals)
            assert np.hypot(v[:, 0], v[:, 1]).max() <= dist.reach + 1e-6
            assert v[:, 2].min() >= dist.z[0] - 1e-6 and v[:, 2].max() <= dist.z[1] + 1e-6
            assert np.hypot(v[:, 0], v[:, 1]).max() > 0.5 * dist.reach  # any direction, far too
        elif isinstance(dist, Rotated):
            v = np.array(vals)
            assert np.abs(v[:, :2]).max() <= dist.tilt_deg + 1e-6
            assert len({round(y / 90) % 4 for y in v[:, 2]}) >= 3  # mounted any way round


def test_unknown_scenario_is_refused():
    with pytest.raises(StemmapError, match="not available for mls-hectare"):
        draw_options("mls-hectare", 0)


def test_a_randomized_drive_runs_the_draw_and_writes_it(tmp_path):
    out = tmp_path / "drive"
    res = simulate("atv-2d", out, seed=5, randomize=True, duration_s=2.0, formats=("csv",), noise_m=0.02)
    saved = json.loads((out / "truth_draw.json").read_text())
    drawn = draw_options("atv-2d", 5)
    assert saved["drawn"] == json.loads(json.dumps(drawn))
    assert saved["overridden"] == ["noise_m"] and saved["used"]["noise_m"] == 0.02
    assert res["draw"]["noise_m"] == 0.02
    # the drawn laser is the one simulated: the scans' beam step and count are the draw's
    row = (out / "csv" / "laser.csv").read_text().splitlines()[1].split(",")
    assert float(row[2]) == pytest.approx(drawn["resolution_deg"], abs=1e-3)
    assert len(row) - 5 == int(round(180.0 / drawn["resolution_deg"])) + 1


def test_cli_randomize_refuses_a_scenario_without_ranges(tmp_path):
    r = CliRunner().invoke(app, ["simulate", "mls-hectare", "--randomize", "-o", str(tmp_path / "h")])
    assert r.exit_code != 0
    assert "not available for mls-hectare" in r.output
    assert "Traceback" not in r.output
