"""COLMAP model folder (text or binary), read through pycolmap: `sparse/0`, `sparse` or the model folder
itself (cameras, images, points3D .txt or .bin), its images in `images/` beside it (or `images=`).

COLMAP poses are world-to-camera in OpenCV axes (turned into camera-to-world here) and of unknown
scale. With `scale` (metres per model unit) they are scaled to metres and depths come out in metres.
Without it they are scaled internally so that the median depth of the model's 3D points (as its
images see them) is `TARGET_MEDIAN_DEPTH_M`, mid-range of the depths the network was trained on, and
the depths are written back in the model's own units (`Sequence.depth_unit_m`). Distorted camera
models are undistorted to their pinhole part (`undistort.colmap_undistortion`); principal points
move from COLMAP's pixel convention to ours (-0.5 px). Frames are in natural order of image name.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..errors import MvdepthError, MvdepthWarning, file_error
from ..undistort import PINHOLE_MODELS, colmap_pinhole_K, colmap_undistortion
from .base import Frame, Sequence, finish, image_size, natural_key
from .colmap_text import check_text_model

NAME = "colmap"
OPTIONS = ("images", "scale")  # open_sequence's options this reader takes
EXTRA = "pip install 'mvdepth[colmap]'"
# the generated training views have median depths of 1-4 m (synthetic.cameras.reference_pose)
TARGET_MEDIAN_DEPTH_M = 2.5
_KINDS = {".bin": "binary", ".txt": "text"}


def _model_kind(folder: Path) -> str | None:
    """".bin" or ".txt" when `folder` holds a COLMAP model of that kind (binary first), else None."""
    for ext in _KINDS:
        if all((folder / f"{name}{ext}").is_file() for name in ("cameras", "images")):
            return ext
    return None


def model_folder(folder: Path) -> Path | None:
    """sparse/0, sparse or the folder itself: the first that holds a COLMAP model."""
    for candidate in (folder / "sparse" / "0", folder / "sparse", folder):
        if _model_kind(candidate):
            return candidate
    return None


def detect(folder: Path) -> bool:
    return model_folder(folder) is not None


def _pycolmap():  # noqa: ANN202 - the module
    try:
        import pycolmap  # noqa: PLC0415
    except ImportError:
        raise MvdepthError(f"reading COLMAP models needs pycolmap, an optional extra: {EXTRA}") from None
    return pycolmap


def _value(obj: object, name: str) -> object:
    """An attribute that is a method in some pycolmap versions and a property in others."""
    value = getattr(obj, name)
    return value() if callable(value) else value


def load_model(model: Path):  # noqa: ANN201 - a pycolmap.Reconstruction
    """The reconstruction in `model`; a malformed model is a one-line error naming its file."""
    pycolmap = _pycolmap()
    ext = _model_kind(model)
    if ext == ".txt":
        n_params = {m: len(pycolmap.Camera.create_from_model_name(1, m, 1.0, 1, 1).params)
                    for m in pycolmap.CameraModelId.__members__ if m != "INVALID"}
        check_text_model(model, n_params)
    rec = pycolmap.Reconstruction()
    try:
        (rec.read_binary if ext == ".bin" else rec.read_text)(str(model))
    except (ValueError, RuntimeError, IndexError) as e:
        why = str(e).split("\n")[0].split("] ", 1)[-1][:160]
        files = ", ".join(p.name for p in sorted(model.glob(f"*{ext}")))
        raise file_error(model, f"is not a readable COLMAP {_KINDS[ext]} model ({files}): pycolmap says: {why}") \
            from None
    return rec


def _image_root(folder: Path, model: Path, images: str | Path | None, name: str) -> Path:
    """The folder the model's image names are relative to: `images`, else images/ beside the model."""
    if images is not None:
        root = Path(images)
        if not root.is_dir():
            raise file_error(root, "--images: not a folder")
        if not (root / name).is_file():
            raise file_error(root, f"--images: the model's image {name} is not in this folder")
        return root
    candidates = dict.fromkeys([folder / "images", model / "images", model.parent / "images",
                                model.parent.parent / "images", folder])
    for root in candidates:
        if (root / name).is_file():
            return root
    raise MvdepthError(f"{model}: the model's images (e.g. {name}) are not in {', '.join(map(str, candidates))}; "
                       "give --images")


def _cam_from_world(image) -> np.ndarray:  # noqa: ANN001 - a pycolmap.Image
    T = np.eye(4)
    T[:3] = np.asarray(_value(image, "cam_from_world").matrix(), np.float64)
    return T


def median_point_depth(rec) -> float | None:  # noqa: ANN001 - a pycolmap.Reconstruction
    """Median depth (model units) of the 3D points over every registered image that observes them."""
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    depths = []
    for image in rec.images.values():
        if not _value(image, "has_pose"):
            continue
        seen = [xyz[p.point3D_id] for p in image.points2D if p.has_point3D() and p.point3D_id in xyz]
        if seen:
            cam_T_world = _cam_from_world(image)
            depths.append((np.asarray(seen) @ cam_T_world[:3, :3].T + cam_T_world[:3, 3])[:, 2])
    z = np.concatenate(depths) if depths else np.zeros(0)
    z = z[np.isfinite(z) & (z > 0)]
    return float(np.median(z)) if z.size else None


