"""What every reader returns: a `Sequence` of posed `Frame`s, and the helpers the readers share."""
from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MvdepthError, file_error
from ..parsers import read_intrinsics
from ..sanity import check_baseline, check_pose_units
from ..undistort import Undistortion

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# Outputs of `mvdepth` itself, never taken as input images.
_OUTPUT_SUFFIXES = (".depth.png", ".preview.png", ".invdepth.exr", ".confidence.png")


@dataclass
class Frame:
    """One posed image. world_T_cam: 4x4 camera-to-world (m); K: 3x3 for the image at its own size;
    depth_scale: depth PNG units per metre; depth_invalid: PNG values that mean no measurement."""

    name: str
    image_path: Path
    depth_path: Path | None
    world_T_cam: np.ndarray
    K: np.ndarray
    depth_scale: float = 1000.0
    depth_invalid: tuple[int, ...] = (0,)
    position: int | None = None  # its place in the recording, frames left out (no pose) counted; None = its index
    undistort: Undistortion | None = None  # a distorted camera's remap to the pinhole K (applied when read)
    timestamp: float | None = None  # capture time (s) where the layout has one (TUM), for trajectory.txt


@dataclass
class Sequence:
    """Frames of one recording in time order. skipped: 'frame: reason' of frames left out;
    notes: what the reader chose (layout, intrinsics source); warnings: suspicious input."""

    name: str
    format: str
    root: Path
    frames: list[Frame]
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    pose_quaternions: bool = False  # the poses were read from qx qy qz qw columns (their order is checked)
    # metres (as the frames' poses hold them) per unit of the depths to write: 1 writes metres; a COLMAP
    # model read without --scale is scaled to the network's depths and writes depths in its own units
    depth_unit_m: float = 1.0
    scale: dict | None = None  # how the poses were scaled (for summary.json), None when they were not

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def poses(self) -> list[np.ndarray]:
        """Camera-to-world 4x4 of every frame."""
        return [f.world_T_cam for f in self.frames]

    @property
    def has_depth(self) -> bool:
        return any(f.depth_path is not None for f in self.frames)

    def load_image(self, i: int) -> np.ndarray:
        """Frame i's colour image, uint8 H x W x 3 RGB."""
        from ..depth_io import read_rgb

        f = self.frames[i]
        rgb = read_rgb(f.image_path)
        return rgb if f.undistort is None else f.undistort.apply(rgb)

    def check_files(self, images: Iterable[int], depths: Iterable[int] = ()) -> tuple[int, int] | None:
        """Check the headers of frames' colour images (all of one size) and depth PNGs (16-bit,
        single channel, the images' aspect ratio) without decoding them: a bad file is reported
        before a run writes anything. Formats other than PNG and JPEG are checked when read.
        Returns the images' (W, H) when a header gave it."""
        from ..evaluation import ASPECT_TOLERANCE
        from ..image_header import check_colour_image, check_depth_png

        first: tuple[Path, int, int] | None = None
        for i in images:
            path = self.frames[i].image_path
            header = check_colour_image(path)
            if header is None:
                continue
            if first is None:
                first = (path, header.width, header.height)
            elif (header.width, header.height) != first[1:]:
                raise file_error(path, f"is {header.width}x{header.height} but {first[0].name} is "
                                       f"{first[1]}x{first[2]}; the frames of a sequence must share a size")
        for i in depths:
            path = self.frames[i].depth_path
            header = check_depth_png(path) if path is not None else None
            if header is not None and first is not None and \
                    abs(first[1] * header.height - header.width * first[2]) > ASPECT_TOLERANCE * header.width * first[2]:
                raise file_error(path, f"is {header.width}x{header.height} but the colour images are "
                                       f"{first[1]}x{first[2]}, another aspect ratio, so it cannot be scored")
        return None if first is None else first[1:]

    def load_depth(self, i: int) -> np.ndarray | None:
        """Frame i's ground-truth depth, float32 H x W metres (0 = invalid), or None without one."""
        from ..depth_io import read_depth_png

        f = self.frames[i]
        if f.depth_path is None:
            return None
        depth = read_depth_png(f.depth_path, f.depth_scale, f.depth_invalid)
        if f.undistort is not None and depth.shape[1::-1] == f.undistort.size:
            depth = f.undistort.apply(depth, nearest=True)
        return depth


def natural_key(name: str) -> list[int | str]:
    """Sort key in which 'img2' comes before 'img10'."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def is_input_image(path: Path) -> bool:
    name = path.name.lower()
    return path.is_file() and name.endswith(IMAGE_EXTS) and not name.endswith(_OUTPUT_SUFFIXES)


def list_images(folder: Path, natural: bool = True) -> list[Path]:
    """Image files directly in `folder`, in natural (else plain lexicographic) name order."""
    if not folder.is_dir():
        return []
    images = [p for p in folder.iterdir() if is_input_image(p)]
    return sorted(images, key=(lambda p: natural_key(p.name)) if natural else (lambda p: p.name))


def image_size(path: Path) -> tuple[int, int]:
    """(W, H) of an image file from its header (PNG, JPEG) or by decoding it (other formats), so a
    corrupt file gives its `MvdepthError` here. Conversion warnings come when the frames are read."""
    import warnings

    from ..depth_io import ConversionWarning, read_rgb
    from ..image_header import check_colour_image

    header = check_colour_image(path)
    if header is not None:
        return header.width, header.height
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConversionWarning)
        h, w = read_rgb(path).shape[:2]
    return w, h


def find_intrinsics(folder: Path, intrinsics: str | Path | None, candidates: tuple[str, ...],
                    first_image: Path) -> tuple[np.ndarray, str] | None:
    """K (for the first image's size) and where it came from: the argument, else the first
    candidate file in `folder`, else None."""
    size = image_size(first_image)
    if intrinsics is not None:
        return read_intrinsics(intrinsics, size), f"intrinsics: {intrinsics}"
    for name in candidates:
        if (folder / name).is_file():
            return read_intrinsics(folder / name, size), f"intrinsics: {folder / name}"
    return None


def finish(seq: Sequence) -> Sequence:
    """Refuse a sequence without frames; add the pose-unit and baseline warnings."""
    if not seq.frames:
        reasons = f" ({seq.skipped[0]})" if seq.skipped else ""
        raise MvdepthError(f"{seq.root}: no usable frames in this {seq.format} folder{reasons}")
    seen: dict[str, Path] = {}
    for f in seq.frames:
        if f.name in seen:
            raise MvdepthError(f"{seq.root}: {seen[f.name].name} and {f.image_path.name} have the same name "
                               f"{f.name!r}, so their outputs would collide; rename one")
        seen[f.name] = f.image_path
    for warning in (check_pose_units(seq.poses, seq.root), check_baseline(seq.poses, seq.root)):
        if warning:
            seq.warnings.append(warning)
    return seq
