"""report.html in a real headless Chromium (selenium 4): it draws without a JavaScript error,
offline, with one stem-map marker per row of trees.csv, the plot figures of summary.json and,
with a reference tally, the evaluation's detection and commission.

Skips only when chromium / chromedriver (or selenium) are absent. A full-page screenshot is
kept in $STEMMAP_ARTIFACTS (default tests/artifacts/, git-ignored) as report_browser*.png.
"""
from __future__ import annotations

import base64
import csv
import re
from pathlib import Path

import pytest

from conftest import artifacts_dir
from stemmap.config import Config
from stemmap.pipeline import inventory
from stemmap.report.html import PLOT_FIGURE_ROWS
from stemmap.sim import simulate






@pytest.fixture(scope="module")
def plot_run(tmp_path_factory):
    """A small simulated plot (two stations, 12 trees) inventoried with its truth as the field tally."""
    tmp = tmp_path_factory.mktemp("browser")
    sim = tmp / "sim"
    simulate("tls-flat", sim, seed=0, plot=1, station_xy=[(-4, 0), (4, 0)], max_range_m=10, angular_step_deg=0.5)
    stations = sorted(sim.glob("station_??.laz"))
    res = inventory(stations, tmp / "inv", Config(), quiet=True)
    ev = inventory(stations, tmp / "inv_ref", Config(), quiet=True, reference=sim / "truth_trees.csv")
    return tmp / "inv", res.summary, tmp / "inv_ref", ev.summary


def open_report(driver, path: Path, timeout_s: float = 30.0) -> list[dict]:
    """Open the page from the file system, wait until every figure is drawn; the browser log."""
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get_log("browser")  # drop what an earlier page logged
    driver.get(path.resolve().as_uri())
    WebDriverWait(driver, timeout_s).until(
        lambda d: d.execute_script("return document.documentElement.dataset.drawn === '1'"))
    return driver.get_log("browser")


def screenshot(driver, name: str) -> Path:
    """A full-page PNG (beyond the viewport) into the artefacts folder."""
    m = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})
    size = m.get("cssContentSize") or m["contentSize"]
    png = driver.execute_cdp_cmd("Page.captureScreenshot", {
        "format": "png", "captureBeyondViewport": True,
        "clip": {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}})
    out = artifacts_dir() / name
    out.write_bytes(base64.b64decode(png["data"]))
    return out


def number(text: str) -> float:
    """A number as the page writes it ('2 661', '28.8', '97.5 %')."""
    return float(re.sub(r"[^\d.\-]", "", text.replace("\u2009", "").replace("\u2212", "-")))


def rows_of(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def check_page(driver, out: Path, summary: dict, log: list[dict]) -> None:
    severe = [e for e in log if e["level"] == "SEVERE"]
    assert not severe, severe  # no JavaScript error, no failed load
    # offline: nothing was fetched from the network
    remote = driver.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name).filter(n => /^https?:/.test(n))")
    assert remote == []
    # one drawn stem-map marker per row of trees.csv (counted in the rendered SVG)
    n_rows = len(rows_of(out / "trees.csv"))
    assert n_rows > 0
    markers = driver.execute_script(
        "return document.querySelectorAll('#fig-stemmap .scatterlayer .trace:first-child .point').length")
    assert markers == n_rows
    labels = driver.execute_script(
        "return Array.from(document.querySelectorAll('#fig-stemmap .scatterlayer .trace:first-child .textpoint'))"
        ".map(t => t.textContent)")
    assert sorted(labels, key=int) == sorted((r["tree_id"] for r in rows_of(out / "trees.csv")), key=int)
    # every tree in the table
    assert driver.execute_script("return document.querySelectorAll('#tree-table tbody tr').length") == n_rows
    # the plot figures on the page are summary.json's, with the page's rounding
    shown = driver.execute_script(
        "return Object.fromEntries(Array.from(document.querySelectorAll('#plot-figures tr[data-key]'))"
        ".map(r => [r.dataset.key, r.cells[r.cells.length - 1].textContent]))")
    decimals = {k: nd for k, _, nd in PLOT_FIGURE_ROWS}
    for key in ("stems_per_ha", "basal_area_m2_per_ha", "volume_m3_per_ha", "mean_dbh_cm",
                "quadratic_mean_dbh_cm", "loreys_height_m", "dominant_height_m"):
        assert number(shown[key]) == pytest.approx(round(summary["plot"][key], decimals[key])), key
    # the 3D view: the decimated cloud and one stem circle per tree
    pts, circles = driver.execute_script(
        "var c = document.getElementById('fig-cloud'); return [+c.dataset.points, +c.dataset.circles]")
    assert 0 < pts <= 200_000 and circles == n_rows


def test_report_draws_in_chromium(browser, plot_run):
    out, summary, _, _ = plot_run
    log = open_report(browser, out / "report.html")
    check_page(browser, out, summary, log)
    assert not browser.find_elements("id", "evaluation")
    shot = screenshot(browser, "report_browser.png")
    assert shot.stat().st_size > 10_000


def test_report_with_reference_shows_the_evaluation(browser, plot_run):
    _, _, out, summary = plot_run
    log = open_report(browser, out / "report.html")
    check_page(browser, out, summary, log)
    ev = summary["evaluation"]
    assert browser.find_elements("id", "evaluation")
    cards = browser.execute_script(
        "return Object.fromEntries(Array.from(document.querySelectorAll('#evaluation .card[data-key]'))"
        ".map(c => [c.dataset.key, c.querySelector('b').textContent]))")
    assert number(cards["detection_rate"]) == pytest.approx(round(100 * ev["detection_rate"], 1))
    assert number(cards["commission_rate"]) == pytest.approx(round(100 * ev["commission_rate"], 1))
    assert cards["n_matched"].replace(" ", "") == f"{ev['n_matched']}/{ev['n_reference']}"
    # the measured-vs-field scatter with its 1:1 line, the error histogram and the per-tree table
    traces = browser.execute_script(
        "return document.getElementById('fig-eval-scatter').data.map(t => [t.name, t.x.length])")
    assert ["1:1", 2] in traces and ["matched trees", ev["n_matched"]] in traces
    assert browser.execute_script("return document.getElementById('fig-eval-errors').data[0].type") == "histogram"
    n_rows = browser.execute_script("return document.querySelectorAll('#eval-table tbody tr').length")
    assert n_rows >= ev["n_matched"] + ev["n_omitted"] + ev["n_commission"]  # (+ excluded pairs)
    shot = screenshot(browser, "report_browser_evaluation.png")
    assert shot.stat().st_size > 10_000
