"""K files (9 numbers or fx fy cx cy) and the TUM RGB-D presets; errors name the file and line."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..errors import MvdepthError, MvdepthWarning, file_error
from ..geometry import make_K
from .text import number, read_rows

# Published freiburg calibrations (fx, fy, cx, cy) of the 640x480 TUM RGB-D colour images.
TUM_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}
TUM_PRESET_SIZE = (640, 480)
MIN_FOCAL_FRACTION, MAX_FOCAL_FRACTION = 20.0, 100.0  # focal length in (size / 20, size * 100) px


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
    values = np.asarray([number(tok, spec, line) for line, tok in tokens])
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
