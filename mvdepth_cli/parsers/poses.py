"""Pose files: 7, 8 (leading timestamp), 12 or 16 numbers a line, or one matrix over any lines.

Every problem with a file is one `MvdepthError` naming the file and, where there is one, the line
(`file_error`). Poses are 4x4 camera-to-world in metres; quaternions are TUM order (qx qy qz qw).
"""
from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import MvdepthWarning, file_error
from ..geometry import ROTATION_TOL, is_rotation, quat_to_rot
from .text import number, read_rows, show

MAX_DT_S = 0.02  # TUM's associate.py default
MAX_TRANSLATION = 1e9  # |t| beyond this (m) is no camera position, whatever the unit
POSE_FIELDS = "7 (tx ty tz qx qy qz qw), 8 (timestamp tx ty tz qx qy qz qw), 12 (3x4) or 16 (4x4)"
_TIMESTAMP_STEM = re.compile(r"^\d+\.\d+$")


def quat_pose(values: np.ndarray, path: str | Path, line: int) -> np.ndarray:
    """tx ty tz qx qy qz qw -> 4x4; a zero or clearly non-unit quaternion is an error."""
    q = values[3:7]
    peak = float(np.abs(q).max())
    if peak < 1e-12:
        raise file_error(path, "quaternion qx qy qz qw is zero", line)
    with np.errstate(over="ignore"):
        norm = peak * float(np.linalg.norm(q / peak))
    if abs(norm - 1.0) > 0.1:
        raise file_error(path, f"quaternion has length {norm:.4g}, not 1 (expected tx ty tz qx qy qz qw)", line)
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(q / peak)
    T[:3, 3] = values[:3]
    return _check_translation(T, path, line)


def _check_translation(T: np.ndarray, path: str | Path, line: int | None) -> np.ndarray:
    if np.abs(T[:3, 3]).max() > MAX_TRANSLATION:
        raise file_error(path, f"translation {' '.join(f'{v:.6g}' for v in T[:3, 3])} is too large to be a "
                               f"camera position (over {MAX_TRANSLATION:g}); metres are expected", line)
    return T


REORTHONORMALISE_BELOW = 1e-2  # rotations this close to orthonormal are rounded exports: fixed, with a warning


def rotation_deviation(R: np.ndarray) -> float:
    """How far a 3x3 matrix is from a rotation: max over |R^T R - I| and |det R - 1| (inf where the
    determinant is not finite)."""
    R = np.asarray(R, np.float64)
    with np.errstate(all="ignore"):  # LAPACK's LU divides by a subnormal pivot (an entry like 1e-319)
        det = float(np.linalg.det(R))
    return max(float(np.abs(R.T @ R - np.eye(3)).max()), abs(det - 1.0) if np.isfinite(det) else np.inf)


