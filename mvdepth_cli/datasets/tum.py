"""TUM RGB-D layout (and ICL-NUIM's TUM-compatible release): rgb.txt, depth.txt, groundtruth.txt.

Colour frames are matched to poses and to depth maps by nearest timestamp within 0.02 s, one to
one, as TUM's associate.py; colour frames without a pose are skipped and listed. Depth PNG / 5000.
"""
from __future__ import annotations

import re
from pathlib import Path

from ..errors import MvdepthError, file_error
from ..parsers import MAX_DT_S, associate, read_intrinsics, read_trajectory, read_tum_list
from .base import Frame, Sequence, finish, image_size

NAME = "tum"
DEPTH_SCALE = 5000.0
K_FILES = ("K.txt", "intrinsics.txt")  # a K file in the folder is used before the name's preset
_PRESET_IN_NAME = re.compile(r"(?:freiburg|fr)([123])(?![0-9])")


def detect(folder: Path) -> bool:
    return (folder / "rgb.txt").is_file()


def _trajectory_file(folder: Path) -> Path:
    """groundtruth.txt, else ICL-NUIM's single `*.gt.freiburg`."""
    gt = folder / "groundtruth.txt"
    if gt.is_file():
        return gt
    icl = sorted(folder.glob("*.gt.freiburg"))
    if len(icl) == 1:
        return icl[0]
    raise file_error(gt, "not found; a TUM folder needs rgb.txt, groundtruth.txt and (for ground truth) depth.txt")


def preset_from_name(folder: Path) -> str | None:
    """'fr2' for a folder named like rgbd_dataset_freiburg2_xyz, else None."""
    m = _PRESET_IN_NAME.search(folder.resolve().name.lower())
    return f"fr{m.group(1)}" if m else None


def read(folder: Path, intrinsics: str | Path | None = None) -> Sequence:
    """Read a TUM RGB-D folder; intrinsics: K file or preset, else a K.txt (intrinsics.txt) in the
    folder, else the freiburg preset of the folder name."""
    rgb = read_tum_list(folder / "rgb.txt", check_files=True)
    traj_path = _trajectory_file(folder)
    pose_ts, poses = read_trajectory(traj_path)
    notes = [f"poses: {traj_path.name}"]
    depth_names: dict[int, str] = {}
    if (folder / "depth.txt").is_file():
        depth = read_tum_list(folder / "depth.txt", check_files=True)
        matches = associate([t for t, _ in rgb], [t for t, _ in depth], MAX_DT_S)
        depth_names = {i: depth[j][1] for i, j in matches}
    else:
        notes.append("no depth.txt: frames have no ground-truth depth")

    k_file = next((folder / n for n in K_FILES if (folder / n).is_file()), None)
    spec = intrinsics if intrinsics is not None else k_file or preset_from_name(folder)
    if spec is None:
        raise MvdepthError(
            f"{folder}: no intrinsics; give --intrinsics (a K file, or fr1, fr2, fr3) or put a K.txt in the folder: "
            "the folder name does not say which freiburg camera recorded it")
    K = read_intrinsics(spec, image_size(folder / rgb[0][1]))
    how = "" if intrinsics is not None or spec == k_file else " (from the folder name)"
    notes.append(f"intrinsics: {spec}{how}")

    pose_of = dict(associate([t for t, _ in rgb], pose_ts, MAX_DT_S))
    frames, skipped = [], []
    for i, (t, name) in enumerate(rgb):
        stem = Path(name).stem
        if i not in pose_of:
            skipped.append(f"{stem}: no pose within {MAX_DT_S} s in {traj_path.name}")
            continue
        frames.append(Frame(
            name=stem, image_path=folder / name,
            depth_path=folder / depth_names[i] if i in depth_names else None,
            world_T_cam=poses[pose_of[i]], K=K.copy(), depth_scale=DEPTH_SCALE, depth_invalid=(0,),
            timestamp=t))
    if skipped:
        notes.append(f"{len(skipped)} of {len(rgb)} colour frames have no pose and are skipped")
    seq = Sequence(name=folder.resolve().name, format=NAME, root=folder, frames=frames,
                   skipped=skipped, notes=notes, pose_quaternions=True)
    return finish(seq)
