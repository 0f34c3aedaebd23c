"""Evaluate predicted depth files against ground truth: matching, alignment, metrics (the error
maps in `error_maps`, the reports in `evaluation_report`).

Folder matching, by a key made from each file name:
- predictions: `S.invdepth.exr|npy` (inverse depth) or `S.depth.exr|npy|png` (depth); with an
  explicit kind also plain `S.exr|npy` (and `S.png` for depth). Several files for one S (as
  `predict` writes `S.invdepth.exr` and `S.depth.png`): the first of that order is used.
- ground truth: `S.depth.png|exr|npy`, else `S.png|exr|npy`; `*.color.*`, `*.preview.*`,
  `*.error.*`, `*.invdepth.*` and `*.confidence.*` files are never ground truth (previews,
  error maps and confidence maps never predictions).
- the key is S without a trailing `.color`, so 7-Scenes `frame-000000.depth.png` matches the
  prediction for its colour image, `frame-000000.color.invdepth.exr`.
Files of either side without a partner are listed in the result; other files are ignored.
"""
from __future__ import annotations

import contextlib
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import depth_io
from .errors import MvdepthError, MvdepthWarning, file_error
from .error_maps import error_map_figure
from .evaluation_report import format_table, write_csv, write_json
from .metrics import MAX_DEPTH_M, MIN_DEPTH_M, depth_metrics, mean_metrics, valid_gt_mask
from .sanity import check_gt_scale

# the figure and the reports live beside it; imported from here as before
__all__ = ["ASPECT_TOLERANCE", "EvalResult", "FrameResult", "GT_SUFFIXES", "Matching", "PRED_SUFFIXES", "RESIZE_MODES",
           "align_pair", "error_map_figure", "evaluate_paths", "format_table", "match_files", "median_ratio",
           "write_csv", "write_json"]

PRED_SUFFIXES = {
    "auto": (".invdepth.exr", ".invdepth.npy", ".depth.exr", ".depth.npy", ".depth.png"),
    "invdepth": (".invdepth.exr", ".invdepth.npy", ".exr", ".npy"),
    "depth": (".depth.exr", ".depth.npy", ".depth.png", ".exr", ".npy", ".png"),
}
GT_SUFFIXES = (".depth.png", ".depth.exr", ".depth.npy", ".png", ".exr", ".npy")
_NOT_GT = (".color.", ".preview.", ".error.", ".invdepth.", ".confidence.")
_NOT_PRED = (".preview.", ".error.", ".confidence.")
ASPECT_TOLERANCE = 0.01
RESIZE_MODES = ("pred-to-gt", "gt-to-pred")


@dataclass
class FrameResult:
    """One evaluated pair: metrics at the evaluation resolution (height, width); scale_ratio: the
    median of predicted / ground-truth depth where both are valid, at any depth (NaN: no such pixel)."""

    name: str
    pred_path: Path
    gt_path: Path
    shape: tuple[int, int]
    metrics: dict[str, float]
    scale_ratio: float = float("nan")


@dataclass
class EvalResult:
    """Per-frame rows, the mean over frames (`SUMMARY_KEYS`) and the files left unpaired."""

    frames: list[FrameResult]
    summary: dict[str, float]
    unmatched_pred: list[Path] = field(default_factory=list)
    unmatched_gt: list[Path] = field(default_factory=list)


@dataclass
class Matching:
    """Pairs (key, prediction, ground truth) in key order, and the unpaired files of each side."""

    pairs: list[tuple[str, Path, Path]]
    unmatched_pred: list[Path]
    unmatched_gt: list[Path]


def _key(name: str, suffixes: Sequence[str], excluded: Sequence[str]) -> tuple[str, int] | None:
    """(match key, suffix priority) of a file name, or None when it is not a candidate."""
    lower = name.lower()
    if any(marker in lower for marker in excluded):
        return None
    for rank, suffix in enumerate(suffixes):
        if lower.endswith(suffix) and len(name) > len(suffix):
            stem = name[: -len(suffix)]
            return (stem[: -len(".color")] if stem.lower().endswith(".color") else stem), rank
    return None


def _candidates(folder: Path, suffixes: Sequence[str], excluded: Sequence[str]) -> dict[str, Path]:
    best: dict[str, tuple[int, Path]] = {}
    for path in sorted(p for p in folder.iterdir() if p.is_file()):
        found = _key(path.name, suffixes, excluded)
        if found and (found[0] not in best or found[1] < best[found[0]][0]):
            best[found[0]] = (found[1], path)
    return {key: path for key, (_, path) in best.items()}


