"""COLMAP models (text and binary, written through pycolmap) and Nerfstudio transforms.json (OpenGL axes):
one generated scene in each reads back to the DeepVideoMVS layout's frames, poses and K; distorted
cameras are undistorted (a straight line stays straight); COLMAP's unknown scale; malformed files."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli import depth_io
from mvdepth_cli.cli import cli
from mvdepth_cli.datasets import open_sequence
from mvdepth_cli.datasets.colmap import TARGET_MEDIAN_DEPTH_M
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.synthetic import SceneGenerator

pycolmap = pytest.importorskip("pycolmap")

H, W = 48, 64
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes: OpenCV <-> OpenGL (its own inverse)


@pytest.fixture(scope="module")
def scene() -> dict:
    """A generated scene as a 4-frame sequence: images, depths (m), camera-to-world poses, one K."""
    s = SceneGenerator(height=H, width=W, n_meas=(3, 3), meas_depth=True, clean=True).sample(5)
    return {"rgb": [s.ref_rgb, *s.meas_rgbs], "depth": [s.depth_m, *s.meas_depth_m],
            "poses": [s.world_T_ref, *s.world_T_meas], "K": s.K, "names": [f"{k:06d}" for k in range(4)]}


def save_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[:, :, ::-1])


def write_images(folder: Path, scene: dict, depth: bool = False) -> None:
    for name, rgb, d in zip(scene["names"], scene["rgb"], scene["depth"]):
        save_rgb(folder / "images" / f"{name}.png", rgb)
        if depth:  # millimetres, 0 = invalid
            (folder / "depth").mkdir(exist_ok=True)
            assert cv2.imwrite(str(folder / "depth" / f"{name}.png"), np.round(d * 1000.0).astype(np.uint16))


def write_dvmvs(folder: Path, scene: dict) -> Path:
    write_images(folder, scene, depth=True)
    (folder / "poses.txt").write_text("".join(" ".join(f"{v:.17g}" for v in T.reshape(-1)) + "\n"
                                              for T in scene["poses"]))
    (folder / "K.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in scene["K"]) + "\n")
    return folder


def colmap_model(scene: dict, model: str = "PINHOLE", extra: tuple[float, ...] = (), points: bool = True,
                 size: tuple[int, int] = (W, H)):
    """A pycolmap reconstruction of the scene: one camera (COLMAP pixel convention: +0.5 px), images
    posed world-to-camera, and 3D points back-projected from the first frame's depth."""
    K = scene["K"]
    camera = pycolmap.Camera.create_from_model_name(1, model, float(K[0, 0]), *size)
    pinhole = ([K[0, 0]] if model.startswith(("SIMPLE", "RADIAL")) else [K[0, 0], K[1, 1]]) + \
        [K[0, 2] + 0.5, K[1, 2] + 0.5]
    camera.params = pinhole + list(extra)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    vs, us = np.mgrid[4:H:8, 4:W:8]
    uv = np.stack([us.ravel(), vs.ravel()], 1).astype(np.float64)
    d = scene["depth"][0][vs.ravel(), us.ravel()]
    uv, d = uv[d > 0], d[d > 0]
    for k, (name, world_T_cam) in enumerate(zip(scene["names"], scene["poses"])):
        keypoints = uv + 0.5 if (k == 0 and points) else np.zeros((0, 2))
        image = pycolmap.Image(name=f"{name}.png", keypoints=keypoints, camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.linalg.inv(world_T_cam)[:3]))
    if points:
        rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(K).T
        T = scene["poses"][0]
        for j, xyz in enumerate((rays * d[:, None]) @ T[:3, :3].T + T[:3, 3]):
            track = pycolmap.Track()
            track.add_element(1, j)
            rec.add_point3D(xyz, track)
    return rec


def write_colmap(folder: Path, scene: dict, binary: bool, where: str = "sparse/0", **kw) -> Path:
    write_images(folder, scene)
    model = folder / where
    model.mkdir(parents=True, exist_ok=True)
    rec = colmap_model(scene, **kw)
    (rec.write_binary if binary else rec.write_text)(str(model))
    return folder


