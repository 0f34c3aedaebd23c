#!/usr/bin/env python
"""The default (the hybrid with its shipped weights) against the default the speed targets started
from (the previous default's network alone: width 0.25, unfactored entry layer, random weights), in
one process, taking turns every few frames: `Predictor.predict` on `speed.py`'s scene (320x256, two
measurement frames). On a shared host whose speed moves by tens of percent within minutes, this is
the comparison `speed.py`'s rows, timed one model after the other, cannot make. Run it as on an
AVX2-only CPU with

    ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 MVDEPTH_NATIVE_AVX512=0 python benchmarks/default_vs_before.py

    python benchmarks/default_vs_before.py [--precision fp32|bf16|auto] [--also int8] [--other WEIGHTS]
                                           [--rounds 20] [--json FILE]

--also PRECISION adds the default in that precision (int8: onnxruntime, `quantize`) to the same turns,
against the same "before" (in --precision); --other WEIGHTS adds the default method over other
weights (a candidate, or the default's file before a change), each network at its own checkpoint's size.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from functools import partial
from pathlib import Path

import numpy as np
import torch

from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS
from mvdepth_cli.predictor import Predictor
from speed_parts import K, benchmark_scene, cpu_name, save_before_model, take_turns  # beside this script


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--also", action="append", default=[], metavar="PRECISION",
                    help="also time the default in this precision, in the same turns (repeatable)")
    ap.add_argument("--other", type=Path, default=None, metavar="WEIGHTS",
                    help="also time the default method over these weights, in the same turns (a candidate, or the "
                         "file the default shipped before a change: `git show REV:mvdepth_cli/weights/"
                         "mvdepth-default.safetensors`)")
    ap.add_argument("--rounds", type=int, default=20, help="turns of each (4 timed frames a turn)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not DEFAULT_WEIGHTS.is_file():
        raise SystemExit(f"{DEFAULT_WEIGHTS}: the shipped weights are not installed")
    torch.manual_seed(0)
    _, scene = benchmark_scene()
    with tempfile.TemporaryDirectory() as tmp:
        before_w = save_before_model(Path(tmp) / "before.safetensors")
        predictors = {"default": Predictor(None, precision=args.precision, threads=args.threads),
                      "before": Predictor(before_w, precision=args.precision, method="network", threads=args.threads)}
        for precision in args.also:
            predictors[f"default-{precision}"] = Predictor(None, precision=precision, threads=args.threads)
        if args.other is not None:
            predictors["other"] = Predictor(args.other, precision=args.precision, threads=args.threads)

        def frame(p: Predictor) -> dict[str, float]:
            p.predict(scene["ref"], scene["meas"], K, scene["ref_T"], scene["meas_T"])
            return {}

        rows = take_turns({name: partial(frame, p) for name, p in predictors.items()}, args.rounds)
    med = {name: float(np.median([r["wall_ms"] for r in timed])) for name, timed in rows.items()}
    res = {"cpu": cpu_name(), "precision": predictors["default"].precision, "threads": args.threads,
           "rounds": args.rounds, "predict_ms": med, "default_over_before": med["default"] / med["before"],
           "default_method": predictors["default"].method}
    print(f"{res['cpu']}, {res['precision']}, {args.threads} threads, {args.rounds} turns of 4 frames each: "
          f"default ({res['default_method']}) {med['default']:.1f} ms = {1e3 / med['default']:.1f} FPS, the previous "
          f"default's network {med['before']:.1f} ms = {1e3 / med['before']:.1f} FPS; default / before "
          f"{res['default_over_before']:.2f}x the time")
    for precision in args.also:
        name = f"default-{precision}"
        res[f"{name}_over_before"] = med[name] / med["before"]
        res[f"{name}_over_default"] = med[name] / med["default"]
        print(f"  the default in {precision}: {med[name]:.1f} ms = {1e3 / med[name]:.1f} FPS; / before "
              f"{res[f'{name}_over_before']:.2f}x, / the default in {res['precision']} "
              f"{res[f'{name}_over_default']:.2f}x")
    if args.other is not None:
        res["other_weights"] = str(args.other)
        res["other_over_default"] = med["other"] / med["default"]
        res["net_size_px"] = {name: [predictors[name].net_width, predictors[name].net_height]
                              for name in ("default", "other")}
        print(f"  the default method over {args.other} ({predictors['other'].net_width}x"
              f"{predictors['other'].net_height}): {med['other']:.1f} ms = {1e3 / med['other']:.1f} FPS; "
              f"it / the default {res['other_over_default']:.2f}x the time")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
