"""What a sequence run reports: summary.json (counts, settings, model, mean metrics: depends only on
the inputs and settings) and timing.json (frames per second, time per stage), built from the plan
and the recorder's tallies; the model description both the summary and the resume record use."""
from __future__ import annotations

import json
import math

import numpy as np

from . import __version__
from .checkpoint import file_sha256, weights_name
from .datasets import Sequence
from .metrics import FRAME_KEYS
from .predictor import NETWORK_METHODS, Predictor
from .sequence_plan import SequencePlan

STAGES = ("load", "wait", "cost_volume", "network", "write", "metrics", "points")


def _json_safe(obj):  # noqa: ANN001, ANN202 - JSON-like values
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def dump_json(obj: dict) -> str:
    """`obj` as indented JSON text, non-finite floats as null."""
    return json.dumps(_json_safe(obj), indent=2, allow_nan=False) + "\n"


def mean_of_rows(rows_nk: np.ndarray) -> dict[str, float]:
    """`metrics.mean_metrics` of per-frame rows of `FRAME_KEYS` values (one row per scored frame)."""
    out: dict[str, float] = {}
    for j, key in enumerate(FRAME_KEYS[:-1]):  # ERROR_KEYS and density
        col = rows_nk[:, j]
        col = col[np.isfinite(col)]
        out[key] = float(col.mean()) if col.size else float("nan")
    out["n_frames"] = int(np.isfinite(rows_nk[:, FRAME_KEYS.index("density")]).sum())
    out["n_pixels"] = int(rows_nk[:, -1].sum())
    return out


def model_info(predictor: Predictor) -> dict:
    """What produced the depth maps, without paths: method, mvdepth's version, weights file name
    ("default" / "default-network" for the shipped ones) and hash, settings. (Also the resume
    record's: frames made by another version are made again.)"""
    s = predictor.settings
    info: dict = {"method": predictor.method, "mvdepth_version": __version__}
    if predictor.method in NETWORK_METHODS:
        path = predictor.weights_path
        digest = file_sha256(path)[:16] if path is not None and path.is_file() else None
        info.update(weights=None if path is None else weights_name(path),
                    weights_sha256=digest, source=s.source, width=s.width, cost_rank=s.cost_rank,
                    cost_images=s.cost_images,
                    precision=predictor.precision,
                    precision_reason=predictor.precision_reason)
    info.update(predictor.method_info())  # the method's own settings (`methods.DepthMethod.info`)
    info.update(n_planes=s.n_planes, plane_depth_range_m=[s.min_depth, s.max_depth],
                net_size_px=[predictor.net_width, predictor.net_height])
    return info


def build_summary(seq: Sequence, plan: SequencePlan, skipped: list[tuple[str, str]], settings: dict, model: dict,
                  n_with_gt: int, metrics: dict[str, float] | None) -> dict:
    """summary.json: counts, the frames skipped and why, settings, model, mean metrics (None without ground truth)."""
    return {
        "sequence": seq.name, "layout": seq.format,
        "counts": {"frames": len(seq) + len(seq.skipped), "without_pose": len(seq.skipped), "posed": len(seq),
                   "selected": len(plan.steps), "processed": len(plan.jobs),
                   "skipped_no_measurement_frame": len(plan.skips),
                   "measurement_frames": len(plan.keyframes), "with_ground_truth": n_with_gt},
        "skipped": [{"frame": f, "reason": r} for f, r in skipped],
        "settings": settings, "model": model,
        **({"scale": seq.scale} if seq.scale else {}),  # how a model's poses were scaled to metres
        "metrics": metrics,
    }


def build_timing(n_jobs: int, n_predicted: int, n_resumed: int, n_with_gt: int, point_cloud: bool,
                 stage_s: dict[str, float], setup_s: float, loop_s: float, wall_s: float, device: str,
                 method: str) -> dict:
    """timing.json: frames per second over the loop (`loop_s`, s), and per stage its total and per-frame ms."""
    counts = {"load": n_jobs, "wait": n_jobs, "cost_volume": n_predicted, "network": n_predicted,
              "write": n_predicted, "metrics": n_with_gt, "points": n_jobs if point_cloud else 0}
    return {
        "frames_per_second": n_jobs / loop_s if loop_s > 0 else None,
        "predicted_per_second": n_predicted / loop_s if loop_s > 0 else None,
        "n_predicted": n_predicted, "n_resumed": n_resumed, "wall_s": wall_s,
        "setup_s": setup_s, "device": device, "method": method,
        "stages_ms": {s: {"total": stage_s[s] * 1e3, "per_frame": stage_s[s] * 1e3 / counts[s] if counts[s] else None}
                      for s in STAGES},
    }
