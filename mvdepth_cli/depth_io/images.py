"""Colour images in and out: any OpenCV-readable image -> uint8 H x W x 3 RGB; RGB -> PNG."""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np

from ..atomic import write_bytes
from ..errors import MvdepthWarning, file_error, one_line
from ..image_header import header_from_bytes
from .files import read_file_bytes


class ConversionWarning(MvdepthWarning):
    """An input was converted to what the tool expects (16-bit to 8-bit, greyscale to RGB)."""


EXIF_ORIENTATIONS = {2: "mirrored", 3: "rotated 180 degrees", 4: "flipped upside down",
                     5: "mirrored and rotated 90 degrees", 6: "rotated 90 degrees clockwise",
                     7: "mirrored and rotated 90 degrees clockwise", 8: "rotated 90 degrees counter-clockwise"}


def decode_image(path: Path) -> np.ndarray:
    """Decode any OpenCV-readable image unchanged (bit depth, channels; BGR order; no EXIF rotation)."""
    data = read_file_bytes(path)
    # The header check refuses cut-off files (libjpeg pads a cut-off JPEG with grey and only prints
    # a warning) and images too large to decode, with the same rules as a sequence's preflight.
    header = header_from_bytes(path, data)
    if header is not None and header.orientation != 1:
        warnings.warn(f"{path}: its EXIF orientation ({header.orientation}: {EXIF_ORIENTATIONS[header.orientation]} for "
                      f"display) is ignored: the image is used as stored, {header.width}x{header.height}, and the "
                      "intrinsics must describe it so", ConversionWarning, stacklevel=3)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise file_error(path, f"not a readable image ({one_line(e)[:160]})") from None
    if image is None or image.size == 0:
        raise file_error(path, "not a readable image (corrupt, truncated or not an image file)")
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """Colour image -> uint8 H x W x 3 RGB. 16-bit is scaled to 8-bit and greyscale replicated to
    three channels (each with a `ConversionWarning`); alpha is dropped."""
    path = Path(path)
    image = decode_image(path)
    if image.dtype == np.uint16:
        warnings.warn(f"{path}: converted 16-bit to 8-bit", ConversionWarning, stacklevel=2)
        image = np.round(image / 257.0).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise file_error(path, f"unsupported pixel type {image.dtype} for a colour image")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        warnings.warn(f"{path}: greyscale image replicated to 3 channels", ConversionWarning, stacklevel=2)
        return np.ascontiguousarray(np.repeat(image[:, :, None], 3, axis=2))
    if image.shape[2] == 4:
        image = image[:, :, :3]
    if image.shape[2] != 3:
        raise file_error(path, f"unsupported image with {image.shape[2]} channels")
    return np.ascontiguousarray(image[:, :, ::-1])


def encode(ext: str, image: np.ndarray) -> bytes:
    """An image in OpenCV's layout (BGR colour, or one channel) encoded by OpenCV as `ext` (".png")."""
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.dtype} {image.shape} image as {ext}")
    return buf.tobytes()


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an image in OpenCV's layout (BGR colour, or one channel) as PNG, atomically."""
    write_bytes(path, lambda: encode(".png", image))


def write_png_rgb(path: str | Path, rgb: np.ndarray) -> None:
    """Write uint8 H x W x 3 RGB as PNG, atomically."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    write_png(path, np.ascontiguousarray(rgb[:, :, ::-1]))
