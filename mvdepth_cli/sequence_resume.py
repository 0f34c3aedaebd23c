"""What a rerun into the same folder may reuse: a record (`RUN_STATE`) of the settings, model and
inputs the folder's frame files come from, checked before anything is written; the frames whose
files are complete; the temporary files a killed run left."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from .atomic import stale_temps, write_text
from .cameras_io import CAMERAS_JSON, TRAJECTORY_TXT, remove_folder_cameras
from .datasets import Sequence
from .outputs import OUTPUT_SUFFIXES, output_paths
from .pointcloud import POINTS_SUFFIX
from .sequence_plan import FRAMES_CSV, RUN_STATE, SUMMARY_JSON, TIMING_JSON
from .sequence_report import dump_json

# The settings that change a frame's files: outputs of a run with other values are not resumed.
OUTPUT_SETTINGS = ("min_angle_deg", "min_baseline_m", "measurements", "depth_scale", "min_confidence")


def remove_stale_temps(out_dir: Path) -> int:
    """Delete temporary files (`.NAME.XXXXXXXX.tmp`) a killed run left for outputs of ours; returns how many."""
    stale = stale_temps(out_dir, (*OUTPUT_SUFFIXES, POINTS_SUFFIX, FRAMES_CSV, SUMMARY_JSON, TIMING_JSON, RUN_STATE,
                                    CAMERAS_JSON, TRAJECTORY_TXT))
    for path in stale:
        path.unlink(missing_ok=True)
    return len(stale)


def frame_complete(out_dir: Path, stem: str, point_cloud: bool = False) -> bool:
    """True when all of a frame's files exist (each is written atomically, so existing = complete)."""
    paths = output_paths(out_dir, stem) + ([out_dir / f"{stem}{POINTS_SUFFIX}"] if point_cloud else [])
    return all(p.is_file() for p in paths)


def inputs_digest(seq: Sequence) -> str:
    """A hash of what a sequence's frames are made from: every frame's name, image file (name, size,
    modification time), pose, K and lens distortion (the undistortion's model and maps, where the
    camera has one). Another image, a corrected pose file or other intrinsics change it."""
    h = hashlib.sha256()
    lens: dict[int, bytes] = {}  # one hash per camera: frames share their camera's Undistortion
    for f in seq.frames:
        try:
            st = f.image_path.stat()
            stamp = f"{st.st_size}:{st.st_mtime_ns}"
        except OSError:
            stamp = "missing"
        h.update(f"{f.name}\0{f.image_path.name}\0{stamp}\0".encode())
        h.update(np.ascontiguousarray(f.world_T_cam, np.float64).tobytes())
        h.update(np.ascontiguousarray(f.K, np.float64).tobytes())
        if f.undistort is not None:  # pinhole frames hash as before, so their earlier runs still resume
            u = f.undistort
            if id(u) not in lens:
                lens[id(u)] = hashlib.sha256(u.model.encode() + np.ascontiguousarray(u.map_x).tobytes()
                                             + np.ascontiguousarray(u.map_y).tobytes()).digest()
            h.update(lens[id(u)])
    return h.hexdigest()[:32]


def claim_folder(out: Path, settings: dict, model: dict, inputs: str,
                 stems: list[str]) -> tuple[bool | None, str, int]:
    """Record in `out` which settings, model and inputs its frame files come from -> (same, why, removed).

    same: True when an earlier run recorded the same (its frames may be resumed), False when it
    recorded others, None when none did. Unless True, the frame files of `stems` already there are
    deleted before the new record is written (`removed` of them), so that an interrupted rerun can
    never pass an earlier run's frames off as its own (cameras.json and trajectory.txt go with them);
    why: what differs ("" when the same)."""
    # why a precision was chosen does not change the frames: an "auto" run resumes an "fp32" one
    record = {"settings": {k: settings[k] for k in OUTPUT_SETTINGS},
              "model": {k: v for k, v in model.items() if k != "precision_reason"}, "inputs": inputs}
    key = dump_json(record)
    try:
        before = (out / RUN_STATE).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        before = None
    if before == key:
        return True, "", 0
    try:
        old = json.loads(before) if before is not None else None
    except ValueError:
        old = None
    if not isinstance(old, dict):
        why = "no record of the run that made them"
    else:
        names = {"settings": "the settings", "model": "the model or method",
                 "inputs": "the inputs (images, poses or intrinsics)"}
        why = " and ".join(names[k] for k in names if old.get(k) != record[k]) + " changed"
    stale = [p for stem in stems for p in (*output_paths(out, stem), out / f"{stem}{POINTS_SUFFIX}") if p.is_file()]
    for path in stale:
        path.unlink(missing_ok=True)
    remove_folder_cameras(out)  # they described the frames just removed; the run writes its own at the end
    write_text(out / RUN_STATE, key)
    return (None if before is None else False), why, len(stale)
