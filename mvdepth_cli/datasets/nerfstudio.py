"""Nerfstudio / instant-ngp `transforms.json` (or a NeRF-synthetic `transforms_train.json`).

Per frame: `file_path` (relative to the JSON's folder; a path without an extension gets `.png`, as
NeRF-synthetic's), `transform_matrix` (4x4 camera-to-world in OpenGL camera axes: x right, y up, z
backward; turned into OpenCV's here), optional `depth_file_path` (16-bit PNG, `depth_unit_scale_factor`
metres per unit, 0.001 by default as in Nerfstudio). Intrinsics per frame or shared at the top level:
`fl_x`, `fl_y` (else from instant-ngp's `camera_angle_x` / `camera_angle_y`), `cx`, `cy` (default the
image centre), `w`, `h` (default the image's size), and `k1 k2 [k3] p1 p2` (`camera_model` OPENCV, the
default) or `k1..k4` (`OPENCV_FISHEYE`): distorted images are undistorted to the pinhole camera.
Principal points move from Nerfstudio's pixel convention to ours (-0.5 px). Poses are taken as metres
unless `scale` (metres per unit) is given. Frames are in natural order of file name.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import MvdepthError, file_error
from ..geometry import make_K, to_opencv_c2w
from ..parsers import pose_from_matrix, read_text
from ..undistort import COLMAP_PIXEL_OFFSET, Undistortion, opencv_undistortion
from .base import Frame, Sequence, finish, image_size, natural_key

NAME = "nerfstudio"
OPTIONS = ("scale",)
FILES = ("transforms.json", "transforms_train.json")
MODELS = ("OPENCV", "OPENCV_FISHEYE", "PINHOLE", "SIMPLE_PINHOLE")
DEPTH_UNIT_M = 1e-3  # Nerfstudio's default depth_unit_scale_factor


def transforms_file(folder: Path) -> Path | None:
    return next((folder / name for name in FILES if (folder / name).is_file()), None)


def detect(folder: Path) -> bool:
    return transforms_file(folder) is not None


def _load(path: Path) -> dict:
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise file_error(path, f"is not valid JSON ({e.msg}, column {e.colno})", e.lineno) from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise file_error(path, "has no 'frames' list (a transforms.json holds {\"frames\": [{\"file_path\": ..., "
                               "\"transform_matrix\": ...}, ...]})")
    return data


def _number(frame: dict, top: dict, key: str, where: str) -> float | None:
    """The frame's own value of `key`, else the file's shared one, else None."""
    value = frame.get(key, top.get(key))
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MvdepthError(f"{where}: {key} is {value!r}, not a finite number")
    return float(value)


def _camera(frame: dict, top: dict, image: Path, where: str) -> tuple[np.ndarray, tuple[int, int], str, tuple]:
    """(K in our pixel convention, (W, H), camera model, distortion coefficients) of one frame."""
    get = lambda key: _number(frame, top, key, where)  # noqa: E731
    w, h = get("w"), get("h")
    if w is None or h is None:
        w, h = image_size(image)
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and (angle := get("camera_angle_x")) is not None:
        fx = 0.5 * w / math.tan(0.5 * angle)
    if fy is None and (angle := get("camera_angle_y")) is not None:
        fy = 0.5 * h / math.tan(0.5 * angle)
    if fx is None and fy is None:
        raise MvdepthError(f"{where}: no focal length (fl_x / fl_y, or instant-ngp's camera_angle_x)")
    fx, fy = fx if fx is not None else fy, fy if fy is not None else fx
    cx, cy = get("cx"), get("cy")
    K = make_K(fx, fy, (w / 2 if cx is None else cx) - COLMAP_PIXEL_OFFSET,
               (h / 2 if cy is None else cy) - COLMAP_PIXEL_OFFSET)
    model = frame.get("camera_model", top.get("camera_model", "OPENCV"))
    if model not in MODELS:
        raise MvdepthError(f"{where}: camera_model {model!r} is not one mvdepth reads ({', '.join(MODELS)})")
    keys = ("k1", "k2", "k3", "k4") if model == "OPENCV_FISHEYE" else ("k1", "k2", "p1", "p2", "k3")
    dist = tuple(get(k) or 0.0 for k in keys) if model.startswith("OPENCV") else ()
    return K, (int(round(w)), int(round(h))), model, dist


def _image_path(root: Path, file_path: str) -> Path:
    path = root / file_path
    return path.with_name(path.name + ".png") if not path.suffix and not path.is_file() else path


def _entries(top: dict, path: Path) -> list[tuple[str, int, dict]]:
    """(file_path, index in the file, frame) of every frame, in natural order of file_path."""
    entries = []
    for k, frame in enumerate(top["frames"]):
        where = f"{path}: frame {k}"
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise MvdepthError(f"{where} has no 'file_path'")
        if "transform_matrix" not in frame:
            raise MvdepthError(f"{where} ({frame['file_path']}) has no 'transform_matrix'")
        entries.append((frame["file_path"], k, frame))
    return sorted(entries, key=lambda e: natural_key(e[0]))


def _pose(frame: dict, where: str, scale: float | None) -> np.ndarray:
    """The frame's transform_matrix (OpenGL camera-to-world) as OpenCV camera-to-world, in metres."""
    try:
        values = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise MvdepthError(f"{where}: transform_matrix is not a 4x4 matrix of numbers") from None
    world_T_cam = to_opencv_c2w(pose_from_matrix(values.reshape(-1), where), "opengl", "c2w")
    if scale is not None:
        world_T_cam[:3, 3] *= scale
    return world_T_cam


