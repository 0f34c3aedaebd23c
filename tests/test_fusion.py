"""TSDF fusion (`tsdf`, `fusion`, `mvdepth fuse`): a box room of known geometry rendered analytically
from cameras inside it is fused into a mesh within one voxel of its walls, covering them; the folder
reader and the command on such a scene written as `sequence` writes it; malformed inputs."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli.cameras_io import CameraRecord, write_folder_cameras
from mvdepth_cli.cli import cli
from mvdepth_cli.depth_io import write_exr
from mvdepth_cli.depth_io.mesh import read_mesh_ply
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.fusion import fuse_folder, write_mesh_ply
from mvdepth_cli.geometry import make_K
from mvdepth_cli.tsdf import DepthFrame, TSDFVolume, fuse

from conftest import assert_one_line_error

LO, HI = np.array([-1.0, -0.8, -1.2]), np.array([1.2, 0.9, 1.0])  # the room's walls (m)
W, H = 64, 48
K = make_K(40.0, 40.0, 31.5, 23.5)


def render_box(world_T_cam: np.ndarray) -> np.ndarray:
    """z-depth (H, W) float32 m of the room's walls seen from inside (rays to the first wall)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ world_T_cam[:3, :3].T
    o = world_T_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rays > 0, (HI - o) / rays, (LO - o) / rays)
    return np.min(np.where(np.isfinite(t) & (t > 0), t, np.inf), -1).astype(np.float32)  # z = t (ray z = 1)


def room_cameras(n_turn: int = 8) -> list[np.ndarray]:
    """Cameras near the room's centre turning around the vertical, looking a little up and down."""
    poses = []
    for a in np.linspace(0, 2 * np.pi, n_turn, endpoint=False):
        for tilt in (-0.5, 0.5):
            ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = ry @ rx, [0.1, 0.05, -0.1]
            poses.append(T)
    return poses


def wall_distance(points: np.ndarray) -> np.ndarray:
    """Distance (m) of points to the nearest wall of the room (from inside or outside)."""
    inside = np.min(np.concatenate([points - LO, HI - points], 1), 1)
    outside = np.max(np.maximum(LO - points, points - HI), 1)
    return np.where(outside > 0, outside, np.abs(inside))


def wall_samples(step: float = 0.05) -> np.ndarray:
    """Points on the four vertical walls at mid height (where every camera ring sees them)."""
    y = np.arange(-0.3, 0.35, step)
    pts = []
    for x in np.arange(LO[0] + 0.2, HI[0] - 0.2, step):
        pts += [[x, yy, LO[2]] for yy in y] + [[x, yy, HI[2]] for yy in y]
    for z in np.arange(LO[2] + 0.2, HI[2] - 0.2, step):
        pts += [[LO[0], yy, z] for yy in y] + [[HI[0], yy, z] for yy in y]
    return np.array(pts)


def box_frames(poses: list[np.ndarray]) -> list[DepthFrame]:
    colour = np.zeros((H, W, 3), np.uint8)
    colour[..., 0] = 200  # a red room
    return [DepthFrame(render_box(T), K, T, colour) for T in poses]


@pytest.mark.parametrize("voxel", [0.05, 0.08])
def test_box_room_fuses_within_one_voxel_of_its_walls(voxel):
    from scipy.spatial import cKDTree

    frames = box_frames(room_cameras())
    mesh = fuse(lambda: iter(frames), voxel, max_depth=5.0, min_views=1)
    assert len(mesh.faces) > 1000 and mesh.faces.max() < len(mesh.vertices)
    assert wall_distance(mesh.vertices.astype(np.float64)).max() < voxel  # accurate: every vertex
    gaps, _ = cKDTree(mesh.vertices).query(wall_samples())
    assert np.quantile(gaps, 0.99) < voxel  # complete: the walls are covered
    assert np.all(mesh.colors[:, 0] == 200) and np.all(mesh.colors[:, 1:] == 0)


