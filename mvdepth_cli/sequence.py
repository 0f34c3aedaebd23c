"""The monocular depth system over a posed sequence (paper sections 5 and 6.2): `run_sequence`.

For every `every`-th frame with a usable measurement frame it writes `S.invdepth.exr`, `S.depth.png`,
`S.preview.png` (and `S.points.ply` with point clouds), then `frames.csv` and `summary.json`, which
depend only on the inputs and settings, and `timing.json`. A run, in its parts:

1. open: the folder's reader (`datasets.open_sequence`), poses brought to OpenCV camera-to-world;
2. plan (`sequence_plan.plan_sequence`, pure): measurement frames, and per selected frame a `Job`
   or a `Skip`;
3. checks before anything is written: the header of every image and depth file the plan reads
   (`Sequence.check_files`), the views' overlap, the pose reading (`sanity`);
4. claim the output folder (an OS lock; `sequence_resume`: the record of what its frame files come
   from, stale frames and temporary files removed) and mark the jobs whose files are complete;
5. execute (`sequence_stream.OrderedExecutor`): inputs read ahead, `workers` frames predicted at
   once, settled in frame order into a `sequence_record.FrameRecorder` (CSV row, metrics, points),
   files written behind, frames.csv and the cloud committed at the end;
6. report (`sequence_report`): summary.json and timing.json.

Memory does not grow with the length of the sequence beyond the reader's frame list (the executor
holds at most `QUEUE_SIZE` frames read ahead and the images of measurement frames still to be used;
frames.csv rows and world points are streamed to hidden temporary files; a frame's metrics are 13
numbers). Resume: a frame whose files all exist (each is written atomically) is not predicted
again; its metrics and points are recomputed from its EXR, so the final files equal an
uninterrupted run's.
"""
from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .atomic import write_text
from .datasets import Sequence, open_sequence
from .depth_io import ConversionWarning
from .errors import DepthPngRangeWarning, MvdepthWarning, NoBaselineWarning
from .geometry import to_opencv_c2w
from .outputs import ensure_out_dir, folder_lock, png_range_note
from .methods import cost_options, far_guard_options, occlusion_options
from .predictor import Predictor
from .sanity import check_pose_reading, check_sequence_overlap
from .sequence_plan import (FRAMES_CSV, RUN_STATE, SUMMARY_JSON, TIMING_JSON, WORLD_PLY, Job, SequenceConfig,
                            SequencePlan, plan_sequence)
from .sequence_record import FrameRecorder, position
from .sequence_report import build_summary, build_timing, dump_json, mean_of_rows, model_info
from .sequence_resume import claim_folder, frame_complete, inputs_digest, remove_stale_temps
from .sequence_stream import FrameSink, OrderedExecutor, plan_workers
from .sequence_threads import QUEUE_SIZE, Prefetcher

__all__ = ["FRAMES_CSV", "QUEUE_SIZE", "RUN_STATE", "SUMMARY_JSON", "TIMING_JSON", "WORLD_PLY", "Job", "Prefetcher",
           "SequenceConfig", "SequenceResult", "frame_complete", "inputs_digest", "mean_of_rows",
           "remove_stale_temps", "run_sequence"]


@dataclass
class SequenceResult:
    """What `run_sequence` did. summary / timing: the contents of summary.json / timing.json.
    complete is False when `max_frames` stopped the run (then frames.csv, summary.json, timing.json
    and sequence.points.ply are not written, as after an interruption)."""

    out_dir: Path
    layout: str
    n_predicted: int
    n_resumed: int
    skipped: list[tuple[str, str]]  # (frame, reason): no pose, or no usable measurement frame
    metrics: dict[str, float] | None
    summary: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    complete: bool = True