def match_files(pred: str | Path, gt: str | Path, pred_kind: str = "auto") -> Matching:
    """Pair prediction and ground-truth files (two files, or two folders matched by key)."""
    pred, gt = Path(pred), Path(gt)
    for path in (pred, gt):
        if not path.exists():
            raise file_error(path, "no such file or folder")
    if pred.is_file() and gt.is_file():
        key = _key(pred.name, PRED_SUFFIXES[pred_kind], ()) or (pred.stem, 0)
        return Matching([(key[0], pred, gt)], [], [])
    if pred.is_file() != gt.is_file():
        raise file_error(pred, f"give two files or two folders (this is a {'file' if pred.is_file() else 'folder'}, "
                               f"ground truth {gt} is not)")
    preds = _candidates(pred, PRED_SUFFIXES[pred_kind], _NOT_PRED)
    if not preds:
        patterns = ", ".join("*" + s for s in PRED_SUFFIXES[pred_kind])
        raise file_error(pred, f"folder holds no prediction files ({patterns})")
    gts = _candidates(gt, GT_SUFFIXES, _NOT_GT)
    if not gts:
        raise file_error(gt, "folder holds no ground-truth depth files (*.png, *.exr, *.npy)")
    keys = sorted(preds.keys() & gts.keys())
    if not keys:
        raise file_error(pred, f"no prediction matches a ground-truth file in {gt} by name "
                               f"(e.g. {next(iter(sorted(preds)))!r} vs {next(iter(sorted(gts)))!r})")
    return Matching([(k, preds[k], gts[k]) for k in keys],
                    [preds[k] for k in sorted(preds.keys() - gts.keys())],
                    [gts[k] for k in sorted(gts.keys() - preds.keys())])


def align_pair(pred_depth: np.ndarray, gt_depth: np.ndarray, resize: str = "pred-to-gt",
               allow_aspect_change: bool = False, pred_name: str = "prediction",
               gt_name: str = "ground truth") -> tuple[np.ndarray, np.ndarray]:
    """Bring two depth maps to one resolution with nearest neighbour: the prediction to the ground
    truth's ("pred-to-gt") or the reverse ("gt-to-pred", as the paper at 320x256). Aspect ratios
    that differ by more than 1 % are refused unless `allow_aspect_change`."""
    (ph, pw), (gh, gw) = pred_depth.shape, gt_depth.shape
    if (ph, pw) == (gh, gw):
        return pred_depth, gt_depth
    if not allow_aspect_change and abs(pw * gh - gw * ph) > ASPECT_TOLERANCE * gw * ph:
        raise file_error(pred_name, f"is {pw}x{ph} but its ground truth {gt_name} is {gw}x{gh}, "
                                    "a different aspect ratio (allow it with --any-aspect)")
    if resize == "pred-to-gt":
        return depth_io.resize_nearest(pred_depth, gh, gw), gt_depth
    if resize == "gt-to-pred":
        return pred_depth, depth_io.resize_nearest(gt_depth, ph, pw)
    raise ValueError(f"unknown resize mode {resize!r}")


def median_ratio(pred_depth: np.ndarray, gt_depth: np.ndarray) -> float:
    """Median of pred / gt over the pixels where both are finite and positive, at any depth (so that
    ground truth read 1000 times too large, all beyond the scored range, still gives its ratio)."""
    with np.errstate(invalid="ignore", over="ignore"):
        both = np.isfinite(pred_depth) & np.isfinite(gt_depth) & (pred_depth > 0) & (gt_depth > 0)
        ratio = pred_depth[both].astype(np.float64) / gt_depth[both]
    return float(np.median(ratio)) if ratio.size else float("nan")


