#!/usr/bin/env python
"""Does masking by confidence remove the worst errors first? Error against the share of pixels kept.

Each method runs end to end (`Predictor.predict_with_confidence`, 320x256, two measurement frames)
on generated scenes of `mvdepth_cli.synthetic` no other run uses (seeds from 50,000,000 on; training
uses seeds below 400,000, its validation 1,000,000,000 on, the tests 10,000,000 on, the hybrid's
choice 30,000,000 on, the accuracy benchmark 40,000,000 on, synthetic_accuracy 20,000,000 on),
rendered ordinary (sensor effects, as in training) and clean (the same scenes without them). The
pixels with ground truth (0.1-50 m) of all scenes of a kind are pooled and ranked by confidence, as
one `--min-confidence` threshold over a sequence would; the table gives L1-rel and C.P. of the
share kept (100 / 90 / 75 / 50 %), the threshold that keeps it, the same shares kept at random
(measured in the same run, seeded) and the ratio of the two L1-rels (< 1: confidence removes larger
errors than chance), and the oracle (the errors themselves: the best any ranking could do).

    python benchmarks/confidence.py [--scenes 24] [--kinds ordinary,clean] [--methods hybrid,sgm]
                                    [--weights W] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mvdepth_cli.metrics import MAX_DEPTH_M, MIN_DEPTH_M
from mvdepth_cli.predictor import DEFAULT_METHOD, Predictor
from mvdepth_cli.synthetic import SceneGenerator

FIRST_SEED = 50_000_000
SHARES = (1.0, 0.9, 0.75, 0.5)


def pixel_errors(predictor: Predictor, scenes: list) -> tuple[np.ndarray, np.ndarray, float]:
    """Pooled (relative depth error, confidence) of every pixel with ground truth; mean confidence ms."""
    errors, confidences, ms = [], [], []
    for s in scenes:
        inv, conf, timings = predictor.predict_with_confidence(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref,
                                                               s.world_T_meas)
        valid = (s.depth_m > MIN_DEPTH_M) & (s.depth_m < MAX_DEPTH_M)
        depth = np.where(inv > 0, 1.0 / np.maximum(inv, 1e-12), np.inf)  # no depth: an infinite error
        errors.append(np.abs(depth[valid] - s.depth_m[valid]) / s.depth_m[valid])
        confidences.append(conf[valid])
        ms.append(timings["confidence_ms"])
    return np.concatenate(errors), np.concatenate(confidences), float(np.mean(ms))


def kept_metrics(rel: np.ndarray, score: np.ndarray, share: float) -> tuple[float, float, float]:
    """(L1-rel, C.P. %, lowest score kept) of the `share` of pixels with the highest `score`
    (ties broken by pixel order: stable)."""
    n = max(1, int(round(share * rel.size)))
    order = np.argsort(-score, kind="stable")[:n]
    kept = rel[order]
    finite = np.where(np.isfinite(kept), kept, 1.0)  # a pixel without depth counts as 100 % off
    return float(finite.mean()), float(100.0 * (kept < 0.1).mean()), float(score[order[-1]])


def curve(rel: np.ndarray, conf: np.ndarray, seed: int) -> dict:
    """Per share kept: by confidence, at random, by the oracle."""
    rng = np.random.default_rng(seed)
    random_score = rng.random(rel.size)
    out = {}
    for share in SHARES:
        l1, cp, threshold = kept_metrics(rel, conf, share)
        l1_r, cp_r, _ = kept_metrics(rel, random_score, share)
        l1_o, cp_o, _ = kept_metrics(rel, -np.nan_to_num(rel, posinf=1e9), share)
        out[f"{round(share * 100)}"] = {"l1_rel": l1, "cp": cp, "min_confidence": threshold, "random_l1_rel": l1_r,
                                        "random_cp": cp_r, "ratio_to_random": l1 / l1_r if l1_r > 0 else None,
                                        "oracle_l1_rel": l1_o, "oracle_cp": cp_o}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=24)
    parser.add_argument("--kinds", default="ordinary,clean")
    parser.add_argument("--methods", default=DEFAULT_METHOD)
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    kinds = [k for k in args.kinds.split(",") if k]
    results: dict = {}
    header = f"{'method':8s} {'kind':8s} {'kept':>5s} {'L1-rel':>7s} {'C.P. %':>7s} {'conf >=':>7s}   " \
             f"{'random':>7s} {'C.P. %':>7s} {'ratio':>6s}   {'oracle':>7s} {'C.P. %':>7s}"
    print(header)
    for method in [m for m in args.methods.split(",") if m]:
        predictor = Predictor(weights=args.weights, method=method, threads=args.threads)
        for kind in kinds:
            generator = SceneGenerator(height=256, width=320, n_meas=(2, 2), clean=kind == "clean")
            scenes = [generator.sample(FIRST_SEED + k) for k in range(args.scenes)]
            rel, conf, conf_ms = pixel_errors(predictor, scenes)
            rows = curve(rel, conf, seed=FIRST_SEED)
            results.setdefault(method, {})[kind] = {"curve": rows, "confidence_ms": conf_ms, "n_pixels": int(rel.size)}
            for share, r in rows.items():
                print(f"{method:8s} {kind:8s} {share + ' %':>5s} {r['l1_rel']:7.4f} {r['cp']:7.2f} "
                      f"{r['min_confidence']:7.3f}   {r['random_l1_rel']:7.4f} {r['random_cp']:7.2f} "
                      f"{r['ratio_to_random']:6.3f}   {r['oracle_l1_rel']:7.4f} {r['oracle_cp']:7.2f}", flush=True)
            print(f"{'':17s}confidence {conf_ms:.1f} ms per frame (mean), {rel.size} pixels", flush=True)
    print(f"{args.scenes} generated scenes per kind (seeds {FIRST_SEED}-{FIRST_SEED + args.scenes - 1}), 320x256, "
          f"2 measurement frames; pixels pooled over the scenes of a kind; {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"scenes": args.scenes, "first_seed": FIRST_SEED, "kinds": kinds,
                                         "shares": list(SHARES), "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
