"""The cameras of the frames whose depth is in an output folder, so that any tool can fuse the depth
maps without the input folder: `cameras.json` (per frame its stem, image size, K at that size and
camera-to-world pose in OpenCV axes) and a TUM `trajectory.txt` (`timestamp tx ty tz qx qy qz qw`).

cameras.json:

    {"version": 1, "units": "m" | "model", "depth_unit_m": float,
     "frames": [{"stem": "S", "width": W, "height": H, "K": [[...3], x3], "world_T_cam": [[...4], x4],
                 "image": "../rgb/S.png", "undistorted": true}, ...]}

`units` is the unit of the translations, the same as the depths' in the folder (`S.depth.png`,
`S.invdepth.exr`, the point clouds): metres, or a COLMAP model's own units when it was read without
`--scale`; `depth_unit_m` is metres per unit (1 for metres; for "model", the scale mvdepth chose
internally from the model's 3D points: an estimate). K maps camera coordinates to pixels of the
frame's image at width x height (pixel centres at integer coordinates, top-left pixel at 0, 0), the
size of its depth maps. Optional per frame: `image`, the source image, as a path relative to the
folder of the cameras.json (absolute where no relative path exists), and `undistorted`: true where
that image was undistorted before use (a distorted camera: K is the pinhole K of the undistorted
image, so the file's own pixels do not follow K without the same remap). Both files are written
through `atomic` (whole or not at all).
"""
from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .atomic import write_text
from .depth_io.files import read_file_bytes
from .errors import MvdepthError, file_error, one_line
from .geometry import is_intrinsics, is_rigid, rot_to_quat

CAMERAS_JSON, TRAJECTORY_TXT = "cameras.json", "trajectory.txt"
VERSION = 1
UNITS = ("m", "model")


@dataclass
class CameraRecord:
    """One frame's camera. K: 3x3 for the image at width x height (px); world_T_cam: 4x4
    camera-to-world, OpenCV axes (x right, y down, z forward), translation in the file's units.
    timestamp: the frame's TUM timestamp (s) or its index in the recording (trajectory.txt's first
    column; not stored in cameras.json). image: the source image relative to the cameras.json's
    folder (None: not recorded); undistorted: that image was undistorted to K before use."""

    stem: str
    width: int
    height: int
    K: np.ndarray
    world_T_cam: np.ndarray
    timestamp: float | None = None
    image: str | None = None
    undistorted: bool = False


def _matrix_rows(M: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(M, np.float64)]


def cameras_document(frames: Sequence[CameraRecord], units: str = "m", depth_unit_m: float = 1.0) -> dict:
    """The contents of cameras.json for `frames` (checked as `read_cameras` checks them)."""
    if units not in UNITS:
        raise MvdepthError(f"camera units must be one of {', '.join(UNITS)}, not {units!r}")
    if not (math.isfinite(depth_unit_m) and depth_unit_m > 0):
        raise MvdepthError(f"depth_unit_m must be a positive number of metres, not {depth_unit_m}")
    for f in frames:
        _check_record(f, "cameras")
    return {"version": VERSION, "units": units, "depth_unit_m": float(depth_unit_m),
            "frames": [_frame_entry(f) for f in frames]}


def _frame_entry(f: CameraRecord) -> dict:
    entry = {"stem": f.stem, "width": int(f.width), "height": int(f.height), "K": _matrix_rows(f.K),
             "world_T_cam": _matrix_rows(f.world_T_cam)}
    if f.image is not None:
        entry["image"] = f.image
    if f.undistorted:
        entry["undistorted"] = True
    return entry


def image_reference(image_path: str | Path, cameras_dir: str | Path) -> str:
    """How cameras.json in `cameras_dir` names a source image: relative to that folder (POSIX
    separators), or absolute where no relative path exists (another drive)."""
    image, folder = Path(image_path).resolve(), Path(cameras_dir).resolve()
    try:
        return Path(os.path.relpath(image, folder)).as_posix()
    except ValueError:
        return image.as_posix()


