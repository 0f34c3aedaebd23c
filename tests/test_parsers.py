"""Text parsers: closed-form poses and intrinsics, TUM lists, association, and every bad-input rule."""
from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.parsers import (
    associate,
    read_intrinsics,
    read_pose_matrix,
    read_poses,
    read_trajectory,
    read_tum_list,
)

S = math.sqrt(0.5)
# 90 degrees about z, then translated by (1, 2, 3): rows of the 4x4.
ROT_Z90_T = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]])


def write(tmp_path: Path, text: str | bytes, name: str = "f.txt") -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def flat(M: np.ndarray) -> str:
    return " ".join(f"{v:.17g}" for v in M.reshape(-1))


@contextlib.contextmanager
def raises_at(path: Path, line: int | None, fragment: str) -> Iterator[None]:
    """Expect one MvdepthError whose one-line message starts `PATH[:LINE]: ` and holds `fragment`."""
    with pytest.raises(MvdepthError) as info:
        yield
    msg = str(info.value)
    assert msg.startswith(f"{path}:{line}: " if line is not None else f"{path}: "), msg
    assert fragment in msg, msg
    assert "\n" not in msg


# --- poses -----------------------------------------------------------------------------------------

def test_all_four_pose_line_forms_give_the_same_closed_form_pose(tmp_path: Path) -> None:
    text = "\n".join([
        f"1 2 3 0 0 {S} {S}",
        f"1305031102.175304 1 2 3 0 0 {S} {S}",
        flat(ROT_Z90_T[:3]),
        flat(ROT_Z90_T),
    ])
    for i, line in enumerate(text.split("\n")):
        poses = read_poses(write(tmp_path, line + "\n", f"p{i}.txt"))
        assert len(poses) == 1
        np.testing.assert_allclose(poses[0], ROT_Z90_T, atol=1e-12)


def test_comments_blank_lines_commas_crlf_and_bom_are_accepted(tmp_path: Path) -> None:
    text = "\ufeff# tx ty tz qx qy qz qw\r\n\r\n0,0,0,0,0,0,1\r\n  # indented comment\r\n1 0 0 0 0 0 1  # trailing\r\n"
    poses = read_poses(write(tmp_path, text))
    assert len(poses) == 2
    assert len(read_poses(write(tmp_path, "0 0 0 0 0 0 1\r1 0 0 0 0 0 1\r", "old_mac.txt"))) == 2
    p = write(tmp_path, "0 0 0 0 0 0 1\r\n1 0 0 0 0 1\r\n", "crlf.txt")
    with raises_at(p, 2, "has 6 numbers"):
        read_poses(p)
    np.testing.assert_allclose(poses[1][:3, 3], [1, 0, 0])
    np.testing.assert_allclose(poses[0], np.eye(4))


def test_quaternion_is_normalised_when_near_unit(tmp_path: Path) -> None:
    (T,) = read_poses(write(tmp_path, "0 0 0 0 0 0.72 0.72\n"))  # length 1.018
    np.testing.assert_allclose(T[:3, :3], ROT_Z90_T[:3, :3], atol=1e-12)


def test_rotation_printed_to_three_decimals_is_fixed_with_one_warning(tmp_path: Path) -> None:
    import warnings as _w

    from mvdepth_cli.errors import MvdepthWarning
    from mvdepth_cli.geometry import is_rotation, quat_to_rot

    rng = np.random.default_rng(0)
    while True:  # the first random rotation that 3 decimals put off by more than the 1e-3 tolerance
        q = rng.normal(size=4)
        R = quat_to_rot(q / np.linalg.norm(q))
        rounded = np.round(R, 3)
        if not is_rotation(rounded):
            break
    text = "".join(" ".join(f"{v:.3f}" for v in np.hstack([rounded, [[0.0], [1.0], [2.0]]]).ravel()) + "\n"
                   for _ in range(3))
    p = write(tmp_path, text)
    with _w.catch_warnings(record=True) as caught:
        _w.simplefilter("default")
        poses = read_poses(p)
    assert all(is_rotation(T[:3, :3], 1e-9) for T in poses)
    np.testing.assert_allclose(poses[0][:3, :3], R, atol=2e-3)
    messages = [str(w.message) for w in caught if issubclass(w.category, MvdepthWarning)]
    assert len(messages) == 1 and "nearest rotations" in messages[0] and str(p) in messages[0]


