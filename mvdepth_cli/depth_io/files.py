"""Reading a file whole, with the errors every reader gives: missing, a folder, unreadable, empty."""
from __future__ import annotations

from pathlib import Path

from ..errors import file_error


def read_file_bytes(path: Path) -> bytes:
    """The bytes of `path`; a one-line `MvdepthError` naming it when it is missing, a folder, unreadable or empty."""
    if not path.exists():
        raise file_error(path, "file not found")
    if path.is_dir():
        raise file_error(path, "is a folder, expected a file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise file_error(path, f"cannot read: {e.strerror or e}") from None
    if not data:
        raise file_error(path, "file is empty")
    return data
