"""Readers of posed image folders: TUM RGB-D, 7-Scenes, DeepVideoMVS/ScanNet export, Nerfstudio /
instant-ngp transforms.json, COLMAP model, plain folder.

`open_sequence(folder)` recognises the layout (or takes the one named) and returns a `Sequence`
whose `format` and first note say which reader was used.
"""
from __future__ import annotations

from pathlib import Path
from types import ModuleType

from ..errors import MvdepthError
from . import colmap, dvmvs, folder as plain, nerfstudio, sevenscenes, tum
from .base import Frame, Sequence

# Order of auto-detection: the most specific layouts first.
READERS: dict[str, ModuleType] = {"tum": tum, "7scenes": sevenscenes, "dvmvs": dvmvs, "nerfstudio": nerfstudio,
                                  "colmap": colmap, "folder": plain}
FORMATS = ("auto", *READERS)


def detect_format(root: Path) -> str:
    """Name of the first layout `root` matches; a one-line error when none does."""
    for name, reader in READERS.items():
        if reader.detect(root):
            return name
    images = plain.image_folder(root)
    if images is not None:
        raise MvdepthError(
            f"{root}: images but no poses; put one of {', '.join(plain.POSE_FILES)} beside them")
    raise MvdepthError(
        f"{root}: unknown layout; expected TUM (rgb.txt, groundtruth.txt), 7-Scenes "
        "(frame-NNNNNN.color.png, .pose.txt), DeepVideoMVS (images/, poses.txt, K.txt), Nerfstudio (transforms.json), "
        "COLMAP (sparse/0/cameras, images, points3D .bin or .txt) or images with poses.txt")


def open_sequence(folder: str | Path, format: str = "auto", intrinsics: str | Path | None = None,
                  images: str | Path | None = None, scale: float | None = None) -> Sequence:
    """Read a posed image folder. format: auto|tum|7scenes|dvmvs|nerfstudio|colmap|folder; intrinsics:
    a K file or TUM preset that overrides the folder's own; images: a COLMAP model's image folder;
    scale: metres per unit of a COLMAP model's or a transforms.json's poses."""
    root = Path(folder)
    if not root.is_dir():
        raise MvdepthError(f"{root}: {'not a folder' if root.exists() else 'folder not found'}")
    if format not in FORMATS:
        raise MvdepthError(f"unknown format {format!r}; choose one of {', '.join(FORMATS)}")
    name = detect_format(root) if format == "auto" else format
    reader = READERS[name]
    options = {key: value for key, value in (("images", images), ("scale", scale)) if value is not None}
    for key in options:
        if key not in getattr(reader, "OPTIONS", ()):
            takers = " and ".join(n for n, r in READERS.items() if key in getattr(r, "OPTIONS", ()))
            raise MvdepthError(f"{root}: --{key} applies to {takers} folders, not to this {name} folder")
    seq = reader.read(root, intrinsics, **options)
    seq.notes.insert(0, f"layout: {name}" + (" (auto-detected)" if format == "auto" else ""))
    return seq


__all__ = ["FORMATS", "Frame", "Sequence", "detect_format", "open_sequence"]
