"""Progress display and timings of pipeline steps (rich), silent with ``--quiet``."""
from __future__ import annotations

import contextlib
import time

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from . import logs


@contextlib.contextmanager
def no_step(name: str, total: int | None = 1):
    """A step that shows nothing (``Steps.step``'s stand-in for callers without a display)."""
    yield lambda n=1: None


class Steps:
    """Named pipeline steps with a live spinner/bar on stderr and their wall times."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.timings: dict[str, float] = {}
        self.console = Console(stderr=True, quiet=quiet)
        self._progress: Progress | None = None

    def __enter__(self):
        if not self.quiet:
            self._progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                      TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                                      console=self.console, transient=False)
            self._progress.start()
        return self

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.stop()
        return False

    @contextlib.contextmanager
    def step(self, name: str, total: int | None = 1):
        """A step; yields ``advance(n=1)`` for steps made of several parts."""
        t0 = time.perf_counter()
        task = self._progress.add_task(name, total=total) if self._progress else None

        def advance(n: int = 1):
            if task is not None:
                self._progress.advance(task, n)

        ok = False
        try:
            yield advance
            ok = True
        finally:
            dt = time.perf_counter() - t0
            self.timings[name] = round(self.timings.get(name, 0.0) + dt, 3)
            logs.event("step", name, step=name, seconds=round(dt, 3), ok=ok)
            if task is not None:
                self._progress.update(task, completed=total or 1, total=total or 1)

    def log(self, msg: str) -> None:
        self.console.print(msg)
        logs.event("warning", msg)

    def note(self, msg: str) -> None:
        """Information, not a warning (e.g. what a resumed run kept)."""
        self.console.print(msg)
        logs.event("note", msg)