def test_rotation_far_off_says_by_how_much_and_the_tolerance(tmp_path: Path) -> None:
    p = write(tmp_path, "1.05 0 0 0 0 1 0 0 0 0 1 0\n")
    with raises_at(p, 1, "off by 0.103, the tolerance is 0.001"):
        read_poses(p)


def test_a_subnormal_entry_is_refused_without_a_numpy_warning(tmp_path: Path) -> None:
    # found by test_fuzz_read_poses: LAPACK's determinant divides by the subnormal pivot 1.1e-319
    import warnings

    p = write(tmp_path, "1 0 0 0.5 0 1 0 0 0 0 1 0 0 0 0 1\n0 -1 0 0 11e-320 0 0 0 0 0 1 0 0 0 0 1\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with raises_at(p, 2, "not a rotation"):
            read_poses(p)


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("0 0 0 0 0 0 1\n1 2 3 4 5\n", 2, "has 5 numbers"),
        ("0 0 0 0 0 0 1\n" + "0 " * 9 + "\n", 2, "has 9 numbers"),
        ("# c\n0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", 3, "line 2 has 7"),
        ("0 0 x 0 0 0 1\n", 1, "'x' is not a number"),
        ("timestamp,tx,ty,tz,qx,qy,qz,qw\n", 1, "'timestamp' is not a number"),
        ("0 0 0 0 0 0 1\n0 nan 0 0 0 0 1\n", 2, "not a finite number"),
        ("0 0 inf 0 0 0 1\n", 1, "not a finite number"),
        ("0 0 0 0 0 0 1\n\n0 0 0 0 0 0 0\n", 3, "quaternion qx qy qz qw is zero"),
        ("1 2 3 0 0 0 2\n", 1, "quaternion has length 2"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", 1, "not a rotation"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0\n", 1, "not a rotation"),  # a reflection, det -1
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1\n", 1, "last row of the 4x4 pose is 0 0 1 1"),
        ("1e300 0 0 0 1e300 0 0 0 1e300 0 0 0\n", 1, "not a rotation"),
    ],
)
def test_bad_pose_lines_name_file_and_line(tmp_path: Path, text: str, line: int, fragment: str) -> None:
    p = write(tmp_path, text)
    with raises_at(p, line, fragment):
        read_poses(p)


@pytest.mark.parametrize(
    "content, fragment",
    [
        (None, "file not found"),
        ("", "is empty"),
        ("  \n\t\n", "is empty"),
        ("# only a comment\n", "has no poses"),
        (b"\x00\x01\x02 binary", "not a text file"),
        (b"\xff\xfe0\x000\x00", "not a text file"),
    ],
)
def test_missing_empty_and_binary_pose_files(tmp_path: Path, content: str | bytes | None, fragment: str) -> None:
    p = tmp_path / "poses.txt" if content is None else write(tmp_path, content, "poses.txt")
    with raises_at(p, None, fragment):
        read_poses(p)


def test_png_given_as_pose_file_and_folder_given_as_file(tmp_path: Path) -> None:
    ok, png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    p = write(tmp_path, png.tobytes(), "poses.png")
    with raises_at(p, None, "not a text file"):
        read_poses(p)
    with raises_at(tmp_path, None, "is a folder"):
        read_poses(tmp_path)


def test_one_pose_per_image_in_order_and_count_mismatch(tmp_path: Path) -> None:
    p = write(tmp_path, "0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n2 0 0 0 0 0 1\n")
    poses = read_poses(p, ["a.png", "b.png", "c.png"])
    assert [T[0, 3] for T in poses] == [0, 1, 2]
    with raises_at(p, None, "has 3 poses but 2 images were given"):
        read_poses(p, ["a.png", "b.png"])


def test_tum_trajectory_matched_to_timestamp_named_images(tmp_path: Path) -> None:
    # Trajectory at 100 Hz, x = 10 * t; images 4 ms and 13 ms off the grid.
    lines = [f"{100 + k / 100:.6f} {10 * k / 100:.4f} 0 0 0 0 0 1" for k in range(20)]
    p = write(tmp_path, "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")
    poses = read_poses(p, ["rgb/100.034000.png", "rgb/100.107000.png", "rgb/100.001000.png"])
    np.testing.assert_allclose([T[0, 3] for T in poses], [0.3, 1.1, 0.0])
    with raises_at(p, None, "no pose within 0.02 s of image rgb/100.500000.png"):
        read_poses(p, ["rgb/100.034000.png", "rgb/100.500000.png"])


