"""The monocular depth system over a posed sequence (paper sections 5 and 6.2): `run_sequence`.

For every `every`-th frame with a usable measurement frame it writes `S.invdepth.exr`, `S.depth.png`,
`S.preview.png` (and `S.points.ply` with point clouds), then `frames.csv` and `summary.json`, which
depend only on the inputs and settings, and `timing.json`. frames.csv has one row per selected frame
in order: frame, index (its place in the recording, frames left out for want of a pose counted), status (done | skipped), note (why skipped), then
per measurement frame its name, baseline (m) and view angle (deg), then `metrics.FRAME_KEYS` where
the folder has ground-truth depth (prediction resized to it, nearest; valid 0.1-50 m).

Before anything is written, the header of every image and depth file the run reads is checked
(`Sequence.check_files`), so a bad file stops the run at once. Memory does not grow with the length
of the sequence beyond the reader's frame list: a background thread (`sequence_stream.Prefetcher`)
reads at most `QUEUE_SIZE` frames ahead of inference, `workers` frames are predicted at once
(`sequence_stream.FrameWorkers`; at most one more waits for a worker) and settled in frame order,
only the images of measurement frames still to be used are held, frames.csv rows and world points
are streamed to hidden temporary files, and a frame's metrics are 13 numbers. Resume: a frame
whose files all exist (each is written atomically) is not predicted again; its metrics and points
are recomputed from its EXR, so the final files equal an uninterrupted run's. `RUN_STATE` records
the settings and model the frame files come from, so a run with others recomputes them; temporary
files of a killed run are removed.
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .atomic import stale_temps
from .checkpoint import DEFAULT_WEIGHTS
from .datasets import Sequence, open_sequence
from .depth_io import ConversionWarning, inverse_to_depth, write_ply, write_text
from .errors import MvdepthError, MvdepthWarning, file_error
from .evaluation import align_pair
from .geometry import POSE_CONVENTIONS, POSE_DIRECTIONS, baseline_m, to_opencv_c2w, view_angle_deg
from .metrics import FRAME_KEYS, MAX_DEPTH_M, MIN_DEPTH_M, depth_metrics
from .outputs import OUTPUT_SUFFIXES, ensure_out_dir, folder_lock, output_paths, png_range_note, write_frame_outputs
from .pointcloud import POINTS_SUFFIX, PlyStream, frame_points, world_points
from .predictor import DEFAULT_METHOD, MIN_BASELINE_M, NETWORK_METHODS, Predictor
from .sanity import SATURATED_FRACTION, check_pose_reading, check_sequence_overlap, saturated_fractions
from .selection import measurement_keyframes, select_measurement_frames
from .sequence_stream import (QUEUE_SIZE, FrameWorkers, Job, Loaded, Prefetcher, StagedCsv,  # noqa: F401 (QUEUE_SIZE)
                              Writer, plan_workers)

FRAMES_CSV, SUMMARY_JSON, TIMING_JSON, WORLD_PLY = "frames.csv", "summary.json", "timing.json", "sequence.points.ply"
RUN_STATE = ".mvdepth-sequence.json"  # the settings and model the folder's frame files come from (resume guard)
STAGES = ("load", "wait", "cost_volume", "network", "write", "metrics", "points")
# The settings that change a frame's files: outputs of a run with other values are not resumed.
_OUTPUT_SETTINGS = ("min_angle_deg", "min_baseline_m", "measurements", "depth_scale")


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


@dataclass
class _InFlight:
    """A frame between reading and settling: its job index `n`, inputs, image and prediction (None
    when resumed from its files); or, with no job, a skipped frame's frames.csv row."""

    n: int = -1
    job: Job | None = None
    item: Loaded | None = None
    rgb: np.ndarray | None = None
    future: Future | None = None
    row: list[str] | None = None

    def ready(self) -> bool:
        return self.future is None or self.future.done()


class _Stopped(BaseException):
    """`max_frames` reached: leave every staged file unrenamed, as a kill would."""


def remove_stale_temps(out_dir: Path) -> int:
    """Delete temporary files (`.NAME.XXXXXXXX.tmp`) a killed run left for outputs of ours; returns how many."""
    stale = stale_temps(out_dir, (*OUTPUT_SUFFIXES, POINTS_SUFFIX, FRAMES_CSV, SUMMARY_JSON, TIMING_JSON, RUN_STATE))
    for path in stale:
        path.unlink(missing_ok=True)
    return len(stale)