def run_sequence(folder: str | Path, out_dir: str | Path, config: SequenceConfig | None = None, *,
                 predictor: Predictor | None = None, log: Callable[[str], None] | None = None,
                 on_frame: Callable[[], object] | None = None,
                 wrap_sink: Callable[[FrameSink, Sequence], FrameSink] | None = None,
                 **settings: object) -> SequenceResult:
    """Depth maps of a posed sequence folder into `out_dir` (see the module docstring).

    config: the run's settings (`SequenceConfig`); `settings`, its fields as keywords
    (`run_sequence(folder, out, method="sgm", every=2)`), replace those of `config`. Measurement
    frames follow the paper: frame 0, then each frame whose view angle (deg) or baseline (m) to the
    last one reaches `min_angle` / `min_baseline`; a frame uses the `measurements` most recent ones
    before it (those at its own position left out). `predictor`: reuse a loaded one (then the
    config's weights / method / device / precision are ignored). `log`: gets the reader's notes.
    `on_frame`: called once per processed frame (predicted or resumed), e.g. for a caller's progress
    bar. `wrap_sink(recorder, seq)`: a `FrameSink` around the run's recorder, made when the frames
    start (`live_view.ViewSink`: the rerun view). The files do not depend on `workers`.
    """
    t_start = time.perf_counter()
    config = replace(config or SequenceConfig(), **settings)
    config.check()
    say = log or (lambda _msg: None)
    seq, raw_poses = _open(folder, config, say)
    plan = plan_sequence(seq.poses, [position(seq, i) for i in range(len(seq))], config)
    _check_inputs(seq, raw_poses, plan, config)
    predictor = predictor or Predictor(weights=config.weights, device=config.device, precision=config.precision,
                                       method=config.method, **cost_options(config.method, config.cost),
                                       **occlusion_options(config.method, config.occlusions),
                                       **far_guard_options(config.method, config.far_guard))
    model = model_info(predictor)
    out = ensure_out_dir(Path(out_dir))
    with folder_lock(out):  # one run at a time writes into a folder (an OS lock: released on death)
        if n_stale := remove_stale_temps(out):
            say(f"removed {n_stale} temporary files left by an interrupted run in {out}")
        t_setup = time.perf_counter()
        plan = _claim(out, seq, plan, config, model, say)
        recorder, complete, write_s = _execute(out, seq, plan, config, predictor, on_frame, wrap_sink)
        skipped = _reader_skipped(seq) + [(seq.frames[s.index].name, s.reason) for s in plan.skips]
        if not complete:
            return SequenceResult(out, seq.format, recorder.n_predicted, recorder.n_resumed, skipped, None,
                                  notes=seq.notes, warnings=seq.warnings, complete=False)
        recorder.stage_s["write"] = write_s
        _warn_after(out, recorder, len(plan.jobs), config.depth_scale)
        mean = recorder.mean_metrics()
        summary = build_summary(seq, plan, skipped, config.settings(), model, recorder.n_with_gt, mean)
        write_text(out / SUMMARY_JSON, dump_json(summary))
        loop_s = time.perf_counter() - t_setup
        timing = build_timing(len(plan.jobs), recorder.n_predicted, recorder.n_resumed, recorder.n_with_gt,
                              config.point_cloud, recorder.stage_s, t_setup - t_start, loop_s,
                              time.perf_counter() - t_start, str(predictor.device), predictor.method)
        write_text(out / TIMING_JSON, dump_json(timing))
        return SequenceResult(out, seq.format, recorder.n_predicted, recorder.n_resumed, skipped, mean, summary,
                              timing, seq.notes, seq.warnings)


def _open(folder: str | Path, config: SequenceConfig, say: Callable[[str], None]) -> tuple[Sequence, list[np.ndarray]]:
    """The folder's sequence, poses made OpenCV camera-to-world -> (sequence, the poses as read)."""
    seq = open_sequence(folder, config.format, config.intrinsics, images=config.images, scale=config.scale)
    raw_poses = [f.world_T_cam for f in seq.frames]
    for f in seq.frames:  # how the folder holds its poses, before anything else
        f.world_T_cam = to_opencv_c2w(f.world_T_cam, config.pose_convention, config.pose_direction)
    for note in seq.notes:
        say(note)
    for message in seq.warnings:
        warnings.warn(message, MvdepthWarning, stacklevel=3)
    return seq, raw_poses


