"""What a sequence run keeps of each frame, in frame order (`FrameRecorder`): its frames.csv row
(staged in a temporary file until the run is complete), its metrics against ground truth, its
points in the sequence's cloud, whether its depth lies mostly at one end of the model's range,
and the time each of these took; and the task that writes a predicted frame's files.

frames.csv has one row per selected frame: frame, index (its place in the recording, frames left
out for want of a pose counted), status (done | skipped), note (why skipped), then per measurement
frame its name, baseline (m) and view angle (deg), then `metrics.FRAME_KEYS` where the folder has
ground-truth depth (prediction resized to it, nearest; valid 0.1-50 m).
"""
from __future__ import annotations

import csv
import functools
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .atomic import StagedFile
from .cameras_io import CameraRecord, camera_units, frame_timestamp, image_reference, write_folder_cameras
from .confidence import confidence_codes, masked_inverse_depth
from .datasets import Sequence
from .depth_io import PlyStream, inverse_to_depth, read_exr, write_ply
from .errors import MvdepthError, file_error
from .evaluation import align_pair
from .geometry import baseline_m, view_angle_deg
from .metrics import FRAME_KEYS, MAX_DEPTH_M, MIN_DEPTH_M, depth_metrics
from .outputs import output_paths, write_frame_outputs
from .pointcloud import POINTS_SUFFIX, frame_points, world_points
from .sanity import SATURATED_FRACTION, saturated_fractions
from .sequence_plan import FRAMES_CSV, WORLD_PLY, Job, SequenceConfig, SequencePlan, Skip
from .sequence_report import STAGES, mean_of_rows
from .sequence_stream import InFlight


class StagedCsv:
    """A CSV written row by row to a hidden temporary file beside `path` (`atomic.StagedFile`);
    `commit` renames it over `path`, `discard` removes it. Write errors name `path`."""

    def __init__(self, path: Path, header: list[str]) -> None:
        self._staged = StagedFile(path, text=True)
        self._writer = csv.writer(self._staged, lineterminator="\n")
        self.writerow(header)

    def writerow(self, row: list[str]) -> None:
        self._writer.writerow(row)

    def commit(self) -> None:
        self._staged.commit()

    def discard(self) -> None:
        self._staged.discard()


def _fmt(value: float | None, spec: str = ".6g") -> str:
    return format(value, spec) if value is not None and math.isfinite(value) else ""


def position(seq: Sequence, i: int) -> int:
    """Frame i's place in the recording (frames a reader left out, e.g. without a pose, counted)."""
    at = seq.frames[i].position
    return i if at is None else at


def csv_header(n_meas: int, scored: bool) -> list[str]:
    cols = ["frame", "index", "status", "note"]
    for k in range(1, n_meas + 1):
        cols += [f"measurement_{k}", f"baseline_{k}_m", f"angle_{k}_deg"]
    return cols + (list(FRAME_KEYS) if scored else [])


def csv_row(seq: Sequence, i: int, meas: tuple[int, ...], n_meas: int, scored: bool, note: str = "",
            metrics: dict[str, float] | None = None) -> list[str]:
    """Frame i's frames.csv row: `note` says why it was skipped (then no measurement frames)."""
    T = seq.frames[i].world_T_cam
    row = [seq.frames[i].name, str(position(seq, i)), "skipped" if note else "done", note]
    for k in range(n_meas):
        if k < len(meas):
            T_m = seq.frames[meas[k]].world_T_cam
            row += [seq.frames[meas[k]].name, _fmt(baseline_m(T, T_m), ".4f"), _fmt(view_angle_deg(T, T_m), ".3f")]
        else:
            row += ["", "", ""]
    if scored:
        row += [""] * len(FRAME_KEYS) if metrics is None else \
            [_fmt(metrics[k]) if k != "n_pixels" else str(int(metrics[k])) for k in FRAME_KEYS]
    return row


