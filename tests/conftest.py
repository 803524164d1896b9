import os
import shutil
from pathlib import Path

import pytest

# shared/ lies beside the checkout (as CI lays it); STEMMAP_SHARED overrides
SHARED = Path(os.environ.get("STEMMAP_SHARED", Path(__file__).resolve().parents[2] / "shared"))
DATA = SHARED / "data"
REAL_LAZ = DATA / "pine_plot_tls.laz"
FIELD_CSV = DATA / "field_plots_pinus.csv"
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def artifacts_dir() -> Path:
    """Where screenshots go: $STEMMAP_ARTIFACTS, default tests/artifacts/ (git-ignored)."""
    d = Path(os.environ.get("STEMMAP_ARTIFACTS") or ARTIFACTS)
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def browser():
    """Debian's headless Chromium through chromedriver (selenium 4); skips only when they are absent."""
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        pytest.skip(f"needs chromium ({CHROMIUM}) and chromedriver ({CHROMEDRIVER}); `make test` installs them")
    webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (the dev extra)")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,1000"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)  # explicit path: no Selenium Manager
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


def pytest_report_header(config):
    return f"shared data: {DATA} ({'found' if DATA.exists() else 'MISSING'})"
