#!/usr/bin/env python
"""Speed of mvdepth at 320x256 with 2 measurement frames, against this machine's own compute limit.

Everything is measured in the same run: GEMM GFLOP/s (fp32, bf16; fp16 on CUDA) with the threads
the tool uses; the cost volume; network and `Predictor.predict` end to end for the default model
and the full-width one (random weights: speed does not depend on them) in each precision, with
counted FLOPs and the time as a multiple of the FLOP bound; `sequence` throughput on a synthetic
posed folder; peak RSS of `mvdepth predict` with the full model; SGM and planesweep; each compiled
kernel against its numpy twin (`native_kernels.py`); load average
at start and end (timings swing with load: on a shared machine compare only figures of one run).

    python benchmarks/speed.py [--device cpu|cuda] [--json FILE] [--quick] [--threads N] [--compile]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import torch

from mvdepth_cli import cost_volume as cost_volume_module, native, quantize
from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS, ModelSettings, save_model
from mvdepth_cli.flops import EXCLUDED
from mvdepth_cli.hardware import cpu_bf16, resolve_precision
from mvdepth_cli.model import MVDepthNet
from mvdepth_cli.methods import HybridTier
from mvdepth_cli.predictor import DEFAULT_METHOD, HYBRID_RULE, Predictor
# speed_parts.py and speed_tool.py, beside this script
from speed_parts import (H, N_PLANES, W, bench_model, benchmark_scene, cost_volume_ms, cpu_name, gemm_gflops,
                         save_before_model, tier_label)
from speed_tool import rss_section, sequence_section, sgm_section


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--quick", action="store_true", help="few repetitions: a smoke check, not a measurement")
    ap.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: their own)")
    ap.add_argument("--compile", action="store_true", help="also time the default model under torch.compile")
    ap.add_argument("--all-precisions", action="store_true",
                    help="also time bf16 where this CPU only emulates it (slow: seconds per frame for the full model)")
    ap.add_argument("--avx2", action="store_true",
                    help="also time the models as on an AVX2-only CPU (a subprocess with ONEDNN_MAX_CPU_ISA=AVX2 "
                         "ATEN_CPU_CAPABILITY=avx2 MVDEPTH_NATIVE_AVX512=0), in the same run")
    ap.add_argument("--models-only", action="store_true", help=argparse.SUPPRESS)  # what --avx2's subprocess runs
    args = ap.parse_args()
    args.reps, args.warmup = (3, 1) if args.quick else (20, 3)
    return args


def machine(args: argparse.Namespace) -> tuple[dict, list[str]]:
    """The machine and settings of this run (printed), and the precisions to time."""
    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    cuda = args.device.startswith("cuda")
    native_bf16, bf16_why = cpu_bf16()
    precisions = ["fp32", "bf16", "fp16"] if cuda else ["fp32", "bf16"] if native_bf16 or args.all_precisions \
        else ["fp32"]
    auto_precision, auto_why = resolve_precision("auto", args.device)
    res: dict = {"load_avg_start": list(os.getloadavg()), "quick": args.quick, "reps": args.reps, "warmup": args.warmup,
                 "size_px": [W, H], "n_meas": 2, "n_planes": N_PLANES,
                 "machine": {"cpu": cpu_name(), "cores": os.cpu_count(),
                             "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                             "cv2_threads": cv2.getNumThreads(), "device": args.device,
                             "gpu": torch.cuda.get_device_name() if cuda else None,
                             "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32 if cuda else None,
                             "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA"),
                             "aten_cpu_capability": os.environ.get("ATEN_CPU_CAPABILITY"),
                             "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                             "native_bf16": native_bf16, "native_bf16_why": bf16_why},
                 "auto_precision": auto_precision, "auto_precision_why": auto_why}
    print(f"mvdepth speed: {res['machine']['cpu']} ({os.cpu_count()} cores), {args.device}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} torch / {cv2.getNumThreads()} cv2 threads, "
          f"load avg {res['load_avg_start'][0]:.2f}"
          + (" [--quick: not a measurement]" if args.quick else ""))
    print(f"torch CPU capability {res['machine']['cpu_capability']}; --precision auto -> {auto_precision} ({auto_why})"
          + ("" if cuda or native_bf16 or args.all_precisions else "; bf16 rows skipped (emulated here: "
                                                                   "--all-precisions times them)"))
    return res, precisions


def gemm_section(args: argparse.Namespace, precisions: list[str], res: dict) -> dict:
    """GEMM GFLOP/s per precision at two sizes, the best of them: the compute limit of the FLOP bound."""
    sizes = (1024, 2048) if args.quick else (2048, 4096)
    gemm = {p: {str(n): gemm_gflops(p, n, args.device) for n in sizes} for p in precisions}
    for g in gemm.values():
        g["best"] = max(g.values())
    res["gemm_gflops"] = gemm
    print("GEMM GFLOP/s: " + ", ".join(f"{p} {g['best']:.0f} ({' / '.join(f'{n}: {g[str(n)]:.0f}' for n in sizes)})"
                                       for p, g in gemm.items()))
    return gemm


def cost_volume_section(args: argparse.Namespace, scene: dict, res: dict) -> None:
    """The bare cost volume, and (where the kernel was built) the kernel and OpenCV's warps in turn."""
    cuda = args.device.startswith("cuda")
    res["cost_volume_ms"] = cost_volume_ms(scene, args.device, args.reps, args.warmup)
    chosen = dict(cost_volume_module.COST_PATHS)  # the one-off measurement's choice for this shape
    res["cost_volume_path_choice"] = {str(k): v for k, v in chosen.items()}
    path = "torch" if cuda else ("compiled kernel" if "native" in chosen.values() else "OpenCV, measured faster") \
        if native.kernels() is not None else "OpenCV"
    res["cost_volume_path"] = path
    print(f"cost volume ({path}, {N_PLANES} planes, 2 frames, {W}x{H}): {res['cost_volume_ms']:.1f} ms (target <= 20 ms)")
    if native.kernels() is not None and not cuda:  # the kernel and the fallback, in the same run
        os.environ["MVDEPTH_COST_PATH"] = "native"
        res["cost_volume_kernel_ms"] = cost_volume_ms(scene, args.device, args.reps, args.warmup)
        del os.environ["MVDEPTH_COST_PATH"]
        print(f"  the compiled kernel: {res['cost_volume_kernel_ms']:.1f} ms")
        with native.using(False):
            res["cost_volume_opencv_ms"] = cost_volume_ms(scene, args.device, args.reps, args.warmup)
        print(f"  OpenCV warps (the fallback): {res['cost_volume_opencv_ms']:.1f} ms "
              f"({res['cost_volume_opencv_ms'] / res['cost_volume_kernel_ms']:.2f}x the kernel's time)")


