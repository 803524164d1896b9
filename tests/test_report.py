"""report.html: self-contained, one marker per tree, the plot figures and the evaluation."""
from __future__ import annotations

import base64
import json
import re

import numpy as np
import plotly.graph_objects as go
import pytest

from stemmap.evaluate import TreeSet, evaluate
from stemmap.inventory import Tree, plot_figures, read_trees_csv, write_trees_csv
from stemmap.report import write_report


def make_trees(n=25, seed=3):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-10, 10, (n, 2))
    return [Tree(k + 1, float(x), float(y), 100.0 + 0.1 * x, float(d), height_m=float(10 + 0.3 * d),
                 crown_base_m=5.0, volume_m3=0.0008 * d ** 2, n_points=200, fit_rmse_cm=0.5,
                 quality=float(q), arc_deg=270.0, top_visible=bool(k % 2))
            for k, ((x, y), d, q) in enumerate(zip(xy, rng.uniform(8, 50, n), rng.uniform(0, 1, n)))]


def figures(text: str) -> dict:
    """The embedded plotly figures of a page, by target div id."""
    blocks = re.findall(r'<script type="application/json" class="plotly-fig" data-target="([^"]+)">(.*?)</script>',
                        text, flags=re.S)
    return {k: json.loads(v) for k, v in blocks}


def summary_for(trees):
    return {"plot": plot_figures(trees, 400.0), "n_trees": len(trees), "inputs": ["s1.laz", "s2.laz"],
            "stations": [{"station": 1, "file": "s1.laz", "x": 0.0, "y": 0.0}, {"station": 2, "file": "s2.laz", "x": 5.0, "y": 0.0}],
            "timings_s": {"terrain": 1.5, "stems": 2.25}, "version": "0.1.0",
            "settings": {"stems": {"min_dbh_cm": 7.0}}, "warnings": ["2 stems had a poor arc coverage"]}


def test_report_is_offline_and_has_one_marker_per_tree(tmp_path):
    trees = make_trees()
    summary = summary_for(trees)
    path = write_report(tmp_path / "report.html", trees, summary)
    text = path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert not re.search(r"<script[^>]*\bsrc\s*=", text, flags=re.I)  # nothing fetched: no CDN
    assert not re.search(r"<link[^>]*href\s*=\s*[\"']https?://", text, flags=re.I)
    assert text.count("* plotly.js v") == 1  # the library is embedded exactly once
    figs = figures(text)
    stem = figs["fig-stemmap"]
    go.Figure(stem)  # a valid plotly figure
    tr = stem["data"][0]  # the trees: the first trace
    assert len(tr["x"]) == len(tr["y"]) == len(tr["marker"]["size"]) == len(trees)
    assert tr["x"][3] == pytest.approx(trees[3].x) and tr["text"][3] == "4"
    big, small = np.argmax([t.dbh_cm for t in trees]), np.argmin([t.dbh_cm for t in trees])
    assert tr["marker"]["size"][big] > tr["marker"]["size"][small]  # sized by DBH
    assert tr["marker"]["color"][5] == pytest.approx(trees[5].quality)
    (stn,) = [t for t in stem["data"] if t["name"] == "scan station"]
    assert stn["x"] == [0.0, 5.0]
    go.Figure(figs["fig-dbh"])
    # plot figures with units, from summary["plot"]
    p = summary["plot"]
    assert "Basal area (m²/ha)" in text and f"{p['basal_area_m2_per_ha']:.1f}" in text
    assert "Stem density (stems/ha)" in text and f"{p['stems_per_ha']:.0f}" in text
    assert "Lorey's mean height (m)" in text and f"{p['loreys_height_m']:.1f}" in text
    assert "Dominant height (m)" in text and f"{p['dominant_height_m']:.1f}" in text
    # the tree table has one row per tree; the diameter-class bars add up to the trees
    trees_table = text.split('id="trees"')[1].split("</section>")[0]
    assert trees_table.count("<tr>") == len(trees) + 1
    assert sum(figs["fig-dbh"]["data"][0]["y"]) == len(trees)
    assert "2 stems had a poor arc coverage" in text and "How this run was made" in text
    assert "s2.laz" in text and "2.25" in text
    assert not list(tmp_path.glob(".*part*"))


def test_report_tolerates_a_bare_summary_and_rows_from_csv(tmp_path):
    trees = make_trees(8)
    write_trees_csv(tmp_path / "trees.csv", trees)
    rows = read_trees_csv(tmp_path / "trees.csv")
    text = write_report(tmp_path / "r1.html", rows, {}).read_text()
    tr = figures(text)["fig-stemmap"]["data"][0]
    assert len(tr["x"]) == 8
    assert "per-hectare figures are not given" in text
    text = write_report(tmp_path / "r2.html", [], None).read_text()
    assert "No trees" in text
    text = write_report(tmp_path / "r3.html", tmp_path / "trees.csv", {"warnings": None}).read_text()
    assert "Stem map" in text


def test_report_escapes_user_text(tmp_path):
    trees = make_trees(3)
    text = write_report(tmp_path / "r.html", trees, {"inputs": ["<script>alert(1)</script>.laz"]}).read_text()
    assert "<script>alert(1)" not in text and "&lt;script&gt;alert(1)" in text


