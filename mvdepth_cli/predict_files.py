"""`predict` on files: read images, poses and intrinsics, run a `Predictor`, write the outputs.
The function a user imports is `predict_files`; the CLI command is a thin wrapper over it."""
from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cameras_io import CameraRecord, add_folder_camera, image_reference
from .confidence import check_min_confidence
from .depth_io import read_rgb
from .errors import DepthPngRangeWarning, MvdepthError, MvdepthWarning, NoBaselineWarning, file_error
from .outputs import FrameOutputs, ensure_out_dir, output_paths, png_range_note, write_frame_outputs
from .parsers import pose_file_has_quaternions, read_intrinsics, read_poses
from .methods import cost_options, far_guard_options, occlusion_options
from .predictor import DEFAULT_METHOD, Predictor
from .geometry import POSE_CONVENTIONS, POSE_DIRECTIONS, to_opencv_c2w
from .sanity import (check_baseline, check_depth_range, check_overlap, check_parallax, check_pose_reading,
                     check_pose_units)

MIN_IMAGE_PX = 8  # smaller images hold too few pixels for a cost volume to tell depths apart


@dataclass
class PredictResult:
    inv_depth: np.ndarray  # (H, W) float32, 1/m
    outputs: FrameOutputs
    timings: dict[str, float]
    confidence: np.ndarray | None = None  # (H, W) float32 in [0, 1]


def load_inputs(ref: Path, meas: Sequence[Path], poses: Path, intrinsics: Sequence[str],
                pose_convention: str = "opencv", pose_direction: str = "c2w"):
    """Read and check everything before any output is written -> (paths, images, Ks, poses as
    camera-to-world in OpenCV axes, poses as read)."""
    paths = [Path(ref), *[Path(m) for m in meas]]
    images = [read_rgb(p) for p in paths]
    for p, img in zip(paths, images):
        if min(img.shape[:2]) < MIN_IMAGE_PX:
            raise file_error(p, f"is {img.shape[1]}x{img.shape[0]} pixels: too small to match between views "
                                f"(at least {MIN_IMAGE_PX}x{MIN_IMAGE_PX})")
    if len(intrinsics) not in (1, len(paths)):
        raise MvdepthError(f"--intrinsics given {len(intrinsics)} times for {len(paths)} images: "
                           "give it once for all images or once per image")
    if len(intrinsics) == 1:
        for p, img in zip(paths[1:], images[1:]):
            if img.shape != images[0].shape:
                raise file_error(p, f"is {img.shape[1]}x{img.shape[0]} but the reference {paths[0]} is "
                                    f"{images[0].shape[1]}x{images[0].shape[0]}; images of one camera must share a size "
                                    "(or give --intrinsics once per image)")
        specs = list(intrinsics) * len(paths)
    else:
        specs = list(intrinsics)
    read: dict[tuple[str, tuple[int, ...]], np.ndarray] = {}  # each file read (and warned about) once
    for spec, img in zip(specs, images):
        if (spec, img.shape) not in read:
            read[spec, img.shape] = read_intrinsics(spec, image_size=(img.shape[1], img.shape[0]))
    Ks = [read[spec, img.shape] for spec, img in zip(specs, images)]
    raw_poses = read_poses(poses, paths)
    world_T_cams = [to_opencv_c2w(T, pose_convention, pose_direction) for T in raw_poses]  # before anything else
    for message in (check_pose_units(world_T_cams, poses), check_baseline(world_T_cams, poses)):
        if message:
            warnings.warn(message, MvdepthWarning, stacklevel=2)
    return paths, images, Ks, world_T_cams, raw_poses


