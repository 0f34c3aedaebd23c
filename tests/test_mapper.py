"""`Mapper`: frames fed one at a time give the depth `sequence` gives for the folder, bit for bit,
holding only the measurement frames still usable; bad inputs as one-line errors."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import mvdepth_cli
from mvdepth_cli.datasets import open_sequence
from mvdepth_cli.depth_io import read_exr
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.geometry import make_K, pose_from_tq
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.selection import select_measurement_frames
from mvdepth_cli.sequence import run_sequence

from test_sequence import hand_path, write_dvmvs


def test_mapper_gives_the_depth_sequence_gives(tmp_path: Path, tiny_weights: Path) -> None:
    folder = write_dvmvs(tmp_path / "scene", hand_path())  # 14 frames; frame 1 stands where frame 0 is
    predictor = Predictor(weights=tiny_weights, precision="fp32")
    out = tmp_path / "out"
    run_sequence(folder, out, predictor=predictor, progress=False)  # 2 frames at once, threads split
    seq = open_sequence(folder)
    mapper = mvdepth_cli.Mapper(predictor, min_angle=15, min_baseline=0.3, measurements=2)
    n_depth, most_held = 0, 0
    for i, frame in enumerate(seq.frames):
        inv = mapper.add_frame(seq.load_image(i), frame.K, frame.world_T_cam)
        exr = out / f"{frame.name}.invdepth.exr"
        assert (inv is None) == (not exr.exists()), frame.name
        if inv is not None:
            assert inv.dtype == np.float32 and np.array_equal(inv, read_exr(exr)), frame.name
            assert mapper.last_confidence.shape == inv.shape
            n_depth += 1
        most_held = max(most_held, len(mapper.held))
    assert n_depth == 12 and mapper.keyframes == [0, 4, 7, 10, 13]
    assert most_held <= 3 and mapper.held == [7, 10, 13]  # measurements + 1 for a moving camera


def _held_by_rule(poses: list[np.ndarray], held_now: list[int], n: int) -> None:
    """Every frame the selection can still pick for a later frame at any of the poses is held."""
    for probe in poses:
        picks = select_measurement_frames([*poses, probe], n_measurements=n, min_used_baseline_m=1e-4)[-1]
        assert set(picks) <= set(held_now), (picks, held_now)


def test_mapper_lets_go_of_frames_no_later_frame_can_use(tmp_path: Path) -> None:
    predictor = Predictor(method="planesweep")
    K = make_K(60.0, 60.0, 31.5, 23.5)
    rgb = np.zeros((48, 64, 3), np.uint8)
    # a camera turning in place (a tripod): every 20 degrees a measurement frame, none usable there
    mapper = mvdepth_cli.Mapper(predictor, measurements=2)
    turning = [pose_from_tq([0.0, 0.0, 0.0], [0.0, math.sin(math.radians(10 * k)), 0.0, math.cos(math.radians(10 * k))])
               for k in range(8)]
    assert all(mapper.add_frame(rgb, K, T) is None for T in turning)
    assert len(mapper.keyframes) == 8 and len(mapper.held) == 2  # the newest two: what a frame elsewhere uses
    _held_by_rule(turning, mapper.held, 2)
    # it then moves away and comes back to within 0.05 mm of its latest measurement frames
    mapper = mvdepth_cli.Mapper(predictor, measurements=2)
    path = [pose_from_tq([0.4 * k, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) for k in range(5)]
    path += [pose_from_tq([1.6 + 5e-5, 0.0, 0.0], [0.0, math.sin(0.2), 0.0, math.cos(0.2)])]
    for T in path:
        mapper.add_frame(rgb, K, T)
    _held_by_rule(path, mapper.held, 2)
    back = pose_from_tq([1.6 + 2e-5, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])  # within 0.1 mm of frames 4 and 5
    assert mapper.add_frame(rgb, K, back) is not None and mapper.last_measurements == (3, 2)


def test_mapper_bad_inputs_are_one_line_errors() -> None:
    mapper = mvdepth_cli.Mapper(Predictor(method="planesweep"))
    K, T, rgb = make_K(60.0, 60.0, 31.5, 23.5), np.eye(4), np.zeros((48, 64, 3), np.uint8)
    for args, needle in (((rgb.astype(np.float32), K, T), "uint8"), ((rgb[:, :, 0], K, T), "H x W x 3"),
                         ((rgb, K[:2], T), "3x3"), ((rgb, K, np.diag([2.0, 1, 1, 1])), "rigid"),
                         ((rgb, K, "pose"), "numeric")):
        with pytest.raises(MvdepthError, match=needle) as e:
            mapper.add_frame(*args)
        assert "\n" not in str(e.value) and str(e.value).startswith("frame 0")
    assert mapper.n_frames == 0 and mapper.keyframes == []  # nothing was added
    with pytest.raises(MvdepthError, match="measurements"):
        mvdepth_cli.Mapper(Predictor(method="planesweep"), measurements=0)
