"""The pieces of `speed.py` (and of `kernel_ab.py`, `default_vs_before.py`): a synthetic posed scene
at 320x256 (a textured plane seen by three cameras), the previous default's network, the CPU's name,
timing helpers (one after another, or taking turns), and one function per thing timed (GEMM, cost
volume, a model through `Predictor.predict`, frame-parallel prediction, peak RSS of `mvdepth predict`)."""
from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from mvdepth_cli.checkpoint import ModelSettings, save_model
from mvdepth_cli.classical import hybrid_statistics
from mvdepth_cli.cost_volume import cost_volume_fast, cost_volume_torch, normalize_image
from mvdepth_cli.flops import count_flops
from mvdepth_cli.geometry import inverse_depth_planes, make_K, plane_homographies, pose_from_tq, relative_pose
from mvdepth_cli.model import MVDepthNet
from mvdepth_cli.methods import HybridTier
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.sequence_stream import FrameWorkers

W, H, N_PLANES = 320, 256, 64
K = make_K(0.8 * W, 0.8 * W, W / 2 - 0.5, H / 2 - 0.5)
PLANE_Z_M = 2.0  # the synthetic scenes show a textured plane z = 2 m in the world frame
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
RSS_WRAPPER = "import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], capture_output=True, text=True); " \
              "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode, repr(r.stderr[-300:]))"


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def median_ms(fn: Callable[[], object], reps: int, warmup: int, device: str = "cpu") -> float:
    """Median wall time (ms) of `fn` over `reps` calls after `warmup` calls."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def gemm_gflops(precision: str, n: int, device: str, reps: int = 3) -> float:
    """Best GFLOP/s of an n x n x n matmul (2 n^3 FLOPs) in `precision`."""
    a = torch.randn(n, n, device=device).to(DTYPES[precision])
    b = torch.randn(n, n, device=device).to(DTYPES[precision])
    a @ b
    sync(device)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        a @ b
        sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best / 1e9


def textured(height: int, width: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.random((height, width, 3)).astype(np.float32)
    img = 0.6 * img + 0.4 * cv2.resize(rng.random((height // 8, width // 8, 3)).astype(np.float32), (width, height))
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    return np.clip((img - img.min()) / (img.max() - img.min()) * 255, 0, 255).astype(np.uint8)


def view(canvas: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray:
    """RGB image of the plane as seen by a camera; canvas = camera-at-origin's view padded by W, H."""
    H_0c = plane_homographies(K, K, relative_pose(np.eye(4), world_T_cam), [1.0 / PLANE_Z_M])[0]
    offset = np.array([[1.0, 0.0, -W], [0.0, 1.0, -H], [0.0, 0.0, 1.0]])
    return cv2.warpPerspective(canvas, H_0c @ offset, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def camera(k: int) -> np.ndarray:
    """Camera k of a path along x (0.15 m steps) with a slow yaw."""
    half = np.radians(1.0 * k) / 2
    return pose_from_tq([0.15 * k, 0.02 * np.sin(k), 0.0], [0.0, np.sin(half), 0.0, np.cos(half)])


def benchmark_scene() -> tuple[np.ndarray, dict]:
    """The scene every speed figure is timed on: (the canvas, {"ref": camera 2's RGB image, "meas":
    cameras 0 and 4's, "ref_T", "meas_T": their camera-to-world poses})."""
    canvas = textured(3 * H, 3 * W, seed=3)
    ref_T, meas_T = camera(2), [camera(0), camera(4)]
    return canvas, {"ref": view(canvas, ref_T), "meas": [view(canvas, T) for T in meas_T], "ref_T": ref_T,
                    "meas_T": meas_T}


def save_before_model(path: Path) -> Path:
    """The default network before the factored entry layer (width 0.25, unfactored, random weights:
    speed does not depend on them), where the speed targets started, saved at `path`."""
    return save_model(path, MVDepthNet(N_PLANES, 0.25), ModelSettings(width=0.25, net_width_px=160, net_height_px=128))


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), or the platform's word for it."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def take_turns(frames: dict[str, Callable[[], dict[str, float]]], rounds: int,
               per_turn: int = 4) -> dict[str, list[dict[str, float]]]:
    """Each callable (one frame; returns its timings, ms) per_turn times in turn, `rounds` turns each,
    after one untimed call per turn (the switch): on a host whose speed moves within minutes, rows
    timed one after the other are not comparable; these are. -> name: every timed frame's timings,
    with its wall time ("wall_ms")."""
    rows: dict[str, list[dict[str, float]]] = {name: [] for name in frames}
    for _ in range(rounds):
        for name, frame in frames.items():
            frame()
            for _ in range(per_turn):
                t0 = time.perf_counter()
                timings = frame()
                rows[name].append(dict(timings, wall_ms=(time.perf_counter() - t0) * 1e3))
    return rows


