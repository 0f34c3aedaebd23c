"""Dataset readers: one synthetic posed RGB-D path written in every layout reads back identically;
each layout's own rules (association, skipped frames, intrinsics sources) and bad folders."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvdepth_cli.datasets import open_sequence
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.geometry import pose_from_tq, rot_to_quat
from mvdepth_cli.parsers import TUM_PRESETS

W, H = 32, 24
N = 6
K = np.array([[30.0, 0.0, 15.5], [0.0, 29.0, 11.5], [0.0, 0.0, 1.0]])
T0 = 1305031102.0


def path_poses(n: int = N) -> list[np.ndarray]:
    """Camera-to-world: 0.1 m steps along x, 3 degrees of yaw per frame."""
    poses = []
    for k in range(n):
        half = math.radians(3.0 * k) / 2
        poses.append(pose_from_tq([0.1 * k, 0.02 * k, 0.0], [0.0, math.sin(half), 0.0, math.cos(half)]))
    return poses


def frame_data(k: int) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 image and depth in whole millimetres (pixel (0, 0) invalid) of frame k."""
    rng = np.random.default_rng(k)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth_mm = rng.integers(500, 5000, (H, W)).astype(np.float64)
    depth_mm[0, 0] = 0
    return rgb, depth_mm / 1000.0


def save_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[:, :, ::-1])


def save_depth(path: Path, depth_m: np.ndarray, scale: float, invalid: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    code = np.round(depth_m * scale).astype(np.uint16)
    code[depth_m == 0] = invalid
    assert cv2.imwrite(str(path), code)


def flat(M: np.ndarray) -> str:
    return " ".join(f"{v:.17g}" for v in np.asarray(M).reshape(-1))


def tq(T: np.ndarray) -> str:
    return flat(np.concatenate([T[:3, 3], rot_to_quat(T[:3, :3])]))


def write_tum(root: Path, n: int = N) -> Path:
    """rgb at 30 Hz; depth 5 ms later; poses 1 ms after each rgb except the last frame (none)."""
    root.mkdir(parents=True)
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# ground truth"]
    for k, T in enumerate(path_poses(n + 1)):
        t = T0 + k / 30
        rgb, depth = frame_data(k)
        save_rgb(root / "rgb" / f"{t:.6f}.png", rgb)
        save_depth(root / "depth" / f"{t + 0.005:.6f}.png", depth, 5000.0)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        if k < n:
            gt_lines.append(f"{t + 0.001:.6f} {tq(T)}")
    gt_lines.append(f"{T0 + 100:.6f} 0 0 0 0 0 0 1")  # far from every image
    for name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines), ("groundtruth.txt", gt_lines)):
        (root / name).write_text("\n".join(lines) + "\n")
    return root


def write_7scenes(root: Path, n: int = N, with_k: bool = True) -> Path:
    root.mkdir(parents=True)
    for k, T in enumerate(path_poses(n)):
        rgb, depth = frame_data(k)
        save_rgb(root / f"frame-{k:06d}.color.png", rgb)
        save_depth(root / f"frame-{k:06d}.depth.png", depth, 1000.0, invalid=65535)
        (root / f"frame-{k:06d}.pose.txt").write_text("\n".join(flat(row) for row in T) + "\n")
    if with_k:
        (root / "camera-intrinsics.txt").write_text("\n".join(flat(row) for row in K) + "\n")
    return root


def write_dvmvs(root: Path, n: int = N) -> Path:
    root.mkdir(parents=True)
    lines = []
    for k, T in enumerate(path_poses(n)):
        rgb, depth = frame_data(k)
        save_rgb(root / "images" / f"{k + 3:05d}.png", rgb)
        save_depth(root / "depth" / f"{k + 3:05d}.png", depth, 1000.0)
        lines.append(flat(T))
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    (root / "K.txt").write_text("\n".join(flat(row) for row in K) + "\n")
    return root


