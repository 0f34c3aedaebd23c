#!/usr/bin/env python
"""What the hybrid's handling of unseen pixels costs a frame, measured interleaved in one process.

`Predictor.predict` on generated scenes (320x256, seeds 30,000,000 on), the default rule against the
same rule without the fill (`hybrid_fill=False`) on two-frame scenes, and against it without the
left-right check (`hybrid_lr_px=0`) on one-frame scenes (the check estimates the measurement view
too). Each round runs every scene with both settings, in alternating order, so that the host's
changes of speed fall on both; prints the median time of each and the median of the per-scene
differences, after a warm-up round. Also the two kernels alone (`occlusion.unseen` of two frames,
`occlusion.fill_from_background`) on one scene.

    python benchmarks/occlusion_cost.py [--scenes 6] [--rounds 8] [--precision bf16]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mvdepth_cli import occlusion
from mvdepth_cli.methods import HYBRID_RULE
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.synthetic import SceneGenerator

# speed_parts.py, beside this script
from speed_parts import median_ms

FIRST_SEED = 30_000_000


def interleaved_ms(a: Predictor, b: Predictor, scenes: list, rounds: int) -> tuple[float, float, float]:
    """(median ms of a, of b, median of the per-call differences a - b) over rounds x scenes, the
    first round a warm-up."""
    times: dict[str, list[float]] = {"a": [], "b": []}
    for r in range(rounds + 1):
        for s in scenes:
            order = (("a", a), ("b", b)) if r % 2 else (("b", b), ("a", a))
            for name, p in order:
                t0 = time.perf_counter()
                p.predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas)
                if r:
                    times[name].append((time.perf_counter() - t0) * 1e3)
    ta, tb = np.array(times["a"]), np.array(times["b"])
    return float(np.median(ta)), float(np.median(tb)), float(np.median(ta - tb))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tier = HYBRID_RULE[0]
    print(f"rule: fill tolerance {tier.fill_tol}, rank {tier.fill_rank}, left-right check {tier.lr_px} px; "
          f"{args.scenes} scenes x {args.rounds} rounds, {args.precision}, {args.threads} threads")
    two = [SceneGenerator(height=256, width=320, n_meas=(2, 2)).sample(FIRST_SEED + k) for k in range(args.scenes)]
    one = [SceneGenerator(height=256, width=320, n_meas=(1, 1)).sample(FIRST_SEED + k) for k in range(args.scenes)]
    default = Predictor(precision=args.precision, threads=args.threads)
    no_fill = Predictor(precision=args.precision, threads=args.threads, hybrid_fill=False)
    no_check = Predictor(precision=args.precision, threads=args.threads, hybrid_lr_px=0)
    on, off, diff = interleaved_ms(default, no_fill, two, args.rounds)
    print(f"two measurement frames: the rule {on:.1f} ms, without the fill {off:.1f} ms (median difference "
          f"{diff:.1f} ms)")
    on, off, diff = interleaved_ms(default, no_check, one, args.rounds)
    print(f"one measurement frame: the rule {on:.1f} ms, without the left-right check {off:.1f} ms (median "
          f"difference {diff:.1f} ms)")
    s = two[0]
    inv = no_fill.estimate(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas)[0]
    _, homs = default.views([s.ref_rgb, *s.meas_rgbs], [s.K] * 3, [s.world_T_ref, *s.world_T_meas], 320, 256,
                            "pixel")
    sizes = [(256, 320)] * len(homs)
    mask = occlusion.unseen(inv, default.inv_depths, homs, sizes, tier.fill_tol, args.threads)
    unseen_ms = median_ms(lambda: occlusion.unseen(inv, default.inv_depths, homs, sizes, tier.fill_tol, args.threads),
                          30, 1)
    fill_ms = median_ms(lambda: occlusion.fill_from_background(inv, mask, tier.fill_rank), 30, 1)
    print(f"kernels alone (320x256, {mask.mean() * 100:.0f} % unseen): unseen of two frames {unseen_ms:.2f} ms, "
          f"fill {fill_ms:.2f} ms")


if __name__ == "__main__":
    main()
