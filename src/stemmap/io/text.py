"""Reading a small text input (a table, a polygon, a trajectory) with one-line errors."""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError


def read_text(path: str | Path, missing: str = "file not found", unreadable: str = "cannot read the file") -> str:
    """The text of ``path`` (UTF-8, a byte-order mark dropped); ``InputError`` naming the file
    with ``missing`` when it does not exist, ``unreadable`` (and the reason) otherwise."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(path, missing) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"{unreadable} ({exc.__class__.__name__})") from None
