"""What a sequence run will do, decided before anything is read or written: its settings
(`SequenceConfig`), and per selected frame a `Job` (predict it, or reuse its files) or a `Skip`
(no usable measurement frame yet). Pure: poses and settings in, a `SequencePlan` out.

Selection is `selection.MeasurementSelector`, one frame at a time, and each frame's step is
`plan_frame`, so a caller fed frames one by one (a streaming mapper) decides as `sequence` does.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import MvdepthError
from .geometry import POSE_CONVENTIONS, POSE_DIRECTIONS
from .metrics import MAX_DEPTH_M, MIN_DEPTH_M
from .predictor import DEFAULT_METHOD, MIN_BASELINE_M
from .selection import MeasurementSelector

FRAMES_CSV, SUMMARY_JSON, TIMING_JSON, WORLD_PLY = "frames.csv", "summary.json", "timing.json", "sequence.points.ply"
RUN_STATE = ".mvdepth-sequence.json"  # the settings, model and inputs the folder's frame files come from


@dataclass(frozen=True)
class SequenceConfig:
    """The settings of a sequence run (the `mvdepth sequence` options; units in the names' docs).

    min_angle (deg) / min_baseline (m): what makes a new measurement frame; measurements: how many
    of the most recent ones a frame uses; every: process every N-th frame of the recording;
    weights / method / cost / device / precision: the predictor made when none is given (cost: what
    the hybrid or SGM matches, `methods.cost_options`; None: the method's own; occlusions: what the
    hybrid does with pixels no measurement frame sees, `methods.occlusion_options`; far_guard: whether
    it keeps the network's value where it refines far behind it, `methods.far_guard_options`); resume: reuse
    frames whose files are complete; point_cloud: also S.points.ply and sequence.points.ply;
    depth_scale: depth PNG units per metre; progress: a progress bar; max_frames: stop, unfinished,
    before predicting frame max_frames + 1; workers: frames predicted at once (None:
    `sequence_stream.plan_workers`); pose_convention / pose_direction: how the folder holds its
    poses; format / intrinsics: the folder's layout and a K overriding its own; images / scale: a
    COLMAP model's image folder and metres per model unit (`datasets.open_sequence`);
    min_confidence: depths of lower confidence (S.confidence.png, 0-1) are 0 in the depth PNGs and
    left out of the point clouds (0: none).
    """

    format: str = "auto"
    intrinsics: str | Path | None = None
    weights: str | Path | None = None
    method: str = DEFAULT_METHOD
    cost: str | None = None
    occlusions: str = "auto"
    far_guard: str = "auto"
    min_angle: float = 15.0
    min_baseline: float = 0.3
    measurements: int = 2
    every: int = 1
    device: str = "cpu"
    precision: str = "fp32"
    resume: bool = True
    point_cloud: bool = False
    depth_scale: float = 5000.0
    progress: bool = True
    max_frames: int | None = None
    workers: int | None = None
    pose_convention: str = "opencv"
    pose_direction: str = "c2w"
    images: str | Path | None = None
    scale: float | None = None
    min_confidence: float = 0.0

    def check(self) -> None:
        """Raise a one-line `MvdepthError` for a setting out of range."""
        checks = (("--min-angle", self.min_angle, 0 <= self.min_angle <= 180),
                  ("--min-baseline", self.min_baseline, self.min_baseline >= 0),
                  ("--measurements", self.measurements, self.measurements >= 1),
                  ("--every", self.every, self.every >= 1), ("--depth-scale", self.depth_scale, self.depth_scale > 0),
                  ("--min-confidence", self.min_confidence, 0 <= self.min_confidence <= 1))
        for name, value, ok in checks:
            if not (ok and math.isfinite(value)):
                raise MvdepthError(f"{name} {value} is out of range")
        if self.pose_convention not in POSE_CONVENTIONS or self.pose_direction not in POSE_DIRECTIONS:
            raise MvdepthError(f"pose convention must be one of {', '.join(POSE_CONVENTIONS)} and direction one of "
                               f"{', '.join(POSE_DIRECTIONS)}")

    def settings(self) -> dict:
        """The settings as summary.json records them (no paths: only the intrinsics file's name)."""
        return {"format": self.format,
                "intrinsics": None if self.intrinsics is None else Path(str(self.intrinsics)).name,
                "min_angle_deg": float(self.min_angle), "min_baseline_m": float(self.min_baseline),
                "measurements": int(self.measurements), "every": int(self.every),
                "depth_scale": float(self.depth_scale), "point_cloud": bool(self.point_cloud),
                "min_confidence": float(self.min_confidence),
                "eval_depth_range_m": [MIN_DEPTH_M, MAX_DEPTH_M]}


@dataclass(frozen=True)
class Job:
    """One frame to process: its index, its measurement frames (most recent first), whether its
    files are complete on disk (then read, not predicted), and the frames whose images it uses."""

    index: int
    meas: tuple[int, ...]
    resume: bool
    needs: tuple[int, ...]


@dataclass(frozen=True)
class Skip:
    """A selected frame left out, and why (frames.csv's note)."""

    index: int
    reason: str


def plan_frame(index: int, position: int, meas: Sequence[int], every: int) -> Job | Skip | None:
    """Frame `index` (at `position` in the recording) with measurement frames `meas`: None when
    `every` leaves it out, a `Skip` when it has no measurement frame, else a `Job` that predicts it."""
    if position % every:
        return None
    if not meas:
        return Skip(index, "no measurement frame yet" if index == 0 else
                    "its measurement frames are where it is (no baseline)")
    return Job(index, tuple(meas), False, (index, *meas))


@dataclass(frozen=True)
class SequencePlan:
    """The selected frames' steps in frame order, and the measurement frames (`keyframes`)."""

    steps: tuple[Job | Skip, ...]
    keyframes: tuple[int, ...]

    @property
    def jobs(self) -> list[Job]:
        return [s for s in self.steps if isinstance(s, Job)]

    @property
    def skips(self) -> list[Skip]:
        return [s for s in self.steps if isinstance(s, Skip)]

    @property
    def selected(self) -> list[int]:
        """The frames `every` selects (processed or skipped), in order."""
        return [s.index for s in self.steps]

    def frames_read(self) -> list[int]:
        """Every frame whose image a job uses (the processed frames and their measurement frames)."""
        return sorted({k for job in self.jobs for k in (job.index, *job.meas)})

    def resumed(self, done: Callable[[int], bool], point_cloud: bool) -> SequencePlan:
        """This plan with the jobs whose files are complete (`done(index)`) reused instead of predicted:
        they read only their own image, and only for the point clouds."""
        def step(s: Job | Skip) -> Job | Skip:
            if isinstance(s, Job) and done(s.index):
                return replace(s, resume=True, needs=(s.index,) if point_cloud else ())
            return s
        return replace(self, steps=tuple(step(s) for s in self.steps))


def plan_sequence(world_T_cams: Sequence[np.ndarray], positions: Sequence[int], config: SequenceConfig) -> SequencePlan:
    """The plan of a sequence's posed frames: poses 4x4 camera-to-world (m, OpenCV axes), each
    frame's place in the recording (frames without a pose counted), the run's settings."""
    selector = MeasurementSelector(config.min_angle, config.min_baseline, config.measurements,
                                   min_used_baseline_m=MIN_BASELINE_M)
    steps = []
    for i, (world_T_cam, position) in enumerate(zip(world_T_cams, positions)):
        if (step := plan_frame(i, position, selector.add(world_T_cam), config.every)) is not None:
            steps.append(step)
    return SequencePlan(tuple(steps), tuple(selector.keyframes))
