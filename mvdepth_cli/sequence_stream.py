"""The streaming part of `run_sequence`: `OrderedExecutor` runs a plan's steps in frame order, with
the frames' inputs read ahead and their files written behind in two background threads
(`sequence_threads.Prefetcher`, `Writer`) and several frames predicted at once (`FrameWorkers`,
sized by `plan_workers`)."""
from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from .datasets import Sequence
from .errors import MvdepthError
from .sequence_plan import Job, Skip
from .sequence_threads import Loaded, Prefetcher, Writer


def plan_workers(device: torch.device, workers: int | None = None) -> tuple[int, int | None]:
    """(frames predicted at once, threads each) for `run_sequence`.

    On a CPU, frames in parallel beat one frame on all cores: a small network's layers do not keep
    two cores busy (measured here: the default model 1.3x (fp32) to 1.6x (bf16) the frames/s of one
    frame at a time on 2 cores), and reading and writing fill the gaps instead of stalling both
    cores' share of a layer. Default on a CPU with 2+ of torch's threads: 2 frames, each with half of
    them; on a GPU: 1 (threads None: the predictor's own).
    """
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise MvdepthError(f"workers must be a whole number >= 1, got {workers}")
    cores = torch.get_num_threads()
    if workers is None:
        workers = 2 if device.type == "cpu" and cores >= 2 else 1
    if workers == 1 or device.type != "cpu":
        return workers, None
    return workers, max(1, cores // workers)


class FrameWorkers:
    """`workers` threads that each run one prediction at a time (`submit` -> a Future). With a thread
    count, torch's intra-op threads (process-wide) are set to it until `close`, which restores them."""

    def __init__(self, workers: int, threads: int | None) -> None:
        self._torch_threads = torch.get_num_threads()
        if threads is not None:
            torch.set_num_threads(threads)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mvdepth-infer")
        self._open = True

    def submit(self, fn: Callable[..., object], *args: object, **kwargs: object) -> Future:
        return self._pool.submit(fn, *args, **kwargs)

    def close(self) -> None:
        """Drop the predictions not started, wait for the running ones, restore torch's threads."""
        if self._open:
            self._open = False
            self._pool.shutdown(wait=True, cancel_futures=True)
            torch.set_num_threads(self._torch_threads)


@dataclass
class InFlight:
    """A step between reading and settling: a `Skip`, or a `Job` with its inputs (`item`), its image,
    the time spent waiting for them (s) and its prediction (`future`; None when resumed). Settling
    fills `inv_depth` (1/m: predicted, or read from its EXR), `confidence` ((H, W) float32 in [0, 1]:
    predicted, or read from S.confidence.png) and, when predicted, `timings` (ms)."""

    step: Job | Skip
    item: Loaded | None = None
    rgb: np.ndarray | None = None
    future: Future | None = None
    wait_s: float = 0.0
    inv_depth: np.ndarray | None = None
    timings: dict[str, float] | None = None
    confidence: np.ndarray | None = None

    def ready(self) -> bool:
        return self.future is None or self.future.done()


class FrameSink(Protocol):
    """What takes the settled frames in frame order (`sequence_record.FrameRecorder`)."""

    def write_task(self, frame: InFlight) -> Callable[[], None]: ...
    def record(self, frame: InFlight) -> None: ...
    def commit(self) -> None: ...
    def discard(self) -> None: ...


Predict = Callable[[Job, np.ndarray, list[np.ndarray], int | None],
                   tuple[np.ndarray, np.ndarray | None, dict[str, float]]]


class OrderedExecutor:
    """Runs a plan's steps and hands them to a `FrameSink` in frame order.

    `predict(job, ref_rgb, meas_rgbs, threads) -> (inv_depth, confidence or None, timings)` runs on `workers` threads
    at once (`threads` each; see `plan_workers`); a settled prediction's files go to the writer
    thread before the sink records it. It owns the frames in flight (at most one more prediction
    than workers waits), the images still to be used, `max_frames` (stop before predicting one
    more: the run is then unfinished, as if killed) and the end of a run: on success every file is
    written before the sink commits; when stopped or on an error the frames settled so far are
    written (so that a rerun resumes after them) and the sink discards its staged files.
    """

    def __init__(self, seq: Sequence, steps: tuple[Job | Skip, ...], out_dir: Path, predict: Predict, workers: int,
                 threads: int | None, max_frames: int | None = None) -> None:
        self.seq, self.steps, self.out_dir, self.predict = seq, steps, out_dir, predict
        self.workers, self.threads, self.max_frames = workers, threads, max_frames
        self.write_s = 0.0  # time the writer spent writing files
        self._writer: Writer | None = None  # the writer thread of the run in progress

    def run(self, sink: FrameSink) -> bool:
        """Every step, in order, into `sink` -> True; False when `max_frames` stopped the run."""
        self._writer = Writer()
        try:
            complete = self._predict_all(sink)
            self._writer.finish()  # every frame's files are on disk before frames.csv says they are
            if complete:
                sink.commit()
        except BaseException:
            self._writer.close_quietly()
            sink.discard()
            raise
        finally:
            self.write_s = self._writer.busy_s
        if not complete:
            sink.discard()
        return complete

    def _predict_all(self, sink: FrameSink) -> bool:
        pool = FrameWorkers(self.workers, self.threads)  # torch's threads are set until pool.close()
        loader = Prefetcher(self.seq, [s for s in self.steps if isinstance(s, Job)], self.out_dir)
        try:
            loader.start()
            return self._feed(sink, loader, pool)
        finally:  # the one place the pool ends: predictions not started are dropped
            pool.close()
            loader.close()

    def _feed(self, sink: FrameSink, loader: Prefetcher, pool: FrameWorkers) -> bool:
        in_flight: deque[InFlight] = deque()
        images: dict[int, np.ndarray] = {}  # the images of frames a later job still uses
        n_submitted, stopped = 0, False
        for step in self.steps:
            if isinstance(step, Job) and not step.resume and self.max_frames is not None \
                    and n_submitted >= self.max_frames:
                stopped = True
                break
            frame = self._start(step, loader, pool, images) if isinstance(step, Job) else InFlight(step)
            n_submitted += frame.future is not None
            in_flight.append(frame)
            # settle what is ready; wait for the oldest prediction once every worker is busy and one
            # more is queued (so that settling a frame here never leaves a worker idle)
            while in_flight and (in_flight[0].ready() or sum(f.future is not None for f in in_flight) > self.workers):
                self._settle(in_flight.popleft(), sink)
        while in_flight:
            self._settle(in_flight.popleft(), sink)
        return not stopped

    def _start(self, job: Job, loader: Prefetcher, pool: FrameWorkers, images: dict[int, np.ndarray]) -> InFlight:
        t0 = time.perf_counter()
        item = loader.get()
        wait_s = time.perf_counter() - t0
        images.update(item.images)
        future = None
        if item.inv_depth is None:
            future = pool.submit(self.predict, job, images[job.index], [images[m] for m in job.meas], self.threads)
        frame = InFlight(job, item, images.get(job.index), future, wait_s)
        for k in item.release:
            images.pop(k, None)
        return frame

    def _settle(self, frame: InFlight, sink: FrameSink) -> None:
        if frame.future is not None:
            frame.inv_depth, frame.confidence, frame.timings = frame.future.result()
            self._writer.submit(sink.write_task(frame))
        elif frame.item is not None:
            frame.inv_depth, frame.confidence = frame.item.inv_depth, frame.item.confidence
        sink.record(frame)