def trajectory_text(frames: Iterable[CameraRecord]) -> str:
    """TUM trajectory lines `timestamp tx ty tz qx qy qz qw`, one per frame (timestamp: the record's,
    else its place in `frames`), translations and quaternions to 9 significant digits."""
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV axes; written by mvdepth)"]
    for i, f in enumerate(frames):
        T = np.asarray(f.world_T_cam, np.float64)
        t = i if f.timestamp is None else f.timestamp
        stamp = str(t) if isinstance(t, int) else f"{t:.6f}"
        values = [*T[:3, 3], *rot_to_quat(T[:3, :3])]
        lines.append(" ".join([stamp, *(f"{v:.9g}" for v in values)]))
    return "\n".join(lines) + "\n"


def write_cameras(path: str | Path, frames: Sequence[CameraRecord], units: str = "m", depth_unit_m: float = 1.0,
                  trajectory: str | Path | None = None) -> Path:
    """Write cameras.json at `path` (and, with `trajectory`, the TUM trajectory there), each atomically."""
    path = Path(path)
    document = cameras_document(frames, units, depth_unit_m)
    write_text(path, json.dumps(document, indent=1, allow_nan=False) + "\n")
    if trajectory is not None:
        write_text(trajectory, trajectory_text(frames))
    return path


def write_folder_cameras(out_dir: str | Path, frames: Sequence[CameraRecord], units: str = "m",
                         depth_unit_m: float = 1.0) -> Path:
    """cameras.json and trajectory.txt in an output folder -> the cameras.json path."""
    out_dir = Path(out_dir)
    return write_cameras(out_dir / CAMERAS_JSON, frames, units, depth_unit_m, trajectory=out_dir / TRAJECTORY_TXT)


def add_folder_camera(out_dir: str | Path, record: CameraRecord, has_depth: Callable[[str], bool]) -> Path:
    """`predict`'s cameras: `record` (metres) added to the folder's cameras.json and trajectory.txt,
    replacing a frame of its stem; the frames of an earlier cameras.json in metres are kept where
    `has_depth(stem)` says their depth is still in the folder (an unreadable one is replaced)."""
    out_dir = Path(out_dir)
    try:
        before = load_cameras(out_dir / CAMERAS_JSON) if (out_dir / CAMERAS_JSON).is_file() else None
    except MvdepthError:
        before = None
    kept = [] if before is None or before.units != "m" else \
        [f for f in before.frames if f.stem != record.stem and has_depth(f.stem)]
    records = [replace(f, timestamp=frame_timestamp(f.stem, k)) for k, f in enumerate(kept)]
    records.append(replace(record, timestamp=frame_timestamp(record.stem, len(kept), record.timestamp)))
    return write_folder_cameras(out_dir, records)


def remove_folder_cameras(out_dir: str | Path) -> None:
    """Remove an output folder's cameras.json and trajectory.txt (when its frames are removed)."""
    for name in (CAMERAS_JSON, TRAJECTORY_TXT):
        (Path(out_dir) / name).unlink(missing_ok=True)