def frame_complete(out_dir: Path, stem: str, point_cloud: bool = False) -> bool:
    """True when all of a frame's files exist (each is written atomically, so existing = complete)."""
    paths = output_paths(out_dir, stem) + ([out_dir / f"{stem}{POINTS_SUFFIX}"] if point_cloud else [])
    return all(p.is_file() for p in paths)


def _fmt(value: float | None, spec: str = ".6g") -> str:
    return format(value, spec) if value is not None and math.isfinite(value) else ""


def _json_safe(obj):  # noqa: ANN001, ANN202 - JSON-like values
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _dump(obj: dict) -> str:
    return json.dumps(_json_safe(obj), indent=2, allow_nan=False) + "\n"


def mean_of_rows(rows_nk: np.ndarray) -> dict[str, float]:
    """`metrics.mean_metrics` of per-frame rows of `FRAME_KEYS` values (one row per scored frame)."""
    out: dict[str, float] = {}
    for j, key in enumerate(FRAME_KEYS[:-1]):  # ERROR_KEYS and density
        col = rows_nk[:, j]
        col = col[np.isfinite(col)]
        out[key] = float(col.mean()) if col.size else float("nan")
    out["n_frames"] = int(np.isfinite(rows_nk[:, FRAME_KEYS.index("density")]).sum())
    out["n_pixels"] = int(rows_nk[:, -1].sum())
    return out


def _model_info(predictor: Predictor, weights: str | Path | None, own_predictor: bool) -> dict:
    """What produced the depth maps, without paths: method, weights file name and hash, settings."""
    s = predictor.settings
    info: dict = {"method": predictor.method}
    if predictor.method in NETWORK_METHODS:
        path = Path(weights) if weights is not None else (DEFAULT_WEIGHTS if own_predictor else None)
        digest = None
        if path is not None and path.is_file():
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            digest = h.hexdigest()[:16]
        info.update(weights=None if path is None else ("default" if path == DEFAULT_WEIGHTS else path.name),
                    weights_sha256=digest, source=s.source, width=s.width, cost_rank=s.cost_rank,
                    precision=predictor.precision,
                    precision_reason=predictor.precision_reason)
        if predictor.method == "hybrid":
            info.update(predictor.hybrid_info())
    elif predictor.method == "sgm":
        info.update(sgm_p1=predictor.sgm_p1, sgm_p2=predictor.sgm_p2)
    else:
        info.update(box=predictor.box)
    info.update(n_planes=s.n_planes, plane_depth_range_m=[s.min_depth, s.max_depth],
                net_size_px=[predictor.net_width, predictor.net_height])
    return info


def inputs_digest(seq: Sequence) -> str:
    """A hash of what a sequence's frames are made from: every frame's name, image file (name, size,
    modification time), pose and K. Another image, a corrected pose file or other intrinsics change it."""
    h = hashlib.sha256()
    for f in seq.frames:
        try:
            st = f.image_path.stat()
            stamp = f"{st.st_size}:{st.st_mtime_ns}"
        except OSError:
            stamp = "missing"
        h.update(f"{f.name}\0{f.image_path.name}\0{stamp}\0".encode())
        h.update(np.ascontiguousarray(f.world_T_cam, np.float64).tobytes())
        h.update(np.ascontiguousarray(f.K, np.float64).tobytes())
    return h.hexdigest()[:32]


def _claim_folder(out: Path, settings: dict, model: dict, inputs: str,
                  stems: list[str]) -> tuple[bool | None, str, int]:
    """Record in `out` which settings, model and inputs its frame files come from -> (same, why, removed).

    same: True when an earlier run recorded the same (its frames may be resumed), False when it
    recorded others, None when none did. Unless True, the frame files of `stems` already there are
    deleted before the new record is written (`removed` of them), so that an interrupted rerun can
    never pass an earlier run's frames off as its own; why: what differs ("" when the same)."""
    # why a precision was chosen does not change the frames: an "auto" run resumes an "fp32" one
    record = {"settings": {k: settings[k] for k in _OUTPUT_SETTINGS},
              "model": {k: v for k, v in model.items() if k != "precision_reason"}, "inputs": inputs}
    key = _dump(record)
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
    write_text(out / RUN_STATE, key)
    return (None if before is None else False), why, len(stale)


