"""A live view of a sequence run through rerun-sdk (`pip install -e ".[rerun]"`): as each frame is
done, its camera (`world/camera`: Transform3D camera-to-world, Pinhole K and size, OpenCV axes), its
image (`world/camera/image/rgb`), its depth (`world/camera/image/depth`, metres) and its points in
the world (`world/points`, coloured), on the timeline `frame` (the frame's place in the recording).

`RerunView(target)`: target a `.rrd` file (written to a hidden temporary beside it and renamed over
it when the run completes, as every mvdepth output; open it with `rerun FILE.rrd`) or None for a
viewer already running (`rerun`, default address). `ViewSink(recorder, view, seq)` is a
`sequence_stream.FrameSink` that logs each frame the recorder records; `run_sequence(view=...)`
puts it in place.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from .atomic import StagedFile
from .datasets import Sequence
from .depth_io import inverse_to_depth
from .errors import MvdepthError, file_error, one_line
from .pointcloud import world_points
from .sequence_plan import Job
from .sequence_stream import FrameSink, InFlight

TIMELINE = "frame"
ENTITIES = ("world/camera", "world/camera/image", "world/camera/image/rgb", "world/camera/image/depth",
            "world/points")


def _rerun():  # noqa: ANN202 - the module, imported on demand (an optional extra)
    try:
        import rerun
    except ImportError:
        raise MvdepthError("--rerun needs rerun-sdk: pip install -e \".[rerun]\" (or pip install rerun-sdk)") from None
    return rerun


class RerunView:
    """One rerun recording of a run (see the module docstring). `log_frame` per frame, then
    `commit` (the file renamed into place) or `discard` (the file removed)."""

    def __init__(self, target: str | Path | None, name: str = "mvdepth") -> None:
        rr = self.rr = _rerun()
        self.path = None if target is None else Path(target)
        self.rec = rr.RecordingStream(name)
        self._staged: StagedFile | None = None
        if self.path is None:
            try:
                self.rec.connect_grpc()
            except Exception as e:  # noqa: BLE001 - any failure of the SDK to connect
                raise MvdepthError(f"--rerun: cannot reach a rerun viewer ({one_line(e)}); start one with `rerun`, "
                                   "or give a file: --rerun run.rrd") from None
        else:
            self._staged = StagedFile(self.path)
            self._staged.file.close()
            try:
                self.rec.save(self._staged.tmp)
            except Exception as e:  # noqa: BLE001
                self._staged.discard()
                raise file_error(self.path, f"cannot write: {one_line(e)}") from None
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)  # the poses' axes: OpenCV's
        self.n_frames = 0

    def log_frame(self, position: int, rgb: np.ndarray, inv_depth: np.ndarray, K: np.ndarray,
                  world_T_cam: np.ndarray) -> None:
        """One frame: rgb (H, W, 3) uint8, inverse depth (h, w) 1/m at K's size, K (3, 3), pose 4x4 (m)."""
        rr, rec = self.rr, self.rec
        rec.set_time(TIMELINE, sequence=int(position))
        T = np.asarray(world_T_cam, np.float64)
        h, w = inv_depth.shape
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=np.asarray(K, np.float64), resolution=[w, h],
                                                 camera_xyz=rr.ViewCoordinates.RDF))
        if rgb.shape[:2] == (h, w):
            rec.log("world/camera/image/rgb", rr.Image(rgb))
        rec.log("world/camera/image/depth", rr.DepthImage(inverse_to_depth(inv_depth), meter=1.0))
        if rgb.shape[:2] == (h, w):
            points, colors = world_points(inv_depth, rgb, K, T)
            rec.log("world/points", rr.Points3D(points, colors=colors))
        self.n_frames += 1

    def commit(self) -> None:
        """Flush the recording; a file is renamed into place."""
        self.rec.flush()
        if self._staged is not None:
            self.rec.disconnect()
            self._staged.commit()

    def discard(self) -> None:
        """Stop recording; a file is removed."""
        if self._staged is not None:
            self.rec.disconnect()
            self._staged.discard()


class ViewSink:
    """A `FrameSink` that hands each frame to `recorder` and logs the recorded jobs to `view`."""

    def __init__(self, recorder: FrameSink, view: RerunView, seq: Sequence) -> None:
        self.recorder, self.view, self.seq = recorder, view, seq

    def write_task(self, frame: InFlight) -> Callable[[], None]:
        return self.recorder.write_task(frame)

    def record(self, frame: InFlight) -> None:
        self.recorder.record(frame)
        if isinstance(frame.step, Job) and frame.inv_depth is not None:
            i = frame.step.index
            f, unit = self.seq.frames[i], self.seq.depth_unit_m
            inv = frame.inv_depth / unit if frame.timings is None and unit != 1.0 else frame.inv_depth
            rgb = frame.rgb if frame.rgb is not None else self.seq.load_image(i)  # a resumed frame's is not read
            self.view.log_frame(f.position if f.position is not None else i, rgb, inv, f.K, f.world_T_cam)

    def commit(self) -> None:
        self.recorder.commit()
        self.view.commit()

    def discard(self) -> None:
        self.recorder.discard()
        self.view.discard()


def read_rrd_counts(path: str | Path) -> dict[str, int]:
    """Rows per entity on the `frame` timeline of a recording file (static entries left out)."""
    _rerun()
    from rerun.chunk import RrdReader  # rerun-sdk 0.46 on

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        if not chunk.is_static and TIMELINE in chunk.timeline_names:
            key = str(chunk.entity_path).lstrip("/")
            counts[key] = counts.get(key, 0) + chunk.num_rows
    return counts
