"""The per-frame outputs of `predict` and `sequence`: `S.invdepth.exr`, `S.depth.png`, `S.preview.png`,
`S.confidence.png`."""
from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .confidence import confidence_codes, masked_inverse_depth, write_confidence_png
from .depth_io import inverse_to_depth, write_depth_png, write_exr, write_preview_png
from .errors import file_error

OUTPUT_SUFFIXES = (".invdepth.exr", ".depth.png", ".preview.png", ".confidence.png")  # the EXR first: written last


@dataclass
class FrameOutputs:
    invdepth_exr: Path
    depth_png: Path
    preview_png: Path
    n_clipped: int  # depths that did not fit the uint16 PNG, written as 0
    confidence_png: Path | None = None  # None when no confidence was given
    confidence_codes: np.ndarray | None = None  # (H, W) uint8 as written (confidence x 255)

    @property
    def paths(self) -> list[Path]:
        return [self.invdepth_exr, self.depth_png, self.preview_png] + \
            ([self.confidence_png] if self.confidence_png is not None else [])


LOCK_NAME = ".mvdepth.lock"


@contextlib.contextmanager
def folder_lock(out_dir: Path) -> Iterator[None]:
    """Hold an exclusive OS lock on `out_dir` (a lock file in it) for the block: a second run into
    the same folder is refused at once with a one-line error. The OS releases the lock when the
    process dies; the file is removed when the block ends. Where the OS has no `fcntl` (Windows) the
    block runs unlocked."""
    try:
        import fcntl  # noqa: PLC0415
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    path = Path(out_dir) / LOCK_NAME
    try:
        handle = open(path, "a+")  # noqa: SIM115 - held for the block
    except OSError as e:
        raise file_error(out_dir, f"cannot create its lock file: {e.strerror or e}") from None
    try:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise file_error(out_dir, "another mvdepth run is writing into this folder (it holds the folder's lock): "
                                      "wait for it to end, or give another --out") from None
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                path.unlink()
    finally:
        handle.close()


def png_range_note(depth_scale: float) -> str:
    """Which depths a uint16 PNG at this scale cannot hold: codes rint(depth x scale) outside 1..65535."""
    return (f"outside what a uint16 PNG holds at scale {depth_scale:g} (depth x scale must round to 1..65535: "
            f"{0.5 / depth_scale:.3g} to {65535.5 / depth_scale:.3g} m)")


def output_paths(out_dir: Path, stem: str) -> list[Path]:
    """The files a frame named `stem` produces in `out_dir` (EXR, depth PNG, preview, confidence)."""
    return [Path(out_dir) / f"{stem}{s}" for s in OUTPUT_SUFFIXES]


def ensure_out_dir(out_dir: Path) -> Path:
    """Create the output folder (and parents) with a clear error when that is impossible."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise file_error(out_dir, f"cannot create the output folder: {e.strerror or e}") from None
    if not out_dir.is_dir():
        raise file_error(out_dir, "the output path exists and is not a folder")
    return out_dir


def write_frame_outputs(out_dir: Path, stem: str, inv_depth_hw: np.ndarray, depth_scale: float = 5000.0,
                        confidence_hw: np.ndarray | None = None, min_confidence: float = 0.0) -> FrameOutputs:
    """Write inverse depth (EXR, 1/m, as estimated), depth (uint16 PNG, metres x depth_scale), a
    preview and, given `confidence_hw` ((H, W) in [0, 1]), S.confidence.png, each atomically.
    min_confidence: depths whose confidence (as written: code / 255) is below it are 0 (invalid) in
    the depth PNG; the EXR and the preview keep them.

    The EXR goes last so that its presence marks a complete frame (what `sequence` resumes by). When a
    write fails (a full disk), the files this call already wrote are removed: a frame has all its
    files or none.
    """
    exr, png, preview, conf_png = output_paths(out_dir, stem)
    written: list[Path] = []
    codes = None
    try:
        codes = None if confidence_hw is None else confidence_codes(confidence_hw)
        depth_inv = masked_inverse_depth(inv_depth_hw, codes, min_confidence)
        n_clipped = write_depth_png(png, inverse_to_depth(depth_inv), depth_scale)
        written.append(png)
        write_preview_png(preview, inv_depth_hw)
        written.append(preview)
        if codes is not None:
            write_confidence_png(conf_png, codes)
            written.append(conf_png)
        write_exr(exr, np.asarray(inv_depth_hw, np.float32))
    except BaseException:
        for path in written:
            with contextlib.suppress(OSError):
                path.unlink()
        raise
    return FrameOutputs(exr, png, preview, n_clipped, conf_png if codes is not None else None, codes)