def _score(seq: Sequence, i: int, inv_depth: np.ndarray, gt_depth: np.ndarray) -> dict[str, float]:
    """Metrics of frame i: prediction resized to the ground truth (nearest), valid gt 0.1-50 m."""
    pred = inverse_to_depth(inv_depth)
    try:
        pred, gt = align_pair(pred, gt_depth, "pred-to-gt")
    except MvdepthError:
        (ph, pw), (gh, gw) = pred.shape, gt_depth.shape
        raise file_error(seq.frames[i].depth_path, f"is {gw}x{gh} but its image is {pw}x{ph}, another aspect "
                                                    "ratio, so it cannot be scored") from None
    return depth_metrics(pred, gt, min_depth=MIN_DEPTH_M, max_depth=MAX_DEPTH_M)


def _csv_header(n_meas: int, scored: bool) -> list[str]:
    cols = ["frame", "index", "status", "note"]
    for k in range(1, n_meas + 1):
        cols += [f"measurement_{k}", f"baseline_{k}_m", f"angle_{k}_deg"]
    return cols + (list(FRAME_KEYS) if scored else [])


def _position(seq: Sequence, i: int) -> int:
    """Frame i's place in the recording (frames a reader left out, e.g. without a pose, counted)."""
    position = seq.frames[i].position
    return i if position is None else position


def _csv_row(seq: Sequence, i: int, meas: list[int], n_meas: int, scored: bool, note: str = "",
             metrics: dict[str, float] | None = None) -> list[str]:
    T = seq.frames[i].world_T_cam
    row = [seq.frames[i].name, str(_position(seq, i)), "skipped" if note else "done", note]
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


def _write_frame(out: Path, name: str, inv: np.ndarray, rgb: np.ndarray, K: np.ndarray, depth_scale: float,
                 point_cloud: bool, clipped: list[str]) -> None:
    """A frame's files (run by the `Writer` thread): all of them or none."""
    ply = out / f"{name}{POINTS_SUFFIX}"
    if point_cloud:  # before the EXR, whose presence marks a complete frame
        write_ply(ply, *frame_points(inv, rgb, K))
    try:
        if write_frame_outputs(out, name, inv, depth_scale).n_clipped > 0:
            clipped.append(name)
    except BaseException:
        if point_cloud:  # write_frame_outputs removes its own files
            ply.unlink(missing_ok=True)
        raise


def _check_settings(min_angle: float, min_baseline: float, measurements: int, every: int, depth_scale: float) -> None:
    checks = (("--min-angle", min_angle, 0 <= min_angle <= 180), ("--min-baseline", min_baseline, min_baseline >= 0),
              ("--measurements", measurements, measurements >= 1), ("--every", every, every >= 1),
              ("--depth-scale", depth_scale, depth_scale > 0))
    for name, value, ok in checks:
        if not (ok and math.isfinite(value)):
            raise MvdepthError(f"{name} {value} is out of range")


