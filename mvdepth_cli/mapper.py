"""The streaming API: depth for frames that arrive one at a time (from SLAM, VIO, a live camera).

    mapper = Mapper(predictor, min_angle=15, min_baseline=0.3, measurements=2)
    inv_depth = mapper.add_frame(rgb, K, world_T_cam)   # (H, W) float32 1/m, or None

The same measurement-frame selection as `mvdepth sequence` (`selection.MeasurementSelector`, one
frame at a time, and `sequence_plan.plan_frame`), and the same prediction call
(`Predictor.predict_with_confidence`), so a folder run through `sequence` and its frames fed to a
`Mapper` in order give the same depth, bit for bit (tested). It holds the images of only the
measurement frames a later frame may still use (see `Mapper.add_frame`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MvdepthError
from .geometry import baseline_m, is_intrinsics, is_rigid
from .predictor import MIN_BASELINE_M, Predictor
from .selection import MeasurementSelector
from .sequence_plan import Skip, plan_frame


@dataclass
class _Held:
    """A measurement frame's image (uint8 H x W x 3 RGB), K (3x3 at its size) and camera-to-world pose."""

    rgb: np.ndarray
    K: np.ndarray
    world_T_cam: np.ndarray


def _checked(rgb: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray, index: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, pose) as float64 after checking the frame's inputs; a one-line `MvdepthError` naming the frame."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise MvdepthError(f"frame {index}: the image must be an RGB uint8 H x W x 3 array, got "
                           f"{getattr(rgb, 'dtype', type(rgb).__name__)} {getattr(rgb, 'shape', '')}")
    try:
        K = np.array(K, dtype=np.float64)
        T = np.array(world_T_cam, dtype=np.float64)
    except (TypeError, ValueError):
        raise MvdepthError(f"frame {index}: K and world_T_cam must be numeric arrays (3x3 and 4x4)") from None
    if not is_intrinsics(K):
        raise MvdepthError(f"frame {index}: K must be a finite 3x3 matrix with positive focal lengths")
    if not is_rigid(T):
        raise MvdepthError(f"frame {index}: world_T_cam must be a finite 4x4 camera-to-world rigid transform "
                           "(metres, OpenCV axes)")
    return K, T


class Mapper:
    """Depth for a stream of posed frames, as `mvdepth sequence` gives it for a folder.

    predictor: a `Predictor` (its method, weights and precision are the run's). min_angle (deg) /
    min_baseline (m): what makes a frame a new measurement frame (paper Eq. 4 / 5, >=);
    measurements: how many of the most recent measurement frames each frame's cost volume uses.
    After each `add_frame`: `last_confidence` ((H, W) float32 in [0, 1] of the depth returned, else
    None), `last_measurements` (indices of the frames it used, most recent first), `keyframes`
    (every measurement frame's index), `held` (the indices whose images are kept). Frames are
    counted from 0 in the order added. Not thread-safe: one caller feeds it.
    """

    def __init__(self, predictor: Predictor, min_angle: float = 15.0, min_baseline: float = 0.3,
                 measurements: int = 2) -> None:
        for name, value, ok in (("min_angle", min_angle, 0 <= min_angle <= 180),
                                ("min_baseline", min_baseline, min_baseline >= 0),
                                ("measurements", measurements, int(measurements) == measurements >= 1)):
            if not (ok and np.isfinite(value)):
                raise MvdepthError(f"Mapper {name}={value} is out of range")
        self.predictor = predictor
        self.measurements = int(measurements)
        # as sequence_plan.plan_sequence makes it: one selection for both
        self._selector = MeasurementSelector(min_angle, min_baseline, self.measurements,
                                             min_used_baseline_m=MIN_BASELINE_M)
        self._held: dict[int, _Held] = {}
        self.n_frames = 0
        self.last_confidence: np.ndarray | None = None
        self.last_measurements: tuple[int, ...] = ()

    @property
    def keyframes(self) -> list[int]:
        return list(self._selector.keyframes)

    @property
    def held(self) -> list[int]:
        return sorted(self._held)

    def add_frame(self, rgb: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray | None:
        """The next frame -> its inverse depth ((H, W) float32, 1/m, at the image's size), or None
        while it has no usable measurement frame (the first frame; a camera that has not moved).

        rgb: uint8 H x W x 3 RGB; K: 3x3 for the image at its size; world_T_cam: 4x4
        camera-to-world, metres, OpenCV axes (x right, y down, z forward). Bad inputs raise a
        one-line `MvdepthError`. The frame becomes a measurement frame when `sequence`'s rule says
        so; then its image is held for later frames, and the measurement frames no later frame can
        use are let go (`_release`: `measurements + 1` held for a moving camera, as a later frame
        skips a recent one within 0.1 mm of it; `measurements` for one rotating in place).
        """
        index = self.n_frames
        K, T = _checked(rgb, K, world_T_cam, index)
        meas = self._selector.add(T)
        self.n_frames += 1
        step = plan_frame(index, index, meas, every=1)
        inv = None
        self.last_confidence, self.last_measurements = None, tuple(meas)
        if not isinstance(step, Skip):
            used = [self._held[m] for m in step.meas]
            inv, self.last_confidence, _ = self.predictor.predict_with_confidence(
                rgb, [f.rgb for f in used], [K] + [f.K for f in used], T, [f.world_T_cam for f in used])
        if self._selector.keyframes and self._selector.keyframes[-1] == index:
            self._held[index] = _Held(rgb, K, T)
            self._release()
        return inv

    def _release(self) -> None:
        """Let go of the held frames no later frame can use. A later frame F takes the `measurements`
        most recent measurement frames not within MIN_BASELINE_M (0.1 mm) of it, so an older frame k
        is needed only while some F away from k sits within 0.1 mm of all but fewer than
        `measurements` of the newer ones; those lie within 0.2 mm of one another, which is what
        `_needed` counts (an over-estimate: it keeps a frame when unsure). Whether a frame is needed
        never comes back once gone (a later frame only adds candidates), so a frame let go is never
        asked for: the selection stays `sequence`'s exactly."""
        newer: list[np.ndarray] = []  # the poses of the newer frames kept (fewer: a safe over-estimate)
        for k in sorted(self._held, reverse=True):
            if self._needed(self._held[k].world_T_cam, newer):
                newer.append(self._held[k].world_T_cam)
            else:
                del self._held[k]

    def _needed(self, world_T_k: np.ndarray, newer: list[np.ndarray]) -> bool:
        """Whether a frame at world_T_k with these newer measurement frames may still be used."""
        m = len(newer) - self.measurements + 1  # newer frames a later frame must skip to reach it
        if m <= 0:
            return True
        near = 2 * MIN_BASELINE_M
        return any(baseline_m(a, world_T_k) > 0 and sum(baseline_m(a, b) < near for b in newer) >= m for a in newer)
