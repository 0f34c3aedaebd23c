"""Text formats users give: pose files, K files, TUM lists and trajectories; timestamp association.

Every problem with a file is one `MvdepthError` naming the file and, where there is one, the line
(`file_error`); no other exception type leaves these parsers. Poses are 4x4 camera-to-world in
metres; quaternions are TUM order (qx qy qz qw). Comment lines start with `#`.
"""
from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .errors import MvdepthError, MvdepthWarning, file_error
from .geometry import ROTATION_TOL, is_rotation, make_K, quat_to_rot

MAX_DT_S = 0.02  # TUM's associate.py default
# Published freiburg calibrations (fx, fy, cx, cy) of the 640x480 TUM RGB-D colour images.
TUM_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}
TUM_PRESET_SIZE = (640, 480)
MAX_TRANSLATION = 1e9  # |t| beyond this (m) is no camera position, whatever the unit
MIN_FOCAL_FRACTION, MAX_FOCAL_FRACTION = 20.0, 100.0  # focal length in (size / 20, size * 100) px
POSE_FIELDS = "7 (tx ty tz qx qy qz qw), 8 (timestamp tx ty tz qx qy qz qw), 12 (3x4) or 16 (4x4)"
_MAX_TEXT_BYTES = 1 << 30
_NUMBER_SEP = re.compile(r"[\s,;]+")
_TIMESTAMP_STEM = re.compile(r"^\d+\.\d+$")

Rows = list[tuple[int, list[str]]]


def _show(token: str) -> str:
    """A token quoted for a one-line message (escapes control characters, truncates)."""
    return repr(token if len(token) <= 80 else token[:80] + "...")


def read_text(path: str | Path) -> str:
    """Whole file as text; missing, unreadable, empty and binary files raise `MvdepthError`."""
    p = Path(path)
    try:
        if p.is_dir():
            raise file_error(p, "is a folder, not a text file")
        if p.stat().st_size > _MAX_TEXT_BYTES:
            raise file_error(p, "is too large to be a text file of poses, intrinsics or timestamps")
        data = p.read_bytes()
    except FileNotFoundError:
        raise file_error(p, "file not found") from None
    except OSError as e:
        raise file_error(p, f"cannot be read ({e.strerror or e})") from None
    except ValueError:  # e.g. a NUL character in the path
        raise file_error(p, "is not a valid file path") from None
    if b"\0" in data:
        raise file_error(p, "is not a text file (it contains binary data)")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise file_error(p, f"is not a text file (byte {e.start} is not UTF-8)") from None
    if not text.strip():
        raise file_error(p, "is empty")
    return text


def read_rows(path: str | Path, numbers: bool = True, brackets: bool = False) -> Rows:
    """(line number from 1, fields) of each line that is not blank or a `#` comment.

    numbers: fields split on whitespace, commas and semicolons (else whitespace only);
    brackets: `[ ] ( )` are treated as separators too (numpy-printed matrices).
    """
    rows: Rows = []
    text = read_text(path).replace("\r\n", "\n").replace("\r", "\n")
    for i, raw in enumerate(text.split("\n"), start=1):
        line = raw.split("#", 1)[0]
        if brackets:
            line = line.translate(str.maketrans("[]()", "    "))
        fields = [f for f in (_NUMBER_SEP.split(line) if numbers else line.split()) if f]
        if fields:
            rows.append((i, fields))
    return rows


def _number(token: str, path: str | Path, line: int, finite: bool = True) -> float:
    """A float (finite unless finite=False) from a token, else a file:line error."""
    try:
        value = float(token)
    except ValueError:
        raise file_error(path, f"{_show(token)} is not a number (comment lines start with #)", line) from None
    if finite and not np.isfinite(value):
        raise file_error(path, f"{_show(token)} is not a finite number (NaN or inf)", line)
    return value


def _quat_pose(values: np.ndarray, path: str | Path, line: int) -> np.ndarray:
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
    """How far a 3x3 matrix is from a rotation: max over |R^T R - I| and |det R - 1|."""
    R = np.asarray(R, np.float64)
    return float(max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0)))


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
        return _quat_pose(values[n - 7 :], path, line)
    return _matrix_pose(values, path, line)


def _read_pose_rows(path: str | Path, allowed: Sequence[int], need: str) -> tuple[list[int], np.ndarray]:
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
        table.append([_number(f, path, line) for f in fields])
    return lines, np.asarray(table, dtype=np.float64)


