"""Middlebury 2014 stereo pairs (MiddEval3 layout): `im0.png` (left, the reference), `im1.png`
(right), `disp0GT.pfm` (left disparity in pixels, `inf` unknown), `calib.txt` (`cam0`, `cam1` 3x3 K,
`doffs`, `baseline` in millimetres).

Posed as the rest of the tool wants it: the left camera at the origin, the right one at +baseline
along the left camera's x axis with the same orientation (camera-to-world translation (b, 0, 0) m);
depth = baseline_m * fx / (disparity + doffs) with fx of `cam0`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..depth_io import read_pfm, read_rgb
from ..errors import file_error

FILES = ("im0.png", "im1.png", "calib.txt")


@dataclass
class StereoPair:
    """One rectified pair; poses camera-to-world (m), K per image at its own size, depth_m float32
    (H, W) of the reference, 0 where unknown."""

    name: str
    ref_rgb: np.ndarray
    meas_rgb: np.ndarray
    K_ref: np.ndarray
    K_meas: np.ndarray
    world_T_ref: np.ndarray
    world_T_meas: np.ndarray
    depth_m: np.ndarray


def detect(folder: Path) -> bool:
    return all((folder / f).is_file() for f in FILES)


def _matrix(path: Path, text: str, key: str) -> np.ndarray:
    m = re.search(rf"^\s*{key}\s*=\s*\[([^\]]*)\]", text, re.MULTILINE)
    if m is None:
        raise file_error(path, f"no '{key}=[...]' line")
    try:
        values = [float(v) for v in m.group(1).replace(";", " ").split()]
    except ValueError:
        raise file_error(path, f"'{key}' holds something that is not a number") from None
    if len(values) != 9:
        raise file_error(path, f"'{key}' has {len(values)} numbers, expected 9 (a 3x3 K)")
    K = np.array(values, np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise file_error(path, f"'{key}' has a focal length that is not positive")
    return K


def _number(path: Path, text: str, key: str) -> float:
    m = re.search(rf"^\s*{key}\s*=\s*(\S+)", text, re.MULTILINE)
    if m is None:
        raise file_error(path, f"no '{key}=' line")
    try:
        return float(m.group(1))
    except ValueError:
        raise file_error(path, f"'{key}' is not a number: {m.group(1)!r}") from None


def read_calib(path: Path) -> tuple[np.ndarray, np.ndarray, float, float]:
    """calib.txt -> (K of cam0, K of cam1, doffs in px, baseline in m)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise file_error(path, f"cannot read: {e.strerror or e}") from None
    baseline_mm = _number(path, text, "baseline")
    if not baseline_mm > 0:
        raise file_error(path, f"baseline must be positive, got {baseline_mm}")
    return _matrix(path, text, "cam0"), _matrix(path, text, "cam1"), _number(path, text, "doffs"), baseline_mm / 1000.0


def read_pair(folder: str | Path) -> StereoPair:
    """Read one Middlebury pair folder; ground truth from disp0GT.pfm where it exists (else all 0)."""
    folder = Path(folder)
    for f in FILES:
        if not (folder / f).is_file():
            raise file_error(folder / f, "file not found (a Middlebury pair needs im0.png, im1.png, calib.txt)")
    K0, K1, doffs, baseline = read_calib(folder / "calib.txt")
    ref, meas = read_rgb(folder / "im0.png"), read_rgb(folder / "im1.png")
    depth = np.zeros(ref.shape[:2], np.float32)
    gt_path = folder / "disp0GT.pfm"
    if gt_path.is_file():
        disp = read_pfm(gt_path)
        if disp.shape != ref.shape[:2]:
            raise file_error(gt_path, f"disparity is {disp.shape[1]}x{disp.shape[0]}, the image "
                                      f"{ref.shape[1]}x{ref.shape[0]}")
        with np.errstate(divide="ignore", invalid="ignore"):
            z = baseline * K0[0, 0] / (disp.astype(np.float64) + doffs)
        depth = np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)
    world_T_meas = np.eye(4)
    world_T_meas[0, 3] = baseline
    return StereoPair(folder.resolve().name, ref, meas, K0, K1, np.eye(4), world_T_meas, depth)


def read_pairs(root: str | Path) -> list[StereoPair]:
    """Every pair folder directly under `root` (sorted by name), or `root` itself if it is one."""
    root = Path(root)
    if detect(root):
        return [read_pair(root)]
    folders = sorted(p for p in root.iterdir() if p.is_dir() and detect(p)) if root.is_dir() else []
    if not folders:
        raise file_error(root, "no Middlebury pair folders (im0.png, im1.png, calib.txt) found")
    return [read_pair(p) for p in folders]