def default_weights(tmp: Path, res: dict) -> tuple[Path | None, Path, Path]:
    """(the default model's weights (None: the shipped ones), the previous default's, the full model's)."""
    torch.manual_seed(0)
    if DEFAULT_WEIGHTS.is_file():
        default_w, res["default_weights"] = None, ("shipped (the hybrid: mvdepth-default.safetensors; the network "
                                                   "alone: mvdepth-network.safetensors)")
    else:
        default_w = save_model(tmp / "default.safetensors", MVDepthNet(N_PLANES, 0.25, 16),
                               ModelSettings(width=0.25, net_width_px=160, net_height_px=128, cost_rank=16))
        res["default_weights"] = "RANDOM width 0.25: the shipped default weights are not installed"
    before_w = save_before_model(tmp / "before.safetensors")
    full_w = save_model(tmp / "full.safetensors", MVDepthNet(N_PLANES, 1.0), ModelSettings(width=1.0))
    return default_w, before_w, full_w


# the tier the rule shipped before the contrast cost (earlier on 2026-12-20) gave clean images: +-7 planes of the network's own costs
PREVIOUS_CLEAN_TIER = HybridTier(0.25, 7, 8.0, 0.5, cost="ad")
# and the first tier of the rule shipped with the contrast cost, before coarse to fine
CONTRAST_W7_TIER = HybridTier(0.3, 7, 8.0, None, cost="contrast")
# and the coarse-to-fine rule before labels between planes (the evening of 2026-12-20)
COARSE_TIER = HybridTier(float("inf"), 3, 8.0, None, cost="contrast", coarse=15)
# and the rule with labels between planes, before the fill of unseen pixels (the night of 2026-12-20)
SUB_TIER = HybridTier(float("inf"), 3, 8.0, None, cost="contrast", coarse=15, sub_px=3.0)


