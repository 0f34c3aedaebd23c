"""Fused meshes of the HoloLens example against the mesh fused from its ground-truth depth.

    python benchmarks/fusion.py --json benchmarks/results/fusion.json

Runs `mvdepth sequence` on examples/hololens-000-20 with each method (default: hybrid and sgm; into
--work, resumed when already there), writes the ground-truth depth of the same frames as an output
folder of its own (S.invdepth.exr from the millimetre PNGs, the same cameras.json), and fuses each
folder with `mvdepth fuse` (the same settings for all; a subprocess each: its wall time and peak RSS are the fusion's alone).
Each mesh is compared with the ground truth's by points sampled uniformly on their surfaces
(area-weighted, fixed seed): accuracy = distance of the method's points to the ground truth's
(median), completeness = the other way; precision / recall = the share within --threshold (5 cm)
of the other mesh; F-score their harmonic mean.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mvdepth_cli.cameras_io import read_cameras, write_folder_cameras  # noqa: E402
from mvdepth_cli.datasets import open_sequence  # noqa: E402
from mvdepth_cli.depth_io import write_exr  # noqa: E402
from mvdepth_cli.depth_io.mesh import read_mesh_ply  # noqa: E402


def run(cmd: list[str]) -> tuple[float, float]:
    """Run a command -> (wall s, peak RSS MiB of that process)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    output = proc.stdout.read()
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"failed: {' '.join(cmd)}\n{output}")
    print(output.strip().splitlines()[-1] if output.strip() else "", file=sys.stderr)
    return wall, usage.ru_maxrss / 1024


def ground_truth_folder(example: Path, like: Path, out: Path) -> None:
    """The example's ground-truth depth of the frames in `like`'s cameras.json, as an output folder."""
    seq = open_sequence(example)
    index = {f.name: i for i, f in enumerate(seq.frames)}
    out.mkdir(parents=True, exist_ok=True)
    cameras = read_cameras(like)
    for cam in cameras:
        depth = seq.load_depth(index[cam.stem])
        inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-6), 0.0).astype(np.float32)
        write_exr(out / f"{cam.stem}.invdepth.exr", inv)
    write_folder_cameras(out, cameras)


def surface_samples(path: Path, n: int, seed: int = 0) -> np.ndarray:
    """`n` points uniformly on a mesh's triangles (area-weighted) -> (n, 3)."""
    v, f, _ = read_mesh_ply(path)
    tri = v[f].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    g = np.random.default_rng(seed)
    pick = g.choice(len(tri), n, p=area / area.sum())
    a, b = g.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[pick]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


def compare(pred: Path, gt: Path, threshold: float, n: int) -> dict[str, float]:
    """Accuracy / completeness (median m), precision / recall / F-score within `threshold` (m)."""
    from scipy.spatial import cKDTree

    p, g = surface_samples(pred, n), surface_samples(gt, n, seed=1)
    to_gt, _ = cKDTree(g).query(p)
    to_pred, _ = cKDTree(p).query(g)
    precision, recall = float(np.mean(to_gt < threshold)), float(np.mean(to_pred < threshold))
    return {"accuracy_median_m": float(np.median(to_gt)), "completeness_median_m": float(np.median(to_pred)),
            "precision": precision, "recall": recall,
            "fscore": 2 * precision * recall / (precision + recall) if precision + recall else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--example", type=Path, default=ROOT / "examples" / "hololens-000-20")
    parser.add_argument("--work", type=Path, default=Path("/tmp/mvdepth-fusion"))
    parser.add_argument("--methods", default="hybrid,sgm")
    parser.add_argument("--voxel", type=float, default=0.02)
    parser.add_argument("--max-depth", type=float, default=4.0)
    parser.add_argument("--min-views", type=int, default=2)
    parser.add_argument("--threshold", type=float, default=0.05)
    parser.add_argument("--samples", type=int, default=200_000)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    mvdepth = [sys.executable, "-m", "mvdepth_cli"]
    fuse = ["fuse", "--voxel", str(args.voxel), "--max-depth", str(args.max_depth), "--images",
            str(args.example / "images"), "--device", args.device, "--min-views", str(args.min_views)]
    results: dict = {"voxel_m": args.voxel, "max_depth_m": args.max_depth, "min_views": args.min_views,
                     "threshold_m": args.threshold,
                     "device": args.device, "methods": {}}
    methods = args.methods.split(",")
    for method in methods:
        out = args.work / method
        run([*mvdepth, "sequence", str(args.example), "--out", str(out), "--method", method, "--quiet"])
    gt = args.work / "ground-truth"
    ground_truth_folder(args.example, args.work / methods[0], gt)
    for name in ["ground-truth", *methods]:
        mesh = args.work / f"{name}.ply"
        wall, rss = run([*mvdepth, *fuse[:1], str(args.work / name), *fuse[1:], "--mesh", str(mesh)])
        _v, f, _c = read_mesh_ply(mesh)
        entry = {"fuse_s": wall, "fuse_peak_rss_mib": rss, "triangles": int(len(f)), "mesh": str(mesh)}
        if name != "ground-truth":
            entry.update(compare(mesh, args.work / "ground-truth.ply", args.threshold, args.samples))
        results["methods"][name] = entry
        print(name, json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in entry.items()}))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