def _check_inputs(seq: Sequence, raw_poses: list[np.ndarray], plan: SequencePlan, config: SequenceConfig) -> None:
    """Before anything is written: every file the run reads (headers only: fast), the views' overlap,
    and whether the images agree with the poses as given or with another reading of them."""
    jobs = plan.jobs
    size = seq.check_files(plan.frames_read(), [job.index for job in jobs])
    pairs = [(job.index, job.meas[0]) for job in jobs]
    if size and (message := check_sequence_overlap(seq.poses, seq.frames[0].K, size, pairs, seq.root)):
        warnings.warn(message, MvdepthWarning, stacklevel=3)
    if not pairs:
        return
    probes = [pairs[k] for k in sorted({0, len(pairs) // 2, len(pairs) - 1})]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConversionWarning)  # said once when the frames are read
        views = [(seq.load_image(r), seq.load_image(m), seq.frames[r].K, seq.frames[m].K) for r, m in probes]
    if message := check_pose_reading(views, [(raw_poses[r], raw_poses[m]) for r, m in probes],
                                     config.pose_convention, config.pose_direction, seq.root,
                                     quaternions=seq.pose_quaternions):
        warnings.warn(message, MvdepthWarning, stacklevel=3)


def _claim(out: Path, seq: Sequence, plan: SequencePlan, config: SequenceConfig, model: dict,
           say: Callable[[str], None]) -> SequencePlan:
    """Record what the folder's frame files will come from; the plan with the jobs whose files are
    complete (and were made by the same settings, model and inputs) reused."""
    # every frame's files, not only the selected ones': also those a run with another --every made
    same_as_before, why, n_removed = claim_folder(out, config.settings(), model, inputs_digest(seq),
                                                  [f.name for f in seq.frames])
    if n_removed:
        say(f"{out}: {why} since its {n_removed} frame files were made: removed them, recomputing every frame")
    if config.resume and same_as_before:
        plan = plan.resumed(lambda i: frame_complete(out, seq.frames[i].name, config.point_cloud), config.point_cloud)
    first = next((job.needs[0] for job in plan.jobs if job.needs), None)
    if first is not None:
        seq.load_image(first)  # conversion warnings (greyscale, 16-bit) once here, not once per frame
    return plan


def _execute(out: Path, seq: Sequence, plan: SequencePlan, config: SequenceConfig, predictor: Predictor,
             on_frame: Callable[[], object] | None = None,
             wrap_sink: Callable[[FrameSink, Sequence], FrameSink] | None = None) -> tuple[FrameRecorder, bool, float]:
    """Every step of the plan through the executor into a recorder -> (recorder, complete, write s)."""
    workers, threads = plan_workers(predictor.device, config.workers)

    def predict(job: Job, ref_rgb: np.ndarray, meas_rgbs: list[np.ndarray],
                threads_each: int | None) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        frame, meas = seq.frames[job.index], [seq.frames[m] for m in job.meas]
        return predictor.predict_with_confidence(ref_rgb, meas_rgbs, [frame.K] + [f.K for f in meas],
                                                 frame.world_T_cam, [f.world_T_cam for f in meas], threads_each)

    near_m, far_m = predictor.settings.min_depth, predictor.settings.max_depth
    executor = OrderedExecutor(seq, plan.steps, out, predict, workers, threads, config.max_frames)
    with tqdm(total=len(plan.jobs), unit="frame", desc=seq.name, disable=not config.progress, file=sys.stderr) as bar:
        recorder = FrameRecorder(seq, plan, config, out, near_m, far_m,
                                 on_frame=lambda: (bar.update(1), on_frame and on_frame()))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=ConversionWarning)
            warnings.simplefilter("ignore", NoBaselineWarning)  # the plan names frames without a baseline
            complete = executor.run(recorder if wrap_sink is None else wrap_sink(recorder, seq))
    return recorder, complete, executor.write_s


def _reader_skipped(seq: Sequence) -> list[tuple[str, str]]:
    """The frames the reader left out (e.g. without a pose) as (frame, reason)."""
    return [tuple(s.split(": ", 1)) if ": " in s else (s, "skipped by the reader") for s in seq.skipped]


def _warn_after(out: Path, recorder: FrameRecorder, n_jobs: int, depth_scale: float) -> None:
    """What the finished run's depth maps say about the inputs: mostly at one end of the model's
    range, or depths the uint16 PNGs could not hold."""
    if recorder.n_saturated > n_jobs / 2:
        warnings.warn(f"{out}: {recorder.n_saturated} of {n_jobs} depth maps lie mostly at one end of the "
                      f"{recorder.near_m:g}-{recorder.far_m:g} m the model resolves: the scene may be beyond that "
                      "range, the poses in another unit than metres, or the baselines too small", MvdepthWarning,
                      stacklevel=3)
    if n_clipped_frames := len(recorder.clipped):
        warnings.warn(f"{out}: {n_clipped_frames} depth PNGs have pixels with depths {png_range_note(depth_scale)}, "
                      "written as 0 (invalid); the EXRs keep them", DepthPngRangeWarning, stacklevel=3)
