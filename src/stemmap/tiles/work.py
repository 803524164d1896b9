"""The work of one task, run on a Dask worker: pure functions of the survey and a tile.

1. ``sample_blocks`` (first pass, per run of blocks): each block split into the tiles'
   parts, and the points of the two coordinate-hashed samples (``sampling``) the ground and
   the detection's sizes are set from, plus the occupied 1 m cells (the scanned area);
2. ``measure_tile`` then ``finish_tile`` (second pass, per tile): the buffered tile's points,
   their heights above the survey's ground, stems detected with the survey's slice spacings
   and each measured on its own; then — once every tile has given its stems' share of the
   survey's stand figures (taper, bark noise) — the rest of the measurement with those; the
   trees whose centre lies in the core;
3. ``write_tile_cloud`` (third pass, per tile): the core's points classified and labelled
   with the final tree ids, as one LAZ file.
"""
from __future__ import annotations

import resource
import time

import numpy as np

from ..sampling import ground_sample, spacing_sample
from .layout import Tile
from .source import Points, Survey, copc_points, read_tile, split_block
from .state import load_ground


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, MB (the worker's, on a Dask worker)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cells(xyz: np.ndarray) -> np.ndarray:
    """Keys of the occupied 1 m cells."""
    i = np.floor(xyz[:, 0]).astype(np.int64) + 2 ** 31
    j = np.floor(xyz[:, 1]).astype(np.int64) + 2 ** 31
    return np.unique((i << 32) | j)


def _samples(xyz: np.ndarray, n_total: int, fit_points: int) -> dict:
    return {"ground": xyz[ground_sample(xyz, n_total, fit_points)],
            "spacing": xyz[spacing_sample(xyz, n_total)], "cells": _cells(xyz)}


def sample_blocks(survey: Survey, blocks: list[int], tiles: list[Tile], n_total: int, fit_points: int) -> dict:
    """First pass over ``blocks`` (indices into ``survey.blocks``), in order."""
    parts, samples, nonzero = [], [], set()
    for k in blocks:
        pts, names, nz = split_block(survey, k, tiles)
        parts.append(names)
        nonzero |= nz
        samples.append(_samples(pts.xyz, n_total, fit_points))
        del pts
    return {"blocks": blocks, "parts": parts, "attrs": nonzero, **_merge(samples), "peak_rss_mb": peak_rss_mb()}


def sample_copc(survey: Survey, f_index: int, tile: Tile, n_total: int, fit_points: int) -> dict:
    """First pass over one COPC file's points in a tile's core."""
    pts = copc_points(survey, f_index, tile.core)
    pts = pts.subset(tile.owns(pts.xyz[:, 0], pts.xyz[:, 1]))
    nonzero = {a for a, v in pts.attrs.items() if v.any()}
    return {"blocks": [], "parts": [], "attrs": nonzero, **_samples(pts.xyz, n_total, fit_points), "peak_rss_mb": peak_rss_mb()}


def _merge(parts: list[dict]) -> dict:
    if not parts:
        return {"ground": np.zeros((0, 3)), "spacing": np.zeros((0, 3)), "cells": np.zeros(0, np.int64)}
    return {"ground": np.concatenate([p["ground"] for p in parts]),
            "spacing": np.concatenate([p["spacing"] for p in parts]),
            "cells": np.unique(np.concatenate([p["cells"] for p in parts]))}


def _inputs(survey: Survey, tile: Tile, ground):
    """The buffered tile's points and their heights above the survey's ground."""
    pts = read_tile(survey, tile)
    return pts, ground.height_above(pts.xyz)


def _measurement(pts: Points, hag: np.ndarray, ground, candidates: list, cfg):
    """``measure_stems``' shared inputs for a tile, on one process (Dask runs the tiles in parallel)."""
    from ..stems.measure import shared_inputs

    return shared_inputs(pts.xyz, ground, candidates, cfg.model_copy(update={"workers": 1}), hag, cfg.seed,
                         pts.attrs.get("intensity"), pts.attrs.get("point_source_id"),
                         gps_time=pts.attrs.get("gps_time"))


def measure_tile(survey: Survey, tile: Tile, ground_file: str, spacings: dict, cfg, state_path: str) -> dict:
    """Second pass, first half, for one tile: stems detected and each measured on its own
    (``measure_candidates``), kept in ``state_path``; returns what the tile's own stems give to
    the survey's ``StandFigures``."""
    import pickle

    from ..errors import NoTreesError
    from ..io.atomic import atomic_path
    from ..stems.detect import detect_stems
    from ..stems.measure import measure_candidates, stand_contributions

    ground = load_ground(ground_file)
    t0 = time.perf_counter()
    pts, hag = _inputs(survey, tile, ground)
    cands, measured, hidden = [], [], []
    if len(pts.xyz) >= 10:
        try:
            cands = detect_stems(pts.xyz, hag, cfg.stems, seed=cfg.seed, workers=1, spacings=spacings)
        except NoTreesError:
            cands = []
    if cands:
        measured, hidden = measure_candidates(_measurement(pts, hag, ground, cands, cfg))
    with atomic_path(state_path) as tmp, open(tmp, "wb") as f:
        pickle.dump({"candidates": cands, "measured": measured, "hidden": hidden}, f, protocol=pickle.HIGHEST_PROTOCOL)
    own = lambda x, y: bool(tile.owns(np.array([x]), np.array([y]))[0])  # noqa: E731
    return {"tile": tile.name, "stand": stand_contributions(measured, cands, cfg, keep=own),
            "points": int(len(pts.xyz)), "seconds": round(time.perf_counter() - t0, 3),
            "peak_rss_mb": round(peak_rss_mb(), 1)}


def finish_tile(survey: Survey, tile: Tile, ground_file: str, stand, cfg, state_path: str) -> dict:
    """Second pass, second half, for one tile: the rest of the measurement with the survey's
    ``StandFigures`` (``finish_stems``); the trees whose centre the tile owns."""
    import pickle

    from ..errors import NoTreesError
    from ..stems.measure import finish_stems

    ground = load_ground(ground_file)
    t0 = time.perf_counter()
    with open(state_path, "rb") as f:
        kept = pickle.load(f)
    trees = []
    if kept["measured"] or kept["hidden"]:
        pts, hag = _inputs(survey, tile, ground)
        try:
            trees = finish_stems(_measurement(pts, hag, ground, kept["candidates"], cfg), kept["measured"],
                                 kept["hidden"], stand)
        except NoTreesError:
            trees = []
    owned = [t for t in trees if tile.owns(np.array([t.x]), np.array([t.y]))[0]]
    return {"tile": tile.name, "trees": owned, "seconds": round(time.perf_counter() - t0, 3),
            "peak_rss_mb": round(peak_rss_mb(), 1)}


def write_tile_cloud(survey: Survey, tile: Tile, ground_file: str, trees: list, path: str) -> dict:
    """Third pass for one tile: its core's points with classes and ``tree_id`` into ``path``."""
    from ..cloud import Cloud
    from ..io import write_cloud
    from ..pipeline import classify_points
    from ..stems.measure import label_points

    ground = load_ground(ground_file)
    t0 = time.perf_counter()
    pts = read_tile(survey, tile, box=tile.core)
    pts = pts.subset(tile.owns(pts.xyz[:, 0], pts.xyz[:, 1]))
    if len(pts.xyz):
        hag = ground.height_above(pts.xyz)
        tid = label_points(pts.xyz, hag, trees).astype(np.uint32)
        kept = {k: pts.attrs[k] for k in ("intensity", "point_source_id") if k in pts.attrs}
        write_cloud(path, Cloud(pts.xyz, survey.offset, {"classification": classify_points(hag, tid),
                                                         "tree_id": tid, **kept}, survey.crs))
    return {"tile": tile.name, "points": int(len(pts.xyz)), "seconds": round(time.perf_counter() - t0, 3),
            "peak_rss_mb": round(peak_rss_mb(), 1)}


__all__ = ["sample_blocks", "sample_copc", "measure_tile", "finish_tile", "write_tile_cloud"]