def _check_record(f: CameraRecord, where: str) -> None:
    if not isinstance(f.stem, str) or not f.stem:
        raise MvdepthError(f"{where}: a frame's stem must be a non-empty string, got {f.stem!r}")
    if f.image is not None and (not isinstance(f.image, str) or not f.image):
        raise MvdepthError(f"{where}: frame {f.stem}: image must be a non-empty path string, got {f.image!r}")
    if not isinstance(f.undistorted, bool):
        raise MvdepthError(f"{where}: frame {f.stem}: undistorted must be true or false, got {f.undistorted!r}")
    for name, value in (("width", f.width), ("height", f.height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise MvdepthError(f"{where}: frame {f.stem}: {name} must be a whole number >= 1, got {value!r}")
    K, T = np.asarray(f.K), np.asarray(f.world_T_cam)
    if not is_intrinsics(K):
        raise MvdepthError(f"{where}: frame {f.stem}: K must be a finite 3x3 matrix with positive focal lengths")
    if not is_rigid(T):
        raise MvdepthError(f"{where}: frame {f.stem}: world_T_cam must be a finite 4x4 rigid transform "
                           "(rotation block, last row 0 0 0 1)")


def _matrix(value: object, shape: tuple[int, int], path: Path, what: str) -> np.ndarray:
    try:
        M = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        M = None
    if M is None or M.shape != shape:
        raise file_error(path, f"{what} must be a {shape[0]}x{shape[1]} nested list of numbers")
    return M


@dataclass
class CamerasFile:
    """A cameras.json read back: its frames, the unit of their translations and depths ("m" or
    "model") and metres per that unit."""

    frames: list[CameraRecord]
    units: str
    depth_unit_m: float


def load_cameras(path: str | Path) -> CamerasFile:
    """A cameras.json (a file, or the output folder holding one) with its units. A malformed file
    raises one `MvdepthError` naming it and what is wrong."""
    path = Path(path)
    if path.is_dir():
        path = path / CAMERAS_JSON
    try:
        doc = json.loads(read_file_bytes(path).decode("utf-8"))
    except UnicodeDecodeError as e:
        raise file_error(path, f"is not a text file (byte {e.start} is not UTF-8)") from None
    except (ValueError, RecursionError) as e:
        raise file_error(path, f"is not valid JSON ({one_line(e)})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise file_error(path, "is not an mvdepth cameras file (no \"frames\" list)")
    if doc.get("version") != VERSION:
        raise file_error(path, f"has version {doc.get('version')!r}; this mvdepth reads version {VERSION}")
    if doc.get("units") not in UNITS:
        raise file_error(path, f"\"units\" must be one of {', '.join(UNITS)}, got {doc.get('units')!r}")
    unit = doc.get("depth_unit_m")
    if isinstance(unit, bool) or not isinstance(unit, (int, float)) or not (math.isfinite(unit) and unit > 0):
        raise file_error(path, f"\"depth_unit_m\" must be a positive number of metres, got {unit!r}")
    records = []
    for n, entry in enumerate(doc["frames"]):
        if not isinstance(entry, dict) or not all(k in entry for k in ("stem", "width", "height", "K", "world_T_cam")):
            raise file_error(path, f"frame {n} must have stem, width, height, K and world_T_cam")
        record = CameraRecord(entry["stem"], entry["width"], entry["height"],
                              _matrix(entry["K"], (3, 3), path, f"frame {n}'s K"),
                              _matrix(entry["world_T_cam"], (4, 4), path, f"frame {n}'s world_T_cam"),
                              image=entry.get("image"), undistorted=entry.get("undistorted", False))
        try:
            _check_record(record, f"frame {n}")
        except MvdepthError as e:
            raise file_error(path, str(e)) from None
        records.append(record)
    return CamerasFile(records, doc["units"], float(unit))


def read_cameras(path: str | Path) -> list[CameraRecord]:
    """The cameras of a cameras.json (a file, or the output folder holding one), in file order
    (`load_cameras` also gives their units)."""
    return load_cameras(path).frames


_TIMESTAMP_STEM = re.compile(r"^\d+\.\d+$")  # TUM's image names: the capture time in seconds


def frame_timestamp(stem: str, index: int, timestamp: float | None = None) -> float | int:
    """trajectory.txt's first column for a frame: its timestamp where the input has one (given, or
    a TUM-style name `1305031102.175304`), else its index in the recording."""
    if timestamp is not None:
        return float(timestamp)
    return float(stem) if _TIMESTAMP_STEM.match(stem) else int(index)


def camera_units(depth_unit_m: float) -> str:
    """cameras.json's `units` for a folder whose depths are in units of `depth_unit_m` metres (1: metres)."""
    return "m" if depth_unit_m == 1.0 else "model"
