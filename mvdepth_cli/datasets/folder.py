"""Plain folder: images (in the folder, or in images/ or rgb/) plus a pose file in any form
`read_poses` accepts and an intrinsics file (or the argument). No ground-truth depth."""
from __future__ import annotations

from pathlib import Path

from ..errors import MvdepthError
from ..parsers import pose_file_has_quaternions, read_poses
from .base import Frame, Sequence, find_intrinsics, finish, list_images

NAME = "folder"
POSE_FILES = ("poses.txt", "trajectory.txt", "groundtruth.txt")
K_FILES = ("K.txt", "intrinsics.txt", "camera-intrinsics.txt")


def image_folder(folder: Path) -> Path | None:
    """The folder itself, images/ or rgb/: the first that holds images."""
    for candidate in (folder, folder / "images", folder / "rgb"):
        if list_images(candidate):
            return candidate
    return None


def pose_file(folder: Path) -> Path | None:
    for name in POSE_FILES:
        if (folder / name).is_file():
            return folder / name
    return None


def detect(folder: Path) -> bool:
    return image_folder(folder) is not None and pose_file(folder) is not None


def read(folder: Path, intrinsics: str | Path | None = None) -> Sequence:
    """Read images in natural name order; the pose file holds one pose per image in that order, or is
    a TUM trajectory matched to images named by timestamps."""
    where = image_folder(folder)
    if where is None:
        raise MvdepthError(f"{folder}: no images (.png, .jpg, ...) in the folder, images/ or rgb/")
    images = list_images(where)
    poses_path = pose_file(folder)
    if poses_path is None:
        raise MvdepthError(
            f"{folder}: no poses; put one of {', '.join(POSE_FILES)} beside the {len(images)} images")
    poses = read_poses(poses_path, images)
    found = find_intrinsics(folder, intrinsics, K_FILES, images[0])
    if found is None:
        raise MvdepthError(f"{folder}: no intrinsics; give --intrinsics or put one of {', '.join(K_FILES)} "
                           "in the folder")
    K, source = found
    frames = [Frame(name=p.stem, image_path=p, depth_path=None, world_T_cam=T, K=K.copy())
              for p, T in zip(images, poses)]
    return finish(Sequence(name=folder.resolve().name, format=NAME, root=folder, frames=frames,
                           notes=[f"poses: {poses_path.name}", source],
                           pose_quaternions=pose_file_has_quaternions(poses_path)))
