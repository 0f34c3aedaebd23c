"""cameras.json and trajectory.txt: written and read back (the poses and K used), malformed files
as one-line errors, and `predict`'s camera of its reference."""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli.cameras_io import (CAMERAS_JSON, TRAJECTORY_TXT, CameraRecord, frame_timestamp, load_cameras,
                                    read_cameras, write_cameras, write_folder_cameras)
from mvdepth_cli.cli import cli
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.geometry import make_K, pose_from_tq
from mvdepth_cli.parsers import read_poses, read_trajectory

from conftest import plane_scene, write_scene


def _records(n: int = 4) -> list[CameraRecord]:
    rng = np.random.default_rng(7)
    out = []
    for k in range(n):
        q = rng.normal(size=4)
        T = pose_from_tq(rng.normal(size=3) * 3, q / np.linalg.norm(q))
        K = make_K(500.0 + k + 1 / 3, 498.25 - k / 7, 319.5 + k * math.pi, 239.5 - k)
        out.append(CameraRecord(f"frame-{k:06d}", 640, 480 + k, K, T, timestamp=1305031102.175304 + k / 30))
    return out


def test_cameras_round_trip_gives_the_poses_and_K_written(tmp_path: Path) -> None:
    records = _records()
    write_folder_cameras(tmp_path, records, units="model", depth_unit_m=0.37)
    doc = load_cameras(tmp_path)  # the folder, or the file
    assert doc.units == "model" and doc.depth_unit_m == 0.37
    back = read_cameras(tmp_path / CAMERAS_JSON)
    assert [r.stem for r in back] == [r.stem for r in records]
    for a, b in zip(records, back):
        assert (b.width, b.height) == (a.width, a.height)
        np.testing.assert_array_equal(b.K, a.K)  # JSON floats are exact
        np.testing.assert_array_equal(b.world_T_cam, a.world_T_cam)
    raw = json.loads((tmp_path / CAMERAS_JSON).read_text())
    assert raw["version"] == 1 and set(raw["frames"][0]) == {"stem", "width", "height", "K", "world_T_cam"}
    # the TUM trajectory: timestamps (given, else the index), and the same poses to 9 digits
    stamps, poses = read_trajectory(tmp_path / TRAJECTORY_TXT)
    np.testing.assert_allclose(stamps, [1305031102.175304 + k / 30 for k in range(4)], atol=2e-6)
    for a, T in zip(records, poses):
        np.testing.assert_allclose(T, a.world_T_cam, atol=1e-7)
    assert len(read_poses(tmp_path / TRAJECTORY_TXT)) == len(records)  # a pose file `predict` reads too
    # without timestamps: each frame's place in the list
    write_folder_cameras(tmp_path, [replace(r, timestamp=None) for r in records])
    assert list(read_trajectory(tmp_path / TRAJECTORY_TXT)[0]) == [0, 1, 2, 3]
    # the source images, where recorded, and whether they were undistorted
    with_images = [replace(r, image=f"../rgb/{r.stem}.png", undistorted=k % 2 == 1) for k, r in enumerate(records)]
    write_folder_cameras(tmp_path, with_images)
    assert [(r.image, r.undistorted) for r in read_cameras(tmp_path)] == [(r.image, r.undistorted) for r in with_images]
    raw = json.loads((tmp_path / CAMERAS_JSON).read_text())
    assert raw["frames"][0]["image"] == "../rgb/frame-000000.png" and "undistorted" not in raw["frames"][0]
    assert raw["frames"][1]["undistorted"] is True


def test_image_references_are_relative_to_the_cameras_folder(tmp_path: Path) -> None:
    from mvdepth_cli.cameras_io import image_reference

    assert image_reference(tmp_path / "in" / "rgb" / "a.png", tmp_path / "out") == "../in/rgb/a.png"
    assert image_reference(tmp_path / "out" / "a.png", tmp_path / "out") == "a.png"


def test_trajectory_timestamps_are_tum_times_or_indices() -> None:
    assert frame_timestamp("1305031102.175304", 4) == pytest.approx(1305031102.175304)
    assert frame_timestamp("frame-000012", 12) == 12 and isinstance(frame_timestamp("000012", 12), int)
    assert frame_timestamp("x", 3, timestamp=7.25) == 7.25


