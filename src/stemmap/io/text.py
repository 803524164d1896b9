"""Reading a small text input (a table, a polygon, a trajectory) with one-line errors."""
from __future__ import annotations

import csv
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


def read_table(path: str | Path, unreadable: str = "cannot read as a text table") -> tuple[list[str], list[tuple[int, list[str]]], str]:
    """A small CSV (``,``, ``;`` or tab, found from the header): the header (lower case,
    stripped), the (line number, cells) of every non-blank row, and the delimiter."""
    path = Path(path)
    text = read_text(path, "file not found", unreadable)
    numbered = [(k + 1, ln) for k, ln in enumerate(text.splitlines()) if ln.strip()]
    if not numbered:
        raise InputError(path, "empty file")
    head = numbered[0][1]
    delim = max(",;\t", key=head.count) if any(c in head for c in ",;\t") else ","
    rows = list(csv.reader([ln for _, ln in numbered], delimiter=delim))
    header = [h.strip().lower() for h in rows[0]]
    return header, [(k, r) for (k, _), r in zip(numbered[1:], rows[1:])], delim
