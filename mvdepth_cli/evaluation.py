"""Evaluate predicted depth files against ground truth: matching, metrics, reports, error maps.

Folder matching, by a key made from each file name:
- predictions: `S.invdepth.exr|npy` (inverse depth) or `S.depth.exr|npy|png` (depth); with an
  explicit kind also plain `S.exr|npy` (and `S.png` for depth). Several files for one S (as
  `predict` writes `S.invdepth.exr` and `S.depth.png`): the first of that order is used.
- ground truth: `S.depth.png|exr|npy`, else `S.png|exr|npy`; `*.color.*`, `*.preview.*`,
  `*.error.*` and `*.invdepth.*` files are never ground truth.
- the key is S without a trailing `.color`, so 7-Scenes `frame-000000.depth.png` matches the
  prediction for its colour image, `frame-000000.color.invdepth.exr`.
Files of either side without a partner are listed in the result; other files are ignored.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from . import depth_io
from .errors import MvdepthError, MvdepthWarning, file_error
from .metrics import (FRAME_KEYS, MAX_DEPTH_M, MIN_DEPTH_M, SUMMARY_KEYS, depth_metrics, mean_metrics,
                      valid_gt_mask)
from .sanity import check_gt_scale

PRED_SUFFIXES = {
    "auto": (".invdepth.exr", ".invdepth.npy", ".depth.exr", ".depth.npy", ".depth.png"),
    "invdepth": (".invdepth.exr", ".invdepth.npy", ".exr", ".npy"),
    "depth": (".depth.exr", ".depth.npy", ".depth.png", ".exr", ".npy", ".png"),
}
GT_SUFFIXES = (".depth.png", ".depth.exr", ".depth.npy", ".png", ".exr", ".npy")
_NOT_GT = (".color.", ".preview.", ".error.", ".invdepth.")
_NOT_PRED = (".preview.", ".error.")
ASPECT_TOLERANCE = 0.01
RESIZE_MODES = ("pred-to-gt", "gt-to-pred")
_MAX_LISTED = 20  # unpaired names printed per side; EvalResult holds all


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


def _inverse(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    inv = np.full(depth.shape, np.nan, dtype=np.float64)
    inv[valid] = 1.0 / depth[valid]
    return inv


def _panel(values: np.ndarray, lo: float, hi: float, title: str, zoom: int) -> np.ndarray:
    """One figure panel: title band, colour-mapped values (zoomed), colour bar with its range."""
    image = depth_io.colorize(values, lo, hi)
    image = np.repeat(np.repeat(image, zoom, axis=0), zoom, axis=1)
    w = image.shape[1]
    font, scale, white = cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255)
    top = np.full((24, w, 3), 32, np.uint8)
    cv2.putText(top, title, (4, 17), font, scale, white, 1, cv2.LINE_AA)
    ramp = np.tile(np.linspace(lo, hi, w)[None, :], (12, 1))
    labels = np.full((20, w, 3), 32, np.uint8)
    cv2.putText(labels, f"{lo:.3g}", (2, 15), font, scale, white, 1, cv2.LINE_AA)
    text = f"{hi:.3g}"
    cv2.putText(labels, text, (w - 2 - cv2.getTextSize(text, font, scale, 1)[0][0], 15), font, scale,
                white, 1, cv2.LINE_AA)
    return np.vstack([top, image, np.full((4, w, 3), 32, np.uint8), depth_io.colorize(ramp, lo, hi), labels])


def error_map_figure(pred_depth: np.ndarray, gt_depth: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """uint8 RGB figure: predicted inverse depth | ground-truth inverse depth | |1/d - 1/g|, each with
    a colour bar (1/m); the first two share one range; pixels without a value are black."""
    pred_ok = np.isfinite(pred_depth) & (pred_depth > 0)
    pred_inv, gt_inv = _inverse(pred_depth, pred_ok), _inverse(gt_depth, gt_valid)
    error = np.abs(pred_inv - gt_inv)  # NaN unless both are valid
    lo, hi = depth_io.robust_range(gt_inv if gt_valid.any() else pred_inv, percentiles=(0.0, 100.0))
    _, err_hi = depth_io.robust_range(error, percentiles=(0.0, 99.0))
    zoom = max(1, math.ceil(240 / pred_depth.shape[1]))
    panels = [_panel(pred_inv, lo, hi, "prediction 1/d (1/m)", zoom),
              _panel(gt_inv, lo, hi, "ground truth 1/g (1/m)", zoom),
              _panel(error, 0.0, err_hi, "|1/d - 1/g| (1/m)", zoom)]
    gap = np.full((panels[0].shape[0], 6, 3), 32, np.uint8)
    return np.hstack([panels[0], gap, panels[1], gap, panels[2]])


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


_LABELS = {"l1_rel": "L1-rel", "l1_inv": "L1-inv", "sc_inv": "sc-inv", "cp": "C.P.%",
           "abs_rel": "abs-rel", "sq_rel": "sq-rel", "rmse": "RMSE", "rmse_log": "RMSE-log",
           "delta1": "d<1.25", "delta2": "d<1.25^2", "delta3": "d<1.25^3", "density": "density"}
_MEANINGS = {"l1_rel": "mean |d-g|/g", "l1_inv": "mean |1/d-1/g| (1/m)",
             "sc_inv": "scale-invariant log error", "cp": "% of pixels with |d-g|/g < 10 %",
             "abs_rel": "mean |d-g|/g", "sq_rel": "mean (d-g)^2/g (m)", "rmse": "m",
             "rmse_log": "RMS of log d - log g", "delta1": "fraction with max(d/g, g/d) < 1.25",
             "delta2": "fraction < 1.25^2", "delta3": "fraction < 1.25^3",
             "density": "fraction of valid ground truth with a valid prediction"}


def format_table(result: EvalResult, per_frame: bool = False) -> str:
    """The report for people: unpaired files, optional per-frame rows, the mean of each metric."""
    s = result.summary
    lines = []
    for side, paths in (("predictions", result.unmatched_pred), ("ground-truth files", result.unmatched_gt)):
        if paths:
            more = f", ... ({len(paths) - _MAX_LISTED} more)" if len(paths) > _MAX_LISTED else ""
            names = ", ".join(p.name for p in paths[:_MAX_LISTED])
            lines.append(f"unmatched {side} ({len(paths)}): {names}{more}")
    if per_frame:
        keys = list(_LABELS)
        width = max([5, *(len(f.name) for f in result.frames)])
        lines.append(f"{'frame':<{width}} " + " ".join(f"{_LABELS[k]:>9}" for k in keys) + "  n_pixels")
        for f in result.frames:
            lines.append(f"{f.name:<{width}} " + " ".join(f"{f.metrics[k]:>9.4f}" for k in keys)
                         + f"  {f.metrics['n_pixels']}")
    lines.append(f"mean over {s['n_frames']} frame(s), {s['n_pixels']} pixels:")
    lines += [f"  {_LABELS[k]:<9} {s[k]:>10.4f}  {_MEANINGS[k]}" for k in _LABELS]
    return "\n".join(lines)


def _json_number(value: float) -> float | int | None:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def write_json(path: str | Path, summary: dict[str, float]) -> None:
    """The summary as a JSON object with `SUMMARY_KEYS` (NaN -> null), atomically."""
    data = {k: _json_number(summary[k]) for k in SUMMARY_KEYS}
    depth_io.write_text(path, json.dumps(data, indent=2) + "\n")


def write_csv(path: str | Path, frames: Sequence[FrameResult]) -> None:
    """One row per frame: frame, pred, gt, width, height and `FRAME_KEYS` (NaN empty), atomically."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["frame", "pred", "gt", "width", "height", *FRAME_KEYS])
    for f in frames:
        values = ["" if _json_number(f.metrics[k]) is None else f.metrics[k] for k in FRAME_KEYS]
        writer.writerow([f.name, f.pred_path, f.gt_path, f.shape[1], f.shape[0], *values])
    depth_io.write_text(path, buf.getvalue())
