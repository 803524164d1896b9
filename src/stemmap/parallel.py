"""Independent per-stem work on all cores of one machine.

The stems of a plot are measured independently (each from its own column of points), so the
work is split over a pool of forked processes that inherit the cloud without copying it
(copy-on-write); only the small per-stem results travel back. Where ``fork`` is not
available, for a handful of items, or inside a daemonic worker process (a pool's or Dask's),
the work runs in this process. (Areas larger than one machine's memory are tiled over Dask
instead.) Whole-cloud steps release the GIL in numpy's and scipy's loops: a ``Background``
thread does independent work beside them (the column index while the ground is fitted, the
compression of cloud.laz while the other outputs are written); it is always joined before
a pool forks.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import threading
from typing import Any, Callable

MIN_ITEMS = 8  # fewer items run in this process: starting the pool costs more than it saves

_STATE: Any = None  # the shared inputs, inherited by the forked workers


def cpu_count() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _call(args):
    fn, i = args
    return fn(_STATE, i)


def map_items(fn: Callable[[Any, int], Any], n: int, state: Any, workers: int = 0,
              progress: Callable[[int], None] | None = None) -> list:
    """``[fn(state, i) for i in range(n)]`` on ``workers`` processes (0: one per core), in
    order; ``progress(1)`` after each item. ``fn`` must be a module-level function."""
    global _STATE
    workers = cpu_count() if workers <= 0 else workers
    workers = min(workers, max(1, n // 4))
    _STATE = state
    try:
        if (workers <= 1 or n < MIN_ITEMS or "fork" not in mp.get_all_start_methods()
                or mp.current_process().daemon):  # a pool's (e.g. Dask's) worker may not fork one
            out = []
            for i in range(n):
                out.append(fn(state, i))
                if progress is not None:
                    progress(1)
            return out
        with mp.get_context("fork").Pool(workers) as pool:
            out = []
            for r in pool.imap(_call, [(fn, i) for i in range(n)], chunksize=max(1, n // (8 * workers))):
                out.append(r)
                if progress is not None:
                    progress(1)
            return out
    finally:
        _STATE = None


class Background:
    """``fn(*args)`` computed in a thread while the caller goes on; ``result()`` waits for it
    and re-raises its error. (numpy's and scipy's loops release the GIL, so on two cores the
    two run side by side.)"""

    def __init__(self, fn: Callable[..., Any], *args):
        self._out: Any = None
        self._err: BaseException | None = None

        def run():
            try:
                self._out = fn(*args)
            except BaseException as exc:  # handed to result()
                self._err = exc

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def result(self) -> Any:
        self._thread.join()
        if self._err is not None:
            raise self._err
        return self._out