def _depth_path(frame: dict, root: Path, where: str) -> Path | None:
    depth = frame.get("depth_file_path")
    if not isinstance(depth, str):
        return None
    path = root / depth
    if path.suffix.lower() != ".png":
        raise MvdepthError(f"{where}: depth_file_path {depth} is not a 16-bit PNG, the depth format read")
    return path if path.is_file() else None


def _notes(path: Path, models: set[str], n_undistorted: int, scale: float | None, frames: list[Frame],
           skipped: list[str], n_entries: int) -> list[str]:
    notes = [f"poses: {path.name} (camera-to-world, OpenGL axes)",
             f"intrinsics: {path.name} ({', '.join(sorted(models)) or 'pinhole'})"]
    if n_undistorted:
        notes.append(f"{n_undistorted} distorted camera(s) ({', '.join(sorted(models))}) undistorted to pinhole "
                     "(same size, focal length and principal point)")
    notes.append(f"poses scaled by --scale {scale:g} m per unit" if scale is not None else
                 "poses taken as metres (--scale: metres per unit of the poses)")
    if skipped:
        notes.append(f"{len(skipped)} of {n_entries} frames have no image file and are skipped")
    missing = sum(f.depth_path is None for f in frames)
    if missing < len(frames) and missing:
        notes.append(f"{missing} of {len(frames)} frames have no depth file")
    return notes


def read(folder: Path, intrinsics: str | Path | None = None, scale: float | None = None) -> Sequence:
    """Read a folder with a transforms.json (see the module docstring)."""
    if intrinsics is not None:
        raise MvdepthError(f"{folder}: a transforms.json holds its own intrinsics; --intrinsics is not used with it")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise MvdepthError(f"--scale {scale} must be a positive number of metres per unit of the poses")
    path = transforms_file(folder)
    if path is None:
        raise MvdepthError(f"{folder}: no {' or '.join(FILES)}")
    top = _load(path)
    depth_unit = _number({}, top, "depth_unit_scale_factor", str(path)) or DEPTH_UNIT_M
    entries = _entries(top, path)
    frames, skipped, models = [], [], set()
    undistortions: dict[tuple, Undistortion] = {}  # one remap per distinct camera
    for file_path, k, frame in entries:
        where = f"{path}: frame {k} ({file_path})"
        world_T_cam = _pose(frame, where, scale)
        image = _image_path(path.parent, file_path)
        if not image.is_file():
            skipped.append(f"{Path(file_path).stem}: image {image} not found")
            continue
        K, size, model, dist = _camera(frame, top, image, where)
        models.add(model)
        key = (tuple(K.reshape(-1)), size, model, dist)
        if any(dist) and key not in undistortions:
            undistortions[key] = opencv_undistortion(K, np.asarray(dist), size, fisheye=model == "OPENCV_FISHEYE")
        frames.append(Frame(name=Path(file_path).stem, image_path=image,
                            depth_path=_depth_path(frame, path.parent, where), world_T_cam=world_T_cam, K=K,
                            depth_scale=1.0 / depth_unit, undistort=undistortions.get(key)))
    notes = _notes(path, models, len(undistortions), scale, frames, skipped, len(entries))
    return finish(Sequence(name=folder.resolve().name, format=NAME, root=folder, frames=frames, skipped=skipped,
                           notes=notes, scale=None if scale is None else {"metres_per_unit": scale,
                                                                          "source": "--scale", "depth_unit": "m"}))