def write_transforms(folder: Path, scene: dict, depth: bool = True, **extra: float) -> Path:
    write_images(folder, scene, depth=depth)
    K = scene["K"]
    frames = [{"file_path": f"images/{n}.png", "transform_matrix": (T @ GL_FROM_CV).tolist(),
               **({"depth_file_path": f"depth/{n}.png"} if depth else {})}
              for n, T in zip(scene["names"], scene["poses"])]
    data = {"camera_model": "OPENCV", "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5,
            "w": W, "h": H, **extra, "frames": frames[::-1]}  # listed in another order than the names'
    (folder / "transforms.json").write_text(json.dumps(data, indent=1))
    return folder


@pytest.mark.parametrize("layout", ["colmap-text", "colmap-binary", "nerfstudio"])
def test_colmap_and_transforms_read_as_the_dvmvs_layout(tmp_path: Path, scene: dict, layout: str) -> None:
    reference = open_sequence(write_dvmvs(tmp_path / "dvmvs", scene))
    if layout == "nerfstudio":
        seq = open_sequence(write_transforms(tmp_path / layout, scene))
    else:
        seq = open_sequence(write_colmap(tmp_path / layout, scene, binary=layout.endswith("binary")), scale=1.0)
    assert seq.format == layout.split("-")[0]
    assert seq.notes[0] == f"layout: {seq.format} (auto-detected)"
    assert [f.name for f in seq.frames] == [f.name for f in reference.frames] == scene["names"]
    for f, g in zip(seq.frames, reference.frames):
        np.testing.assert_allclose(f.world_T_cam, g.world_T_cam, atol=1e-9)
        np.testing.assert_allclose(f.K, g.K, atol=1e-9)
        assert f.undistort is None
        np.testing.assert_array_equal(seq.load_image(seq.frames.index(f)),
                                      reference.load_image(reference.frames.index(g)))
    if layout == "nerfstudio":  # depth_file_path, millimetres as Nerfstudio's default
        np.testing.assert_allclose(seq.load_depth(2), reference.load_depth(2))
    assert seq.depth_unit_m == 1.0


@pytest.mark.parametrize("where", ["sparse/0", "sparse", "."])
def test_colmap_model_folder_places_and_images_option(tmp_path: Path, scene: dict, where: str) -> None:
    folder = write_colmap(tmp_path / "p", scene, binary=False, where=where)
    seq = open_sequence(folder, "colmap", scale=1.0)
    assert len(seq) == 4 and seq.frames[0].image_path == folder / "images" / "000000.png"
    model = tmp_path / "model"
    model.mkdir()
    colmap_model(scene).write_text(str(model))  # no images beside it
    with pytest.raises(MvdepthError, match="give --images"):
        open_sequence(model)
    assert open_sequence(model, images=folder / "images", scale=1.0).frames[3].image_path.parent == folder / "images"


