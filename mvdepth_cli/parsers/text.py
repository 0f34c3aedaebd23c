"""Text files as users give them: read whole with clear errors, split into rows of fields.

Every problem with a file is one `MvdepthError` naming the file and, where there is one, the line
(`file_error`). Comment lines start with `#`.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import file_error

_MAX_TEXT_BYTES = 1 << 30
_NUMBER_SEP = re.compile(r"[\s,;]+")

Rows = list[tuple[int, list[str]]]


def show(token: str) -> str:
    """A token quoted for a one-line message (escapes control characters, truncates)."""
    return repr(token if len(token) <= 80 else token[:80] + "...")


def read_text(path: str | Path) -> str:
    """Whole file as text; missing, unreadable, empty and binary files raise `MvdepthError`."""
    p = Path(path)
    try:
        if p.is_dir():
            raise file_error(p, "is a folder, not a text file")
        if p.stat().st_size > _MAX_TEXT_BYTES:
            raise file_error(p, "is too large to be a text file of poses, intrinsics or timestamps")
        data = p.read_bytes()
    except FileNotFoundError:
        raise file_error(p, "file not found") from None
    except OSError as e:
        raise file_error(p, f"cannot be read ({e.strerror or e})") from None
    except ValueError:  # e.g. a NUL character in the path
        raise file_error(p, "is not a valid file path") from None
    if b"\0" in data:
        raise file_error(p, "is not a text file (it contains binary data)")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise file_error(p, f"is not a text file (byte {e.start} is not UTF-8)") from None
    if not text.strip():
        raise file_error(p, "is empty")
    return text


def read_rows(path: str | Path, numbers: bool = True, brackets: bool = False) -> Rows:
    """(line number from 1, fields) of each line that is not blank or a `#` comment.

    numbers: fields split on whitespace, commas and semicolons (else whitespace only);
    brackets: `[ ] ( )` are treated as separators too (numpy-printed matrices).
    """
    rows: Rows = []
    text = read_text(path).replace("\r\n", "\n").replace("\r", "\n")
    for i, raw in enumerate(text.split("\n"), start=1):
        line = raw.split("#", 1)[0]
        if brackets:
            line = line.translate(str.maketrans("[]()", "    "))
        fields = [f for f in (_NUMBER_SEP.split(line) if numbers else line.split()) if f]
        if fields:
            rows.append((i, fields))
    return rows


def number(token: str, path: str | Path, line: int, finite: bool = True) -> float:
    """A float (finite unless finite=False) from a token, else a file:line error."""
    try:
        value = float(token)
    except ValueError:
        raise file_error(path, f"{show(token)} is not a number (comment lines start with #)", line) from None
    if finite and not np.isfinite(value):
        raise file_error(path, f"{show(token)} is not a finite number (NaN or inf)", line)
    return value


def check_sorted(timestamps: np.ndarray, lines: list[int], path: str | Path) -> None:
    """File:line errors for a repeated timestamp or one earlier than the line before."""
    for k in range(1, len(timestamps)):
        if timestamps[k] == timestamps[k - 1]:
            raise file_error(path, f"timestamp {timestamps[k]:.6f} repeats line {lines[k - 1]}", lines[k])
        if timestamps[k] < timestamps[k - 1]:
            raise file_error(
                path, f"timestamp {timestamps[k]:.6f} is earlier than line {lines[k - 1]}'s; "
                "entries must be sorted by time", lines[k])
