"""The run's work folder, ``OUT/tiles/``: what makes a tiled run resumable.

- ``plan.json``: the inputs (path, points, size, modification time), the tile layout and
  every setting; a rerun resumes only when its plan is the same;
- ``survey.pkl`` and ``ground.pkl``: the first pass's result (which tiles have parts of which
  blocks, the slice spacings, the scanned area; the ground, which every worker reads once),
  so a resumed run does not redo it;
- ``parts/<tile>/``: the tiles' points cut out of the input's blocks by the first pass
  (removed when the run is complete);
- ``state/<tile>.pkl`` and ``<tile>.measured.json``: a tile's stems measured one by one (the
  first half of its work) and their share of the stand figures;
- ``<tile>.json``: a finished tile's trees (written atomically when the tile is done: a tile
  without one is computed again, never half-kept); ``<tile>.cloud.json``: its cloud is written.
"""
from __future__ import annotations

import functools
import json
import pickle
import shutil
from dataclasses import fields
from pathlib import Path

from ..errors import StemmapError
from ..inventory import Tree
from ..io.atomic import atomic_path, write_text

WORK = "tiles"


def tree_to_json(t: Tree) -> dict:
    d = {f.name: _plain(getattr(t, f.name)) for f in fields(Tree)}
    d["slices"] = [[lo, hi, _plain(v[0]), _plain(v[1])] for (lo, hi), v in t.slices.items()]
    return d


def tree_from_json(d: dict) -> Tree:
    t = Tree(**{f.name: d.get(f.name) for f in fields(Tree)})
    t.slices = {(lo, hi): (dbh, cred) for lo, hi, dbh, cred in d.get("slices", [])}
    return t


def _plain(v):
    if v is None or isinstance(v, (bool, int, str)):
        return v
    if hasattr(v, "item"):
        v = v.item()
    return v if not isinstance(v, float) else float(v)


class WorkFolder:
    """``OUT/tiles``: the plan, the first pass and the finished tiles."""

    def __init__(self, out: Path, plan: dict, force: bool):
        self.out = Path(out)
        self.dir = self.out / WORK
        self.plan = plan
        plan_file = self.dir / "plan.json"
        if self.out.exists() and any(self.out.iterdir()):
            if force:
                shutil.rmtree(self.out)
            elif not plan_file.exists():
                raise StemmapError(f"{self.out} is not empty and holds no tiled run to resume; "
                                   "give another -o or --force to replace it")
            elif json.loads(plan_file.read_text()) != json.loads(json.dumps(plan)):
                raise StemmapError(f"{self.out} holds a tiled run of other inputs or settings; "
                                   "give another -o, the same inputs and settings to resume it, or --force to start over")
        self.resumed = plan_file.exists()
        self.dir.mkdir(parents=True, exist_ok=True)
        if not self.resumed:
            write_text(plan_file, json.dumps(plan, indent=1))

    def load_survey(self):
        p = self.dir / "survey.pkl"
        if not p.exists():
            return None
        with open(p, "rb") as f:
            return dict(pickle.load(f), ground=load_ground(self.ground_file()))

    def save_survey(self, obj) -> None:
        """The first pass: the ground into ``ground.pkl`` (first: ``survey.pkl`` marks the pass done), the rest into ``survey.pkl``."""
        with atomic_path(self.dir / "ground.pkl") as tmp, open(tmp, "wb") as f:
            pickle.dump(obj["ground"], f, protocol=pickle.HIGHEST_PROTOCOL)
        rest = {k: v for k, v in obj.items() if k != "ground"}
        with atomic_path(self.dir / "survey.pkl") as tmp, open(tmp, "wb") as f:
            pickle.dump(rest, f, protocol=pickle.HIGHEST_PROTOCOL)

    def ground_file(self) -> str:
        """The survey's ground model, for the workers (``load_ground``)."""
        return str(self.dir / "ground.pkl")

    def done(self, name: str) -> dict | None:
        p = self.dir / f"{name}.json"
        return json.loads(p.read_text()) if p.exists() else None

    def save_tile(self, result: dict) -> None:
        r = dict(result, trees=[tree_to_json(t) for t in result["trees"]])
        write_text(self.dir / f"{result['tile']}.json", json.dumps(r))

    def state_path(self, name: str) -> Path:
        (self.dir / "state").mkdir(exist_ok=True)
        return self.dir / "state" / f"{name}.pkl"

    def measured(self, name: str) -> dict | None:
        """The tile's first half: its stand-figure share (None when it must be measured again:
        never done, or its state gone before the tile was finished)."""
        p = self.dir / f"{name}.measured.json"
        if not p.exists() or (self.done(name) is None and not self.state_path(name).exists()):
            return None
        return json.loads(p.read_text())

    def save_measured(self, result: dict) -> None:
        write_text(self.dir / f"{result['tile']}.measured.json", json.dumps(result))

    def cloud_done(self, name: str) -> bool:
        return (self.dir / f"{name}.cloud.json").exists()

    def save_cloud(self, result: dict) -> None:
        write_text(self.dir / f"{result['tile']}.cloud.json", json.dumps(result))

    def remove_parts(self) -> None:
        """The tiles' inputs and half-way states: not needed once every tile is done."""
        shutil.rmtree(self.dir / "parts", ignore_errors=True)
        shutil.rmtree(self.dir / "state", ignore_errors=True)


@functools.lru_cache(maxsize=2)
def _ground(path: str, mtime_ns: int):
    with open(path, "rb") as f:
        return pickle.load(f)


def load_ground(path: str):
    """The ground model of ``ground.pkl`` (read once per worker process)."""
    return _ground(path, Path(path).stat().st_mtime_ns)
