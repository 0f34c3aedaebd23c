"""Samples/s of the synthetic scene generator at 320x256 and 160x128 (2 measurement frames).

usage: python benchmarks/synthetic_speed.py [--device cpu] [--n 20] [--supersample 1 2] [--threads N]
                                           [--processes P]

On a machine shared with other work (e.g. a training process), --threads 1 is the relevant figure:
two intra-op threads competing with another busy process slow down badly. --processes P runs P
generators at once, one thread each, as training's data-loading workers do, and reports their
combined rate (all samples over the wall time from a common start).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import torch

from mvdepth_cli.synthetic import SceneGenerator


def samples_per_s(gen: SceneGenerator, n: int) -> float:
    gen.sample(10_000)  # warm-up
    t0 = time.perf_counter()
    for seed in range(n):
        gen.sample(seed)
    return n / (time.perf_counter() - t0)


def _worker(args: tuple) -> tuple[float, float]:
    """One generator process: warm up, wait for the others, then time n samples -> (start, end)."""
    h, w, ss, n, device, barrier = args
    torch.set_num_threads(1)
    gen = SceneGenerator(height=h, width=w, n_meas=(2, 2), device=device, supersample=ss)
    gen.sample(10_000)
    barrier.wait()
    t0 = time.time()
    for seed in range(n):
        gen.sample(seed)
    return t0, time.time()


def combined_samples_per_s(h: int, w: int, ss: int, n: int, device: str, processes: int) -> float:
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, ctx.Pool(processes) as pool:
        barrier = manager.Barrier(processes)
        spans = pool.map(_worker, [(h, w, ss, n, device, barrier)] * processes)
    return processes * n / (max(e for _, e in spans) - min(s for s, _ in spans))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--supersample", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    ap.add_argument("--processes", type=int, default=None, help="generators in this many processes at once")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {args.device}, load avg {load:.2f}")
    for h, w in ((256, 320), (128, 160)):
        for ss in args.supersample:
            if args.processes:
                rate = combined_samples_per_s(h, w, ss, args.n, args.device, args.processes)
                print(f"{w}x{h} supersample {ss}, 2 measurement frames, {args.processes} processes: "
                      f"{rate:.1f} samples/s together")
                continue
            gen = SceneGenerator(height=h, width=w, n_meas=(2, 2), device=args.device, supersample=ss)
            print(f"{w}x{h} supersample {ss}, 2 measurement frames: {samples_per_s(gen, args.n):.1f} samples/s")


if __name__ == "__main__":
    main()
