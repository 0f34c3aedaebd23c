"""The streaming parts of `run_sequence`: the frames' inputs read ahead in a background thread
(`Prefetcher`, at most `QUEUE_SIZE` jobs ahead, each image read once and released after its last
use), several frames predicted at once (`FrameWorkers`), the frames' outputs written behind in
another thread (`Writer`, at most `WRITE_QUEUE_SIZE` frames behind), and frames.csv written row by
row to a temporary file (`StagedCsv`)."""
from __future__ import annotations

import contextlib
import csv
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .datasets import Sequence
from .atomic import StagedFile
from .depth_io import read_exr
from .errors import MvdepthError, file_error
from .outputs import output_paths

QUEUE_SIZE = 4  # jobs read ahead of inference
WRITE_QUEUE_SIZE = 2  # frames whose files may still be being written while the next is inferred


@dataclass(frozen=True)
class Job:
    """One frame to process: its index, its measurement frames (most recent first), whether its
    files are complete on disk (then read, not predicted), and the frames whose images it uses."""

    index: int
    meas: tuple[int, ...]
    resume: bool
    needs: tuple[int, ...]


@dataclass
class Loaded:
    """What a job needs, read ahead: images not sent before, images no later job uses (release),
    ground-truth depth (m) and, for a resumed frame, its inverse depth (1/m) from the EXR."""

    job: Job
    images: dict[int, np.ndarray]
    release: tuple[int, ...]
    gt_depth: np.ndarray | None
    inv_depth: np.ndarray | None
    load_s: float


class Prefetcher:
    """Reads the jobs' inputs in a background thread, at most QUEUE_SIZE jobs ahead of `get`; each
    image is read once and sent with the first job that uses it."""

    def __init__(self, seq: Sequence, jobs: list[Job], out_dir: Path) -> None:
        self.seq, self.jobs, self.out_dir = seq, jobs, out_dir
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_SIZE)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mvdepth-prefetch", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _image(self, k: int, size: list[tuple[int, int]]) -> np.ndarray:
        image = self.seq.load_image(k)
        if not size:
            size.append(image.shape[:2])
        elif image.shape[:2] != size[0]:
            raise file_error(self.seq.frames[k].image_path, f"is {image.shape[1]}x{image.shape[0]} but the "
                             f"first frame is {size[0][1]}x{size[0][0]}; the frames of a sequence must share a size")
        return image

    def _run(self) -> None:
        try:
            last_use = {k: p for p, job in enumerate(self.jobs) for k in job.needs}
            held: set[int] = set()
            size: list[tuple[int, int]] = []
            for p, job in enumerate(self.jobs):
                t0 = time.perf_counter()
                images = {k: self._image(k, size) for k in job.needs if k not in held}
                held.update(images)
                release = tuple(k for k in job.needs if last_use[k] == p)
                held.difference_update(release)
                inv = read_exr(output_paths(self.out_dir, self.seq.frames[job.index].name)[0]) if job.resume else None
                gt = self.seq.load_depth(job.index)
                if not self._put(Loaded(job, images, release, gt, inv, time.perf_counter() - t0)):
                    return
        except BaseException as e:  # handed to the consumer, which raises it
            self._put(e)

    def _put(self, item: object) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def get(self) -> Loaded:
        """The next job's inputs (blocks until read); re-raises the reader thread's error."""
        while True:
            try:
                item = self._queue.get(timeout=0.5)
                break
            except queue.Empty:
                if not self._thread.is_alive():
                    raise RuntimeError("the prefetch thread ended early") from None
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)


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


class Writer:
    """Runs write tasks (callables) in order in a background thread, so that encoding and writing a
    frame's files overlaps the next frame's inference. The first task that fails stops it: its
    error is raised by the next `submit` or by `finish`, and later tasks are dropped (each task
    leaves no partial file of its own: the outputs are written atomically)."""

    def __init__(self) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=WRITE_QUEUE_SIZE)
        self._error: BaseException | None = None
        self.failed = False  # a task has raised (stays set once its error was handed on)
        self.busy_s = 0.0  # time spent in tasks
        self._thread = threading.Thread(target=self._run, name="mvdepth-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (task := self._queue.get()) is not None:
            if self._error is None:
                t0 = time.perf_counter()
                try:
                    task()
                except BaseException as e:  # raised in the caller's thread
                    self._error, self.failed = e, True
                self.busy_s += time.perf_counter() - t0

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def submit(self, task: Callable[[], object]) -> None:
        """Queue `task` (blocks while WRITE_QUEUE_SIZE tasks wait); raises an earlier task's error."""
        self._raise()
        self._queue.put(task)

    def _stop(self) -> None:
        """Let the thread run what is queued, then end it."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()

    def finish(self) -> None:
        """Wait for every queued task; raises the first error. The writer cannot be used after."""
        self._stop()
        self._raise()

    def abandon(self) -> None:
        """Drop the tasks not started, wait for the running one, and forget any error."""
        with contextlib.suppress(queue.Empty):
            while True:
                self._queue.get_nowait()
        self._stop()
        self._error = None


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