def test_colmap_without_scale_is_scaled_by_its_points_and_writes_model_units(tmp_path: Path, scene: dict,
                                                                            monkeypatch) -> None:  # noqa: ANN001
    folder = write_colmap(tmp_path / "p", scene, binary=True)
    seq = open_sequence(folder)
    median = float(np.median(scene["depth"][0][4:H:8, 4:W:8][scene["depth"][0][4:H:8, 4:W:8] > 0]))
    s = TARGET_MEDIAN_DEPTH_M / median
    assert seq.depth_unit_m == pytest.approx(s) and seq.scale["depth_unit"] == "model units"
    np.testing.assert_allclose(seq.frames[2].world_T_cam[:3, 3], scene["poses"][2][:3, 3] * s, atol=1e-9)
    assert any("model's own units" in n for n in seq.notes)

    monkeypatch.setenv("MVDEPTH_COST_PATH", "opencv")  # one cost-volume path for both runs (they differ by rounding)
    runner = CliRunner()
    base = ["sequence", str(folder), "--method", "planesweep", "--min-baseline", "0", "--min-angle", "0",
            "--workers", "1", "--quiet"]
    own = runner.invoke(cli, [*base, "--out", str(tmp_path / "own")])
    assert own.exit_code == 0, own.output
    assert "model's own units" in own.output
    summary = json.loads((tmp_path / "own" / "summary.json").read_text())
    assert summary["layout"] == "colmap" and summary["scale"]["depth_unit"] == "model units"
    assert summary["scale"]["metres_per_unit"] == pytest.approx(s)
    metric = runner.invoke(cli, [*base, "--out", str(tmp_path / "metric"), "--scale", repr(seq.depth_unit_m)])
    assert metric.exit_code == 0, metric.output
    assert json.loads((tmp_path / "metric" / "summary.json").read_text())["scale"]["depth_unit"] == "m"
    for name in scene["names"][1:]:  # the same computation, written in model units (1/unit = s / m)
        inv_own = depth_io.read_exr(tmp_path / "own" / f"{name}.invdepth.exr")
        inv_m = depth_io.read_exr(tmp_path / "metric" / f"{name}.invdepth.exr")
        np.testing.assert_allclose(inv_own, inv_m * seq.depth_unit_m, rtol=1e-6)


def test_colmap_without_points_takes_units_as_metres_and_warns(tmp_path: Path, scene: dict) -> None:
    folder = write_colmap(tmp_path / "p", scene, binary=False, points=False)
    with pytest.warns(UserWarning, match="no 3D points.*--scale"):
        seq = open_sequence(folder)
    assert seq.depth_unit_m == 1.0


def straightness_px(image_rgb: np.ndarray) -> float:
    """Largest distance (px) of the dark line's pixels (per column, intensity-weighted centre) from
    their least-squares straight line."""
    dark = 255.0 - image_rgb.astype(np.float64).mean(axis=2)
    dark[dark < 60] = 0
    cols = [u for u in range(8, image_rgb.shape[1] - 8) if dark[:, u].sum() > 200]
    v = np.array([(dark[:, u] * np.arange(image_rgb.shape[0])).sum() / dark[:, u].sum() for u in cols])
    u = np.array(cols, np.float64)
    fit = np.polyval(np.polyfit(u, v, 1), u)
    return float(np.abs(v - fit).max())


def line_image(K: np.ndarray, size: tuple[int, int], distorted_to_pinhole) -> np.ndarray:  # noqa: ANN001
    """What a distorted camera sees of a straight dark line across a pinhole view: each distorted
    pixel looks up the pinhole image at `distorted_to_pinhole(uv (N, 2)) -> uv (N, 2)`."""
    w, h = size
    pinhole = np.full((h, w, 3), 255, np.uint8)
    cv2.line(pinhole, (0, int(h * 0.12)), (w - 1, int(h * 0.3)), (0, 0, 0), 3, cv2.LINE_AA)  # off the centre
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    src = distorted_to_pinhole(np.stack([u.ravel(), v.ravel()], 1)).astype(np.float32)
    return cv2.remap(pinhole, src[:, 0].reshape(h, w), src[:, 1].reshape(h, w), cv2.INTER_LINEAR,
                     borderValue=(255, 255, 255))


@pytest.mark.parametrize("model,extra", [("SIMPLE_RADIAL", (-0.25,)), ("OPENCV", (-0.3, 0.08, 0.002, -0.001)),
                                         ("nerfstudio", (-0.3, 0.08, 0.002, -0.001))])
