#!/usr/bin/env python
"""Accuracy on the real evaluation data and on generated scenes (protocol of shared/data/README.md).

Data: the HoloLens and 7-Scenes sequences, the six Middlebury pairs of `middlebury-dev` (left
reference, right measurement, per-image K), and two generated benchmarks of `--scenes` scenes from
seeds no training run or model choice sees (40,000,000 on; 320x256, two measurement frames): the
ordinary one (sensor noise, blur, vignetting, exposure changes as in training), a clean one
(the same scenes and cameras rendered without any of them: where SGM is at its best), and with
`--generated` also a handheld one (the ordinary scenes with a motion streak per frame and JPEG:
`SceneGenerator(motion_px=..., jpeg=...)`) and a glossy one (half the surfaces glossy).

Rows: every method over the same cost volume (`--method network` with its own shipped weights,
"prior": the network alone with the hybrid's weights, the hybrid, planesweep, SGM; the network in
fp32, `--methods network-bf16,hybrid-bf16` for bf16; `sgm-contrast`: SGM over the volume of
contrast-normalised images, the hybrid's cost), the authors' checkpoint if --authors is given, and
the per-frame median-depth oracle for orientation. Columns: the paper's metrics, the usual ones,
and C.P. away from depth edges (more than 3 px from a ground-truth inverse-depth step of over 5 %).
The real data is for measuring only: never train or tune on it.

    python benchmarks/accuracy.py [--data ../shared/data] [--weights W] [--authors opensource_model.pth.tar]
                                  [--scenes 200] [--generated ordinary,clean,handheld,glossy] [--only NAME,...]
                                  [--json benchmarks/results/accuracy.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS
from mvdepth_cli.datasets import open_sequence
from mvdepth_cli.datasets.middlebury import read_pairs
from mvdepth_cli.geometry import make_K
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.protocol import ProtocolResult, View, evaluate_protocol, evaluate_views, score_frame
from mvdepth_cli.metrics import mean_metrics
from hybrid_selection import kind_generator  # the scripts' folder is on sys.path

KEYS = ("l1_rel", "l1_inv", "sc_inv", "cp", "cp_off_edges", "abs_rel", "rmse", "delta1")
# 7-Scenes colour is not registered to its depth camera (f = 585): photometric methods use f = 525,
# as DeepVideoMVS does.
SEVEN_SCENES_COLOUR_K = make_K(525.0, 525.0, 320.0, 240.0)
BENCHMARK_SEED = 40_000_000  # generated benchmarks; model choice uses 20,000,000+ / 30,000,000+


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# the generated benchmarks: name -> the kind of `hybrid_selection.kind_generator` they render
# (320x256, two measurement frames)
GENERATED = {"ordinary": "ordinary", "clean": "clean", "handheld": "ordinary-motion", "glossy": "ordinary-gloss"}


def datasets(data: Path, n_scenes: int, generated: Sequence[str] = ("ordinary", "clean")):
    """(name, Sequence or list of View) for each data set present, then the `generated` benchmarks."""
    holo = data / "hololens-000"
    if holo.exists():
        yield "hololens-000", open_sequence(holo)
    seven = data / "7scenes-0-119"
    if seven.exists():
        seq = open_sequence(seven)
        for f in seq.frames:
            f.K = SEVEN_SCENES_COLOUR_K.copy()
        yield "7scenes-0-119 (f=525)", seq
    midd = data / "middlebury-dev"
    if midd.exists():
        yield "middlebury-dev", [View(p.name, p.ref_rgb, [p.meas_rgb], [p.K_ref, p.K_meas], p.world_T_ref,
                                      [p.world_T_meas], p.depth_m) for p in read_pairs(midd)]
    for kind in generated if n_scenes > 0 else ():
        gen = kind_generator(GENERATED[kind])
        views = []
        for k in range(n_scenes):
            s = gen.sample(BENCHMARK_SEED + k)
            views.append(View(f"seed-{BENCHMARK_SEED + k}", s.ref_rgb, list(s.meas_rgbs), [s.K] * 3, s.world_T_ref,
                              list(s.world_T_meas), s.depth_m))
        yield f"generated-{kind}", views


def median_oracle(views: list[View]) -> ProtocolResult:
    rows = []
    for v in views:
        valid = (v.depth_m > 0.1) & (v.depth_m < 50) & np.isfinite(v.depth_m)
        inv = np.full(v.depth_m.shape, 1.0 / float(np.median(v.depth_m[valid])) if valid.any() else 1.0, np.float32)
        rows.append({"frame": v.name, **score_frame(inv, v.depth_m)})
    return ProtocolResult(mean_metrics(rows), rows, 0.0)


def print_table(results: dict) -> None:
    """The figures of every data set and method, one row each, and the machine."""
    header = f"{'data':24s} {'method':13s} " + " ".join(f"{k:>12s}" for k in KEYS) + f" {'frames':>6s}"
    print(header)
    print("-" * len(header))
    for name, rows in results["sequences"].items():
        for method, r in rows.items():
            print(f"{name:24s} {method:13s} " + " ".join(f"{r[k]:12.3f}" for k in KEYS) + f" {r['n_frames']:6d}")
    print("(cp, cp_off_edges in %, delta1 as a fraction; gt-median is an oracle using the ground truth's median depth)")
    print(f"machine: {results['machine']}")


def main() -> int:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=here.parent.parent / "shared" / "data")
    ap.add_argument("--weights", type=Path, default=None, help="network weights (default: the shipped model)")
    ap.add_argument("--authors", type=Path, default=None, help="the authors' opensource_model.pth.tar, if you have it")
    ap.add_argument("--methods", default="network,prior,hybrid,planesweep,sgm,sgm-contrast,gt-median",
                    help="comma-separated; network: --method network (its own shipped weights), prior: the "
                         "network alone with the hybrid's weights; add network-bf16 / hybrid-bf16 (slow where "
                         "bf16 is emulated), sgm-contrast (SGM over contrast-normalised images)")
    ap.add_argument("--scenes", type=int, default=200, help="generated scenes per generated benchmark (0: none)")
    ap.add_argument("--generated", default="ordinary,clean",
                    help=f"comma-separated generated benchmarks, of {', '.join(GENERATED)}")
    ap.add_argument("--only", default="", help="comma-separated data set names (prefixes) to run")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=here / "results" / "accuracy.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    methods = [m for m in args.methods.split(",") if m]
    if args.authors:
        methods.append("authors")
    only = [o for o in args.only.split(",") if o]
    generated = [g for g in args.generated.split(",") if g]
    if unknown := set(generated) - set(GENERATED):
        ap.error(f"unknown generated benchmarks: {sorted(unknown)} (known: {', '.join(GENERATED)})")
    results: dict = {"machine": f"{cpu_name()}, {args.threads} threads, torch {torch.__version__}",
                     "date": time.strftime("%Y-%m-%d"), "weights": str(args.weights or "default"),
                     "generated_scenes": args.scenes, "generated_first_seed": BENCHMARK_SEED, "sequences": {}}
    predictors: dict[str, Predictor] = {}

    def predictor(method: str) -> Predictor:
        if method not in predictors:
            base, _, variant = method.partition("-")
            weights = args.authors if method == "authors" else args.weights
            if base == "prior":  # the network alone with the hybrid's weights: what the hybrid refines
                weights = weights or DEFAULT_WEIGHTS
            cost = {"sgm_cost": "contrast"} if method == "sgm-contrast" else {}
            runs_network = base in ("network", "prior", "hybrid", "authors")
            predictors[method] = Predictor(weights=weights if runs_network else None,
                                           method="network" if base in ("authors", "prior") else base,
                                           precision="fp32" if cost or not variant else variant, **cost)
        return predictors[method]

    for name, data in datasets(args.data, args.scenes, generated):
        if only and not any(name.startswith(o) for o in only):
            continue
        results["sequences"][name] = {}
        for method in methods:
            t0 = time.perf_counter()
            views = isinstance(data, list)
            if method == "gt-median":
                res = median_oracle(data) if views else evaluate_protocol(None, data, constant="gt-median",
                                                                          progress=False)
            elif views:
                res = evaluate_views(predictor(method), data, progress=sys.stderr.isatty(), desc=name)
            else:
                res = evaluate_protocol(predictor(method), data, progress=sys.stderr.isatty())
            results["sequences"][name][method] = {**res.summary, "seconds_per_frame": res.seconds_per_frame,
                                                  "wall_s": time.perf_counter() - t0}
            print(f"{name:24s} {method:13s} " + " ".join(f"{k}={res.summary[k]:.3f}" for k in KEYS[:5]),
                  file=sys.stderr, flush=True)
    print_table(results)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2, default=lambda x: None if x != x else float(x)) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
