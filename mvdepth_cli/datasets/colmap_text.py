"""Line checks of a COLMAP text model before pycolmap reads it, so that a malformed file is reported as
`FILE:LINE: problem` (pycolmap's own message names neither). Only the shape of each line is checked
(field counts, numbers, camera models, references to cameras); pycolmap does the reading.

Formats (COLMAP's `reconstruction_io_text`): cameras.txt `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`;
images.txt two lines per image, `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` then
`POINTS2D[]` as (X, Y, POINT3D_ID) triples (that line may be empty); points3D.txt
`POINT3D_ID X Y Z R G B ERROR TRACK[]` as (IMAGE_ID, POINT2D_IDX) pairs. `#` starts a comment line.
"""
from __future__ import annotations

import math
from pathlib import Path

from ..errors import file_error
from ..parsers import read_text


def _lines(path: Path) -> list[tuple[int, str]]:
    """(line number from 1, stripped text) of every line; an empty file has none."""
    try:
        empty = path.stat().st_size == 0
    except OSError:
        empty = False
    text = "" if empty else read_text(path)
    return [(i, raw.strip()) for i, raw in enumerate(text.replace("\r\n", "\n").split("\n"), start=1)]


def _int(token: str, path: Path, line: int, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise file_error(path, f"{what} {token!r} is not an integer", line) from None


def _float(token: str, path: Path, line: int, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise file_error(path, f"{what} {token!r} is not a number", line) from None
    if not math.isfinite(value):
        raise file_error(path, f"{what} {token!r} is not a finite number", line)
    return value


def check_cameras(path: Path, n_params: dict[str, int]) -> set[int]:
    """The camera ids of a cameras.txt whose every line is well formed (n_params: model -> its count)."""
    ids: set[int] = set()
    for line, text in _lines(path):
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        if len(fields) < 4:
            raise file_error(path, f"has {len(fields)} fields; a camera line needs CAMERA_ID MODEL WIDTH HEIGHT "
                                   "PARAMS[]", line)
        ids.add(_int(fields[0], path, line, "camera id"))
        model = fields[1]
        if model not in n_params:
            raise file_error(path, f"camera model {model!r} is not a COLMAP model ({', '.join(n_params)})", line)
        for token, what in ((fields[2], "width"), (fields[3], "height")):
            if _int(token, path, line, what) <= 0:
                raise file_error(path, f"{what} {token} is not positive", line)
        if len(fields) - 4 != n_params[model]:
            raise file_error(path, f"camera model {model} takes {n_params[model]} parameters, the line has "
                                   f"{len(fields) - 4}", line)
        for token in fields[4:]:
            _float(token, path, line, "camera parameter")
    return ids


def check_images(path: Path, camera_ids: set[int]) -> None:
    """Each image's pose line (10 fields, a non-zero quaternion, a known camera) and points line."""
    lines = _lines(path)
    k = 0
    while k < len(lines):
        line, text = lines[k]
        k += 1
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        if len(fields) != 10:
            raise file_error(path, f"has {len(fields)} fields; an image line needs 10 (IMAGE_ID QW QX QY QZ TX TY TZ "
                                   "CAMERA_ID NAME), each followed by a line of 2D points", line)
        _int(fields[0], path, line, "image id")
        q = [_float(t, path, line, "pose value") for t in fields[1:8]][:4]
        if math.sqrt(sum(v * v for v in q)) < 1e-9:
            raise file_error(path, "quaternion QW QX QY QZ is zero", line)
        if (camera := _int(fields[8], path, line, "camera id")) not in camera_ids:
            raise file_error(path, f"camera id {camera} is not in cameras.txt", line)
        if k < len(lines):  # the 2D points line, which may be empty
            line, text = lines[k]
            k += 1
            tokens = text.split()
            if len(tokens) % 3:
                raise file_error(path, f"has {len(tokens)} numbers; a 2D points line holds X Y POINT3D_ID triples",
                                 line)
            for j, token in enumerate(tokens):
                (_int if j % 3 == 2 else _float)(token, path, line, "2D point value")


def check_points(path: Path) -> None:
    """Each 3D point line: 8 fields and (IMAGE_ID, POINT2D_IDX) pairs, all numbers."""
    for line, text in _lines(path):
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        if len(fields) < 8 or (len(fields) - 8) % 2:
            raise file_error(path, f"has {len(fields)} fields; a 3D point line needs POINT3D_ID X Y Z R G B ERROR "
                                   "then (IMAGE_ID, POINT2D_IDX) pairs", line)
        _int(fields[0], path, line, "point id")
        for token in fields[1:4] + fields[7:8]:
            _float(token, path, line, "point value")
        for token in fields[4:7] + fields[8:]:
            _int(token, path, line, "point value")


def check_text_model(folder: Path, n_params: dict[str, int]) -> None:
    """Check cameras.txt, images.txt and (where there is one) points3D.txt of a text model folder."""
    camera_ids = check_cameras(folder / "cameras.txt", n_params)
    check_images(folder / "images.txt", camera_ids)
    if (folder / "points3D.txt").is_file():
        check_points(folder / "points3D.txt")
