"""A coloured triangle mesh from an output folder of `sequence` (or `predict`): its cameras.json, the
frames' `S.invdepth.exr` (and `S.confidence.png` with `min_confidence`) fused by `tsdf.fuse`.

    mesh = fuse_folder("out/holo", voxel_m=0.02, images="examples/hololens-000-20/images")
    write_mesh_ply("mesh.ply", mesh)

Lengths (voxel, truncation, maximum depth) are given in metres and converted to the folder's units
(cameras.json's `depth_unit_m`); the mesh is in the folder's units, in the cameras' world frame.
Colours come from the frames' images (the folder has none of its own): a folder of images named by
stem (`S.png`, `S.jpg`), the input `datasets.Sequence`, or a function of the stem; without any the
mesh is grey.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from .cameras_io import CAMERAS_JSON, CameraRecord, load_cameras
from .datasets import Sequence
from .depth_io import inverse_to_depth, read_exr, read_rgb
from .depth_io.mesh import write_mesh_ply as _write_mesh_ply
from .errors import MvdepthError, file_error
from .outputs import OUTPUT_SUFFIXES
from .tsdf import DepthFrame, Mesh, fuse

INVDEPTH_SUFFIX, CONFIDENCE_SUFFIX = OUTPUT_SUFFIXES[0], ".confidence.png"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
ImageSource = str | Path | Sequence | Callable[[str], np.ndarray | None] | None

__all__ = ["Mesh", "fuse_folder", "read_confidence", "write_mesh_ply"]


def write_mesh_ply(path: str | Path, mesh: Mesh) -> Path:
    """The mesh as a binary PLY (vertex colours where it has them), written atomically."""
    return _write_mesh_ply(path, mesh.vertices, mesh.faces, mesh.colors)


def read_confidence(path: Path) -> np.ndarray:
    """A confidence PNG -> float32 (H, W) in [0, 1] (8-bit / 255, 16-bit / 65535)."""
    if not path.is_file():
        raise file_error(path, "not found: --min-confidence needs the confidence maps sequence writes beside the depth")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        raise file_error(path, "is not a single-channel 8- or 16-bit PNG confidence map")
    return raw.astype(np.float32) / (255.0 if raw.dtype == np.uint8 else 65535.0)


def _image_source(images: ImageSource) -> Callable[[str], np.ndarray | None]:
    if images is None:
        return lambda _stem: None
    if isinstance(images, Sequence):  # a sequence's frames by name (undistorted as the run read them)
        index = {f.name: i for i, f in enumerate(images.frames)}
        return lambda stem: images.load_image(index[stem]) if stem in index else None
    if callable(images):
        return images
    folder = Path(images)
    if not folder.is_dir():
        raise file_error(folder, "is not a folder of images")

    def load(stem: str) -> np.ndarray | None:
        for suffix in IMAGE_SUFFIXES:
            if (path := folder / f"{stem}{suffix}").is_file():
                return read_rgb(path)
        raise file_error(folder, f"has no image {stem}.png or {stem}.jpg for the frame {stem}")
    return load


def _depth_frame(out: Path, cam: CameraRecord, image: Callable[[str], np.ndarray | None],
                 min_confidence: float | None) -> DepthFrame:
    """One frame of the folder: depth (folder units), K, pose, colours at the depth's size, weight."""
    path = out / f"{cam.stem}{INVDEPTH_SUFFIX}"
    if not path.is_file():
        raise file_error(path, f"not found: {CAMERAS_JSON} lists the frame {cam.stem} but its depth is missing")
    depth = inverse_to_depth(read_exr(path))
    if depth.shape != (cam.height, cam.width):
        raise file_error(path, f"is {depth.shape[1]}x{depth.shape[0]} but {CAMERAS_JSON} says the frame is "
                               f"{cam.width}x{cam.height}")
    rgb = image(cam.stem)
    if rgb is not None and rgb.shape[:2] != depth.shape:
        rgb = cv2.resize(rgb, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    if min_confidence is not None:
        conf_path = out / f"{cam.stem}{CONFIDENCE_SUFFIX}"
        conf = read_confidence(conf_path)
        if conf.shape != depth.shape:
            raise file_error(conf_path, f"is {conf.shape[1]}x{conf.shape[0]}, not the depth's {cam.width}x{cam.height}")
        depth = np.where(conf >= min_confidence, depth, 0.0).astype(np.float32)
    return DepthFrame(depth, np.asarray(cam.K, np.float64), np.asarray(cam.world_T_cam, np.float64), rgb)


def fuse_folder(out_dir: str | Path, voxel_m: float = 0.02, trunc_m: float | None = None,
                max_depth_m: float = 4.0, min_confidence: float | None = None, images: ImageSource = None,
                device: str = "cpu", min_views: int = 2) -> Mesh:
    """TSDF fusion of an output folder's depth maps -> Mesh (see the module docstring).

    voxel_m: voxel edge (m); trunc_m: truncation distance (m; None: 4 voxels); max_depth_m: depths
    beyond it are left out (m); min_confidence: pixels of lower confidence (0-1, `S.confidence.png`)
    left out; images: the frames' colours; device: torch device of the voxel grid (cpu, cuda);
    min_views: frames that must observe a voxel for it to be meshed."""
    out = Path(out_dir)
    if not out.is_dir():
        raise file_error(out, "is not a folder (give the --out folder of mvdepth sequence)")
    if not (voxel_m > 0 and np.isfinite(voxel_m)):
        raise MvdepthError(f"--voxel must be a positive number of metres, got {voxel_m}")
    if trunc_m is not None and not trunc_m > 0:
        raise MvdepthError(f"--trunc must be a positive number of metres, got {trunc_m}")
    if min_confidence is not None and not 0 <= min_confidence <= 1:
        raise MvdepthError(f"--min-confidence must be within 0-1, got {min_confidence}")
    cameras = load_cameras(out / CAMERAS_JSON)
    if not cameras.frames:
        raise file_error(out / CAMERAS_JSON, "lists no frames: nothing to fuse")
    unit, image = cameras.depth_unit_m, _image_source(images)

    def frames() -> Iterator[DepthFrame]:
        for cam in cameras.frames:
            yield _depth_frame(out, cam, image, min_confidence)

    if min_views < 1:
        raise MvdepthError(f"--min-views must be at least 1, got {min_views}")
    return fuse(frames, voxel_m / unit, None if trunc_m is None else trunc_m / unit, max_depth_m / unit, device,
                min_views=min_views)
