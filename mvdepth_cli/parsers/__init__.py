"""Text formats users give: pose files (`poses`), K files (`intrinsics`), TUM lists and
trajectories with timestamp association (`tum`), over one text reader (`text`).

Every problem with a file is one `MvdepthError` naming the file and, where there is one, the line
(`file_error`); no other exception type leaves these parsers. Poses are 4x4 camera-to-world in
metres; quaternions are TUM order (qx qy qz qw). Comment lines start with `#`. The names are
re-exported here: `from mvdepth_cli.parsers import read_poses` as before.
"""
from .intrinsics import MAX_FOCAL_FRACTION, MIN_FOCAL_FRACTION, TUM_PRESET_SIZE, TUM_PRESETS, read_intrinsics
from .poses import (MAX_DT_S, MAX_TRANSLATION, POSE_FIELDS, REORTHONORMALISE_BELOW, pose_file_has_quaternions,
                    pose_from_matrix, read_pose_matrix, read_poses, rotation_deviation)
from .text import Rows, read_rows, read_text
from .tum import associate, read_trajectory, read_tum_list

__all__ = [
    "MAX_DT_S", "MAX_FOCAL_FRACTION", "MAX_TRANSLATION", "MIN_FOCAL_FRACTION", "POSE_FIELDS", "REORTHONORMALISE_BELOW",
    "Rows", "TUM_PRESETS", "TUM_PRESET_SIZE", "associate", "pose_file_has_quaternions", "pose_from_matrix",
    "read_intrinsics", "read_pose_matrix", "read_poses", "read_rows", "read_text", "read_trajectory",
    "read_tum_list", "rotation_deviation",
]
