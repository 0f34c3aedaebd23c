#!/usr/bin/env python
"""The network in int8 through onnxruntime, against torch fp32 / bf16 and onnxruntime fp32 (and
OpenVINO fp32 / int8 on the same two ONNX files, where `openvino` is installed: not a dependency).

Exports the network (`export.export_onnx`: the shipped model unless --weights), quantizes it as
`--precision int8` does (`quantize.quantize_int8`: the entry equalized, QDQ with per-channel int8
weights and uint8 activations calibrated on --calibration generated scenes of seeds 50,000,000 on,
which no choice uses, the output head in float), then in
one process, interleaved in rounds: the network's time on one generated 320x256 scene with two
measurement frames (torch's prepared network, `Predictor.infer`; onnxruntime's session, its inputs
from `export.onnx_feed`), and the accuracy of each on --scenes generated scenes (seeds 40,000,000
on, the accuracy benchmark's). onnxruntime picks its kernels by cpuid (no switch caps it to AVX2
as ONEDNN_MAX_CPU_ISA caps oneDNN), so this measures the CPU it runs on only. Needs the `onnx` extra.

    python benchmarks/int8_onnx.py [--weights W] [--rounds 8] [--scenes 16] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from accuracy import cpu_name  # the scripts' folder is on sys.path
from mvdepth_cli import Predictor
from mvdepth_cli.export import export_onnx, onnx_feed
from mvdepth_cli.quantize import quantize_int8
from mvdepth_cli.metrics import depth_metrics
from mvdepth_cli.synthetic import SceneGenerator

BENCHMARK_SEED = 40_000_000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--calibration", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    try:
        import onnxruntime as ort
    except ImportError:
        sys.exit("this benchmark needs onnxruntime: pip install -e \".[onnx]\"")
    torch.set_num_threads(args.threads)
    preds = {p: Predictor(weights=args.weights, method="network", precision=p, threads=args.threads)
             for p in ("fp32", "bf16")}
    gen = SceneGenerator(height=256, width=320, n_meas=(2, 2))

    def volume(seed: int):
        s = gen.sample(seed)
        return s, preds["fp32"].cost_volume(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, list(s.world_T_meas))

    options = ort.SessionOptions()
    options.intra_op_num_threads = args.threads
    with tempfile.TemporaryDirectory() as tmp:
        fp32_path, int8_path = Path(tmp) / "net.onnx", Path(tmp) / "int8.onnx"
        export_onnx(fp32_path, args.weights)
        t0 = time.perf_counter()
        quantize_int8(preds["fp32"].weights_path, int8_path, scenes=args.calibration)
        print(f"quantized on {args.calibration} generated scenes in {time.perf_counter() - t0:.0f} s")
        sessions = {name: ort.InferenceSession(str(p), options, providers=["CPUExecutionProvider"])
                    for name, p in (("onnxruntime-fp32", fp32_path), ("onnxruntime-int8", int8_path))}
        # each network: (normalised reference, cost volume) -> inverse depth at the network's size
        runs = {f"torch-{p}": pred.infer for p, pred in preds.items()}
        for name, sess in sessions.items():
            runs[name] = lambda ref_norm, cost, sess=sess: sess.run(None, onnx_feed(ref_norm, cost))[0][0, 0]
        try:
            import openvino
        except ImportError:
            openvino = None
        if openvino is not None:  # the QDQ model runs in int8 there too
            core = openvino.Core()
            config = {"INFERENCE_NUM_THREADS": args.threads, "PERFORMANCE_HINT": "LATENCY",
                      "INFERENCE_PRECISION_HINT": "f32"}
            for name, p in (("openvino-fp32", fp32_path), ("openvino-int8", int8_path)):
                request = core.compile_model(str(p), "CPU", config).create_infer_request()
                runs[name] = lambda ref_norm, cost, r=request: r.infer(onnx_feed(ref_norm, cost))[0][0, 0]
        _, timed = volume(BENCHMARK_SEED + 3)
        for run in runs.values():
            for _ in range(3):
                run(*timed)
        ms: dict[str, list[float]] = {name: [] for name in runs}
        for _ in range(args.rounds):
            for name, run in runs.items():
                times = []
                for _ in range(args.reps):
                    t0 = time.perf_counter()
                    run(*timed)
                    times.append(time.perf_counter() - t0)
                ms[name].append(1000 * float(np.median(times)))
        accuracy: dict[str, list[list[float]]] = {name: [] for name in runs}
        for k in range(args.scenes):
            s, inputs = volume(BENCHMARK_SEED + k)
            for name, run in runs.items():
                inv = cv2.resize(np.asarray(run(*inputs), np.float32), (320, 256), interpolation=cv2.INTER_LINEAR)
                m = depth_metrics(1.0 / np.maximum(inv, 1e-6), s.depth_m)
                accuracy[name].append([m["l1_rel"], m["l1_inv"], m["cp"]])
    ref = np.median(ms["torch-fp32"])
    result = {"machine": f"{cpu_name()}, {args.threads} threads, torch "
                         f"{torch.__version__}, onnxruntime {ort.__version__}"
                         + (f", openvino {openvino.__version__}" if openvino is not None else ""),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rounds": args.rounds, "reps": args.reps,
              "scenes": args.scenes, "rows": {}}
    print(f"{'network':18s} {'ms (median of rounds)':>22s} {'x torch fp32':>13s} {'per round':>10s}   "
          f"L1-rel  L1-inv  C.P. % ({args.scenes} scenes)")
    for name in runs:
        mean = np.nanmean(accuracy[name], 0)
        ratios = [a / b for a, b in zip(ms[name], ms["torch-fp32"])]
        result["rows"][name] = {"ms_rounds": ms[name], "ms": float(np.median(ms[name])),
                                "ratio_to_torch_fp32_rounds": ratios, "l1_rel": mean[0], "l1_inv": mean[1],
                                "cp": mean[2]}
        print(f"{name:18s} {np.median(ms[name]):22.1f} {np.median(ms[name]) / ref:13.2f} "
              f"{min(ratios):.2f}-{max(ratios):.2f}   {mean[0]:.4f}  {mean[1]:.4f}  {mean[2]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