def test_unseen_space_makes_no_surface_and_max_depth_is_obeyed():
    frames = box_frames(room_cameras(4))
    with pytest.raises(MvdepthError, match="no valid depth up to 0.5"):  # the walls are 0.9+ m away
        fuse(lambda: iter(frames), 0.08, max_depth=0.5)
    mesh = fuse(lambda: iter(frames), 0.08, max_depth=1.25, min_views=1)
    cams = np.array([T[:3, 3] for T in room_cameras(4)])
    # no vertex beyond the maximum depth from every camera (1.5: the corner rays' length over z; + trunc)
    far = np.min(np.linalg.norm(mesh.vertices[:, None] - cams[None], axis=-1), 1)
    assert len(mesh.faces) > 0 and far.max() < 1.25 * 1.5 + 4 * 0.08
    assert len(mesh.faces) < 0.8 * len(fuse(lambda: iter(frames), 0.08, max_depth=5.0, min_views=1).faces)
    volume = TSDFVolume(0.1, 0.3)
    assert len(volume.mesh().faces) == 0  # nothing integrated: no surface


def _room_folder(tmp_path, with_confidence: bool = False):
    out = tmp_path / "out"
    out.mkdir()
    images = tmp_path / "images"
    images.mkdir()
    records = []
    import cv2

    for i, T in enumerate(room_cameras(6)):
        stem = f"{i:05d}"
        depth = render_box(T)
        write_exr(out / f"{stem}.invdepth.exr", (1.0 / depth).astype(np.float32))
        rgb = np.full((H, W, 3), (30, 160, 90), np.uint8)
        cv2.imwrite(str(images / f"{stem}.png"), rgb[:, :, ::-1])
        if with_confidence:
            conf = np.full((H, W), 255, np.uint8)
            conf[:, : W // 2] = 10  # the left half untrusted
            cv2.imwrite(str(out / f"{stem}.confidence.png"), conf)
        records.append(CameraRecord(stem, W, H, K, T))
    write_folder_cameras(out, records)
    return out, images


def test_a_surface_one_frame_alone_saw_is_left_out_by_min_views():
    frames = box_frames(room_cameras())
    wrong = DepthFrame(np.full((H, W), 0.5, np.float32), K, frames[0].world_T_cam, frames[0].rgb)  # a phantom wall
    phantom = fuse(lambda: iter([*frames, wrong]), 0.05, max_depth=5.0, min_views=1)
    assert wall_distance(phantom.vertices.astype(np.float64)).max() > 0.3  # the phantom is meshed
    kept = fuse(lambda: iter([*frames, wrong]), 0.05, max_depth=5.0, min_views=2)
    assert len(kept.faces) > 1000 and wall_distance(kept.vertices.astype(np.float64)).max() < 0.05


def test_fuse_folder_and_the_command_write_the_coloured_mesh(tmp_path):
    out, images = _room_folder(tmp_path)
    mesh = fuse_folder(out, voxel_m=0.08, images=images)
    assert wall_distance(mesh.vertices.astype(np.float64)).max() < 0.08
    assert np.all(mesh.colors == (30, 160, 90))
    result = CliRunner().invoke(cli, ["fuse", str(out), "--voxel", "0.08", "--images", str(images),
                                      "--mesh", str(tmp_path / "room.ply")])
    assert result.exit_code == 0, result.output
    vertices, faces, colors = read_mesh_ply(tmp_path / "room.ply")
    np.testing.assert_array_equal(vertices, mesh.vertices)
    np.testing.assert_array_equal(faces, mesh.faces)
    np.testing.assert_array_equal(colors, mesh.colors)
    grey = fuse_folder(out, voxel_m=0.08)  # no images: grey
    assert np.all(grey.colors == grey.colors[0])


def test_min_confidence_leaves_out_untrusted_pixels(tmp_path):
    out, _ = _room_folder(tmp_path, with_confidence=True)
    full = fuse_folder(out, voxel_m=0.08)
    masked = fuse_folder(out, voxel_m=0.08, min_confidence=0.5)
    assert 0 < len(masked.faces) < len(full.faces)
    assert wall_distance(masked.vertices.astype(np.float64)).max() < 0.08


def test_mesh_ply_round_trip_and_bad_files(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    f = np.array([[0, 1, 2]], np.int32)
    write_mesh_ply(tmp_path / "t.ply", type("M", (), {"vertices": v, "faces": f, "colors": None})())
    rv, rf, rc = read_mesh_ply(tmp_path / "t.ply")
    np.testing.assert_array_equal(rv, v)
    np.testing.assert_array_equal(rf, f)
    assert rc is None
    (tmp_path / "cut.ply").write_bytes((tmp_path / "t.ply").read_bytes()[:-3])
    with pytest.raises(Exception, match="cut.ply: holds"):
        read_mesh_ply(tmp_path / "cut.ply")


@pytest.mark.parametrize("damage, needle", [
    ("no_cameras", "cameras.json: file not found"),
    ("bad_json", "cameras.json: is not valid JSON"),
    ("missing_exr", "00002.invdepth.exr: not found"),
    ("wrong_size", "00001.invdepth.exr: is 32x16 but cameras.json says the frame is 64x48"),
    ("no_confidence", "00000.confidence.png: not found"),
    ("no_image", "has no image 00000.png"),
])
def test_malformed_folders_give_one_line_and_write_nothing(tmp_path, damage, needle):
    out, images = _room_folder(tmp_path)
    args = ["fuse", str(out), "--voxel", "0.08", "--mesh", str(tmp_path / "m.ply")]
    if damage == "no_cameras":
        (out / "cameras.json").unlink()
    elif damage == "bad_json":
        (out / "cameras.json").write_text("{")
    elif damage == "missing_exr":
        (out / "00002.invdepth.exr").unlink()
    elif damage == "wrong_size":
        write_exr(out / "00001.invdepth.exr", np.ones((16, 32), np.float32))
    elif damage == "no_confidence":
        args += ["--min-confidence", "0.5"]
    elif damage == "no_image":
        (images / "00000.png").unlink()
        args += ["--images", str(images)]
    result = CliRunner().invoke(cli, args)
    assert_one_line_error(result, needle)
    assert not (tmp_path / "m.ply").exists() and not list(tmp_path.glob(".m.ply*"))


def test_a_scene_too_large_for_the_grid_is_refused(tmp_path):
    out, _ = _room_folder(tmp_path)
    result = CliRunner().invoke(cli, ["fuse", str(out), "--voxel", "0.0005", "--mesh", str(tmp_path / "m.ply")])
    assert_one_line_error(result, "voxels of 0.0005, more than")  # the bounding box: before integrating
    doc = json.loads((out / "cameras.json").read_text())
    assert doc["units"] == "m"


def test_predicts_single_frame_fuses_with_min_views_1(tmp_path):
    from conftest import plane_scene, write_scene

    files = write_scene(tmp_path / "in", plane_scene(2.0))
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["predict", *map(str, files["images"]), "--poses", str(files["poses"]),
                                      "--intrinsics", str(files["K"]), "--method", "planesweep", "--out", str(out)])
    assert result.exit_code == 0, result.output
    one = CliRunner().invoke(cli, ["fuse", str(out), "--voxel", "0.05", "--mesh", str(tmp_path / "m.ply")])
    assert_one_line_error(one, "no surface seen by 2 frames", "--min-views 1")
    assert not (tmp_path / "m.ply").exists()
    ok = CliRunner().invoke(cli, ["fuse", str(out), "--voxel", "0.05", "--min-views", "1", "--images",
                                  str(tmp_path / "in"), "--mesh", str(tmp_path / "m.ply")])
    assert ok.exit_code == 0, ok.output
    vertices, faces, _ = read_mesh_ply(tmp_path / "m.ply")
    # the plane 2 m in front of the reference camera (at z = 0.05 in the world): most vertices on it
    assert len(faces) > 50 and np.median(np.abs(vertices[:, 2] - 2.05)) < 0.05