def test_distorted_camera_is_undistorted_so_a_straight_line_stays_straight(tmp_path: Path, scene: dict, model: str,
                                                                          extra: tuple) -> None:
    size = (160, 120)
    K = np.array([[120.0, 0.0, 79.5], [0.0, 120.0, 59.5], [0.0, 0.0, 1.0]])
    big = {**scene, "K": K, "rgb": [cv2.resize(im, size) for im in scene["rgb"]],
           "depth": [cv2.resize(d, size, interpolation=cv2.INTER_NEAREST) for d in scene["depth"]]}
    if model == "nerfstudio":
        k1, k2, p1, p2 = extra

        def to_pinhole(uv: np.ndarray) -> np.ndarray:
            xy = cv2.undistortPoints(uv[:, None, :], K, np.array([k1, k2, p1, p2]),
                                     criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10))
            return xy.reshape(-1, 2) * K[0, 0] + K[:2, 2]
    else:
        camera = colmap_model(big, model, extra, size=size).cameras[1]

        def to_pinhole(uv: np.ndarray) -> np.ndarray:  # pycolmap's inverse of the model, COLMAP pixels
            return camera.cam_from_img(uv + 0.5) * K[0, 0] + K[:2, 2]
    seen = line_image(K, size, to_pinhole)
    big["rgb"] = [seen] * 4
    if model == "nerfstudio":
        folder = write_transforms(tmp_path / "p", big, depth=False, w=size[0], h=size[1], fl_x=120.0, fl_y=120.0,
                                  cx=80.0, cy=60.0, k1=extra[0], k2=extra[1], p1=extra[2], p2=extra[3])
        seq = open_sequence(folder)
    else:
        seq = open_sequence(write_colmap(tmp_path / "p", big, binary=True, model=model, extra=extra, size=size),
                            scale=1.0)
    assert straightness_px(seen) > 2.0  # bent by the lens
    undistorted = seq.load_image(0)
    assert undistorted.shape == (120, 160, 3) and seq.frames[0].undistort is not None
    assert straightness_px(undistorted) < 0.5
    np.testing.assert_allclose(seq.frames[0].K, K, atol=1e-9)
    assert any("undistorted to pinhole" in n for n in seq.notes)