def test_eight_columns_with_non_timestamp_names_are_one_per_image(tmp_path: Path) -> None:
    p = write(tmp_path, "5 0 0 0 0 0 0 1\n3 1 0 0 0 0 0 1\n")
    poses = read_poses(p, ["00003.png", "00004.png"])  # digits but no fraction: not timestamps
    assert [T[0, 3] for T in poses] == [0, 1]


def test_pose_matrix_file_over_four_lines(tmp_path: Path) -> None:
    p = write(tmp_path, "\n".join(flat(row) for row in ROT_Z90_T) + "\n")
    np.testing.assert_allclose(read_pose_matrix(p), ROT_Z90_T)
    bad = write(tmp_path, "-inf -inf -inf -inf\n" * 3 + "0 0 0 1\n", "lost.txt")
    assert read_pose_matrix(bad, allow_nonfinite=True) is None
    with raises_at(bad, 1, "not a finite number"):
        read_pose_matrix(bad)
    with raises_at(p, None, "has 9 numbers"):
        read_pose_matrix(write(tmp_path, "1 0 0\n0 1 0\n0 0 1\n"))


# --- intrinsics ------------------------------------------------------------------------------------

K_EXPECTED = np.array([[585.0, 0.0, 320.0], [0.0, 580.0, 240.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    "text",
    [
        "585 0 320\n0 580 240\n0 0 1\n",
        "585, 0, 320, 0, 580, 240, 0, 0, 1",
        "[[585. 0. 320.]\n [0. 580. 240.]\n [0. 0. 1.]]\n",
        "# fx fy cx cy\n585 580 320 240\n",
        "585\n580\n320\n240\n",
    ],
)
def test_intrinsics_files_9_or_4_numbers(tmp_path: Path, text: str) -> None:
    np.testing.assert_array_equal(read_intrinsics(write(tmp_path, text), (640, 480)), K_EXPECTED)


def test_tum_presets_are_the_published_freiburg_calibrations(tmp_path: Path) -> None:
    expected = {"fr1": (517.3, 516.5, 318.6, 255.3), "fr2": (520.9, 521.0, 325.1, 249.7),
                "fr3": (535.4, 539.2, 320.1, 247.6)}
    for name, (fx, fy, cx, cy) in expected.items():
        K = read_intrinsics(name, (640, 480))
        np.testing.assert_array_equal(K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    np.testing.assert_array_equal(read_intrinsics("Freiburg2"), read_intrinsics("fr2"))
    with pytest.raises(MvdepthError, match="preset fr1 is the calibration of 640x480"):
        read_intrinsics("fr1", (320, 240))


def test_an_existing_file_named_like_a_preset_is_read_as_a_file(tmp_path: Path, monkeypatch) -> None:
    write(tmp_path, "100 100 50 40\n", "fr1")
    monkeypatch.chdir(tmp_path)
    np.testing.assert_array_equal(read_intrinsics("fr1"), [[100, 0, 50], [0, 100, 40], [0, 0, 1]])


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("585 0 320 0 580 240\n", None, "has 6 numbers; expected 9 (a 3x3 K) or 4 (fx fy cx cy)"),
        ("585 0 320\n0 580 240\n0 0 1\n0\n", None, "has 10 numbers"),
        ("0 580 320 240\n", 1, "focal length fx = 0 must be positive"),
        ("585 0 320\n0 -580 240\n0 0 1\n", 2, "focal length fy = -580 must be positive"),
        ("585 580\nnan 240\n", 2, "not a finite number"),
        ("585 0 320\n0 580 240\n0 0 2\n", 3, "last row of K is 0 0 2, expected 0 0 1"),
        ("585 0 320\n7 580 240\n0 0 1\n", 2, "K[1][0] is 7"),
        ("585 580 320 f\n", 1, "'f' is not a number"),
        ("585 580 700 240\n", 1, "principal point (700, 240) lies outside the 640x480 image"),
        ("585 580 320\n-5\n", 2, "principal point (320, -5) lies outside"),
    ],
)
def test_bad_intrinsics_name_file_and_line(tmp_path: Path, text: str, line: int | None, fragment: str) -> None:
    p = write(tmp_path, text)
    with raises_at(p, line, fragment):
        read_intrinsics(p, (640, 480))


def test_missing_intrinsics_file_mentions_the_presets(tmp_path: Path) -> None:
    with raises_at(tmp_path / "K.txt", None, "or a preset fr1, fr2, fr3"):
        read_intrinsics(tmp_path / "K.txt")


# --- TUM lists and trajectories ----------------------------------------------------------------------

TUM_HEADER = "# color images\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp filename\n"


def test_tum_list_reads_and_checks_files(tmp_path: Path) -> None:
    (tmp_path / "rgb").mkdir()
    for name in ("1.000000.png", "1.033000.png"):
        (tmp_path / "rgb" / name).write_bytes(b"x")
    p = write(tmp_path, TUM_HEADER + "1.000000 rgb/1.000000.png\n1.033000 rgb/1.033000.png\n", "rgb.txt")
    assert read_tum_list(p, check_files=True) == [(1.0, "rgb/1.000000.png"), (1.033, "rgb/1.033000.png")]
    p2 = write(tmp_path, TUM_HEADER + "1.000000 rgb/1.000000.png\n1.066000 rgb/1.066000.png\n", "rgb2.txt")
    assert len(read_tum_list(p2)) == 2
    with raises_at(p2, 5, "refers to 'rgb/1.066000.png', which does not exist"):
        read_tum_list(p2, check_files=True)


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("1.0 a.png\n0.5 b.png\n", 2, "is earlier than line 1's; entries must be sorted by time"),
        ("1.0 a.png\n2.0 b.png\n2.0 c.png\n", 3, "timestamp 2.000000 repeats line 2"),
        ("1.0 a.png extra\n", 1, "has 3 fields; a list line needs 2"),
        ("1.0\n", 1, "has 1 fields"),
        ("one a.png\n", 1, "'one' is not a number"),
        ("inf a.png\n", 1, "not a finite number"),
        (TUM_HEADER, None, "has no entries"),
    ],
)
def test_bad_tum_lists(tmp_path: Path, text: str, line: int | None, fragment: str) -> None:
    p = write(tmp_path, text, "rgb.txt")
    with raises_at(p, line, fragment):
        read_tum_list(p)