def _cameras(rec, frames_images: list, root: Path, notes: list[str]) -> dict:  # noqa: ANN001
    """camera id -> (K, Undistortion or None) for the cameras of the images, each checked against
    its first image's size (rescaled to it when the aspect ratio is the same)."""
    out: dict = {}
    for image in frames_images:
        if image.camera_id in out:
            continue
        camera = rec.cameras[image.camera_id]
        if _value(camera, "is_spherical") or not list(camera.focal_length_idxs()):
            raise MvdepthError(f"{root}: COLMAP camera {image.camera_id} is {camera.model.name}, not a perspective "
                               "camera; only perspective models can be undistorted to pinhole")
        w, h = image_size(root / image.name)
        if (w, h) != (camera.width, camera.height):
            if abs(w * camera.height - h * camera.width) > 0.01 * w * camera.height:
                raise file_error(root / image.name, f"is {w}x{h} but COLMAP camera {image.camera_id} is "
                                                    f"{camera.width}x{camera.height}, another aspect ratio")
            camera.rescale(w, h)
            notes.append(f"COLMAP camera {image.camera_id} rescaled to the images' {w}x{h}")
        if camera.model.name in PINHOLE_MODELS:
            out[image.camera_id] = (colmap_pinhole_K(camera), None)
        else:
            undistortion = colmap_undistortion(camera)
            out[image.camera_id] = (undistortion.K, undistortion)
            notes.append(f"COLMAP camera {image.camera_id} ({camera.model.name}: {' '.join(f'{v:.6g}' for v in camera.params)}) "
                         "undistorted to pinhole (same size, focal length and principal point)")
    return out


def _scale(rec, model: Path, scale: float | None) -> tuple[float, float, dict, str]:  # noqa: ANN001
    """(metres per model unit, metres per written depth unit, summary entry, note)."""
    median = median_point_depth(rec)
    if scale is not None:
        return scale, 1.0, {"metres_per_unit": scale, "source": "--scale", "depth_unit": "m",
                            "median_point_depth_units": median}, \
            f"COLMAP model units: {scale:g} m each (--scale); depths are written in metres"
    if median is None:
        warnings.warn(f"{model}: the COLMAP model has no 3D points seen by its images to choose a scale from: its "
                      "units are taken as metres; give --scale (metres per model unit)", MvdepthWarning, stacklevel=3)
        return 1.0, 1.0, {"metres_per_unit": 1.0, "source": "none (no 3D points)", "depth_unit": "m",
                          "median_point_depth_units": None}, "COLMAP model units taken as metres"
    s = TARGET_MEDIAN_DEPTH_M / median
    return s, s, {"metres_per_unit": s, "source": "median depth of the model's 3D points",
                  "target_median_depth_m": TARGET_MEDIAN_DEPTH_M, "median_point_depth_units": median,
                  "depth_unit": "model units"}, \
        (f"COLMAP model of unknown scale: scaled by {s:.4g} internally (median 3D point depth {median:.4g} units "
         f"-> {TARGET_MEDIAN_DEPTH_M:g} m); depths are written in the model's own units (give --scale, metres per "
         "unit, for metres)")


def read(folder: Path, intrinsics: str | Path | None = None, images: str | Path | None = None,
         scale: float | None = None) -> Sequence:
    """Read a COLMAP model folder (see the module docstring); its registered images are the frames."""
    if intrinsics is not None:
        raise MvdepthError(f"{folder}: a COLMAP model holds its own cameras; --intrinsics is not used with it")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise MvdepthError(f"--scale {scale} must be a positive number of metres per model unit")
    model = model_folder(folder)
    if model is None:
        raise MvdepthError(f"{folder}: no COLMAP model (cameras, images, points3D .bin or .txt) in sparse/0, "
                           "sparse or the folder itself")
    rec = load_model(model)
    registered = sorted((im for im in rec.images.values() if _value(im, "has_pose")),
                        key=lambda im: natural_key(im.name))
    if not registered:
        raise file_error(model, "the COLMAP model has no registered images")
    root = _image_root(folder, model, images, registered[0].name)
    notes = [f"COLMAP {_KINDS[_model_kind(model)]} model: {model}", f"images: {root}"]
    others = sorted(p.name for p in model.parent.iterdir() if p != model and p.is_dir() and _model_kind(p)) \
        if model.name == "0" else []
    if others:
        notes.append(f"other models beside it not used: {', '.join(others)} (give the one to use as FOLDER)")
    present, skipped = [], []
    for image in registered:
        (present if (root / image.name).is_file() else skipped).append(image)
    skipped_names = [f"{Path(im.name).with_suffix('').as_posix()}: image {im.name} not found in {root}"
                     for im in skipped]
    cameras = _cameras(rec, present, root, notes)
    metres_per_unit, depth_unit_m, scale_info, note = _scale(rec, model, scale)
    notes.append(note)
    frames = []
    for image in present:
        world_T_cam = np.linalg.inv(_cam_from_world(image))
        world_T_cam[:3, 3] *= metres_per_unit
        K, undistortion = cameras[image.camera_id]
        frames.append(Frame(name=Path(image.name).with_suffix("").as_posix().replace("/", "_"),
                            image_path=root / image.name, depth_path=None, world_T_cam=world_T_cam,
                            K=K.copy(), undistort=undistortion))
    if skipped:
        notes.append(f"{len(skipped)} of {len(registered)} registered images are not in {root} and are skipped")
    return finish(Sequence(name=folder.resolve().name, format=NAME, root=folder, frames=frames, skipped=skipped_names,
                           notes=notes, depth_unit_m=depth_unit_m, scale=scale_info))
