#!/usr/bin/env python
"""Accuracy of checkpoints on generated scenes no training run sees: what we choose models by.

Each checkpoint runs end to end (`Predictor.predict`, 320x256, two measurement frames) on the same
unseen scenes of `mvdepth_cli.synthetic` (seeds from 20,000,000 on; training uses seeds below
400,000, its validation 1,000,000,000 on, the tests 10,000,000 on). Prints one table (mean over
scenes of L1-rel, L1-inv, sc-inv, C.P.) and writes JSON. The real sequences of shared/data are
never used to choose between models: `benchmarks/accuracy.py` measures the chosen one.

    python benchmarks/synthetic_accuracy.py CKPT [CKPT ...] [--scenes 40] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mvdepth_cli.metrics import depth_metrics
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.synthetic import SceneGenerator

FIRST_SEED = 20_000_000
KEYS = ("l1_rel", "l1_inv", "sc_inv", "cp")


def evaluate(weights: Path, scenes: list, threads: int | None) -> dict[str, float]:
    """Mean metrics of one checkpoint over the scenes."""
    predictor = Predictor(weights=weights, threads=threads)
    rows = []
    for s in scenes:
        inv = predictor.predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas)
        rows.append(depth_metrics(1.0 / inv, s.depth_m))
    return {k: float(np.mean([r[k] for r in rows])) for k in KEYS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    gen = SceneGenerator(height=256, width=320, n_meas=(2, 2))
    scenes = [gen.sample(FIRST_SEED + k) for k in range(args.scenes)]
    results = {}
    print(f"{'checkpoint':60s} {'L1-rel':>7s} {'L1-inv':>7s} {'sc-inv':>7s} {'C.P. %':>7s}")
    for path in args.checkpoints:
        m = results[str(path)] = evaluate(path, scenes, args.threads)
        print(f"{str(path):60s} {m['l1_rel']:7.4f} {m['l1_inv']:7.4f} {m['sc_inv']:7.4f} {m['cp']:7.2f}")
    print(f"{args.scenes} generated scenes (seeds {FIRST_SEED}-{FIRST_SEED + args.scenes - 1}), 320x256, "
          f"2 measurement frames; {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"scenes": args.scenes, "first_seed": FIRST_SEED, "results": results},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
