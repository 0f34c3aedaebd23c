"""sanity: warnings for valid but suspicious input, against hand-computed parallax, overlap and shares."""
from __future__ import annotations

import math

import numpy as np

from mvdepth_cli.geometry import make_K, pose_from_tq
from mvdepth_cli.sanity import (check_baseline, check_depth_range, check_overlap, check_parallax, check_pose_units,
                                check_sequence_overlap, plane_range_parallax_px, saturated_fractions, view_overlap)

K = make_K(100.0, 100.0, 49.5, 37.5)  # a 100 x 75 image
SIZE = (100, 75)


def at(x_m: float, yaw_deg: float = 0.0) -> np.ndarray:
    half = math.radians(yaw_deg) / 2
    return pose_from_tq([x_m, 0.0, 0.0], [0.0, math.sin(half), 0.0, math.cos(half)])


def test_parallax_over_the_plane_range_is_f_b_times_the_inverse_depth_span() -> None:
    assert math.isclose(plane_range_parallax_px(100.0, 0.1, 0.5, 50.0), 100 * 0.1 * (2.0 - 0.02))  # 19.8 px
    assert check_parallax(at(0), [at(0.1)], 100.0, 0.5, 50.0, "poses.txt") is None
    message = check_parallax(at(0), [at(0.02), at(-0.05)], 100.0, 0.5, 50.0, "poses.txt")
    # the farthest camera is 0.05 m away: 9.9 px; 16 px needs 0.05 * 16 / 9.9 = 0.081 m
    assert message.startswith("poses.txt: ") and "0.05 m" in message and "9.9 px" in message and "0.081 m" in message
    assert check_parallax(at(0), [at(0)], 100.0, 0.5, 50.0, "p") is None  # no baseline: check_baseline's case


def test_view_overlap_closed_forms() -> None:
    assert view_overlap(K, SIZE, K, SIZE, np.eye(4)) == 1.0
    # the measurement camera 0.5 m to the right: at 1 m a pixel moves 50 px left, so the 6 of 12 grid
    # columns at u >= 54 stay inside (u = 0, 9, ..., 99)
    meas_T_ref = np.linalg.inv(at(0.5))
    assert view_overlap(K, SIZE, K, SIZE, meas_T_ref, depths_m=(1.0,)) == 0.5
    assert view_overlap(K, SIZE, K, SIZE, np.linalg.inv(at(1.0)), depths_m=(1.0,)) == 0.0
    # turned around: nothing is in front of it at any depth
    assert view_overlap(K, SIZE, K, SIZE, np.linalg.inv(at(0.0, 180.0))) == 0.0


def test_check_overlap_names_the_camera_facing_away() -> None:
    message = check_overlap(at(0), [at(0.2), at(0.1, 180.0)], [K] * 3, [SIZE] * 3, ["ref.png", "a.png", "b.png"],
                            "poses.txt")
    assert message.startswith("poses.txt: b.png (0%)") and "a.png" not in message
    assert "camera-to-world" in message and "metres" in message
    assert check_overlap(at(0), [at(0.2)], [K] * 2, [SIZE] * 2, ["r", "a"], "p") is None


def test_sequence_overlap_warns_only_when_most_pairs_fail() -> None:
    poses = [at(0), at(0.1), at(0.2, 180.0), at(0.3, 180.0)]
    assert check_sequence_overlap(poses, K, SIZE, [(1, 0), (2, 1), (3, 2)], "seq") is None  # 1 of 3 fails
    message = check_sequence_overlap(poses, K, SIZE, [(2, 1), (2, 0), (3, 2)], "seq")
    assert message.startswith("seq: 2 of 3 frames")


def test_saturated_shares_and_their_warnings() -> None:
    inv = np.full((10, 10), 0.5)  # 2 m
    inv[:4] = 1 / 50.0  # 40 % at the far plane
    inv[4, :5] = 0.0  # invalid, not counted: 40 of 95 valid
    inv[5, :2] = 0.96 / 0.5  # within 5 % of the near plane
    near, far = saturated_fractions(inv, 0.5, 50.0)
    assert math.isclose(far, 40 / 95) and math.isclose(near, 2 / 95)
    message = check_depth_range(inv, 0.5, 50.0, "ref.png")
    assert message.startswith("ref.png: 42% of the depth map is at the far end (50 m)") and "millimetres" in message
    assert check_depth_range(np.full((4, 4), 1.9), 0.5, 50.0, "r").split(": ")[1].startswith("100% of the depth map "
                                                                                               "is at the near end")
    assert check_depth_range(np.full((4, 4), 0.5), 0.5, 50.0, "r") is None
    assert saturated_fractions(np.zeros((3, 3)), 0.5, 50.0) == (0.0, 0.0)


# --- pose sanity warnings ----------------------------------------------------------------------------

def _path(step: float, n: int = 10) -> list[np.ndarray]:
    poses = []
    for k in range(n):
        T = np.eye(4)
        T[:3, 3] = [k * step, 0.5 * k * step, 0.0]
        poses.append(T)
    return poses


def test_millimetre_looking_poses_warn_metres_do_not() -> None:
    assert check_pose_units(_path(0.01), "p.txt") is None
    assert check_pose_units(_path(2.0), "p.txt") is None  # large but plausible metres
    warning = check_pose_units(_path(10.0), "p.txt")  # median step 11.2 units
    assert warning is not None and warning.startswith("p.txt: ")
    assert "millimetres" in warning and "metres are expected" in warning
    assert check_pose_units(_path(0.01, n=1), "p.txt") is None


def test_identical_positions_warn_no_baseline() -> None:
    same = [np.eye(4) for _ in range(3)]
    assert "no baseline" in check_baseline(same, "p.txt")
    rotated = np.eye(4)
    rotated[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    assert "no baseline" in check_baseline([np.eye(4), rotated], "p.txt")  # pure rotation
    assert check_baseline(_path(0.01, n=2), "p.txt") is None
