"""The sequence plan (pure: poses and settings in, steps out) and the one-frame-at-a-time selection it uses."""
from __future__ import annotations

import numpy as np
import pytest

from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.geometry import pose_from_tq
from mvdepth_cli.predictor import MIN_BASELINE_M
from mvdepth_cli.selection import MeasurementSelector, measurement_keyframes, select_measurement_frames
from mvdepth_cli.sequence_plan import Job, SequenceConfig, Skip, plan_frame, plan_sequence


def cam(x_m: float) -> np.ndarray:
    """Camera-to-world at (x, 0, 0), looking along z."""
    return pose_from_tq([x_m, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])


# steps from the last measurement frame reach 0.3 m at frames 3, 5 and 7; frames 1 and 2 stand still
XS = [0.0, 0.0, 0.0, 0.35, 0.5, 0.7, 0.8, 1.1]


def test_the_selector_one_frame_at_a_time_equals_the_whole_sequence_selection() -> None:
    rng = np.random.default_rng(3)
    poses = [pose_from_tq(rng.normal(0, 0.4, 3), q / np.linalg.norm(q)) for q in rng.normal(0, 1, (40, 4))]
    for n, used in ((1, 0.0), (2, 0.05), (3, 0.2)):
        selector = MeasurementSelector(20.0, 0.3, n, used)
        assert [selector.add(T) for T in poses] == select_measurement_frames(poses, 20.0, 0.3, n, used)
        assert selector.keyframes == measurement_keyframes(poses, 20.0, 0.3)


def test_plan_lists_a_step_per_selected_frame_in_order() -> None:
    poses = [cam(x) for x in XS]
    plan = plan_sequence(poses, list(range(len(XS))), SequenceConfig())
    meas = select_measurement_frames(poses, 15.0, 0.3, 2, min_used_baseline_m=MIN_BASELINE_M)
    assert plan.keyframes == (0, 3, 5, 7)
    assert plan.steps[0] == Skip(0, "no measurement frame yet")
    # frames 1 and 2 stand where frame 0 is: no usable baseline
    assert plan.steps[1] == Skip(1, "its measurement frames are where it is (no baseline)")
    assert [s.index for s in plan.jobs] == [3, 4, 5, 6, 7]
    assert all(job == Job(job.index, tuple(meas[job.index]), False, (job.index, *meas[job.index])) for job in plan.jobs)
    assert plan.frames_read() == [0, 3, 4, 5, 6, 7]
    # every 2nd frame of the recording, counted by position (frame 4 has none: a reader left one out)
    every = plan_sequence(poses, [0, 1, 2, 3, 5, 6, 7, 8], SequenceConfig(every=2))
    assert every.selected == [0, 2, 5, 7]


def test_resumed_plan_reuses_done_jobs_and_reads_only_what_they_need() -> None:
    plan = plan_sequence([cam(x) for x in XS], list(range(len(XS))), SequenceConfig())
    for point_cloud, needs in ((False, ()), (True, (4,))):
        resumed = plan.resumed(lambda i: i in (4, 6), point_cloud)
        assert [s for s in resumed.steps if isinstance(s, Skip)] == plan.skips
        by_index = {job.index: job for job in resumed.jobs}
        assert by_index[4].resume and by_index[4].needs == needs and by_index[4].meas == plan.jobs[1].meas
        assert not by_index[5].resume and by_index[5] == plan.jobs[2]
    assert plan_frame(3, 3, [0], every=2) is None and plan_frame(2, 4, [], every=2) == Skip(2, plan.steps[1].reason)


def test_config_checks_its_ranges() -> None:
    SequenceConfig().check()
    for bad in (dict(min_angle=200.0), dict(measurements=0), dict(every=0), dict(depth_scale=float("nan")),
                dict(pose_convention="blender")):
        with pytest.raises(MvdepthError):
            SequenceConfig(**bad).check()


def test_inputs_digest_changes_with_the_lens_distortion_and_not_for_pinhole_frames(tmp_path) -> None:
    from mvdepth_cli.datasets.base import Frame, Sequence
    from mvdepth_cli.geometry import make_K
    from mvdepth_cli.sequence_resume import inputs_digest
    from mvdepth_cli.undistort import opencv_undistortion

    K = make_K(50.0, 50.0, 16.0, 12.0)
    image = tmp_path / "a.png"
    image.write_bytes(b"x")

    def digest(distortion: list[float] | None) -> str:
        lens = None if distortion is None else opencv_undistortion(K, np.array(distortion), (32, 24))
        frames = [Frame("a", image, None, np.eye(4), K.copy(), undistort=lens)]
        return inputs_digest(Sequence("s", "folder", tmp_path, frames))

    pinhole = digest(None)
    assert digest(None) == pinhole  # stable
    assert len({pinhole, digest([0.1, 0.0, 0.0, 0.0]), digest([0.2, 0.0, 0.0, 0.0])}) == 3
    assert digest([0.1, 0.0, 0.0, 0.0]) == digest([0.1, 0.0, 0.0, 0.0])
