import pytest

from stemmap.config import Config, load_config
from stemmap.errors import StemmapError


def test_defaults_and_toml_override(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("seed = 3\n[measure]\nbreast_height_m = 1.37\n[registration]\npair_tolerance_m = 0.08\n")
    c = load_config(p)
    assert c.seed == 3 and c.measure.breast_height_m == 1.37 and c.registration.pair_tolerance_m == 0.08
    assert c.stems.min_dbh_cm == Config().stems.min_dbh_cm


@pytest.mark.parametrize("text,msg", [
    ("[measure]\nbreast_height_m = -1\n", "measure.breast_height_m"),
    ("[measure]\nbrest_height_m = 1\n", "brest_height_m"),
    ("[measure\n", "not valid TOML"),
])
def test_invalid_config_is_one_line(tmp_path, text, msg):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(StemmapError) as e:
        load_config(p)
    assert msg in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)


def test_printed_config_loads_back(tmp_path):
    from typer.testing import CliRunner
    from stemmap.cli import app
    r = CliRunner().invoke(app, ["config"])
    assert r.exit_code == 0
    p = tmp_path / "all.toml"
    p.write_text(r.stdout)
    assert load_config(p) == Config()
