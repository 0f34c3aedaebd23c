"""`mvdepth sequence`: a thin wrapper over `mvdepth_cli.sequence.run_sequence`."""
from __future__ import annotations

import functools
from pathlib import Path

import click

from ..datasets import FORMATS
from ..predictor import DEFAULT_METHOD, METHODS
from .after_options import after_options, check_after_options, live_sink, write_mesh
from .hybrid_options import far_guard_option
from .pose_options import pose_options

_SHOWN = (("l1_rel", "L1-rel", ".4f"), ("l1_inv", "L1-inv", ".4f"), ("sc_inv", "sc-inv", ".4f"),
          ("cp", "C.P. %", ".2f"), ("rmse", "RMSE m", ".4f"), ("delta1", "delta<1.25", ".4f"))


@click.command("sequence")
@click.argument("folders", nargs=-1, required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder (created if needed); with several FOLDERs (or --recursive) each sequence goes "
                   "into OUT/<name>/, with OUT/summary.json and OUT/sequences.csv over all of them.")
@click.option("--recursive", is_flag=True,
              help="Each FOLDER holds sequence folders (at any depth): run every sequence found below it.")
@click.option("--format", "layout", type=click.Choice(FORMATS), default="auto", show_default=True,
              help="Folder layout; auto recognises each and says which it chose.")
@click.option("--intrinsics", default=None, help="K file (9 numbers or fx fy cx cy) or TUM preset fr1/fr2/fr3; "
                                                 "overrides the folder's own.")
@click.option("--images", "images", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="COLMAP: the folder the model's image names are relative to [default: images/ beside the model].")
@click.option("--scale", type=click.FloatRange(min=0, min_open=True), default=None,
              help="COLMAP, Nerfstudio: metres per unit of the poses (depths then in metres). COLMAP default: scaled "
                   "internally by its 3D points' median depth, depths written in the model's units; Nerfstudio: 1.")
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Checkpoint (default: the weights shipped for the method: --method network has its own).")
@click.option("--method", type=click.Choice(METHODS), default=DEFAULT_METHOD, show_default=True,
              help="network (MVDepthNet alone), hybrid (the network, refined at 320x256 by SGM near its estimate "
                   "over contrast-normalised images), "
                   "planesweep (winner-take-all) or sgm (semi-global matching).")
@click.option("--cost", type=click.Choice(["ad", "contrast"]), default=None,
              help="What the hybrid or sgm matches: ad (absolute differences of the images, the network's cost "
                   "volume) or contrast (of locally contrast-normalised images) [default: the method's own: "
                   "hybrid contrast, sgm ad].")
@click.option("--occlusions", type=click.Choice(["auto", "fill", "off"]), default="auto", show_default=True,
              help="What the hybrid does with pixels no measurement frame sees: auto fills them from the farther "
                   "surface beside them, with a left-right check for frames with one measurement frame (twice the "
                   "time there); fill: the fill without that check; off: neither.")
@far_guard_option
@click.option("--min-angle", type=click.FloatRange(0, 180), default=15.0, show_default=True,
              help="View-angle change (degrees) that makes a new measurement frame.")
@click.option("--min-baseline", type=click.FloatRange(min=0), default=0.3, show_default=True,
              help="Baseline (m) that makes a new measurement frame.")
@click.option("--measurements", type=click.IntRange(min=1), default=2, show_default=True,
              help="Most recent measurement frames each frame's cost volume uses.")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True, help="Process every N-th frame.")
@click.option("--device", default="cpu", show_default=True, help="auto, cpu or cuda.")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16", "fp16", "int8"]), default="auto",
              show_default=True,
              help="Network precision; auto = bf16 where the CPU (AMX, AVX512-BF16) or GPU computes it natively, "
                   "else fp32; int8 = the network quantized and run by onnxruntime on a CPU (the onnx extra; "
                   "quantized once, cached): faster where the CPU has no native bf16.")
@click.option("--no-resume", is_flag=True, help="Recompute frames whose outputs already exist.")
@click.option("--point-cloud", is_flag=True,
              help="Also write S.points.ply (camera frame) and sequence.points.ply (world frame), subsampled.")
@click.option("--depth-scale", type=click.FloatRange(min=0, min_open=True), default=5000.0, show_default=True,
              help="Depth PNG units per metre (5000 = TUM, 1000 = millimetres).")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Depths whose confidence (S.confidence.png, 0-1) is below this are 0 (invalid) in the depth PNGs "
                   "and left out of the point clouds; the EXRs keep them.")
@pose_options
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Frames predicted at once [default: 2 on a CPU with 2+ cores, each with half of the threads; "
                   "1 on a GPU]. The files do not depend on it.")