def score(seq: Sequence, i: int, inv_depth: np.ndarray, gt_depth: np.ndarray) -> dict[str, float]:
    """Metrics of frame i: prediction resized to the ground truth (nearest), valid gt 0.1-50 m."""
    pred = inverse_to_depth(inv_depth)
    try:
        pred, gt = align_pair(pred, gt_depth, "pred-to-gt")
    except MvdepthError:
        (ph, pw), (gh, gw) = pred.shape, gt_depth.shape
        raise file_error(seq.frames[i].depth_path, f"is {gw}x{gh} but its image is {pw}x{ph}, another aspect "
                                                    "ratio, so it cannot be scored") from None
    return depth_metrics(pred, gt, min_depth=MIN_DEPTH_M, max_depth=MAX_DEPTH_M)


def write_frame_files(out: Path, name: str, inv: np.ndarray, rgb: np.ndarray, K: np.ndarray, depth_scale: float,
                      point_cloud: bool, clipped: list[str], confidence: np.ndarray | None = None,
                      min_confidence: float = 0.0) -> None:
    """A frame's files (run by the `Writer` thread): all of them or none. Appends `name` to
    `clipped` when its depth PNG has depths that do not fit uint16. Depths of confidence below
    `min_confidence` are left out of the depth PNG and the frame's points."""
    ply = out / f"{name}{POINTS_SUFFIX}"
    if point_cloud:  # before the EXR, whose presence marks a complete frame
        codes = None if confidence is None else confidence_codes(confidence)
        write_ply(ply, *frame_points(masked_inverse_depth(inv, codes, min_confidence), rgb, K))
    try:
        if write_frame_outputs(out, name, inv, depth_scale, confidence, min_confidence).n_clipped > 0:
            clipped.append(name)
    except BaseException:
        if point_cloud:  # write_frame_outputs removes its own files
            ply.unlink(missing_ok=True)
        raise


