"""The one error type the tool raises for bad input; the CLI prints it as one line."""
from __future__ import annotations

from pathlib import Path


class MvdepthError(Exception):
    """A user-facing problem: the message is one sentence naming the file and what is wrong."""


def file_error(path: str | Path, problem: str, line: int | None = None) -> MvdepthError:
    """Build an error `PATH[:LINE]: problem` (line numbers count from 1)."""
    where = f"{path}:{line}" if line is not None else f"{path}"
    return MvdepthError(f"{where}: {problem}")


class MvdepthWarning(UserWarning):
    """Something the user should know (a conversion, a suspicious pose, an unobservable depth); the CLI prints one line."""


class NoBaselineWarning(MvdepthWarning):
    """The measurement cameras sit where the reference camera is: depth is unobservable. Given per
    prediction by `Predictor.cost_volume`; `predict` and `sequence` check the poses once themselves
    and ignore this one by its class."""


class DepthPngRangeWarning(MvdepthWarning):
    """Valid depths that a uint16 depth PNG cannot hold at the depth scale were written as 0 (the EXR
    keeps them)."""


def one_line(e: BaseException) -> str:
    """An exception's text on one line (a library's messages may span several); its type when empty."""
    return " ".join(str(e).split()) or type(e).__name__
