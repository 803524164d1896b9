"""Machine-readable logs (``--log-json FILE``): one JSON object per line.

Every command logs its start (command and arguments), each pipeline step as it ends (name and
seconds), warnings, the files it wrote and how it ended (exit code, seconds, the error message).
The lines are appended and flushed as they happen, so a crashed or killed run leaves the log
of what it did. Records go through the standard ``logging`` logger ``stemmap``; without
``--log-json`` nothing is written.
"""
from __future__ import annotations

import datetime as _dt
import json
import logging
import os
from pathlib import Path

LOGGER = logging.getLogger("stemmap")
_current: Path | None = None  # the file of this process's JSON log, if any


class JsonLines(logging.Formatter):
    """A record as one JSON object: time (UTC, ISO 8601), level, event, message and the
    record's ``data`` (a dict given as ``extra={"data": ...}``)."""

    def format(self, record: logging.LogRecord) -> str:
        out = {"time": _dt.datetime.fromtimestamp(record.created, _dt.timezone.utc).isoformat(timespec="milliseconds"),
               "level": record.levelname.lower(), "event": getattr(record, "event", "message"),
               "message": record.getMessage()}
        out.update(getattr(record, "data", {}) or {})
        return json.dumps(out, default=str, ensure_ascii=False)


def open_json_log(path: str | Path) -> Path:
    """Start appending this process's log records to ``path`` (its folder is created)."""
    global _current
    path = Path(path).expanduser().resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    handler.setFormatter(JsonLines())
    handler.setLevel(logging.INFO)
    LOGGER.addHandler(handler)
    LOGGER.setLevel(logging.INFO)
    LOGGER.propagate = False
    _current = path
    return path


def close_json_log() -> None:
    global _current
    for h in list(LOGGER.handlers):
        if isinstance(h, logging.FileHandler):
            h.close()
            LOGGER.removeHandler(h)
    _current = None


def current_log() -> Path | None:
    """The JSON log file of this process (an output folder does not count it as content)."""
    return _current


def event(name: str, message: str = "", level: int = logging.INFO, **data) -> None:
    """Log one event with its data (a no-op without a JSON log)."""
    if LOGGER.handlers:
        LOGGER.log(level, message or name, extra={"event": name, "data": data})


def is_log_file(p: Path) -> bool:
    return _current is not None and os.path.abspath(p) == str(_current)
