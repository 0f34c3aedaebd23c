"""Which earlier frames each frame's cost volume uses.

`MeasurementSelector` / `select_measurement_frames`: the paper's system (section 5, thresholds of
section 6.2), one frame at a time / over a whole sequence.
`protocol_measurement_frames`: the project's accuracy protocol (shared/data/README.md).
Poses are 4x4 camera-to-world in metres; angles are between optical axes (paper Eq. 4), baselines
between camera centres (Eq. 5).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import MvdepthError
from .geometry import baseline_m, view_angle_deg


class MeasurementSelector:
    """The paper's measurement-frame selection, one frame at a time (what `sequence` and a streaming
    caller share): `add(world_T_cam)` gives the new frame's measurement frames (the `n_measurements`
    most recent before it, most recent first, those nearer than `min_used_baseline_m` left out), then
    makes it a measurement frame itself when it is the first or its view angle (deg) or baseline (m)
    to the last one reaches `min_angle_deg` / `min_baseline_m` (>=). Holds only the measurement
    frames' poses; `keyframes` lists their indices (frames counted from 0 in the order added)."""

    def __init__(self, min_angle_deg: float = 15.0, min_baseline_m: float = 0.3, n_measurements: int = 2,
                 min_used_baseline_m: float = 0.0) -> None:
        if n_measurements < 1:
            raise MvdepthError(f"the number of measurement frames must be at least 1, not {n_measurements}")
        self.min_angle_deg, self.min_baseline_m = min_angle_deg, min_baseline_m
        self.n_measurements, self.min_used_baseline_m = n_measurements, min_used_baseline_m
        self.keyframes: list[int] = []
        self._key_poses: list[np.ndarray] = []
        self._n_frames = 0

    def add(self, world_T_cam: np.ndarray) -> list[int]:
        """The next frame's measurement frames (indices of earlier frames); [] while there is none."""
        usable: list[int] = []
        for k in range(len(self.keyframes) - 1, -1, -1):
            if len(usable) == self.n_measurements:
                break
            if baseline_m(self._key_poses[k], world_T_cam) >= self.min_used_baseline_m:
                usable.append(self.keyframes[k])
        last = self._key_poses[-1] if self._key_poses else None
        if last is None or (view_angle_deg(last, world_T_cam) >= self.min_angle_deg
                            or baseline_m(last, world_T_cam) >= self.min_baseline_m):
            self.keyframes.append(self._n_frames)
            self._key_poses.append(world_T_cam)
        self._n_frames += 1
        return usable


def measurement_keyframes(world_T_cams: Sequence[np.ndarray], min_angle_deg: float = 15.0,
                          min_baseline_m: float = 0.3) -> list[int]:
    """Indices of the measurement frames: frame 0, then each frame whose view angle or baseline to
    the last measurement frame reaches its threshold (>=)."""
    selector = MeasurementSelector(min_angle_deg, min_baseline_m)
    for world_T_cam in world_T_cams:
        selector.add(world_T_cam)
    return selector.keyframes


def select_measurement_frames(world_T_cams: Sequence[np.ndarray], min_angle_deg: float = 15.0,
                              min_baseline_m: float = 0.3, n_measurements: int = 2,
                              min_used_baseline_m: float = 0.0) -> list[list[int]]:
    """For every frame, the `n_measurements` most recent measurement frames strictly before it,
    most recent first (empty for frame 0, which has none yet): `MeasurementSelector` over all frames.

    min_used_baseline_m: leave out measurement frames nearer than this to the frame (e.g. a camera
    still standing where the first frame was); 0 keeps the paper's rule.
    """
    selector = MeasurementSelector(min_angle_deg, min_baseline_m, n_measurements, min_used_baseline_m)
    return [selector.add(world_T_cam) for world_T_cam in world_T_cams]


def _protocol_pick(centres_n3: np.ndarray, axes_n3: np.ndarray, target: int, min_distance_m: float,
                   max_angle_deg: float) -> int | None:
    """Latest frame j < target whose centre is >= min_distance_m from target's and whose optical
    axis is within max_angle_deg of target's."""
    dist = np.linalg.norm(centres_n3[:target] - centres_n3[target], axis=1)
    cos = np.clip(axes_n3[:target] @ axes_n3[target], -1.0, 1.0)
    ok = np.flatnonzero((dist >= min_distance_m) & (np.degrees(np.arccos(cos)) <= max_angle_deg))
    return int(ok[-1]) if len(ok) else None


def protocol_measurement_frames(world_T_cams: Sequence[np.ndarray], every: int = 5, min_distance_m: float = 0.10,
                                max_angle_deg: float = 30.0) -> list[tuple[int, list[int]]]:
    """(reference, [m] or [m, m2]) per the accuracy protocol.

    References: every `every`-th frame starting at the first frame that has a measurement frame
    (later ones without one are left out). m: the latest earlier frame >= min_distance_m away with
    its optical axis within max_angle_deg; m2: picked from before m by the same rule relative to m.
    """
    if every < 1:
        raise MvdepthError(f"the reference frame step must be at least 1, not {every}")
    n = len(world_T_cams)
    poses = np.asarray(world_T_cams, dtype=np.float64).reshape(n, 4, 4)
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]  # camera centres; optical axes (z) in the world
    first = next((r for r in range(n)
                  if _protocol_pick(centres, axes, r, min_distance_m, max_angle_deg) is not None), None)
    if first is None:
        return []
    out: list[tuple[int, list[int]]] = []
    for ref in range(first, n, every):
        m = _protocol_pick(centres, axes, ref, min_distance_m, max_angle_deg)
        if m is None:
            continue
        m2 = _protocol_pick(centres, axes, m, min_distance_m, max_angle_deg)
        out.append((ref, [m] if m2 is None else [m, m2]))
    return out
