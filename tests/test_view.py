"""`stemmap view` and `--log-json`: the folder is served on localhost, foreign folders are refused
in one line, and the JSON log records the run."""
import json
import urllib.request

import pytest

from stemmap.view import find_report, serve

from test_cli import one_line_error, run


def _outdir(tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    (d / "report.html").write_text("<!DOCTYPE html><html><body>stem map</body></html>", encoding="utf-8")
    (d / "summary.json").write_text("{}", encoding="utf-8")
    (d / "trees.csv").write_text("tree_id,x,y\n1,0.5,1.5\n", encoding="utf-8")
    return d


def test_view_serves_the_folder_on_localhost(tmp_path):
    d = _outdir(tmp_path)
    server, url = serve(d, port=0)
    try:
        assert url.startswith("http://127.0.0.1:") and url.endswith("/report.html")
        with urllib.request.urlopen(url, timeout=5) as r:
            assert r.status == 200 and b"stem map" in r.read()
        with urllib.request.urlopen(url.replace("report.html", "trees.csv"), timeout=5) as r:
            assert r.read().startswith(b"tree_id")
    finally:
        server.shutdown()
        server.server_close()


def test_view_finds_the_evaluation_report_of_a_demo_folder(tmp_path):
    d = tmp_path / "demo"
    ev = d / "evaluation"
    ev.mkdir(parents=True)
    (ev / "report.html").write_text("<html></html>")
    (ev / "evaluation.json").write_text("{}")
    assert find_report(d) == ev / "report.html"


@pytest.mark.parametrize("kind,needle", [("missing", "no such folder"), ("foreign", "not a stemmap output folder"),
                                          ("file", "not a folder")])
def test_view_refuses_missing_or_foreign_folders_in_one_line(tmp_path, kind, needle):
    p = tmp_path / "x"
    if kind == "foreign":
        p.mkdir()
        (p / "report.html").write_text("<html>someone else's</html>")  # no stemmap files beside it
    elif kind == "file":
        p.write_text("not a folder")
    one_line_error(run("view", p, "--no-browser"), str(p), needle)


def test_log_json_records_the_run_and_its_error(tmp_path):
    log = tmp_path / "logs" / "run.jsonl"
    r = run("evaluate", tmp_path / "missing.csv", "--reference", tmp_path / "ref.csv", "-o", tmp_path / "ev",
            "--log-json", log)
    assert r.exit_code == 1
    lines = [json.loads(s) for s in log.read_text(encoding="utf-8").splitlines()]
    assert lines[0]["event"] == "start" and lines[0]["command"] == "evaluate"
    assert lines[-1]["event"] == "end" and lines[-1]["exit_code"] == 1 and "missing.csv" in lines[-1]["error"]
    assert all({"time", "level", "event", "message"} <= set(x) for x in lines)