def _check_sorted(timestamps: np.ndarray, lines: list[int], path: str | Path) -> None:
    for k in range(1, len(timestamps)):
        if timestamps[k] == timestamps[k - 1]:
            raise file_error(path, f"timestamp {timestamps[k]:.6f} repeats line {lines[k - 1]}", lines[k])
        if timestamps[k] < timestamps[k - 1]:
            raise file_error(
                path, f"timestamp {timestamps[k]:.6f} is earlier than line {lines[k - 1]}'s; "
                "entries must be sorted by time", lines[k])


def read_poses(path: str | Path, image_paths: Sequence[str | Path] | None = None) -> list[np.ndarray]:
    """Camera-to-world 4x4 poses (metres), one per pose line of the file.

    Lines hold 7, 8 (leading timestamp), 12 or 16 numbers. With `image_paths`: a TUM trajectory
    (8 columns) whose images are named by timestamps is matched to them, nearest within 0.02 s;
    otherwise the file must hold exactly one pose per image, in order.
    """
    lines, table = _read_pose_rows(path, (7, 8, 12, 16), POSE_FIELDS)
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
    arr = np.asarray([_number(token, path, line, finite=False) for line, token in tokens])
    if not np.all(np.isfinite(arr)):
        if allow_nonfinite:
            return None
        bad = int(np.argmin(np.isfinite(arr)))
        raise file_error(path, f"{_show(tokens[bad][1])} is not a finite number (NaN or inf)", tokens[bad][0])
    return _matrix_pose(arr, path, None)


def pose_file_has_quaternions(path: str | Path) -> bool:
    """Whether a pose file (already read without error) holds translation + quaternion lines (7 or 8 numbers)."""
    rows = read_rows(path)
    return bool(rows) and len(rows[0][1]) in (7, 8)


def _exists(path: str | Path) -> bool:
    try:
        return Path(path).exists()
    except (OSError, ValueError):
        return False


def _preset_key(spec: str) -> str | None:
    key = spec.strip().lower().replace("freiburg", "fr")
    return key if key in TUM_PRESETS else None


def read_intrinsics(spec: str | Path, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """3x3 K from a file of 9 numbers (K) or 4 (fx fy cx cy), or a TUM preset `fr1`/`fr2`/`fr3`.

    image_size: (W, H) of the images K is for; the principal point must lie inside it.
    """
    key = _preset_key(str(spec))
    if key is not None and not _exists(spec):
        if image_size is not None and tuple(image_size) != TUM_PRESET_SIZE:
            w, h = image_size
            raise MvdepthError(
                f"intrinsics preset {key} is the calibration of 640x480 TUM images but the images "
                f"are {w}x{h}; give a K file for them")
        return make_K(*TUM_PRESETS[key])
    if not _exists(spec):
        raise file_error(spec, "file not found (give a K file of 9 or 4 numbers, or a preset fr1, fr2, fr3)")
    tokens = [(line, f) for line, fields in read_rows(spec, brackets=True) for f in fields]
    if len(tokens) not in (9, 4):
        raise file_error(spec, f"has {len(tokens)} numbers; expected 9 (a 3x3 K) or 4 (fx fy cx cy)")
    values = np.asarray([_number(tok, spec, line) for line, tok in tokens])
    if len(values) == 4:
        K = make_K(*values)
        at = {"fx": tokens[0][0], "fy": tokens[1][0], "cx": tokens[2][0], "cy": tokens[3][0]}
    else:
        K = values.reshape(3, 3)
        at = {"fx": tokens[0][0], "fy": tokens[4][0], "cx": tokens[2][0], "cy": tokens[5][0]}
        if np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-6:
            last = " ".join(f"{v:.6g}" for v in K[2])
            raise file_error(spec, f"last row of K is {last}, expected 0 0 1", tokens[6][0])
        if abs(K[1, 0]) > 1e-6:
            raise file_error(spec, f"K[1][0] is {K[1, 0]:.6g}; a pinhole K has 0 there", tokens[3][0])
        K[1, 0], K[2] = 0.0, [0.0, 0.0, 1.0]  # exactly, not within the tolerance
    for name, value in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if value <= 0:
            raise file_error(spec, f"focal length {name} = {value:.6g} must be positive", at[name])
    if image_size is not None:
        _check_K_fits(K, image_size, spec, at)
    return K


def _check_K_fits(K: np.ndarray, image_size: tuple[int, int], spec: str | Path, at: dict[str, int]) -> None:
    """Errors for a K that cannot be the images' (principal point outside, a focal length that is no
    pinhole camera's); a warning for a principal point far from the centre (K of another size?)."""
    w, h = image_size
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx < w and 0 <= cy < h):
        raise file_error(spec, f"principal point ({cx:.6g}, {cy:.6g}) lies outside the {w}x{h} image",
                         at["cx"] if not 0 <= cx < w else at["cy"])
    for name, f, size in (("fx", K[0, 0], w), ("fy", K[1, 1], h)):
        if f < size / MIN_FOCAL_FRACTION:
            raise file_error(spec, f"focal length {name} = {f:.6g} px is far too short for a {w}x{h} image (a field "
                             "of view over 168 degrees); K must be in pixels of the images as given, not normalised",
                             at[name])
        if f > size * MAX_FOCAL_FRACTION:
            raise file_error(spec, f"focal length {name} = {f:.6g} px is implausibly long for a {w}x{h} image "
                             "(a field of view under 0.6 degrees); K must be in pixels of the images as given",
                             at[name])
    if abs(cx - w / 2) > w / 4 or abs(cy - h / 2) > h / 4:
        warnings.warn(f"{spec}: principal point ({cx:.6g}, {cy:.6g}) is far from the centre of the {w}x{h} "
                      "image; is K for another image size? It must be for the images as given", MvdepthWarning,
                      stacklevel=3)


