"""Atomic output: every file is written to a temporary name and renamed when complete,
and an output folder is prepared so that nothing is half-written or overwritten silently."""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from .. import logs
from ..errors import StemmapError

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; rename it over ``path`` if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part" + path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are ordinary files
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")


class OutputDir:
    """An output folder filled in a staging folder and moved into place on success.

    ``OutputDir(out, force)`` refuses a non-empty folder without ``force``; files are written
    under ``.staging`` and moved to ``out`` by ``commit()``; ``abort()`` removes the staging, so a
    failed run leaves nothing half-written.
    """

    def __init__(self, out: str | Path, force: bool = False):
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise StemmapError(f"{self.out}: output path exists and is not a folder")
        if self.out.is_dir() and any(not p.name.startswith(".stemmap-staging") and not logs.is_log_file(p)
                                     for p in self.out.iterdir()) and not force:
            raise StemmapError(f"{self.out}: output folder is not empty (use --force to overwrite)")
        self.created = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        self.staging = Path(tempfile.mkdtemp(prefix=".stemmap-staging-", dir=self.out))

    def path(self, name: str) -> Path:
        p = self.staging / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def commit(self) -> list[Path]:
        written = []
        for p in sorted(self.staging.rglob("*")):
            if p.is_file():
                dest = self.out / p.relative_to(self.staging)
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(p, dest)
                written.append(dest)
        shutil.rmtree(self.staging, ignore_errors=True)
        return written

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)
        with contextlib.suppress(OSError):
            if self.created and not any(self.out.iterdir()):
                self.out.rmdir()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.abort()
        return False