def models_section(args: argparse.Namespace, tmp: Path, scene: dict, precisions: list[str], gemm: dict,
                   res: dict) -> tuple[dict[str, Predictor], Path]:
    """The table of models x methods x precisions; the default predictors (by precision) and the full
    model's weights, for the sections after."""
    default_w, before_w, full_w = default_weights(tmp, res)
    print(f"default model: {res['default_weights']}; before = the previous default's network (width 0.25, "
          f"unfactored, random weights); full model: random width 1.0")
    print(f"{'model':8s} {'method':10s} {'net':7s} {'prec':5s} {'GFLOP':>7s} {'cost ms':>8s} {'net ms':>8s} "
          f"{'refine ms':>9s} {'predict ms':>10s} {'FPS':>6s} {'bound ms':>9s} {'x bound':>8s}")
    res["models"], predictors = [], {}
    jobs = [("default", default_w, p, False, m, None) for p in precisions for m in ("hybrid", "network")]
    # every tier of the rule forced (the scene is clean: the rule gives it the first), and the
    # previous rule's tier for clean images (refinement over the network's own costs)
    jobs += [("default", default_w, p, False, "hybrid", t) for p in precisions
             for t in dict.fromkeys((*HYBRID_RULE, SUB_TIER, COARSE_TIER, CONTRAST_W7_TIER, PREVIOUS_CLEAN_TIER))]
    if DEFAULT_WEIGHTS.is_file():  # the network alone with the hybrid's weights (its prior: raw-image costs)
        jobs += [("prior", DEFAULT_WEIGHTS, p, False, "network", None) for p in precisions]
    if args.device == "cpu" and quantize.available():  # `--precision int8`: onnxruntime (quantized once, cached)
        jobs += [("default", default_w, "int8", False, m, None) for m in ("hybrid", "network")]
    jobs += [("before", before_w, p, False, "network", None) for p in precisions]
    jobs += [("full", full_w, p, False, "network", None) for p in precisions]
    jobs += [("default", default_w, "bf16", True, "network", None)] if args.compile else []
    for name, weights, precision, compiled, method, tier in jobs:
        row, p = bench_model(name, weights, precision, scene, args, gemm, compiled, method, tier)
        res["models"].append(row)
        if name == "default" and method == DEFAULT_METHOD and tier is None and not compiled:
            predictors[precision] = p
        del p
        print(f"{name + ('*' if compiled else ''):8s} {row['method']:10s} {row['net_size']:7s} {precision:5s} "
              f"{row['flops'] / 1e9:7.1f} {row['cost_volume_ms']:8.1f} {row['network_ms']:8.1f} "
              f"{row['refine_ms']:9.1f} {row['predict_ms']:10.1f} {row['fps']:6.1f} {row['flop_bound_ms']:9.1f} {row['x_flop_bound']:8.2f}")
    print(f"  input 320x256, resized to each model's net size; predict ms = Predictor.predict end to end; "
          f"cost ms = its resize + normalise + cost volume; net ms = the network; refine ms = the hybrid's "
          f"refinement at 320x256 (windowed cost volume + SGM; hybrid[wN/cost]: that tier forced); "
          f"FLOPs = 2 x conv MACs counted from the layer shapes (not counted: {EXCLUDED})"
          + ("; * = torch.compile" if args.compile else ""))
    return predictors, full_w


def avx2_section(args: argparse.Namespace, res: dict) -> None:
    """The same rows as on an AVX2-only CPU, in the same run (a subprocess with oneDNN capped)."""
    # the compiled cost volumes' AVX-512 sampling and the contrast's 512-bit filter off too; the other compiled
    # kernels pick their clone by cpuid
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2", "MVDEPTH_NATIVE_AVX512": "0"}
    cmd = [sys.executable, __file__, "--models-only", "--device", args.device] + (["--quick"] if args.quick else []) \
        + (["--threads", str(args.threads)] if args.threads else [])
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    sub_res = json.loads(run.stdout.strip().splitlines()[-1])
    res["models_avx2"], res["machine_avx2"] = sub_res["models"], sub_res["machine"]
    print("as AVX2-only (ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 MVDEPTH_NATIVE_AVX512=0; the other compiled "
          "kernels pick their path by cpuid): " + "; ".join(f"{r['model']} {r['method']} {r['precision']} {r['fps']:.1f} FPS"
                                           for r in res["models_avx2"]))