def test_instant_ngp_camera_angle_and_extensionless_paths(tmp_path: Path, scene: dict) -> None:
    folder = tmp_path / "ngp"
    write_images(folder, scene)
    frames = [{"file_path": f"./images/{n}", "transform_matrix": (T @ GL_FROM_CV).tolist()}
              for n, T in zip(scene["names"], scene["poses"])]
    angle = 2 * np.arctan(0.5 * W / 40.0)
    (folder / "transforms.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    seq = open_sequence(folder, "nerfstudio")
    np.testing.assert_allclose(seq.frames[0].K, [[40.0, 0, W / 2 - 0.5], [0, 40.0, H / 2 - 0.5], [0, 0, 1]])
    np.testing.assert_allclose(seq.frames[1].world_T_cam, scene["poses"][1], atol=1e-9)


def _assert_one_line_error(result, *fragments: str) -> None:  # noqa: ANN001
    assert result.exit_code != 0
    assert "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def _sequence(folder: Path, tmp_path: Path, *args: str):  # noqa: ANN202
    return CliRunner().invoke(cli, ["sequence", str(folder), "--out", str(tmp_path / "out"), "--method", "planesweep",
                                    "--quiet", *args])


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_malformed_colmap_text_files_name_the_file_and_line(tmp_path: Path, scene: dict) -> None:
    folder = write_colmap(tmp_path / "p", scene, binary=False)
    model = folder / "sparse" / "0"
    good = {name: (model / name).read_text() for name in ("cameras.txt", "images.txt", "points3D.txt")}
    lines = good["images.txt"].splitlines()
    first = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    cases = [("images.txt", lines[first], " ".join(lines[first].split()[:9]), f"images.txt:{first + 1}",
              "has 9 fields"),
             ("cameras.txt", " PINHOLE ", " FISHEYE_PRO ", "cameras.txt:", "is not a COLMAP model"),
             ("cameras.txt", " PINHOLE ", " OPENCV ", "cameras.txt:", "takes 8 parameters"),
             ("images.txt", lines[first], lines[first].replace(" 1 000000.png", " 7 000000.png"), "images.txt:",
              "camera id 7"),
             ("points3D.txt", "\n1 ", "\n1 x", "points3D.txt:", "is not a number")]
    for name, old, new, where, problem in cases:
        _edit(model / name, old, new)
        _assert_one_line_error(_sequence(folder, tmp_path), str(model / name).rsplit("/", 1)[0], where, problem)
        (model / name).write_text(good[name])


def test_malformed_colmap_binary_and_transforms_json_are_one_line_errors(tmp_path: Path, scene: dict) -> None:
    folder = write_colmap(tmp_path / "b", scene, binary=True)
    images_bin = folder / "sparse" / "0" / "images.bin"
    images_bin.write_bytes(images_bin.read_bytes()[:50])
    _assert_one_line_error(_sequence(folder, tmp_path), str(folder / "sparse" / "0"), "not a readable COLMAP binary")

    folder = write_transforms(tmp_path / "n", scene)
    path = folder / "transforms.json"
    good = path.read_text()
    path.write_text(good.replace('"frames"', '"frames" x', 1))
    _assert_one_line_error(_sequence(folder, tmp_path), f"{path}:", "not valid JSON")
    data = json.loads(good)
    for edit, problem in [(lambda d: d["frames"][1].pop("transform_matrix"), "has no 'transform_matrix'"),
                          (lambda d: d["frames"][2].update(transform_matrix=[[1, 0, 0], [0, 1, 0]]), "has 6 numbers"),
                          (lambda d: d.pop("frames"), "has no 'frames' list"),
                          (lambda d: [d.pop(k) for k in ("fl_x", "fl_y")], "no focal length"),
                          (lambda d: d.update(camera_model="EQUIRECTANGULAR"), "camera_model 'EQUIRECTANGULAR'")]:
        broken = json.loads(good)
        edit(broken)
        path.write_text(json.dumps(broken))
        _assert_one_line_error(_sequence(folder, tmp_path), str(path), problem)
    assert data  # the good file parsed


def test_options_that_do_not_apply_and_pycolmap_missing(tmp_path: Path, scene: dict,
                                                        monkeypatch) -> None:  # noqa: ANN001
    dvmvs = write_dvmvs(tmp_path / "d", scene)
    _assert_one_line_error(_sequence(dvmvs, tmp_path, "--scale", "2"), "--scale applies to", "colmap")
    _assert_one_line_error(_sequence(dvmvs, tmp_path, "--images", str(dvmvs / "images")), "--images applies to")
    folder = write_colmap(tmp_path / "c", scene, binary=False)
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # as if it were not installed
    _assert_one_line_error(_sequence(folder, tmp_path), "pycolmap", "pip install 'mvdepth[colmap]'")


def test_colmap_images_txt_given_as_a_pose_file_points_to_the_colmap_format(tmp_path: Path, scene: dict) -> None:
    from mvdepth_cli.parsers import read_poses

    folder = write_colmap(tmp_path / "p", scene, binary=False)
    with pytest.raises(MvdepthError, match="images.txt:.*--format colmap"):
        read_poses(folder / "sparse" / "0" / "images.txt")
    (folder / "sparse" / "1").mkdir()
    colmap_model(scene).write_binary(str(folder / "sparse" / "1"))
    assert "other models beside it not used: 1" in " ".join(open_sequence(folder, scale=1.0).notes)


def test_cameras_json_names_the_source_images_and_says_they_were_undistorted(tmp_path: Path, scene: dict) -> None:
    from mvdepth_cli.cameras_io import read_cameras

    folder = write_colmap(tmp_path / "p", scene, binary=True, model="SIMPLE_RADIAL", extra=(-0.1,))
    result = _sequence(folder, tmp_path, "--scale", "1")
    assert result.exit_code == 0, result.output
    cams = read_cameras(tmp_path / "out")
    assert cams and all(c.undistorted for c in cams)  # K is the undistorted image's, not the file's
    for c in cams:
        assert (tmp_path / "out" / c.image).resolve() == (folder / "images" / f"{c.stem}.png").resolve()
