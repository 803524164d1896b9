import os
from pathlib import Path

import pytest

# shared/ lies beside the checkout (as CI lays it); STEMMAP_SHARED overrides
SHARED = Path(os.environ.get("STEMMAP_SHARED", Path(__file__).resolve().parents[2] / "shared"))
DATA = SHARED / "data"
REAL_LAZ = DATA / "pine_plot_tls.laz"
FIELD_CSV = DATA / "field_plots_pinus.csv"
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


def pytest_report_header(config):
    return f"shared data: {DATA} ({'found' if DATA.exists() else 'MISSING'})"
