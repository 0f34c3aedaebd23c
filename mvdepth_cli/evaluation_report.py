"""`eval`'s reports: the table for people, summary JSON and per-frame CSV (NaN -> null / empty),
written atomically."""
from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from . import depth_io
from .metrics import FRAME_KEYS, SUMMARY_KEYS

if TYPE_CHECKING:
    from .evaluation import EvalResult, FrameResult

MAX_LISTED = 20  # unpaired names printed per side; EvalResult holds all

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
            more = f", ... ({len(paths) - MAX_LISTED} more)" if len(paths) > MAX_LISTED else ""
            names = ", ".join(p.name for p in paths[:MAX_LISTED])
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