@click.option("--quiet", is_flag=True, help="No progress bar or notes.")
@after_options
def command(folders: tuple[Path, ...], out_dir: Path, recursive: bool, layout: str, intrinsics: str | None,
            weights: Path | None, method: str, cost: str | None, occlusions: str, far_guard: str,
            min_angle: float, min_baseline: float,
            measurements: int, every: int,
            device: str, precision: str, no_resume: bool, point_cloud: bool, depth_scale: float, workers: int | None,
            quiet: bool, pose_convention: str, pose_direction: str, images: Path | None, scale: float | None,
            min_confidence: float, mesh: Path | None, voxel: float, rerun: str | None) -> None:
    """Depth maps for every frame of a posed sequence FOLDER (TUM RGB-D, 7-Scenes, DeepVideoMVS/ScanNet
    export, Nerfstudio transforms.json, COLMAP model, or images with a pose file), choosing measurement
    frames as the paper's system does.

    Writes S.invdepth.exr, S.depth.png, S.preview.png, S.confidence.png per frame, and frames.csv,
    summary.json, timing.json, cameras.json, trajectory.txt in --out. A rerun resumes: frames already
    complete are not recomputed.

    Several FOLDERs, or --recursive: every sequence into OUT/<name>/ (a name shared by several folders:
    the later ones get -2, -3, ...), then OUT/summary.json and OUT/sequences.csv; under torchrun or a
    Slurm array each process takes its share of the sequences.

    Example: mvdepth sequence rgbd_dataset_freiburg1_desk --out desk_depth
    """
    from ..sequence import SUMMARY_JSON, run_sequence

    say = (lambda _msg: None) if quiet else (lambda msg: click.echo(msg, err=True))
    check_after_options(0 if recursive else len(folders), mesh, rerun)
    reader = dict(format=layout, intrinsics=intrinsics, images=images, scale=scale)  # --mesh's colours
    if recursive or len(folders) > 1:
        from .many import run_many

        run = functools.partial(run_many, folders, recursive, say)
    else:
        from ..sequences import launch_info

        launch = launch_info()
        if launch.rank > 0:  # torchrun / srun with one folder: rank 0 runs it, the others would only wait
            click.echo(f"rank {launch.rank} of {launch.world_size} ({launch.source}): one sequence, run by rank 0; "
                       "nothing to do here")
            return
        run = functools.partial(run_sequence, folders[0], log=say, wrap_sink=live_sink(rerun))
    result = run(out_dir, format=layout, intrinsics=intrinsics, weights=weights, method=method, cost=cost,
                 occlusions=occlusions, far_guard=far_guard,
                 min_angle=min_angle, min_baseline=min_baseline, measurements=measurements, every=every,
                 device=device, precision=precision, resume=not no_resume, point_cloud=point_cloud,
                 depth_scale=depth_scale, progress=not quiet,
                 workers=workers, pose_convention=pose_convention, pose_direction=pose_direction,
                 images=images, scale=scale, min_confidence=min_confidence)
    if result is None:  # several sequences: run_many has reported them
        return
    counts, timing = result.summary["counts"], result.timing
    resumed = f" ({result.n_resumed} already done)" if result.n_resumed else ""
    no_pose = f" ({counts['without_pose']} without a pose)" if counts["without_pose"] else ""
    click.echo(f"{result.layout} sequence: {counts['processed']} of {counts['frames']} frames processed{resumed}, "
               f"{len(result.skipped)} skipped{no_pose}, {counts['measurement_frames']} measurement frames, "
               f"{timing['frames_per_second'] or 0:.2f} frames/s")
    if result.skipped:
        names = ", ".join(f for f, _ in result.skipped[:5]) + (", ..." if len(result.skipped) > 5 else "")
        click.echo(f"skipped: {names} (reasons in frames.csv and {SUMMARY_JSON})")
    if result.metrics:
        m = result.metrics
        shown = "  ".join(f"{label} {m[key]:{spec}}" for key, label, spec in _SHOWN if m.get(key) == m.get(key))
        click.echo(f"metrics over {m['n_frames']} frames with ground truth: {shown}")
    scale = result.summary.get("scale") or {}
    if scale.get("depth_unit") == "model units":
        click.echo(f"depths are in the COLMAP model's own units (scaled by {scale['metres_per_unit']:.4g} internally to "
                   "the network's depths; --scale S, metres per unit, writes metres)")
    if mesh is not None and result.complete:
        click.echo(write_mesh(result.out_dir, mesh, voxel, min_confidence, folders[0], reader))
    click.echo(f"wrote {result.out_dir}")