@pytest.mark.parametrize("text, needle", [
    ("", "empty"),
    ("{not json", "not valid JSON"),
    ("[]", "no \"frames\" list"),
    ('{"version": 2, "units": "m", "depth_unit_m": 1, "frames": []}', "version 2"),
    ('{"version": 1, "units": "ft", "depth_unit_m": 1, "frames": []}', "\"units\""),
    ('{"version": 1, "units": "m", "depth_unit_m": -1, "frames": []}', "depth_unit_m"),
    ('{"version": 1, "units": "m", "depth_unit_m": 1, "frames": [{"stem": "a"}]}', "frame 0 must have"),
    ('{"version": 1, "units": "m", "depth_unit_m": 1, "frames": [{"stem": "a", "width": 4, "height": 4, '
     '"K": [[1, 0], [0, 1]], "world_T_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}]}', "3x3"),
    ('{"version": 1, "units": "m", "depth_unit_m": 1, "frames": [{"stem": "a", "width": 4.5, "height": 4, '
     '"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "world_T_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], '
     '[0, 0, 0, 1]]}]}', "width"),
    ('{"version": 1, "units": "m", "depth_unit_m": 1, "frames": [{"stem": "a", "width": 4, "height": 4, '
     '"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "world_T_cam": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], '
     '[0, 0, 0, 1]]}]}', "rigid"),
    ('{"version": 1, "units": "m", "depth_unit_m": 1, "frames": [{"stem": "a", "width": 4, "height": 4, '
     '"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "world_T_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], '
     '[0, 0, 0, 1]], "image": 5}]}', "image must be"),
    ('{"version": 1, "units": "m", "depth_unit_m": 1, "frames": [{"stem": "a", "width": 4, "height": 4, '
     '"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "world_T_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], '
     '[0, 0, 0, 1]], "undistorted": "yes"}]}', "undistorted must be"),
])
def test_malformed_cameras_files_give_one_line_errors(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / CAMERAS_JSON
    path.write_text(text)
    with pytest.raises(MvdepthError) as e:
        read_cameras(path)
    message = str(e.value)
    assert needle in message and str(path) in message and "\n" not in message


def test_writing_checks_the_cameras(tmp_path: Path) -> None:
    bad = CameraRecord("a", 4, 4, np.eye(3), np.diag([1.0, 1.0, 1.0, 2.0]))
    with pytest.raises(MvdepthError, match="rigid"):
        write_cameras(tmp_path / CAMERAS_JSON, [bad])
    assert not (tmp_path / CAMERAS_JSON).exists()


def test_predict_writes_the_camera_of_its_reference(tmp_path: Path) -> None:
    scene = plane_scene(2.0)
    first = write_scene(tmp_path / "in", scene)
    second = write_scene(tmp_path / "in2", plane_scene(2.0, seed=1), stem="other")
    out = tmp_path / "out"
    for files in (first, second, first):  # the same reference again replaces its entry
        result = CliRunner().invoke(cli, ["predict", *map(str, files["images"]), "--poses", str(files["poses"]),
                                          "--intrinsics", str(files["K"]), "--method", "planesweep", "--out", str(out)])
        assert result.exit_code == 0, result.output
    cams = read_cameras(out)
    assert [c.stem for c in cams] == ["other", "ref"]
    ref_rgb, _, K, world_T_ref, _ = scene
    cam = cams[1]
    assert (cam.width, cam.height) == (ref_rgb.shape[1], ref_rgb.shape[0])
    np.testing.assert_allclose(cam.K, K, atol=1e-6)  # as the K file holds it (6 decimals)
    np.testing.assert_allclose(cam.world_T_cam, world_T_ref, atol=1e-9)
    assert (out / cam.image).resolve() == Path(first["images"][0]).resolve() and not cam.undistorted
    assert load_cameras(out).units == "m"
    stamps, _ = read_trajectory(out / TRAJECTORY_TXT)
    assert list(stamps) == [0, 1]
    # a frame whose depth is no longer in the folder is dropped at the next write
    (out / "other.invdepth.exr").unlink()
    result = CliRunner().invoke(cli, ["predict", *map(str, first["images"]), "--poses", str(first["poses"]),
                                      "--intrinsics", str(first["K"]), "--method", "planesweep", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert [c.stem for c in read_cameras(out)] == ["ref"]


def test_predict_cost_sets_what_sgm_matches_and_is_refused_for_planesweep(tmp_path: Path) -> None:
    files = write_scene(tmp_path / "in", plane_scene(2.0))
    args = ["predict", *map(str, files["images"]), "--poses", str(files["poses"]), "--intrinsics", str(files["K"])]
    outs = []
    for cost in ("ad", "contrast"):
        out = tmp_path / cost
        result = CliRunner().invoke(cli, [*args, "--method", "sgm", "--cost", cost, "--out", str(out)])
        assert result.exit_code == 0, result.output
        outs.append((out / "ref.invdepth.exr").read_bytes())
    assert outs[0] != outs[1]
    bad = CliRunner().invoke(cli, [*args, "--method", "planesweep", "--cost", "contrast", "--out", str(tmp_path / "x")])
    assert bad.exit_code != 0 and "--cost applies to the hybrid and sgm" in bad.output
    assert len(bad.output.strip().splitlines()) == 1 and "Traceback" not in bad.output
    assert not (tmp_path / "x" / "ref.invdepth.exr").exists()
