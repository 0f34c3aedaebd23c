"""Microsoft 7-Scenes layout: frame-NNNNNN.color.(png|jpg), .depth.png (uint16 mm, 65535 and 0
invalid), .pose.txt (4x4 camera-to-world, m). Intrinsics: the argument, else camera-intrinsics.txt."""
from __future__ import annotations

import re
from pathlib import Path

from ..errors import MvdepthError
from ..parsers import read_pose_matrix
from .base import Frame, Sequence, find_intrinsics, finish

NAME = "7scenes"
DEPTH_SCALE = 1000.0
DEPTH_INVALID = (0, 65535)
_COLOR = re.compile(r"^(frame-(\d+))\.color\.(png|jpg|jpeg)$", re.IGNORECASE)
COLOUR_NOTE = ("7-Scenes colour images are better with f = 525 (a K file '525 525 320 240' as --intrinsics): "
               "camera-intrinsics.txt describes the depth camera")


def _colour_files(folder: Path) -> list[tuple[int, str, Path]]:
    """(frame number, stem, path) of each colour image, by frame number; one per frame."""
    found: dict[int, tuple[int, str, Path]] = {}
    for p in folder.iterdir() if folder.is_dir() else []:
        m = _COLOR.match(p.name)
        if m and p.is_file():
            found.setdefault(int(m.group(2)), (int(m.group(2)), m.group(1), p))
    return [found[k] for k in sorted(found)]


def detect(folder: Path) -> bool:
    return bool(_colour_files(folder))


def read(folder: Path, intrinsics: str | Path | None = None) -> Sequence:
    """Read a 7-Scenes sequence folder; frames whose pose file is missing or not finite are skipped."""
    colour = _colour_files(folder)
    if not colour:
        raise MvdepthError(f"{folder}: no 7-Scenes colour images (frame-NNNNNN.color.png or .jpg)")
    found = find_intrinsics(folder, intrinsics, ("camera-intrinsics.txt",), colour[0][2])
    if found is None:
        raise MvdepthError(
            f"{folder}: no intrinsics; give --intrinsics (7-Scenes colour: 525 525 320 240) or put a "
            "camera-intrinsics.txt in the folder")
    K, source = found
    notes = [source]
    if intrinsics is None:
        notes.append(COLOUR_NOTE)
    frames, skipped = [], []
    for position, (_, stem, image) in enumerate(colour):
        pose_path = folder / f"{stem}.pose.txt"
        if not pose_path.is_file():
            skipped.append(f"{stem}: no {pose_path.name}")
            continue
        world_T_cam = read_pose_matrix(pose_path, allow_nonfinite=True)
        if world_T_cam is None:
            skipped.append(f"{stem}: pose is not finite (tracking lost)")
            continue
        depth = folder / f"{stem}.depth.png"
        frames.append(Frame(name=stem, image_path=image, depth_path=depth if depth.is_file() else None,
                            world_T_cam=world_T_cam, K=K.copy(), depth_scale=DEPTH_SCALE,
                            depth_invalid=DEPTH_INVALID, position=position))
    if skipped:
        notes.append(f"{len(skipped)} of {len(colour)} frames have no usable pose and are skipped")
    return finish(Sequence(name=folder.resolve().name, format=NAME, root=folder, frames=frames,
                           skipped=skipped, notes=notes))
