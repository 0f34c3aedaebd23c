#!/usr/bin/env python
"""The default (the hybrid with its shipped weights) against the default the speed targets started
from (the previous default's network alone: width 0.25, unfactored entry layer, random weights), in
one process, taking turns every few frames: `Predictor.predict` on `speed.py`'s scene (320x256, two
measurement frames). On a shared host whose speed moves by tens of percent within minutes, this is
the comparison `speed.py`'s rows, timed one model after the other, cannot make. Run it as on an
AVX2-only CPU with

    ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 MVDEPTH_NATIVE_AVX512=0 python benchmarks/default_vs_before.py

    python benchmarks/default_vs_before.py [--precision fp32|bf16|auto] [--rounds 20] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS, ModelSettings, save_model
from mvdepth_cli.model import MVDepthNet
from mvdepth_cli.predictor import Predictor
from speed_parts import H, K, N_PLANES, W, camera, textured, view  # benchmarks/speed_parts.py, beside this script


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), or the platform's word for it."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--rounds", type=int, default=20, help="turns of each (4 timed frames a turn)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not DEFAULT_WEIGHTS.is_file():
        raise SystemExit(f"{DEFAULT_WEIGHTS}: the shipped weights are not installed")
    torch.manual_seed(0)
    canvas = textured(3 * H, 3 * W, seed=3)
    ref_T, meas_T = camera(2), [camera(0), camera(4)]
    ref, meas = view(canvas, ref_T), [view(canvas, T) for T in meas_T]
    with tempfile.TemporaryDirectory() as tmp:
        before_w = save_model(Path(tmp) / "before.safetensors", MVDepthNet(N_PLANES, 0.25),
                              ModelSettings(width=0.25, net_width_px=160, net_height_px=128))
        predictors = {"default": Predictor(None, precision=args.precision, threads=args.threads),
                      "before": Predictor(before_w, precision=args.precision, method="network", threads=args.threads)}
        rows: dict[str, list[float]] = {name: [] for name in predictors}
        for _ in range(args.rounds):
            for name, p in predictors.items():
                p.predict(ref, meas, K, ref_T, meas_T)  # one untimed frame after the switch
                for _ in range(4):
                    t0 = time.perf_counter()
                    p.predict(ref, meas, K, ref_T, meas_T)
                    rows[name].append((time.perf_counter() - t0) * 1e3)
    med = {name: float(np.median(r)) for name, r in rows.items()}
    res = {"cpu": cpu_name(), "precision": predictors["default"].precision, "threads": args.threads,
           "rounds": args.rounds, "predict_ms": med, "default_over_before": med["default"] / med["before"],
           "default_method": predictors["default"].method}
    print(f"{res['cpu']}, {res['precision']}, {args.threads} threads, {args.rounds} turns of 4 frames each: "
          f"default ({res['default_method']}) {med['default']:.1f} ms = {1e3 / med['default']:.1f} FPS, the previous "
          f"default's network {med['before']:.1f} ms = {1e3 / med['before']:.1f} FPS; default / before "
          f"{res['default_over_before']:.2f}x the time")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