def evaluate_paths(pred: str | Path, gt: str | Path, *, gt_scale: float = 5000.0,
                   pred_kind: str = "auto", pred_scale: float = 5000.0,
                   min_depth: float = MIN_DEPTH_M, max_depth: float = MAX_DEPTH_M,
                   resize: str = "pred-to-gt", allow_aspect_change: bool = False,
                   gt_invalid: Sequence[int] = (0,), error_maps_dir: str | Path | None = None,
                   progress: bool = False) -> EvalResult:
    """Evaluate a prediction file/folder against a ground-truth file/folder (see module docstring).

    PNG depth is code / scale (`gt_scale`, `pred_scale`); `gt_invalid` PNG codes are invalid.
    Writes `DIR/<key>.error.png` figures when `error_maps_dir` is given.
    """
    if not 0 <= min_depth < max_depth:
        raise MvdepthError(f"the depth range must satisfy 0 <= min < max, got {min_depth} and {max_depth}")
    for name, scale in (("--gt-scale", gt_scale), ("--pred-scale", pred_scale)):
        if not (math.isfinite(scale) and scale > 0):
            raise MvdepthError(f"{name} {scale} must be a positive finite number of PNG units per metre")
    matching = match_files(pred, gt, pred_kind)
    maps_dir = Path(error_maps_dir) if error_maps_dir is not None else None
    made_dir = maps_dir is not None and not maps_dir.exists()
    if maps_dir is not None:
        try:
            maps_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise file_error(maps_dir, f"cannot create the folder: {e.strerror or e}") from None
        if not maps_dir.is_dir():
            raise file_error(maps_dir, "exists and is not a folder")
    written: list[Path] = []
    try:
        frames = _evaluate_pairs(matching, pred_kind, gt_scale, pred_scale, min_depth, max_depth, resize,
                                 allow_aspect_change, gt_invalid, maps_dir, written, progress)
        ratios = [f.scale_ratio for f in frames if math.isfinite(f.scale_ratio)]
        png = all(f.gt_path.suffix.lower() == ".png" for f in frames)
        scale_warning = check_gt_scale(float(np.median(ratios)) if ratios else math.nan, gt_scale, gt, png)
        if frames and not any(f.metrics["n_pixels"] for f in frames):
            n_gt = sum(1 for f in frames if f.metrics["density"] == f.metrics["density"])  # not NaN
            why = ("no prediction is valid where the ground truth is" if n_gt else
                   f"no ground-truth pixel lies within {min_depth:g}-{max_depth:g} m (check --gt-scale)")
            hint = scale_warning.split(": ", 1)[1] if scale_warning else ""
            raise MvdepthError(f"{gt}: no pixel could be scored in any of the {len(frames)} frames: {why}"
                               + (f"; {hint}" if hint else ""))
        if scale_warning:
            warnings.warn(scale_warning, MvdepthWarning, stacklevel=2)
    except BaseException:  # a bad file part-way: leave no error maps of a run that gave no result
        for path in written:
            path.unlink(missing_ok=True)
        if made_dir:
            with contextlib.suppress(OSError):
                maps_dir.rmdir()
        raise
    return EvalResult(frames, mean_metrics(f.metrics for f in frames),
                      matching.unmatched_pred, matching.unmatched_gt)


def _evaluate_pairs(matching: Matching, pred_kind: str, gt_scale: float, pred_scale: float, min_depth: float,
                    max_depth: float, resize: str, allow_aspect_change: bool, gt_invalid: Sequence[int],
                    maps_dir: Path | None, written: list[Path], progress: bool) -> list[FrameResult]:
    """Metrics of each matched pair (and its error map, whose path is appended to `written`)."""
    frames: list[FrameResult] = []
    # a bar only on a terminal (tqdm's disable=None), so logs and captured output stay clean
    show = progress and len(matching.pairs) > 1
    pairs = tqdm(matching.pairs, desc="eval", unit="frame", file=sys.stderr, leave=False,
                 disable=None if show else True)
    for key, pred_path, gt_path in pairs:
        pred_depth = depth_io.read_prediction(pred_path, pred_kind, scale=pred_scale)
        gt_depth = depth_io.read_depth(gt_path, scale=gt_scale, invalid_values=gt_invalid)
        pred_depth, gt_depth = align_pair(pred_depth, gt_depth, resize, allow_aspect_change,
                                          str(pred_path), str(gt_path))
        metrics = depth_metrics(pred_depth, gt_depth, min_depth=min_depth, max_depth=max_depth)
        frames.append(FrameResult(key, pred_path, gt_path, gt_depth.shape, metrics, median_ratio(pred_depth, gt_depth)))
        if maps_dir is not None:
            figure = error_map_figure(pred_depth, gt_depth, valid_gt_mask(gt_depth, min_depth, max_depth))
            depth_io.write_png_rgb(maps_dir / f"{key}.error.png", figure)
            written.append(maps_dir / f"{key}.error.png")
    return frames
