"""`speed.py`'s sections of the tool at work: `sequence` throughput against predict-only frames/s
(alone and with the same frames at once), peak RSS of a `mvdepth predict` subprocess, SGM and
planesweep on one volume and each compiled kernel against its numpy twin (`native_kernels.py`)."""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

import native_kernels  # benchmarks/native_kernels.py, beside this script
from mvdepth_cli import native
from mvdepth_cli.classical import planesweep_inverse_depth, sgm_inverse_depth
from mvdepth_cli.geometry import inverse_depth_planes
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.sequence import run_sequence
from mvdepth_cli.sequence_stream import plan_workers
from speed_parts import H, K, N_PLANES, W, median_ms, parallel_predict_fps, peak_rss_mb, write_sequence


def sequence_section(args: argparse.Namespace, tmp: Path, canvas: np.ndarray, scene: dict,
                     predictors: dict[str, Predictor], res: dict) -> None:
    """`run_sequence` frames/s against predict-only frames/s, measured around it, per precision."""
    res["sequence"] = []
    folder = write_sequence(tmp / "seq", canvas, 8 if args.quick else 100)
    n_workers, threads_each = plan_workers(torch.device(args.device))
    for precision, p in predictors.items():
        # predict-only FPS (as in the table) measured again just before and after the sequence
        # run, so that the ratio compares two figures of the same minute on this noisy machine
        call = lambda: p.predict(scene["ref"], scene["meas"], K, scene["ref_T"], scene["meas_T"])  # noqa: E731
        before_fps = 1e3 / median_ms(call, args.reps, args.warmup)
        result = run_sequence(folder, tmp / f"seq-out-{precision}", predictor=p, progress=False, resume=False)
        fps = result.timing["frames_per_second"]
        after_fps = 1e3 / median_ms(call, args.reps, args.warmup)
        predict_fps = (before_fps + after_fps) / 2
        parallel_fps = parallel_predict_fps(p, scene, n_workers, threads_each, 10 if args.quick else 60)
        res["sequence"].append({"precision": precision, "frames": result.n_predicted, "fps": fps,
                                "workers": n_workers, "threads_per_worker": threads_each,
                                "predict_fps": predict_fps, "predict_fps_before_after": [before_fps, after_fps],
                                "ratio": fps / predict_fps,
                                "parallel_predict_fps": parallel_fps, "ratio_to_parallel": fps / parallel_fps,
                                "stages_ms_per_frame": {k: v["per_frame"]
                                                        for k, v in result.timing["stages_ms"].items()}})
        print(f"sequence (default model, {precision}, {result.n_predicted} frames, load + select + predict + write "
              f"+ metrics, {n_workers} frames at once): {fps:.1f} frames/s = {fps / predict_fps:.2f} x predict-only "
              f"({predict_fps:.1f}); {fps / parallel_fps:.2f} x predict-only with the same {n_workers} frames at once "
              f"and no files ({parallel_fps:.1f})")


def rss_section(args: argparse.Namespace, tmp: Path, scene: dict, full_w: Path, precisions: list[str],
                res: dict) -> None:
    """Peak RSS of a `mvdepth predict` subprocess with the full model on the 320x256 pair."""
    (tmp / "pair").mkdir()
    paths = {"images": [tmp / "pair" / n for n in ("ref.png", "meas0.png", "meas1.png")],
             "poses": tmp / "pair" / "poses.txt", "K": tmp / "pair" / "K.txt", "out": tmp / "pair-out"}
    for path, img in zip(paths["images"], [scene["ref"], *scene["meas"]]):
        cv2.imwrite(str(path), img[:, :, ::-1])
    paths["poses"].write_text("".join(" ".join(f"{x:.12g}" for x in T.flatten()) + "\n" for T in [scene["ref_T"], *scene["meas_T"]]))
    paths["K"].write_text("\n".join(" ".join(f"{x:.9g}" for x in row) for row in K) + "\n")
    rss_precisions = ["fp32"] if args.quick else precisions
    res["peak_rss_mb"] = {p: peak_rss_mb(paths, full_w, p, args.device) for p in rss_precisions}
    print("peak RSS of `mvdepth predict`, full model: " + ", ".join(
        f"{p} {v:.0f} MiB" if v is not None else f"{p} failed" for p, v in res["peak_rss_mb"].items()))


def sgm_section(args: argparse.Namespace, res: dict) -> None:
    """SGM (compiled and not) and planesweep on one volume; every compiled kernel against its numpy twin."""
    cost = np.random.default_rng(0).random((N_PLANES, H, W), dtype=np.float32) * 3
    inv_depths = inverse_depth_planes(N_PLANES)
    threads = torch.get_num_threads()
    res["sgm_native"] = native.kernels() is not None
    res["sgm_ms_threads"] = {t: median_ms(lambda: sgm_inverse_depth(cost, inv_depths, threads=t),
                                          max(1, args.reps // 2), 1) for t in sorted({1, threads})}
    res["sgm_ms"] = median_ms(lambda: sgm_inverse_depth(cost, inv_depths), max(1, args.reps // 2), 1)  # default
    with native.using(False):  # the numpy / torch code that runs where the kernels were not built (one thread)
        res["sgm_torch_ms"] = median_ms(lambda: sgm_inverse_depth(cost, inv_depths), max(1, args.reps // 4), 1)
    res["planesweep_ms"] = median_ms(lambda: planesweep_inverse_depth(cost, inv_depths), args.reps, 1)
    print(f"SGM per {W}x{H}x{N_PLANES} volume ({'compiled kernels' if res['sgm_native'] else 'torch code'}): "
          + ", ".join(f"{t} thread{'s' * (t > 1)} {v:.0f} ms" for t, v in res["sgm_ms_threads"].items())
          + f", default {res['sgm_ms']:.0f} ms; without the compiled kernels {res['sgm_torch_ms']:.0f} ms "
          f"({res['sgm_torch_ms'] / res['sgm_ms']:.1f}x); planesweep: {res['planesweep_ms']:.1f} ms")
    if native.available():  # each compiled kernel against its numpy twin (native_kernels.py)
        res["native_kernels"] = native_kernels.run(640, 480, 10 if args.quick else 50)
        native_kernels.print_tables(res["native_kernels"])