def test_report_with_cloud_and_evaluation(tmp_path):
    trees = make_trees(20)
    n = len(trees)
    xy = np.array([[t.x, t.y] for t in trees])
    dbh = np.array([t.dbh_cm for t in trees]) - 1.0  # the stem map overestimates by 1 cm
    nan = np.full(n + 1, np.nan)
    ref = TreeSet([f"F{k}" for k in range(n + 1)], np.vstack([xy, [[30.0, 30.0]]]), np.append(dbh, 25.0),
                  nan, nan, nan, source="tally.csv")
    ev = evaluate(trees, ref)
    assert ev.n_matched == n and ev.n_reference == n + 1
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(250_000, 3)) * [5, 5, 3] + [500_000.0, 4_100_000.0, 300.0]
    text = write_report(tmp_path / "r.html", trees, summary_for(trees), evaluation=ev, cloud_sample=cloud).read_text()
    figs = figures(text)
    view = json.loads(re.search(r'<script type="application/json" class="cloud-data"[^>]*>(.*?)</script>', text,
                                flags=re.S).group(1))
    assert view["n"] == 200_000  # decimated to the cap
    q = np.frombuffer(base64.b64decode(view["pos"]), "<u2").reshape(-1, 3)
    xyz = q / 65535 * np.array(view["span"]) - np.array(view["span"]) / 2 + view["centre"]
    assert np.abs(xyz.mean(0) - [500_000.0, 4_100_000.0, 300.0]).max() < 0.1  # quantised over the box
    assert len(base64.b64decode(view["h"])) == 200_000
    # one stem circle per tree: DBH radius at breast height above its ground (relative to the centre)
    assert len(view["trees"]) == n
    t0 = view["trees"][0]
    assert t0[3] == pytest.approx(trees[0].dbh_cm / 200, abs=1e-4) and t0[4] == trees[0].tree_id
    assert t0[2] + view["centre"][2] == pytest.approx(trees[0].z_ground + 1.3, abs=2e-3)
    sc = figs["fig-eval-scatter"]
    go.Figure(sc)
    (pts_tr,) = [t for t in sc["data"] if t["name"] == "matched trees"]
    assert np.allclose(np.array(pts_tr["y"]) - np.array(pts_tr["x"]), 1.0)
    go.Figure(figs["fig-eval-errors"])
    assert np.allclose(figs["fig-eval-errors"]["data"][0]["x"], 1.0)
    (om,) = [t for t in figs["fig-stemmap"]["data"] if t["name"] == "reference tree not found"]
    assert om["x"] == [30.0]
    assert "Evaluation against the reference" in text and "95.2 %" in text  # 20 of 21 found
    ev_table = text.split('id="evaluation"')[1].split("</section>")[0]
    assert ev_table.count('<tr class="matched">') == n and ev_table.count('<tr class="omission">') == 1


def test_marker_sizes_follow_dbh_and_stand_spacing():
    from stemmap.report.html import marker_sizes
    xy = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2) * 3.0  # 3 m spacing
    dbh = np.full(25, 30.0)
    dbh[0] = 60.0
    s = marker_sizes(xy, dbh, map_px=150.0)
    assert s[1] == pytest.approx(0.45 * 3.0 * 150.0 / 12.0)  # median tree: 0.45 of the spacing
    assert s[0] == pytest.approx(2 * s[1])
    assert np.allclose(marker_sizes(xy * 10, dbh, 150.0)[1:], s[1:], rtol=1e-9)  # scale-free


def test_report_package_import_is_cheap():
    import subprocess
    import sys
    code = "import sys, stemmap.report; print('plotly' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_stem_map_has_equal_aspect_over_the_data_and_a_trajectory(tmp_path):
    trees = make_trees(30)
    traj = np.column_stack([np.linspace(-10, 10, 50), np.linspace(-3, 3, 50)])
    text = write_report(tmp_path / "r.html", trees, summary_for(trees), trajectory=traj).read_text()
    stem = figures(text)["fig-stemmap"]
    xr, yr = stem["layout"]["xaxis"]["range"], stem["layout"]["yaxis"]["range"]
    xs = [t.x for t in trees] + [0.0, 5.0]
    ys = [t.y for t in trees] + [0.0, 5.0]
    assert xr[0] < min(xs) and xr[1] > max(xs) and xr[1] - xr[0] < 1.3 * (max(xs) - min(xs)) + 5
    assert yr[0] < min(ys) and yr[1] > max(ys)
    assert stem["layout"]["yaxis"]["scaleanchor"] == "x"
    (tj,) = [t for t in stem["data"] if t["name"] == "trajectory"]
    assert len(tj["x"]) == 50 and tj["mode"] == "lines"


def test_report_tables_list_every_tree_and_the_plot_figures_carry_keys(tmp_path):
    trees = make_trees(120)
    summary = summary_for(trees)
    text = write_report(tmp_path / "r.html", trees, summary).read_text()
    table = text.split('id="tree-table"')[1].split("</table>")[0]
    assert table.count("<tr>") == 121
    for key in ("stems_per_ha", "basal_area_m2_per_ha", "dominant_height_m"):
        assert f'data-key="{key}"' in text.split('id="plot-figures"')[1].split("</table>")[0]
    assert "-0.0<" not in text and "All 32 settings" not in text  # (no Config dump given here)


def test_run_section_shows_changed_settings_first(tmp_path):
    from stemmap.config import Config
    cfg = Config().model_dump(mode="json")
    cfg["stems"]["min_dbh_cm"] = 9.5
    trees = make_trees(5)
    text = write_report(tmp_path / "r.html", trees, {}, run_info={"settings": cfg, "numpy": "9.9"}).read_text()
    run = text.split('id="run"')[1]
    assert "Changed from the defaults" in run and "stems.min_dbh_cm</code> = 9.5" in run
    assert run.index("Changed from the defaults") < run.index("<details>")
    assert "numpy 9.9" in run