def write_folder(root: Path, n: int = N) -> Path:
    root.mkdir(parents=True)
    for k in range(n):
        save_rgb(root / f"img{k}.png", frame_data(k)[0])
    (root / "poses.txt").write_text("# tx ty tz qx qy qz qw\n" + "\n".join(tq(T) for T in path_poses(n)) + "\n")
    (root / "intrinsics.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    return root


WRITERS = {"tum": write_tum, "7scenes": write_7scenes, "dvmvs": write_dvmvs, "folder": write_folder}


@pytest.fixture
def k_file(tmp_path: Path) -> Path:
    p = tmp_path / "K_for_tum.txt"
    p.write_text(flat(K))
    return p


@pytest.mark.parametrize("layout", list(WRITERS))
def test_every_layout_reads_the_same_frames_poses_and_K(tmp_path: Path, layout: str, k_file: Path) -> None:
    root = WRITERS[layout](tmp_path / f"seq_{layout}")
    seq = open_sequence(root, intrinsics=k_file if layout == "tum" else None)
    assert seq.format == layout and seq.notes[0] == f"layout: {layout} (auto-detected)"
    assert len(seq) == N and seq.warnings == []
    for k, (frame, T) in enumerate(zip(seq.frames, path_poses())):
        np.testing.assert_allclose(frame.world_T_cam, T, atol=1e-12)
        np.testing.assert_array_equal(frame.K, K)
        rgb, depth = frame_data(k)
        np.testing.assert_array_equal(seq.load_image(k), rgb)
        gt = seq.load_depth(k)
        if layout == "folder":
            assert gt is None
        else:
            assert gt.dtype == np.float32 and gt[0, 0] == 0  # invalid (0, or 65535 in 7-Scenes) -> 0
            np.testing.assert_array_equal(gt, depth.astype(np.float32))


def test_frame_names_follow_each_layout(tmp_path: Path, k_file: Path) -> None:
    assert open_sequence(write_tum(tmp_path / "t"), intrinsics=k_file).frames[1].name == f"{T0 + 1 / 30:.6f}"
    assert open_sequence(write_7scenes(tmp_path / "s")).frames[1].name == "frame-000001"
    assert open_sequence(write_dvmvs(tmp_path / "d")).frames[1].name == "00004"
    assert open_sequence(write_folder(tmp_path / "f")).frames[1].name == "img1"


def test_explicit_format_and_unknown_format(tmp_path: Path) -> None:
    root = write_dvmvs(tmp_path / "d")
    seq = open_sequence(root, format="dvmvs")
    assert seq.format == "dvmvs" and seq.notes[0] == "layout: dvmvs"
    with pytest.raises(MvdepthError, match="unknown format 'kitti'"):
        open_sequence(root, format="kitti")
    with pytest.raises(MvdepthError, match=r"rgb\.txt: file not found"):
        open_sequence(root, format="tum")


# --- TUM ---------------------------------------------------------------------------------------------

def test_tum_skips_and_lists_frames_without_pose(tmp_path: Path, k_file: Path) -> None:
    seq = open_sequence(write_tum(tmp_path / "t"), intrinsics=k_file)
    last = f"{T0 + N / 30:.6f}"
    assert seq.skipped == [f"{last}: no pose within 0.02 s in groundtruth.txt"]
    assert any("1 of 7 colour frames have no pose" in note for note in seq.notes)


def test_tum_depth_further_than_20ms_is_not_associated(tmp_path: Path, k_file: Path) -> None:
    root = write_tum(tmp_path / "t")
    lines = (root / "depth.txt").read_text().split("\n")
    t, name = lines[2].split()  # frame 1's depth, moved to 25 ms after its colour frame
    moved = f"{float(t) + 0.020:.6f}"
    (root / name).rename(root / f"depth/{moved}.png")
    lines[2] = f"{moved} depth/{moved}.png"
    (root / "depth.txt").write_text("\n".join(lines))
    seq = open_sequence(root, intrinsics=k_file)
    assert seq.frames[1].depth_path is None and seq.load_depth(1) is None
    assert seq.frames[0].depth_path is not None and seq.frames[2].depth_path is not None


def test_tum_preset_from_folder_name(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg2_synthetic"
    root.mkdir()
    save_rgb(root / "rgb/10.000000.png", np.zeros((480, 640, 3), np.uint8))
    (root / "rgb.txt").write_text("10.000000 rgb/10.000000.png\n")
    (root / "groundtruth.txt").write_text("10.001 0 0 0 0 0 0 1\n")
    seq = open_sequence(root)
    fx, fy, cx, cy = TUM_PRESETS["fr2"]
    np.testing.assert_array_equal(seq.frames[0].K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert "intrinsics: fr2 (from the folder name)" in seq.notes
    assert seq.frames[0].depth_path is None and any("no depth.txt" in note for note in seq.notes)


def test_tum_without_intrinsics_or_preset_name_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(MvdepthError, match="no intrinsics; give --intrinsics"):
        open_sequence(write_tum(tmp_path / "my_recording"))


def test_tum_k_file_in_the_folder_comes_before_the_name_preset(tmp_path: Path) -> None:
    root = write_tum(tmp_path / "rgbd_dataset_freiburg1_own_calibration")
    (root / "K.txt").write_text(flat(K))
    seq = open_sequence(root)
    np.testing.assert_array_equal(seq.frames[0].K, K)
    assert f"intrinsics: {root / 'K.txt'}" in seq.notes


def test_tum_missing_lists_and_files(tmp_path: Path, k_file: Path) -> None:
    root = write_tum(tmp_path / "t")
    (root / "groundtruth.txt").unlink()
    with pytest.raises(MvdepthError, match=r"groundtruth\.txt: not found; a TUM folder needs"):
        open_sequence(root, intrinsics=k_file)
    root = write_tum(tmp_path / "t2")
    first = (root / "rgb.txt").read_text().split("\n")[1].split()[1]
    (root / first).unlink()
    with pytest.raises(MvdepthError, match=rf"rgb\.txt:2: refers to '{first}', which does not exist"):
        open_sequence(root, intrinsics=k_file)


def test_tum_unsorted_rgb_list(tmp_path: Path, k_file: Path) -> None:
    root = write_tum(tmp_path / "t")
    lines = (root / "rgb.txt").read_text().split("\n")
    lines[2], lines[3] = lines[3], lines[2]
    (root / "rgb.txt").write_text("\n".join(lines))
    with pytest.raises(MvdepthError, match=r"rgb\.txt:4: timestamp .* must be sorted by time"):
        open_sequence(root, intrinsics=k_file)


def test_icl_nuim_trajectory_name(tmp_path: Path, k_file: Path) -> None:
    root = write_tum(tmp_path / "living_room_traj0_frei_png")
    (root / "groundtruth.txt").rename(root / "livingRoom0.gt.freiburg")
    seq = open_sequence(root, intrinsics=k_file)
    assert len(seq) == N and "poses: livingRoom0.gt.freiburg" in seq.notes


# --- 7-Scenes ----------------------------------------------------------------------------------------

def test_7scenes_skips_missing_and_lost_poses_and_notes_colour_focal(tmp_path: Path) -> None:
    root = write_7scenes(tmp_path / "s")
    (root / "frame-000002.pose.txt").unlink()
    (root / "frame-000004.pose.txt").write_text("-inf -inf -inf -inf\n" * 3 + "0 0 0 1\n")
    seq = open_sequence(root)
    assert [f.name for f in seq.frames] == ["frame-000000", "frame-000001", "frame-000003", "frame-000005"]
    assert seq.skipped == ["frame-000002: no frame-000002.pose.txt", "frame-000004: pose is not finite (tracking lost)"]
    assert any("f = 525" in note for note in seq.notes)


def test_7scenes_needs_intrinsics(tmp_path: Path, k_file: Path) -> None:
    root = write_7scenes(tmp_path / "s", with_k=False)
    with pytest.raises(MvdepthError, match="no intrinsics; give --intrinsics"):
        open_sequence(root)
    seq = open_sequence(root, intrinsics=k_file)
    np.testing.assert_array_equal(seq.frames[0].K, K)
    assert not any("f = 525" in note for note in seq.notes)


def test_7scenes_bad_pose_file_names_file_and_line(tmp_path: Path) -> None:
    root = write_7scenes(tmp_path / "s")
    (root / "frame-000001.pose.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(MvdepthError, match=r"frame-000001\.pose\.txt: rotation part of the pose is not a rotation"):
        open_sequence(root)


# --- DeepVideoMVS and plain folders ------------------------------------------------------------------

def test_pose_file_with_fewer_lines_than_images(tmp_path: Path) -> None:
    root = write_dvmvs(tmp_path / "d")
    lines = (root / "poses.txt").read_text().strip().split("\n")
    (root / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(MvdepthError, match=rf"poses\.txt: has {N - 1} poses but {N} images were given"):
        open_sequence(root)


def test_missing_depth_map_leaves_that_frame_without_depth(tmp_path: Path) -> None:
    root = write_dvmvs(tmp_path / "d")
    (root / "depth" / "00005.png").unlink()
    seq = open_sequence(root)
    assert seq.frames[2].depth_path is None and seq.frames[1].depth_path is not None
    assert any("1 of 6 frames have no depth/ map" in note for note in seq.notes)


def test_folder_with_images_but_no_poses(tmp_path: Path) -> None:
    root = write_folder(tmp_path / "f")
    (root / "poses.txt").unlink()
    with pytest.raises(MvdepthError, match="images but no poses; put one of poses.txt"):
        open_sequence(root)
    with pytest.raises(MvdepthError, match=r"no poses; put one of poses\.txt, trajectory\.txt, groundtruth\.txt"):
        open_sequence(root, format="folder")


def test_folder_in_images_subfolder_with_tum_trajectory(tmp_path: Path) -> None:
    root = tmp_path / "f"
    gt = []
    for k, T in enumerate(path_poses(3)):
        save_rgb(root / "images" / f"{T0 + k:.6f}.png", frame_data(k)[0])
        gt.append(f"{T0 + k + 0.004:.6f} {tq(T)}")
    (root / "trajectory.txt").write_text("\n".join(reversed(gt)) + "\n")  # order does not matter here
    (root / "K.txt").write_text(flat(K))
    seq = open_sequence(root)
    assert seq.format == "folder" and len(seq) == 3
    for frame, T in zip(seq.frames, path_poses(3)):
        np.testing.assert_allclose(frame.world_T_cam, T, atol=1e-12)


def test_folder_ignores_mvdepth_outputs_and_refuses_colliding_names(tmp_path: Path) -> None:
    root = write_folder(tmp_path / "f")
    save_rgb(root / "img0.preview.png", frame_data(0)[0])
    save_depth(root / "img0.depth.png", frame_data(0)[1], 5000.0)
    assert len(open_sequence(root)) == N
    save_rgb(root / "img0.jpg", frame_data(0)[0])
    lines = (root / "poses.txt").read_text().strip().split("\n")
    (root / "poses.txt").write_text("\n".join(lines + lines[-1:]) + "\n")
    with pytest.raises(MvdepthError, match="the same name 'img0'"):
        open_sequence(root)


def test_unknown_layout_and_missing_folder(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello\n")
    with pytest.raises(MvdepthError, match="unknown layout; expected TUM"):
        open_sequence(tmp_path)
    with pytest.raises(MvdepthError, match="folder not found"):
        open_sequence(tmp_path / "nope")
    with pytest.raises(MvdepthError, match="not a folder"):
        open_sequence(tmp_path / "notes.txt")


def test_millimetre_poses_and_static_camera_warn(tmp_path: Path) -> None:
    root = write_dvmvs(tmp_path / "mm")
    mm = [T.copy() for T in path_poses()]
    for T in mm:
        T[:3, 3] *= 1000.0
    (root / "poses.txt").write_text("\n".join(flat(T) for T in mm) + "\n")
    warnings = open_sequence(root).warnings
    assert len(warnings) == 1 and "looks like millimetres" in warnings[0]
    (root / "poses.txt").write_text("\n".join(flat(np.eye(4)) for _ in range(N)) + "\n")
    warnings = open_sequence(root).warnings
    assert len(warnings) == 1 and "no baseline" in warnings[0]


def test_7scenes_every_and_index_count_the_frames_without_a_pose(tmp_path: Path) -> None:
    import csv

    from click.testing import CliRunner

    from mvdepth_cli.cli import cli

    root = write_7scenes(tmp_path / "s", n=8)
    (root / "frame-000002.pose.txt").unlink()  # a gap: positions after it must not shift
    seq = open_sequence(root)
    assert [f.position for f in seq.frames] == [0, 1, 3, 4, 5, 6, 7]
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["sequence", str(root), "--out", str(out), "--every", "3", "--method", "planesweep",
                                 "--min-baseline", "0", "--min-angle", "0"])
    assert r.exit_code == 0, r.output
    with open(out / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    # every 3rd frame of the recording: positions 0, 3, 6 (2 has no pose, so is not there to pick)
    assert [(row["frame"], row["index"]) for row in rows] == [("frame-000000", "0"), ("frame-000003", "3"),
                                                              ("frame-000006", "6")]