class FrameRecorder:
    """Takes each settled frame in frame order (`record`) and keeps what the run reports of it;
    frames.csv and sequence.points.ply are staged until `commit` (or dropped by `discard`).

    Tallies: `n_predicted`, `n_resumed`, `n_saturated` (depth maps mostly at one end of the
    `near_m`-`far_m` range the model resolves), `clipped` (frames whose depth PNG lost depths),
    `stage_s` (seconds per `STAGES` entry; "write" is the writer's, filled by the caller)."""

    def __init__(self, seq: Sequence, plan: SequencePlan, config: SequenceConfig, out: Path, near_m: float,
                 far_m: float, on_frame: Callable[[], object] = lambda: None) -> None:
        self.seq, self.config, self.out, self.near_m, self.far_m = seq, config, out, near_m, far_m
        self.on_frame = on_frame
        self.scored = seq.has_depth
        self.rows_nk = np.full((len(plan.jobs), len(FRAME_KEYS)), np.nan)
        self.has_gt = np.zeros(len(plan.jobs), dtype=bool)
        self.stage_s = dict.fromkeys(STAGES, 0.0)
        self.n_predicted = self.n_resumed = self.n_saturated = 0
        self.clipped: list[str] = []
        self._n_jobs = 0
        self._sizes: list[tuple[int, int, int]] = []  # (frame index, W, H) of the frames recorded: cameras.json
        self._rows = StagedCsv(out / FRAMES_CSV, csv_header(config.measurements, self.scored))
        try:
            self._world = PlyStream(out / WORLD_PLY) if config.point_cloud else None
        except BaseException:
            self._rows.discard()
            raise

    def write_task(self, frame: InFlight) -> Callable[[], None]:
        """The task that writes a predicted frame's files (for the writer thread), in the units the
        sequence's depths are written in (`Sequence.depth_unit_m` metres; 1/m unless a model's own)."""
        f, unit = self.seq.frames[frame.step.index], self.seq.depth_unit_m
        inv = frame.inv_depth * unit if unit != 1.0 else frame.inv_depth
        return functools.partial(write_frame_files, self.out, f.name, inv, frame.rgb, f.K,
                                 self.config.depth_scale, self.config.point_cloud, self.clipped, frame.confidence,
                                 self.config.min_confidence)

    def record(self, frame: InFlight) -> None:
        """A settled frame: its row, and for a job its metrics, points and tallies."""
        step = frame.step
        if isinstance(step, Skip):
            self._rows.writerow(csv_row(self.seq, step.index, (), self.config.measurements, self.scored,
                                        note=step.reason))
            return
        self._record_job(step, frame)
        self._n_jobs += 1
        self.on_frame()

    def _record_job(self, job: Job, frame: InFlight) -> None:
        inv, n, unit = frame.inv_depth, self._n_jobs, self.seq.depth_unit_m
        self._sizes.append((job.index, inv.shape[1], inv.shape[0]))
        if frame.timings is None and unit != 1.0:
            inv = inv / unit  # a resumed frame's EXR holds the written units
        self.stage_s["wait"] += frame.wait_s
        self.stage_s["load"] += frame.item.load_s
        if frame.timings is not None:
            self.stage_s["cost_volume"] += frame.timings["cost_volume_ms"] / 1e3
            self.stage_s["network"] += frame.timings["network_ms"] / 1e3
            self.n_predicted += 1
        else:
            self.n_resumed += 1
        self.n_saturated += max(saturated_fractions(inv, self.near_m, self.far_m)) > SATURATED_FRACTION
        t0 = time.perf_counter()
        metrics = None
        if frame.item.gt_depth is not None:
            metrics = score(self.seq, job.index, inv, frame.item.gt_depth)
            self.rows_nk[n] = [metrics[k] for k in FRAME_KEYS]
            self.has_gt[n] = True
        t1 = time.perf_counter()
        if self._world is not None:
            f = self.seq.frames[job.index]
            codes = None if frame.confidence is None else confidence_codes(frame.confidence)
            points_n3, colours_n3 = world_points(masked_inverse_depth(inv, codes, self.config.min_confidence),
                                                 frame.rgb, f.K, f.world_T_cam)
            self._world.add(points_n3 / unit if unit != 1.0 else points_n3, colours_n3)
        self.stage_s["metrics"] += t1 - t0
        self.stage_s["points"] += time.perf_counter() - t1
        self._rows.writerow(csv_row(self.seq, job.index, job.meas, self.config.measurements, self.scored,
                                    metrics=metrics))

    @property
    def n_with_gt(self) -> int:
        return int(self.has_gt.sum())

    def mean_metrics(self) -> dict[str, float] | None:
        """The mean metrics over the frames with ground truth (None without any)."""
        return mean_of_rows(self.rows_nk[self.has_gt]) if self.has_gt.any() else None

    def cameras(self) -> list[CameraRecord]:
        """The cameras of the frames whose depth is in the folder, in frame order: those recorded, and
        those an earlier run of the same settings, model and inputs made under another `every`
        (`claim_folder` removes the frame files of any other run). Translations in the units the
        depths are written in (over `Sequence.depth_unit_m`), K at the size of their depth maps."""
        unit, records, sizes = self.seq.depth_unit_m, [], list(self._sizes)
        recorded = {i for i, _, _ in sizes}
        for i, f in enumerate(self.seq.frames):
            exr = output_paths(self.out, f.name)[0]  # written last: a complete frame
            if i not in recorded and exr.is_file():
                h, w = read_exr(exr).shape
                sizes.append((i, w, h))
        for i, w, h in sorted(sizes):
            f = self.seq.frames[i]
            world_T_cam = np.array(f.world_T_cam, np.float64)
            world_T_cam[:3, 3] /= unit
            records.append(CameraRecord(f.name, w, h, np.array(f.K, np.float64), world_T_cam,
                                        frame_timestamp(f.name, position(self.seq, i), f.timestamp),
                                        image=image_reference(f.image_path, self.out),
                                        undistorted=f.undistort is not None))
        return records

    def commit(self) -> None:
        """Write frames.csv, sequence.points.ply, cameras.json and trajectory.txt in place (every frame recorded)."""
        self._rows.commit()
        write_folder_cameras(self.out, self.cameras(), camera_units(self.seq.depth_unit_m), self.seq.depth_unit_m)
        if self._world is not None:
            self._world.close()

    def discard(self) -> None:
        """Drop the staged frames.csv and cloud: the folder keeps only whole frames' files."""
        self._rows.discard()
        if self._world is not None:
            self._world.discard()
