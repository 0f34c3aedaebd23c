"""The two background threads of a sequence run: `Prefetcher` reads the jobs' inputs ahead (at most
`QUEUE_SIZE` jobs ahead of inference, each image read once and released after its last use) and
`Writer` writes the frames' files behind (at most `WRITE_QUEUE_SIZE` frames behind)."""
from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .confidence import confidence_from_codes, read_confidence_png
from .datasets import Sequence
from .depth_io import read_exr
from .errors import file_error
from .outputs import output_paths
from .sequence_plan import Job

QUEUE_SIZE = 4  # jobs read ahead of inference
WRITE_QUEUE_SIZE = 2  # frames whose files may still be being written while the next is inferred


@dataclass
class Loaded:
    """What a job needs, read ahead: images not sent before, images no later job uses (release),
    ground-truth depth (m) and, for a resumed frame, its inverse depth (1/m) from the EXR and its
    confidence ([0, 1], as written) from S.confidence.png."""

    job: Job
    images: dict[int, np.ndarray]
    release: tuple[int, ...]
    gt_depth: np.ndarray | None
    inv_depth: np.ndarray | None
    load_s: float
    confidence: np.ndarray | None = None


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
                files = output_paths(self.out_dir, self.seq.frames[job.index].name)
                inv = read_exr(files[0]) if job.resume else None
                conf = confidence_from_codes(read_confidence_png(files[3])) if job.resume else None
                gt = self.seq.load_depth(job.index)
                if not self._put(Loaded(job, images, release, gt, inv, time.perf_counter() - t0, conf)):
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

    def close_quietly(self) -> None:
        """After another error: run the queued tasks unless one has failed, then forget any error
        (the error to report is the other one)."""
        if not self.failed:
            with contextlib.suppress(BaseException):
                self.finish()
        self.abandon()
