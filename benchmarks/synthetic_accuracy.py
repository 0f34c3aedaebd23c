#!/usr/bin/env python
"""Accuracy of checkpoints on generated scenes no training run sees: what we choose models by.

Each checkpoint runs end to end (`Predictor.predict`, 320x256, two measurement frames, the default
method unless --methods says otherwise) on the same unseen scenes of `mvdepth_cli.synthetic` (seeds
from 20,000,000 on; training uses seeds below 400,000, its validation 1,000,000,000 on, the tests
10,000,000 on, the hybrid's choice of window 30,000,000 on, the accuracy benchmark 40,000,000 on),
rendered ordinary (with sensor effects, as in training) and clean (the same scenes without them),
and with `--kinds` also ordinary-wide and clean-wide (three times the baselines: several pixels
of image motion between neighbouring planes) and the other kinds of `hybrid_selection.py` (light
sensor effects, measurement poses with a SLAM system's errors "+pose", one measurement frame "-1").
Prints one table (mean over scenes of L1-rel, L1-inv, sc-inv, C.P., per kind and the mean C.P. of
the kinds) and writes JSON. The real data of shared/data is never used to choose between models:
`benchmarks/accuracy.py` measures the chosen one.

    python benchmarks/synthetic_accuracy.py CKPT [CKPT ...] [--scenes 80] [--kinds ordinary,clean]
                                            [--methods hybrid,network] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mvdepth_cli.metrics import depth_metrics
from mvdepth_cli.predictor import DEFAULT_METHOD, Predictor
from hybrid_selection import KINDS as SELECTION_KINDS  # the scripts' folder is on sys.path
from hybrid_selection import MORE_KINDS, kind_generator, kind_sample

FIRST_SEED = 20_000_000
KINDS = ("ordinary", "clean", "ordinary-wide", "clean-wide", *(k for k in (*SELECTION_KINDS, *MORE_KINDS)
                                                                 if k not in ("ordinary", "clean", "ordinary-wide",
                                                                              "clean-wide")))
KEYS = ("l1_rel", "l1_inv", "sc_inv", "cp")


def evaluate(weights: Path, method: str, scenes: list, threads: int | None,
             precision: str = "fp32") -> dict[str, float]:
    """Mean metrics of one checkpoint over the scenes ((sample, measurement poses) each)."""
    predictor = Predictor(weights=weights, threads=threads, method=method, precision=precision)
    rows = []
    for s, meas_T in scenes:
        inv = predictor.predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, meas_T)
        rows.append(depth_metrics(1.0 / inv, s.depth_m))
    return {k: float(np.mean([r[k] for r in rows])) for k in KEYS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--scenes", type=int, default=80)
    parser.add_argument("--kinds", default="ordinary,clean", help=f"comma-separated, of {', '.join(KINDS)}")
    parser.add_argument("--methods", default=DEFAULT_METHOD)
    parser.add_argument("--precisions", default="fp32",
                        help="comma-separated network precisions, each a row (int8: onnxruntime); fp32 rows are "
                             "keyed by the method alone in the JSON, others METHOD@PRECISION")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    kinds = [k for k in args.kinds.split(",") if k]
    if unknown := set(kinds) - set(KINDS):
        parser.error(f"unknown kinds: {sorted(unknown)} (known: {', '.join(KINDS)})")
    scenes = {kind: [kind_sample(kind, gen, FIRST_SEED + k) for k in range(args.scenes)]
              for kind in kinds for gen in [kind_generator(kind)]}
    results: dict = {}
    print(f"{'checkpoint':48s} {'method':13s} " + " ".join(f"{kind[:5]:>5s} {'L1-rel':>7s} {'L1-inv':>7s} {'C.P. %':>7s}"
                                                          for kind in kinds) + f" {'mean C.P.':>9s}")
    for path in args.checkpoints:
        for method, precision in [(m, p) for m in args.methods.split(",") if m
                                  for p in args.precisions.split(",") if p]:
            row = method if precision == "fp32" else f"{method}@{precision}"
            r = results.setdefault(str(path), {})[row] = {
                kind: evaluate(path, method, scenes[kind], args.threads, precision) for kind in kinds}
            r["mean_cp"] = float(np.mean([r[kind]["cp"] for kind in kinds]))
            print(f"{str(path)[-48:]:48s} {row:13s} " + " ".join(
                f"{'':5s} {r[k]['l1_rel']:7.4f} {r[k]['l1_inv']:7.4f} {r[k]['cp']:7.2f}" for k in kinds)
                + f" {r['mean_cp']:9.2f}", flush=True)
    print(f"{args.scenes} generated scenes per kind (seeds {FIRST_SEED}-{FIRST_SEED + args.scenes - 1}), 320x256, "
          f"2 measurement frames (1 for the -1 kinds); {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"scenes": args.scenes, "first_seed": FIRST_SEED, "kinds": kinds,
                                         "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