def _matrix_pose(values: np.ndarray, path: str | Path, line: int | None) -> np.ndarray:
    """12 (3x4) or 16 (4x4) row-major numbers -> 4x4, checking the rotation and the last row. A
    rotation off by less than `REORTHONORMALISE_BELOW` (poses printed to 3 decimals) is replaced by
    the nearest rotation (SVD) with a warning naming the file; one further off is refused, saying by
    how much and the tolerance."""
    T = np.eye(4)
    T[: len(values) // 4] = values.reshape(-1, 4)
    if len(values) == 16 and np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        last = " ".join(f"{v:.6g}" for v in T[3])
        raise file_error(path, f"last row of the 4x4 pose is {last}, expected 0 0 0 1", line)
    T[3] = [0.0, 0.0, 0.0, 1.0]  # exactly, not within the tolerance
    R = T[:3, :3]
    if np.abs(R).max() > 1.01 or not is_rotation(R):
        deviation = rotation_deviation(R) if np.abs(R).max() <= 1e6 else np.inf
        if deviation >= REORTHONORMALISE_BELOW or np.linalg.det(R) <= 0:
            raise file_error(path, f"rotation part of the pose is not a rotation (not orthonormal with det +1): "
                                   f"R^T R - I or det R - 1 is off by {deviation:.3g}, the tolerance is "
                                   f"{ROTATION_TOL:g} (up to {REORTHONORMALISE_BELOW:g} is fixed with a warning)", line)
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
        warnings.warn(f"{path}: rotations off orthonormal by up to {REORTHONORMALISE_BELOW:g} (as poses printed to few "
                      "decimals are) were replaced by the nearest rotations", MvdepthWarning, stacklevel=3)
    return _check_translation(T, path, line)


def pose_from_matrix(values: Sequence[float] | np.ndarray, source: str | Path) -> np.ndarray:
    """12 (3x4) or 16 (4x4) row-major numbers of a camera-to-world pose from another file format
    (e.g. JSON) -> 4x4, checked (and rounded rotations fixed) as a pose file line is; errors name
    `source`."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(values) not in (12, 16):
        raise file_error(source, f"has {len(values)} numbers; a pose needs 16 (4x4) or 12 (3x4)")
    if not np.all(np.isfinite(values)):
        raise file_error(source, "pose has a value that is not a finite number (NaN or inf)")
    return _matrix_pose(values, source, None)


def _pose_from_values(values: np.ndarray, path: str | Path, line: int) -> np.ndarray:
    n = len(values)
    if n in (7, 8):
        return quat_pose(values[n - 7 :], path, line)
    return _matrix_pose(values, path, line)


def read_pose_rows(path: str | Path, allowed: Sequence[int], need: str) -> tuple[list[int], np.ndarray]:
    """Line numbers and an (N, C) float array of pose rows that all have the same allowed count C."""
    rows = read_rows(path)
    if not rows:
        raise file_error(path, "has no poses (only comments or blank lines)")
    first_line, first = rows[0]
    lines, table = [], []
    for line, fields in rows:
        if len(fields) not in allowed:
            colmap = (" (a COLMAP images.txt: run `mvdepth sequence --format colmap` on its model folder)"
                      if Path(path).name == "images.txt" else "")
            raise file_error(path, f"has {len(fields)} numbers; a pose line needs {need}{colmap}", line)
        if len(fields) != len(first):
            raise file_error(path, f"has {len(fields)} numbers but line {first_line} has {len(first)}", line)
        lines.append(line)
        table.append([number(f, path, line) for f in fields])
    return lines, np.asarray(table, dtype=np.float64)


def read_poses(path: str | Path, image_paths: Sequence[str | Path] | None = None) -> list[np.ndarray]:
    """Camera-to-world 4x4 poses (metres), one per pose line of the file.

    Lines hold 7, 8 (leading timestamp), 12 or 16 numbers. With `image_paths`: a TUM trajectory
    (8 columns) whose images are named by timestamps is matched to them, nearest within 0.02 s;
    otherwise the file must hold exactly one pose per image, in order.
    """
    lines, table = read_pose_rows(path, (7, 8, 12, 16), POSE_FIELDS)
    poses = [_pose_from_values(v, path, line) for line, v in zip(lines, table)]
    if image_paths is None:
        return poses
    stems = [Path(p).stem for p in image_paths]
    if table.shape[1] == 8 and stems and all(_TIMESTAMP_STEM.match(s) for s in stems):
        order = np.argsort(table[:, 0], kind="stable")
        ts = table[order, 0]
        matched = []
        for image, stem in zip(image_paths, stems):
            t = float(stem)
            k = int(np.searchsorted(ts, t))
            near = [j for j in (k - 1, k) if 0 <= j < len(ts)]
            best = min(near, key=lambda j: abs(ts[j] - t))
            if abs(ts[best] - t) >= MAX_DT_S:
                raise file_error(path, f"no pose within {MAX_DT_S} s of image {image} (timestamp {stem})")
            matched.append(poses[int(order[best])])
        return matched
    if len(poses) != len(image_paths):
        raise file_error(
            path, f"has {len(poses)} poses but {len(image_paths)} images were given; "
            "one pose per image, in order, is expected")
    return poses


def read_pose_matrix(path: str | Path, allow_nonfinite: bool = False) -> np.ndarray | None:
    """One 4x4 (16 numbers) or 3x4 (12) camera-to-world pose laid out over any lines (7-Scenes .pose.txt).

    allow_nonfinite: return None for a pose with NaN/inf entries (lost tracking) instead of an error.
    """
    tokens = [(line, f) for line, fields in read_rows(path, brackets=True) for f in fields]
    if len(tokens) not in (12, 16):
        raise file_error(path, f"has {len(tokens)} numbers; a pose file needs 16 (4x4) or 12 (3x4)")
    arr = np.asarray([number(token, path, line, finite=False) for line, token in tokens])
    if not np.all(np.isfinite(arr)):
        if allow_nonfinite:
            return None
        bad = int(np.argmin(np.isfinite(arr)))
        raise file_error(path, f"{show(tokens[bad][1])} is not a finite number (NaN or inf)", tokens[bad][0])
    return _matrix_pose(arr, path, None)


def pose_file_has_quaternions(path: str | Path) -> bool:
    """Whether a pose file (already read without error) holds translation + quaternion lines (7 or 8 numbers)."""
    rows = read_rows(path)
    return bool(rows) and len(rows[0][1]) in (7, 8)