def write_sequence(folder: Path, canvas: np.ndarray, n_frames: int) -> Path:
    """A DeepVideoMVS-layout folder (images/, depth/ in mm, poses.txt, K.txt) of the camera path,
    cameras 0-39 and back again, as often as `n_frames` takes."""
    (folder / "images").mkdir(parents=True)
    (folder / "depth").mkdir()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_hw3 = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    poses = [camera(k % 80 if k % 80 < 40 else 79 - k % 80) for k in range(n_frames)]  # there and back
    for k, T in enumerate(poses):
        cv2.imwrite(str(folder / "images" / f"{k:05d}.png"), view(canvas, T)[:, :, ::-1])
        depth_m = (PLANE_Z_M - T[2, 3]) / (rays_hw3 @ T[:3, :3].T)[..., 2]
        cv2.imwrite(str(folder / "depth" / f"{k:05d}.png"), np.round(depth_m * 1000).astype(np.uint16))
    (folder / "poses.txt").write_text("".join(" ".join(f"{x:.12g}" for x in T.flatten()) + "\n" for T in poses))
    (folder / "K.txt").write_text("\n".join(" ".join(f"{x:.9g}" for x in row) for row in K) + "\n")
    return folder


def cost_volume_ms(scene: dict, device: str, reps: int, warmup: int) -> float:
    """The bare cost volume (64 planes, 2 frames): `cost_volume_fast` on CPU (the compiled kernel
    where it was built, else OpenCV warps), torch path on CUDA."""
    ref_n = normalize_image(scene["ref"])
    meas_n = [normalize_image(m) for m in scene["meas"]]
    inv_depths = inverse_depth_planes(N_PLANES)
    homs = [plane_homographies(K, K, relative_pose(scene["ref_T"], T), inv_depths) for T in scene["meas_T"]]
    if not device.startswith("cuda"):
        out = np.empty((N_PLANES, H, W), np.float32)
        return median_ms(lambda: cost_volume_fast(ref_n, meas_n, homs, out_dhw=out), reps, warmup)
    to_t = lambda a: torch.from_numpy(a).to(device).permute(2, 0, 1)  # noqa: E731
    ref_t, meas_t = to_t(ref_n)[None], torch.stack([to_t(m) for m in meas_n])[None]
    homs_t = torch.from_numpy(np.stack(homs)).to(device)[None]
    return median_ms(lambda: cost_volume_torch(ref_t, meas_t, homs_t), reps, warmup, device)


def tier_label(tier: HybridTier) -> str:
    """A tier's refinement in a word: w<window>/P2=<p2>/band=<band>/<cost>[/coarse=<c>][/sub=<s>px][/fill=<t>r<k>]."""
    return f"w{tier.window}/P2={tier.p2:g}/band={'-' if tier.band is None else f'{tier.band:g}'}/{tier.cost}" + \
        (f"/coarse={tier.coarse}" if tier.coarse else "") + (f"/sub={tier.sub_px:g}px" if tier.sub_px else "") + \
        ("" if tier.fill_tol is None else f"/fill={tier.fill_tol:g}r{tier.fill_rank}")