def predict_files(ref: Path, meas: Sequence[Path], poses: Path, intrinsics: Sequence[str], out_dir: Path = Path("."),
                  weights: Path | None = None, device: str = "cpu", precision: str = "fp32", method: str = DEFAULT_METHOD,
                  depth_scale: float = 5000.0, predictor: Predictor | None = None, pose_convention: str = "opencv",
                  pose_direction: str = "c2w", min_confidence: float = 0.0, cost: str | None = None,
                  occlusions: str = "auto", far_guard: str = "auto") -> PredictResult:
    """Depth of image `ref` from the `meas` images; writes S.invdepth.exr, S.depth.png, S.preview.png,
    S.confidence.png in out_dir, and adds the reference's camera to out_dir's cameras.json and
    trajectory.txt (`cameras_io`). pose_convention / pose_direction: how the pose file holds its poses
    (`geometry.to_opencv_c2w`). min_confidence: depths of lower confidence are 0 (invalid) in the depth
    PNG (the EXR keeps them). occlusions: what the hybrid does with pixels no measurement image sees
    (`methods.occlusion_options`); far_guard: whether it keeps the network's value where it refines
    far behind it (`methods.far_guard_options`)."""
    if not meas:
        raise MvdepthError("give at least one measurement image after the reference image")
    if pose_convention not in POSE_CONVENTIONS or pose_direction not in POSE_DIRECTIONS:
        raise MvdepthError(f"pose convention must be one of {', '.join(POSE_CONVENTIONS)} and direction one of "
                           f"{', '.join(POSE_DIRECTIONS)}")
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise MvdepthError(f"--depth-scale {depth_scale} must be a positive finite number of PNG units per metre")
    check_min_confidence(min_confidence)
    paths, images, Ks, world_T_cams, raw_poses = load_inputs(ref, meas, poses, intrinsics, pose_convention,
                                                             pose_direction)
    predictor = predictor or Predictor(weights=weights, device=device, precision=precision, method=method,
                                       **cost_options(method, cost), **occlusion_options(method, occlusions),
                                       **far_guard_options(method, far_guard))
    s = predictor.settings
    sizes = [(img.shape[1], img.shape[0]) for img in images]
    fx_net = float(Ks[0][0, 0]) * predictor.net_width / sizes[0][0]
    for message in (check_parallax(world_T_cams[0], world_T_cams[1:], fx_net, s.min_depth, s.max_depth, poses),
                    check_overlap(world_T_cams[0], world_T_cams[1:], Ks, sizes, [p.name for p in paths], poses),
                    check_pose_reading([(images[0], img, Ks[0], K) for img, K in zip(images[1:], Ks[1:])],
                                       [(raw_poses[0], T) for T in raw_poses[1:]], pose_convention, pose_direction,
                                       poses, quaternions=pose_file_has_quaternions(poses))):
        if message:
            warnings.warn(message, MvdepthWarning, stacklevel=2)
    with warnings.catch_warnings():
        # the Predictor's own no-baseline warning repeats the pose-file check above
        warnings.simplefilter("ignore", NoBaselineWarning)
        inv, conf, timings = predictor.predict_with_confidence(images[0], images[1:],
                                                               Ks if len(set(map(id, Ks))) > 1 else Ks[0],
                                                               world_T_cams[0], world_T_cams[1:])
    if message := check_depth_range(inv, s.min_depth, s.max_depth, paths[0]):
        warnings.warn(message, MvdepthWarning, stacklevel=2)
    out_dir = ensure_out_dir(out_dir)
    stem = paths[0].stem
    outputs = write_frame_outputs(out_dir, stem, inv, depth_scale, conf, min_confidence)
    add_folder_camera(out_dir, CameraRecord(stem, inv.shape[1], inv.shape[0], Ks[0], world_T_cams[0],
                                            image=image_reference(paths[0], out_dir)),
                      lambda s: output_paths(out_dir, s)[0].is_file())  # its EXR: written last
    if outputs.n_clipped:
        warnings.warn(f"{outputs.depth_png}: {outputs.n_clipped} pixels have depths {png_range_note(depth_scale)} "
                      "and were written as 0 (invalid); the EXR keeps them", DepthPngRangeWarning, stacklevel=2)
    predictor.last_timings = timings
    return PredictResult(inv, outputs, timings, conf)