def read_tum_list(path: str | Path, check_files: bool = False) -> list[tuple[float, str]]:
    """(timestamp s, file name) of each line of a TUM `rgb.txt`/`depth.txt`, sorted, no repeats.

    check_files: every file (relative to the list's folder) must exist.
    """
    entries: list[tuple[float, str]] = []
    lines: list[int] = []
    for line, fields in read_rows(path, numbers=False):
        if len(fields) != 2:
            raise file_error(path, f"has {len(fields)} fields; a list line needs 2 (timestamp filename)", line)
        t = _number(fields[0], path, line)
        if check_files:
            try:
                exists = (Path(path).parent / fields[1]).is_file()
            except (OSError, ValueError):
                exists = False
            if not exists:
                raise file_error(path, f"refers to {_show(fields[1])}, which does not exist", line)
        entries.append((t, fields[1]))
        lines.append(line)
    if not entries:
        raise file_error(path, "has no entries (only comments or blank lines)")
    _check_sorted(np.asarray([t for t, _ in entries]), lines, path)
    return entries


def read_trajectory(path: str | Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """TUM trajectory `timestamp tx ty tz qx qy qz qw` -> (timestamps (N,) s, N camera-to-world 4x4)."""
    lines, table = _read_pose_rows(path, (8,), "8 (timestamp tx ty tz qx qy qz qw)")
    poses = [_quat_pose(v[1:], path, line) for line, v in zip(lines, table)]
    _check_sorted(table[:, 0], lines, path)
    return table[:, 0].copy(), poses


def associate(ts_a: Sequence[float] | np.ndarray, ts_b: Sequence[float] | np.ndarray,
              max_dt: float = MAX_DT_S) -> list[tuple[int, int]]:
    """One-to-one nearest-timestamp matches (i, j), |a_i - b_j| < max_dt, sorted by i.

    As TUM's associate.py: all candidate pairs are taken greedily by smallest difference, each
    timestamp used at most once.
    """
    a = np.asarray(ts_a, dtype=np.float64).reshape(-1)
    b = np.asarray(ts_b, dtype=np.float64).reshape(-1)
    order_b = np.argsort(b, kind="stable")
    b_sorted = b[order_b]
    lo = np.searchsorted(b_sorted, a - max_dt, side="left")
    hi = np.searchsorted(b_sorted, a + max_dt, side="right")
    candidates = []
    for i in range(len(a)):
        for k in range(int(lo[i]), int(hi[i])):
            diff = abs(a[i] - b_sorted[k])
            if diff < max_dt:
                candidates.append((diff, i, int(order_b[k])))
    candidates.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    matches = []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            matches.append((i, j))
    return sorted(matches)