def bench_model(name: str, weights: Path | None, precision: str, scene: dict, args: argparse.Namespace,
                gemm: dict, compile: bool = False, method: str = "network",
                tier: HybridTier | None = None) -> tuple[dict, Predictor]:
    """Median cost-volume / network / refine / end-to-end times of `Predictor.predict`, FLOPs and FLOP
    bound (of the network only). tier: the hybrid with that tier's window, penalties, band, cost,
    coarse window, sub-plane step and fill for every image instead of the tier its rule picks for this scene."""
    forced = {} if tier is None else dict(hybrid_window=tier.window, hybrid_p2=tier.p2, hybrid_band=tier.band,
                                          sgm_p1=tier.p1, hybrid_cost=tier.cost, hybrid_coarse=tier.coarse,
                                          hybrid_sub_px=tier.sub_px or 0,
                                          hybrid_fill=False if tier.fill_tol is None else tier.fill_tol)
    p = Predictor(weights, device=args.device, precision=precision, compile=compile, method=method, **forced)
    call = lambda: p.predict(scene["ref"], scene["meas"], K, scene["ref_T"], scene["meas_T"])  # noqa: E731
    t_first = time.perf_counter()
    call()
    first_s = time.perf_counter() - t_first
    for _ in range(args.warmup):
        call()
    rows = []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        call()
        rows.append(dict(p.last_timings, wall_ms=(time.perf_counter() - t0) * 1e3))
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    s = p.settings
    with torch.device("meta"):
        net = MVDepthNet(s.n_planes, s.width, s.cost_rank)
        h, w = p.net_height, p.net_width  # the network runs at its checkpoint's size (the input is resized)
        flops = count_flops(net, torch.empty(1, 3, h, w), torch.empty(1, s.n_planes, h, w)).flops
    # int8 against the fp32 GEMM rate (no int8 GEMM is timed): "x bound" < 1 is then possible
    bound_ms = flops / (gemm[p.precision if p.precision in gemm else "fp32"]["best"] * 1e9) * 1e3
    if method == "hybrid":
        ref_norm, cost = p.cost_volume(scene["ref"], scene["meas"], K, scene["ref_T"], scene["meas_T"])
        chosen = p.depth_method.tier(hybrid_statistics(np.ascontiguousarray(cost))[1])
        method = f"hybrid{'' if tier is None else '[' + tier_label(chosen) + ']'}"
    row = {"model": name, "method": method, "cost_rank": s.cost_rank, "precision_asked": precision,
           "precision_reason": p.precision_reason, "width": s.width, "net_size": f"{w}x{h}", "precision": p.precision, "compiled": compile,
           "fused_layers": p.n_fused,
           "flops": flops, "cost_volume_ms": med["cost_volume_ms"], "network_ms": med["network_ms"],
           "refine_ms": med["refine_ms"],
           "predict_ms": med["wall_ms"], "fps": 1e3 / med["wall_ms"], "flop_bound_ms": bound_ms,
           "x_flop_bound": med["network_ms"] / bound_ms, "first_call_s": first_s}
    return row, p


def parallel_predict_fps(p: Predictor, scene: dict, workers: int, threads: int | None, n_frames: int) -> float:
    """Frames/s of `Predictor.predict_timed` on `workers` threads at once (as `run_sequence` runs it),
    in memory: no reading, selection, scoring or writing."""
    pool = FrameWorkers(workers, threads)
    try:
        call = lambda: p.predict_timed(scene["ref"], scene["meas"], K, scene["ref_T"], scene["meas_T"], threads)  # noqa: E731
        for f in [pool.submit(call) for _ in range(2 * workers)]:  # warm-up at this thread count
            f.result()
        t0 = time.perf_counter()
        for f in [pool.submit(call) for _ in range(n_frames)]:
            f.result()
        return n_frames / (time.perf_counter() - t0)
    finally:
        pool.close()


def peak_rss_mb(paths: dict, weights: Path, precision: str, device: str) -> float | None:
    """Peak resident memory (MiB) of a `mvdepth predict` subprocess on the 320x256 pair."""
    cmd = [sys.executable, "-m", "mvdepth_cli", "predict", *map(str, paths["images"]), "--poses", str(paths["poses"]),
           "--intrinsics", str(paths["K"]), "--weights", str(weights), "--out", str(paths["out"]),
           "--precision", precision, "--device", device]
    wrapped = subprocess.run([sys.executable, "-c", RSS_WRAPPER, *cmd], capture_output=True, text=True, check=True)
    out = wrapped.stdout.split(" ", 2)
    if out[1] != "0":
        print(f"  mvdepth predict failed: {out[2]}", file=sys.stderr)
        return None
    return int(out[0]) / 1024.0  # ru_maxrss is in KiB on Linux
