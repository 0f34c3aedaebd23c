"""DeepVideoMVS / ScanNet export: images/, depth/ (uint16 mm, 0 invalid), poses.txt (one flattened
4x4 camera-to-world per line, in sorted image-name order), K.txt."""
from __future__ import annotations

from pathlib import Path

from ..errors import MvdepthError, file_error
from ..parsers import pose_file_has_quaternions, read_poses
from .base import Frame, Sequence, find_intrinsics, finish, list_images

NAME = "dvmvs"
DEPTH_SCALE = 1000.0


def detect(folder: Path) -> bool:
    return (folder / "images").is_dir() and (folder / "poses.txt").is_file()


def read(folder: Path, intrinsics: str | Path | None = None) -> Sequence:
    """Read a DeepVideoMVS-style folder; a depth map is taken where depth/<image stem>.png exists."""
    images = list_images(folder / "images", natural=False)  # the exporter's plain sorted order
    if not images:
        raise file_error(folder / "images", "has no images")
    poses = read_poses(folder / "poses.txt", images)
    found = find_intrinsics(folder, intrinsics, ("K.txt",), images[0])
    if found is None:
        raise MvdepthError(f"{folder}: no intrinsics; give --intrinsics or put a K.txt in the folder")
    K, source = found
    frames = []
    for image, world_T_cam in zip(images, poses):
        depth = folder / "depth" / f"{image.stem}.png"
        frames.append(Frame(name=image.stem, image_path=image, depth_path=depth if depth.is_file() else None,
                            world_T_cam=world_T_cam, K=K.copy(), depth_scale=DEPTH_SCALE, depth_invalid=(0,)))
    notes = [source]
    missing = sum(f.depth_path is None for f in frames)
    if missing:
        notes.append(f"{missing} of {len(frames)} frames have no depth/ map")
    return finish(Sequence(name=folder.resolve().name, format=NAME, root=folder, frames=frames, notes=notes,
                           pose_quaternions=pose_file_has_quaternions(folder / "poses.txt")))
