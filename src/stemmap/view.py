"""`stemmap view OUTDIR`: serve an output folder on localhost and open its report.

The report works from the file system too; served over http the browser also lets it fetch
the folder's other files (trees.csv, trees.geojson) and keeps one address per run to share on
the machine. Only this machine can connect (127.0.0.1), the folder is served read-only and
nothing else of the file system.
"""
from __future__ import annotations

import functools
import threading
import webbrowser
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from .errors import StemmapError

REPORTS = ("report.html", "evaluation/report.html", "inventory/report.html")
MARKERS = ("summary.json", "trees.csv", "evaluation.json")  # files every stemmap output folder holds one of


def find_report(outdir: Path) -> Path:
    """The report of a stemmap output folder (a demo folder: the evaluation's); a one-line
    error for a missing folder or one stemmap did not write."""
    outdir = Path(outdir)
    if not outdir.exists():
        raise StemmapError(f"{outdir}: no such folder")
    if not outdir.is_dir():
        raise StemmapError(f"{outdir}: not a folder (give the output folder of `stemmap inventory -o`)")
    for rel in REPORTS:
        p = outdir / rel
        if p.is_file() and any((p.parent / m).is_file() for m in MARKERS):
            return p
    raise StemmapError(f"{outdir}: not a stemmap output folder (no report.html beside a summary.json, "
                       f"trees.csv or evaluation.json; make one with `stemmap inventory ... -o {outdir}`)")


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # no request log on the console
        pass


def serve(outdir: Path, port: int = 8765, host: str = "127.0.0.1") -> tuple[ThreadingHTTPServer, str]:
    """A server for ``outdir`` on ``host:port`` (the next free port if that one is taken; 0:
    any), running in a background thread; returns it and the report's URL."""
    report = find_report(outdir)
    handler = functools.partial(_Quiet, directory=str(Path(outdir).resolve()))
    server = None
    for p in ([port + k for k in range(20)] if port else [0]):
        try:
            server = ThreadingHTTPServer((host, p), handler)
            break
        except OSError:
            continue
    if server is None:
        raise StemmapError(f"no free port from {port} to {port + 19} on {host} (choose one with --port)")
    threading.Thread(target=server.serve_forever, daemon=True).start()
    rel = report.relative_to(Path(outdir)).as_posix()
    return server, f"http://{host}:{server.server_address[1]}/{rel}"


def open_in_browser(url: str) -> bool:
    """Open ``url`` in the user's browser; False when there is none (a server, a container)."""
    try:
        return bool(webbrowser.open(url))
    except webbrowser.Error:
        return False
