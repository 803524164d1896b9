"""Remeasurement step 1: a campaign — one measurement of the plot: its trees, date and frame.

A campaign is an inventory output folder (trees.csv; summary.json gives the survey date, the
DBH threshold and the CRS; georeference.json, when present, places its frame in a CRS) or a
trees table from any source: our trees.csv, a field tally (one plot chosen with ``plot``) or
any table with an id, x/y and DBH (``evaluate.read_reference``). Dates given by the user win
over the files' own.
"""
from __future__ import annotations

import datetime
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, StemmapError
from ..evaluate import TreeSet, read_reference, tree_set
from ..io.text import read_table

DEFAULT_MIN_DBH_CM = 7.0  # the inventory threshold when a table does not say


@dataclass
class Campaign:
    """One measurement of the plot, in its own frame."""
    label: str                 # "old" or "new" (messages)
    source: str
    trees: TreeSet
    date: datetime.date
    date_source: str           # where the date came from
    min_dbh_cm: float          # the campaign's DBH threshold
    kind: str                  # "inventory" or "table"
    georef: object | None = None  # a georef.Georeference, when the campaign is placed in a CRS

    @property
    def has_volume(self) -> bool:
        return bool(np.isfinite(self.trees.volume_m3).any())


def parse_date(text: str, what: str) -> datetime.date:
    """A date as YYYY-MM-DD (or a year YYYY, taken as 1 July); one-line error otherwise."""
    s = str(text).strip()
    try:
        if len(s) == 4 and s.isdigit():
            return datetime.date(int(s), 7, 1)
        return datetime.date.fromisoformat(s)
    except ValueError:
        raise StemmapError(f"{what} {s!r}: expected a date YYYY-MM-DD (or a year YYYY)") from None


def read_campaign(path: str | Path, label: str, date: str | None = None, plot=None) -> Campaign:
    """Read a campaign (inventory folder or trees table); ``date`` overrides the files' date,
    ``plot`` picks one plot of a multi-plot tally."""
    path = Path(path)
    opt = f"--{label}-date"
    if not path.exists():
        raise InputError(path, "not found (give an inventory output folder or a trees table)")
    summary, georef, kind = {}, None, "table"
    if path.is_dir():
        table = path / "trees.csv"
        if not table.is_file():
            raise InputError(path, "not an inventory output folder (no trees.csv in it)")
        kind = "inventory"
        if (path / "summary.json").is_file():
            try:
                summary = json.loads((path / "summary.json").read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise InputError(path / "summary.json", f"not readable JSON ({exc})") from None
        from ..georef import load_georeference
        georef = load_georeference(path)
        if georef is None and summary.get("crs"):  # the scans were in a CRS already
            from ..georef import Georeference
            georef = Georeference(summary["crs"], np.eye(3), "inventory CRS", 0, None)
        trees = tree_set(table)
    else:
        trees = _read_table(path, plot, label)
    if len(trees) == 0:
        raise InputError(path, "holds no trees")
    if not np.isfinite(trees.xy).all():
        raise InputError(path, "some trees have no position (x, y): remeasurement matches trees by position")
    if date is not None:
        when, where = parse_date(date, opt), opt
    elif summary.get("survey_date"):
        when, where = parse_date(summary["survey_date"], f"{path}/summary.json survey_date"), \
            "summary.json (the scans' LAS creation date)"
    else:
        raise StemmapError(f"{path}: the date of the {label} campaign is unknown (its files carry none): "
                           f"give {opt} YYYY-MM-DD")
    stems = ((summary.get("run") or {}).get("settings") or {}).get("stems") or {}
    min_dbh = float(stems.get("min_dbh_cm", DEFAULT_MIN_DBH_CM))
    return Campaign(label, str(path), trees, when, where, min_dbh, kind, georef)


def _read_table(path: Path, plot, label: str) -> TreeSet:
    """A trees table: our trees.csv (every column) or any tally (``read_reference``)."""
    cols, _, _ = read_table(path)
    if plot is None and {"tree_id", "x", "y", "dbh_cm", "quality"} <= set(cols):
        return tree_set(path)  # our own trees.csv, outside its folder
    try:
        return read_reference(path, plot)
    except InputError as exc:
        if "choose one with --plot" in exc.problem:
            raise InputError(path, exc.problem.replace("--plot", f"--{label}-plot")) from None
        if "missing column" in exc.problem and ("x_m" in exc.problem or "y_m" in exc.problem):
            raise InputError(path, exc.problem + "; remeasurement needs each tree's position") from None
        raise
