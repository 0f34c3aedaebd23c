"""The one way mvdepth writes a file: atomically, through a hidden temporary file beside it.

A `StagedFile` is written at `.NAME.XXXXXXXX.tmp` in the output's folder and renamed over `NAME`
with `os.replace` only once complete (`commit`), so a crash or kill never leaves a partial output;
`discard` removes it. Everything else is built on it: `atomic_file` (a `with` block that commits on
success and discards on any error), `atomic_path` (the same for a library that writes by path:
safetensors, torch.save), `write_bytes` / `write_text`, and the streamed outputs (frames.csv, the
sequence's PLY) that keep one open across a run. Errors (a full disk, a read-only folder, an
encoder's failure inside the block) become one `MvdepthError` naming the output. The temporary
names are this module's: `stale_temps` finds the ones a killed run left.
"""
from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import IO

from .errors import MvdepthError, file_error, one_line

_UMASK = os.umask(0o022)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK  # what open() gives a new file; mkstemp (and safetensors) give 0600
_TEMP_NAME = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")  # mkstemp's 8 characters between our affixes


def write_error(path: Path, e: BaseException) -> BaseException:
    """`e` as the one-line `MvdepthError` "PATH: cannot write: ..." (MvdepthErrors and interrupts as they are)."""
    if isinstance(e, MvdepthError) or not isinstance(e, Exception):
        return e
    detail = e.strerror if isinstance(e, OSError) and e.strerror else one_line(e)
    return file_error(path, f"cannot write: {detail}")


class StagedFile:
    """An output being written: a hidden temporary file beside `path`, open as `file` (binary, or
    UTF-8 text with `text=True`; csv-ready: no newline translation). `commit` renames it over
    `path` with the usual permissions; `discard` removes it and leaves `path` as it was."""

    def __init__(self, path: str | Path, text: bool = False) -> None:
        self.path = Path(path)
        try:
            fd, name = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        except OSError as e:
            raise write_error(self.path, e) from None
        self.tmp = Path(name)
        self.file: IO = os.fdopen(fd, "w", newline="", encoding="utf-8") if text else os.fdopen(fd, "wb", buffering=0)

    def write(self, data: bytes | str) -> None:
        """Append `data`; an error discards the file and names `path`."""
        try:
            if isinstance(data, str):
                self.file.write(data)
                return
            view = memoryview(data)
            while view:  # an unbuffered file may write less than asked
                view = view[self.file.write(view):]
        except BaseException as e:
            self.discard()
            raise write_error(self.path, e)

    def commit(self) -> Path:
        """Close the file and rename it over `path` (permissions as open() gives); returns `path`."""
        try:
            if not self.file.closed:
                self.file.flush()
                os.fchmod(self.file.fileno(), FILE_MODE)
                self.file.close()
            else:  # written by path (atomic_path): the writer may have made a new file of its own
                os.chmod(self.tmp, FILE_MODE)
            os.replace(self.tmp, self.path)
        except BaseException as e:
            self.discard()
            raise write_error(self.path, e)
        return self.path

    def discard(self) -> None:
        """Remove the temporary file (nothing happens to `path`)."""
        with contextlib.suppress(OSError):
            self.file.close()
        with contextlib.suppress(OSError):
            self.tmp.unlink()


@contextlib.contextmanager
def atomic_file(path: str | Path, text: bool = False) -> Iterator[StagedFile]:
    """A `StagedFile` for the block: committed when it ends, discarded on any error (which then
    names `path`, as one `MvdepthError`)."""
    staged = StagedFile(path, text)
    try:
        yield staged
    except BaseException as e:
        staged.discard()
        raise write_error(staged.path, e)
    staged.commit()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path` for a writer that takes a path; it is renamed to `path`
    when the block ends and removed on any error (one `MvdepthError` naming `path`)."""
    with atomic_file(path) as staged:
        staged.file.close()
        yield staged.tmp


def write_bytes(path: str | Path, data: bytes | Callable[[], bytes]) -> None:
    """Write `data` (or what the callable returns: its errors name `path` too) to `path` atomically."""
    with atomic_file(path) as staged:
        staged.write(data() if callable(data) else data)


def write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically."""
    write_bytes(path, text.encode("utf-8"))


def stale_temps(folder: Path, names: Collection[str]) -> list[Path]:
    """The temporary files in `folder` that writes of outputs ending in one of `names` left behind
    (a killed process's: nothing else leaves them)."""
    ends = tuple(names)
    return [p for p in Path(folder).iterdir()
            if (m := _TEMP_NAME.match(p.name)) and m["name"].endswith(ends) and p.is_file()]