def run_sequence(folder: str | Path, out_dir: str | Path, format: str = "auto", intrinsics: str | Path | None = None,
                 weights: str | Path | None = None, method: str = DEFAULT_METHOD, min_angle: float = 15.0,
                 min_baseline: float = 0.3, measurements: int = 2, every: int = 1, device: str = "cpu",
                 precision: str = "fp32", resume: bool = True, point_cloud: bool = False, depth_scale: float = 5000.0,
                 progress: bool = True, predictor: Predictor | None = None, max_frames: int | None = None,
                 log: Callable[[str], None] | None = None, workers: int | None = None,
                 pose_convention: str = "opencv", pose_direction: str = "c2w", images: str | Path | None = None,
                 scale: float | None = None) -> SequenceResult:
    """Depth maps of a posed sequence folder into `out_dir` (see the module docstring).

    Measurement frames follow the paper: frame 0, then each frame whose view angle (deg) or baseline
    (m) to the last one reaches `min_angle` / `min_baseline`; a frame uses the `measurements` most
    recent ones before it (those at its own position left out). `every`: process every N-th frame.
    `predictor`: reuse a loaded one (then weights/method/device/precision are ignored). `log`: gets
    the reader's notes. `max_frames`: stop before predicting frame max_frames + 1, unfinished.
    `workers`: frames predicted at once (None = `sequence_stream.plan_workers`' choice: 2 on a CPU
    with 2+ threads, each with half of torch's threads, which are restored afterwards; 1 on a GPU).
    The files do not depend on it. `images`, `scale`: a COLMAP model's image folder and metres per
    model unit (`datasets.open_sequence`); depths are written in the units `Sequence.depth_unit_m` says.
    """
    t_start = time.perf_counter()
    _check_settings(min_angle, min_baseline, measurements, every, depth_scale)
    say = log or (lambda _msg: None)
    if pose_convention not in POSE_CONVENTIONS or pose_direction not in POSE_DIRECTIONS:
        raise MvdepthError(f"pose convention must be one of {', '.join(POSE_CONVENTIONS)} and direction one of "
                           f"{', '.join(POSE_DIRECTIONS)}")
    seq = open_sequence(folder, format, intrinsics, images=images, scale=scale)
    unit = seq.depth_unit_m  # metres per unit of the written depths (1 unless a model's own units)
    raw_poses = [f.world_T_cam for f in seq.frames]
    for f in seq.frames:  # how the folder holds its poses, before anything else
        f.world_T_cam = to_opencv_c2w(f.world_T_cam, pose_convention, pose_direction)
    for note in seq.notes:
        say(note)
    for message in seq.warnings:
        warnings.warn(message, MvdepthWarning, stacklevel=2)
    keyframes = measurement_keyframes(seq.poses, min_angle, min_baseline)
    meas_of = select_measurement_frames(seq.poses, min_angle, min_baseline, measurements,
                                        min_used_baseline_m=MIN_BASELINE_M)
    selected = [i for i in range(len(seq)) if _position(seq, i) % every == 0]  # every N-th of the recording
    processed = [i for i in selected if meas_of[i]]
    # every file the run reads is checked before anything is written (headers only: fast)
    size = seq.check_files(sorted({k for i in processed for k in (i, *meas_of[i])}), processed)
    pairs = [(i, meas_of[i][0]) for i in processed]
    if size and (message := check_sequence_overlap(seq.poses, seq.frames[0].K, size, pairs, seq.root)):
        warnings.warn(message, MvdepthWarning, stacklevel=2)
    if pairs:  # do the images agree with the poses as given, or with another reading of them?
        probes = [pairs[k] for k in sorted({0, len(pairs) // 2, len(pairs) - 1})]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConversionWarning)  # said once when the frames are read
            views = [(seq.load_image(r), seq.load_image(m), seq.frames[r].K, seq.frames[m].K) for r, m in probes]
        if message := check_pose_reading(views, [(raw_poses[r], raw_poses[m]) for r, m in probes], pose_convention,
                                         pose_direction, seq.root, quaternions=seq.pose_quaternions):
            warnings.warn(message, MvdepthWarning, stacklevel=2)
    own_predictor = predictor is None
    predictor = predictor or Predictor(weights=weights, device=device, precision=precision, method=method)
    out = ensure_out_dir(Path(out_dir))
    with folder_lock(out):  # one run at a time writes into a folder (an OS lock: released on death)
        if n_stale := remove_stale_temps(out):
            say(f"removed {n_stale} temporary files left by an interrupted run in {out}")
        t_setup = time.perf_counter()

        settings = {"format": format, "intrinsics": None if intrinsics is None else Path(str(intrinsics)).name,
                    "min_angle_deg": float(min_angle), "min_baseline_m": float(min_baseline),
                    "measurements": int(measurements), "every": int(every), "depth_scale": float(depth_scale),
                    "point_cloud": bool(point_cloud),
                    "eval_depth_range_m": [MIN_DEPTH_M, MAX_DEPTH_M]}
        model = _model_info(predictor, weights, own_predictor)
        same_as_before, why, n_removed = _claim_folder(out, settings, model, inputs_digest(seq),
                                                       [seq.frames[i].name for i in selected])
        if n_removed:
            say(f"{out}: {why} since its {n_removed} frame files were made: removed them, recomputing every frame")
        resume = resume and bool(same_as_before)
        jobs: list[Job] = []
        for i in selected:
            if meas_of[i]:
                done = resume and frame_complete(out, seq.frames[i].name, point_cloud)
                jobs.append(Job(i, tuple(meas_of[i]), done, ((i,) if point_cloud else ()) if done else (i, *meas_of[i])))
        scored = seq.has_depth
        first = next((j.needs[0] for j in jobs if j.needs), None)
        if first is not None:
            seq.load_image(first)  # conversion warnings (greyscale, 16-bit) once here, not once per frame

        skipped = [tuple(s.split(": ", 1)) if ": " in s else (s, "skipped by the reader") for s in seq.skipped]
        rows_nk = np.full((len(jobs), len(FRAME_KEYS)), np.nan)
        has_gt = np.zeros(len(jobs), dtype=bool)
        stage_s = dict.fromkeys(STAGES, 0.0)
        n_pred = n_resumed = n_saturated = n_submitted = 0
        near_m, far_m = predictor.settings.min_depth, predictor.settings.max_depth
        bar = tqdm(total=len(jobs), unit="frame", desc=seq.name, disable=not progress, file=sys.stderr)
        loader = Prefetcher(seq, jobs, out)
        images: dict[int, np.ndarray] = {}  # the images of frames a later job still uses
        in_flight: deque[_InFlight] = deque()  # frames read (and predicting), settled in frame order
        rows: StagedCsv | None = None
        world: PlyStream | None = None
        n_workers, threads_each = plan_workers(predictor.device, workers)
        writer = Writer()
        pool = FrameWorkers(n_workers, threads_each)  # from here on, `finally` restores torch's threads
        clipped: list[str] = []  # frames whose depth PNG has pixels too far for uint16 (from the writer)

        def settle() -> None:
            """The oldest frame in flight: hand its files to the writer, score it, write its row."""
            nonlocal n_pred, n_resumed, n_saturated
            f = in_flight.popleft()
            if f.job is None:
                rows.writerow(f.row)
                return
            frame = seq.frames[f.job.index]
            if f.future is not None:
                inv, t_ms = f.future.result()
                stage_s["cost_volume"] += t_ms["cost_volume_ms"] / 1e3
                stage_s["network"] += t_ms["network_ms"] / 1e3
                writer.submit(functools.partial(_write_frame, out, frame.name, inv * unit if unit != 1.0 else inv,
                                                f.rgb, frame.K, depth_scale, point_cloud, clipped))
                n_pred += 1
            else:
                inv = f.item.inv_depth / unit if unit != 1.0 else f.item.inv_depth  # its EXR holds written units
                n_resumed += 1
            n_saturated += max(saturated_fractions(inv, near_m, far_m)) > SATURATED_FRACTION
            t3 = time.perf_counter()
            metrics = None
            if f.item.gt_depth is not None:
                metrics = _score(seq, f.job.index, inv, f.item.gt_depth)
                rows_nk[f.n] = [metrics[k] for k in FRAME_KEYS]
                has_gt[f.n] = True
            t4 = time.perf_counter()
            if world is not None:
                points_n3, colours_n3 = world_points(inv, f.rgb, frame.K, frame.world_T_cam)
                world.add(points_n3 / unit if unit != 1.0 else points_n3, colours_n3)
            stage_s["metrics"] += t4 - t3
            stage_s["points"] += time.perf_counter() - t4
            rows.writerow(_csv_row(seq, f.job.index, list(f.job.meas), measurements, scored, metrics=metrics))
            bar.update(1)

        try:
            rows = StagedCsv(out / FRAMES_CSV, _csv_header(measurements, scored))
            world = PlyStream(out / WORLD_PLY) if point_cloud else None
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", category=ConversionWarning)
                warnings.filterwarnings("ignore", message=".*no baseline.*", category=MvdepthWarning)
                loader.start()
                n = 0
                for i in selected:
                    if not meas_of[i]:
                        why = ("no measurement frame yet" if i == 0 else
                               "its measurement frames are where it is (no baseline)")
                        skipped.append((seq.frames[i].name, why))
                        in_flight.append(_InFlight(row=_csv_row(seq, i, [], measurements, scored, note=why)))
                    else:
                        job = jobs[n]
                        if not job.resume and max_frames is not None and n_submitted >= max_frames:
                            while in_flight:
                                settle()
                            raise _Stopped
                        t0 = time.perf_counter()
                        item = loader.get()
                        stage_s["wait"] += time.perf_counter() - t0
                        stage_s["load"] += item.load_s
                        images.update(item.images)
                        future = None
                        if item.inv_depth is None:
                            frame = seq.frames[i]
                            future = pool.submit(predictor.predict_timed, images[i], [images[m] for m in job.meas],
                                                 [frame.K] + [seq.frames[m].K for m in job.meas], frame.world_T_cam,
                                                 [seq.frames[m].world_T_cam for m in job.meas], threads_each)
                            n_submitted += 1
                        in_flight.append(_InFlight(n, job, item, images.get(i), future))
                        for k in item.release:
                            images.pop(k, None)
                        n += 1
                    # settle what is ready; wait for the oldest prediction once every worker is busy and
                    # one more is queued (so that settling a frame here never leaves a worker idle)
                    while in_flight and (in_flight[0].ready() or
                                         sum(f.future is not None for f in in_flight) > n_workers):
                        settle()
                while in_flight:
                    settle()
            pool.close()
            writer.finish()  # every frame's files are on disk before frames.csv says they are
            rows.commit()
            if world is not None:
                world.close()
        except BaseException as e:
            pool.close()
            # the frames predicted and settled so far are whole: write them (also when something else
            # failed, so that a rerun resumes after them), unless writing is what failed
            write_error: BaseException | None = None
            if writer.failed:
                writer.abandon()
            else:
                try:
                    writer.finish()
                except BaseException as err:
                    writer.abandon()
                    write_error = err
            for stage in (rows, world):
                if stage is not None:
                    stage.discard()
            if not isinstance(e, _Stopped):
                raise  # the first error is the one to report
            if write_error is not None:
                raise write_error
            return SequenceResult(out, seq.format, n_pred, n_resumed, skipped, None, notes=seq.notes,
                                  warnings=seq.warnings, complete=False)
        finally:
            pool.close()
            loader.close()
            bar.close()
        if n_saturated > len(jobs) / 2:
            warnings.warn(f"{out}: {n_saturated} of {len(jobs)} depth maps lie mostly at one end of the {near_m:g}-"
                          f"{far_m:g} m the model resolves: the scene may be beyond that range, the poses in another "
                          "unit than metres, or the baselines too small", MvdepthWarning, stacklevel=2)
        stage_s["write"] = writer.busy_s
        if n_clipped_frames := len(clipped):
            warnings.warn(f"{out}: {n_clipped_frames} depth PNGs have pixels with depths {png_range_note(depth_scale)}, "
                          "written as 0 (invalid); the EXRs keep them", MvdepthWarning, stacklevel=2)

        mean = mean_of_rows(rows_nk[has_gt]) if has_gt.any() else None
        n_no_meas = sum(1 for i in selected if not meas_of[i])
        summary = {
            "sequence": seq.name, "layout": seq.format,
            "counts": {"frames": len(seq) + len(seq.skipped), "without_pose": len(seq.skipped), "posed": len(seq),
                       "selected": len(selected), "processed": len(jobs), "skipped_no_measurement_frame": n_no_meas,
                       "measurement_frames": len(keyframes), "with_ground_truth": int(has_gt.sum())},
            "skipped": [{"frame": f, "reason": r} for f, r in skipped],
            "settings": settings, "model": model,
            **({"scale": seq.scale} if seq.scale else {}),
            "metrics": mean,
        }
        write_text(out / SUMMARY_JSON, _dump(summary))
        loop_s = time.perf_counter() - t_setup
        counts = {"load": len(jobs), "wait": len(jobs), "cost_volume": n_pred, "network": n_pred, "write": n_pred,
                  "metrics": int(has_gt.sum()), "points": len(jobs) if point_cloud else 0}
        timing = {
            "frames_per_second": len(jobs) / loop_s if loop_s > 0 else None,
            "predicted_per_second": n_pred / loop_s if loop_s > 0 else None,
            "n_predicted": n_pred, "n_resumed": n_resumed, "wall_s": time.perf_counter() - t_start,
            "setup_s": t_setup - t_start, "device": str(predictor.device), "method": predictor.method,
            "stages_ms": {s: {"total": stage_s[s] * 1e3, "per_frame": stage_s[s] * 1e3 / counts[s] if counts[s] else None}
                          for s in STAGES},
        }
        write_text(out / TIMING_JSON, _dump(timing))
        return SequenceResult(out, seq.format, n_pred, n_resumed, skipped, mean, summary, timing, seq.notes, seq.warnings)