def targets_section(res: dict) -> None:
    """The project's speed targets, from the figures above."""
    rows = {(r["model"], r["method"], r["precision"]): r for r in res["models"] if not r["compiled"]}
    full_low = rows.get(("full", "network", "bf16"), rows[("full", "network", "fp32")])
    best_default = max((r for r in res["models"] if r["model"] == "default" and r["method"] == DEFAULT_METHOD),
                       key=lambda r: r["fps"])
    before = max((r for r in res["models"] if r["model"] == "before"), key=lambda r: r["fps"])
    # the default's slowest case: its wide window (clean images), in the precision of its best figure
    slowest = min((r for r in res["models"] if r["model"] == "default" and r["method"].startswith("hybrid")
                   and r["precision"] == best_default["precision"] and not r["compiled"]), key=lambda r: r["fps"])
    previous = next((r for r in res["models"] if r["model"] == "default" and not r["compiled"]
                     and r["method"] == f"hybrid[{tier_label(PREVIOUS_CLEAN_TIER)}]"
                     and r["precision"] == best_default["precision"]), None)
    res["targets"] = {
        "cost_volume_le_20ms": res["cost_volume_ms"] <= 20.0,
        "default_ge_25fps": best_default["fps"] >= 25.0,
        "default_not_slower_than_before": best_default["fps"] >= before["fps"],
        "default_wide_window_not_slower_than_before": slowest["fps"] >= before["fps"],
        "default_not_slower_than_previous_rule": previous is None or best_default["fps"] >= previous["fps"],
        "full_low_precision_within_1.5x_bound": full_low["x_flop_bound"] <= 1.5,
        "sequence_within_10pct": all(s["ratio"] >= 0.9 for s in res["sequence"]),
        "sgm_le_100ms": res["sgm_ms"] <= 100.0,
    }
    res["load_avg_end"] = list(os.getloadavg())
    print(f"targets: cost volume {res['cost_volume_ms']:.1f} ms (<= 20), default ({DEFAULT_METHOD}) best "
          f"{best_default['fps']:.1f} FPS ({best_default['precision']}, >= 25; the previous default's network "
          f"{before['fps']:.1f} FPS in this run: {best_default['fps'] / before['fps']:.2f}x; the default's slowest case, "
          f"{slowest['method']}, {slowest['fps']:.1f} FPS: {slowest['fps'] / before['fps']:.2f}x), full {full_low['precision']} {full_low['x_flop_bound']:.2f} x bound "
          f"(<= 1.5), sequence {min(s['ratio'] for s in res['sequence']):.2f} x predict (>= 0.9)"
          + ("" if previous is None else f"; the previous rule's clean tier {previous['fps']:.1f} FPS: "
             f"the default {best_default['fps'] / previous['fps']:.2f}x of it"))
    print(f"load avg at start {res['load_avg_start'][0]:.2f}, at end {res['load_avg_end'][0]:.2f}")


def main() -> None:
    args = parse_args()
    res, precisions = machine(args)
    gemm = gemm_section(args, precisions, res)
    canvas, scene = benchmark_scene()
    cost_volume_section(args, scene, res)
    with tempfile.TemporaryDirectory(prefix="mvdepth-speed-") as tmp_dir:
        tmp = Path(tmp_dir)
        predictors, full_w = models_section(args, tmp, scene, precisions, gemm, res)
        if args.models_only:
            print(json.dumps({"models": res["models"], "machine": res["machine"]}))
            return
        if args.avx2:
            avx2_section(args, res)
        sequence_section(args, tmp, canvas, scene, predictors, res)
        del predictors
        rss_section(args, tmp, scene, full_w, precisions, res)
    sgm_section(args, res)
    targets_section(res)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