def test_trajectory_reads_timestamps_and_poses(tmp_path: Path) -> None:
    p = write(tmp_path, f"# ground truth\n10.0 1 2 3 0 0 {S} {S}\n10.5 0 0 0 0 0 0 1\n", "groundtruth.txt")
    ts, poses = read_trajectory(p)
    np.testing.assert_array_equal(ts, [10.0, 10.5])
    np.testing.assert_allclose(poses[0], ROT_Z90_T, atol=1e-12)


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("10.0 0 0 0 0 0 1\n", 1, "has 7 numbers; a pose line needs 8 (timestamp tx ty tz qx qy qz qw)"),
        ("10.0 0 0 0 0 0 0 1\n9.0 0 0 0 0 0 0 1\n", 2, "must be sorted"),
        ("10.0 0 0 0 0 0 0 1\n10.0 0 0 0 0 0 0 1\n", 2, "repeats line 1"),
        ("10.0 0 0 0 0 0 0 0\n", 1, "zero"),
        ("nan 0 0 0 0 0 0 1\n", 1, "not a finite number"),
    ],
)
def test_bad_trajectories(tmp_path: Path, text: str, line: int, fragment: str) -> None:
    p = write(tmp_path, text, "groundtruth.txt")
    with raises_at(p, line, fragment):
        read_trajectory(p)


# --- association ------------------------------------------------------------------------------------

def _associate_reference(a: list[float], b: list[float], max_dt: float) -> list[tuple[int, int]]:
    """TUM associate.py's algorithm written out plainly (all pairs, greedy by difference)."""
    pairs = sorted((abs(x - y), i, j) for i, x in enumerate(a) for j, y in enumerate(b) if abs(x - y) < max_dt)
    used_a, used_b, out = set(), set(), []
    for _, i, j in pairs:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j))
    return sorted(out)


def test_associate_hand_checked() -> None:
    assert associate([0.0, 0.03, 0.06, 0.10], [0.005, 0.031, 0.032, 0.2]) == [(0, 0), (1, 1)]
    assert associate([0.0, 0.01], [0.009]) == [(1, 0)]  # the nearer one wins, each used once
    assert associate([0.0], [0.0199]) == [(0, 0)]
    assert associate([0.0], [0.0201]) == []
    assert associate([1.0, 2.0], [2.001, 0.999]) == [(0, 1), (1, 0)]  # indices into unsorted input
    assert associate([], [1.0]) == []


def test_associate_matches_tum_algorithm_on_random_streams() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.sort(rng.uniform(0, 2, 60)).tolist()
        b = np.sort(rng.uniform(0, 2, 150)).tolist()
        assert associate(a, b, 0.02) == _associate_reference(a, b, 0.02)
