"""`mvdepth predict` end to end through click's CliRunner on small scenes made here."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli.cli import cli
from mvdepth_cli.depth_io import read_exr
from mvdepth_cli.geometry import inverse_depth_planes

from conftest import assert_one_line_error, plane_scene, write_scene

DEPTH_M = float(1.0 / inverse_depth_planes()[20])  # 1.54 m


def _run(args):
    return CliRunner().invoke(cli, args, catch_exceptions=False)


def _args(paths, out, *extra):
    return ["predict", *map(str, paths["images"]), "--poses", str(paths["poses"]), "--intrinsics", str(paths["K"]),
            "--out", str(out), *extra]


@pytest.fixture
def scene_paths(tmp_path):
    return write_scene(tmp_path / "in", plane_scene(DEPTH_M, height=96, width=128, baseline_m=0.15))


def test_writes_three_files_of_the_right_kind(scene_paths, tmp_path, tiny_weights):
    out = tmp_path / "out"
    result = _run(_args(scene_paths, out, "--weights", str(tiny_weights)))
    assert result.exit_code == 0, result.output
    inv = read_exr(out / "ref.invdepth.exr")
    assert inv.shape == (96, 128) and inv.dtype == np.float32 and np.isfinite(inv).all()
    depth = cv2.imread(str(out / "ref.depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (96, 128)
    np.testing.assert_allclose(depth[inv > 0] / 5000.0, 1.0 / inv[inv > 0], rtol=1e-3, atol=2e-4)
    preview = cv2.imread(str(out / "ref.preview.png"), cv2.IMREAD_UNCHANGED)
    assert preview.dtype == np.uint8 and preview.shape == (96, 128, 3)


def test_resizes_for_the_network_and_back(tmp_path, tiny_weights):
    # 100x75 is no multiple of 32: resized to the network's 128x96 and brought back
    paths = write_scene(tmp_path / "in", plane_scene(2.0, height=75, width=100, baseline_m=0.15))
    result = _run(_args(paths, tmp_path / "out", "--weights", str(tiny_weights)))
    assert result.exit_code == 0, result.output
    assert read_exr(tmp_path / "out" / "ref.invdepth.exr").shape == (75, 100)


def test_planesweep_recovers_the_plane_depth(scene_paths, tmp_path):
    out = tmp_path / "out"
    result = _run(_args(scene_paths, out, "--method", "planesweep"))
    assert result.exit_code == 0, result.output
    inv = read_exr(out / "ref.invdepth.exr")
    depth = 1.0 / inv[16:-16, 24:-24]
    assert np.median(np.abs(depth - DEPTH_M) / DEPTH_M) < 0.05
    assert (np.abs(depth - DEPTH_M) / DEPTH_M < 0.05).mean() > 0.9


def test_depth_scale_too_small_for_the_png_says_near_not_far(scene_paths, tmp_path):
    # at 1e-6 every depth of a few metres rounds to code 0: the pixels are too *near* for that scale
    result = CliRunner().invoke(cli, _args(scene_paths, tmp_path / "out", "--method", "planesweep",
                                           "--depth-scale", "1e-6"))
    assert result.exit_code == 0, result.output
    assert "outside what a uint16 PNG holds at scale 1e-06" in result.output
    assert "5e+05 to 6.55e+10 m" in result.output and "too far" not in result.output


def test_tiny_image_is_refused_for_its_size(scene_paths, tmp_path):
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.full((1, 1, 3), 128, np.uint8))
    paths = dict(scene_paths, images=[tiny, *scene_paths["images"][1:]])
    result = CliRunner().invoke(cli, _args(paths, tmp_path / "out", "--method", "planesweep"))
    assert_one_line_error(result, "tiny.png", "1x1 pixels", "too small")
    assert "camera-to-world" not in result.output and not (tmp_path / "out").exists()


def test_depth_scale_option(scene_paths, tmp_path):
    out = tmp_path / "out"
    assert _run(_args(scene_paths, out, "--method", "planesweep", "--depth-scale", "1000")).exit_code == 0
    inv = read_exr(out / "ref.invdepth.exr")
    depth = cv2.imread(str(out / "ref.depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(depth[inv > 0] / 1000.0, 1.0 / inv[inv > 0], atol=6e-4)


def test_per_image_intrinsics(scene_paths, tmp_path):
    k = str(scene_paths["K"])
    base = ["predict", *map(str, scene_paths["images"]), "--poses", str(scene_paths["poses"]), "--method", "planesweep"]
    result = _run(base + ["--intrinsics", k] * 3 + ["--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    wrong = CliRunner().invoke(cli, base + ["--intrinsics", k] * 2 + ["--out", str(tmp_path / "o2")])
    assert_one_line_error(wrong, "--intrinsics")


def test_identical_poses_warn_unobservable(scene_paths, tmp_path):
    T = " ".join(["1 0 0 0", "0 1 0 0", "0 0 1 0", "0 0 0 1"])
    scene_paths["poses"].write_text("\n".join([T] * 3) + "\n")
    result = CliRunner().invoke(cli, _args(scene_paths, tmp_path / "out", "--method", "planesweep"))
    assert result.exit_code == 0
    assert "no baseline" in result.output and "observ" in result.output


def _broken(kind, paths, tmp_path):
    """Damage one input; return the path the error must name."""
    if kind == "missing image":
        paths["images"][1].unlink()
        return paths["images"][1]
    if kind == "different sizes":
        cv2.imwrite(str(paths["images"][2]), np.zeros((50, 60, 3), np.uint8))
        return paths["images"][2]
    if kind == "pose line with 5 numbers":
        lines = paths["poses"].read_text().splitlines()
        lines[2] = "1 2 3 4 5"
        paths["poses"].write_text("\n".join(lines) + "\n")
        return f"{paths['poses']}:3"
    if kind == "non-rotation":
        rows = [ln.split()[:12] for ln in paths["poses"].read_text().splitlines()[1:]]  # as 3x4 rows
        rows[1] = "2 0 0 0 0 1 0 0 0 0 1 0".split()  # whose 3x3 is no rotation
        paths["poses"].write_text("\n".join(" ".join(r) for r in rows) + "\n")
        return f"{paths['poses']}:2"
    if kind == "nan in pose":
        lines = paths["poses"].read_text().splitlines()
        lines[3] = lines[3].replace(lines[3].split()[3], "nan", 1)
        paths["poses"].write_text("\n".join(lines) + "\n")
        return f"{paths['poses']}:4"
    if kind == "K with 6 numbers":
        paths["K"].write_text("100 0 50 0 100 40\n")
        return paths["K"]
    if kind == "corrupt png":
        data = paths["images"][0].read_bytes()
        paths["images"][0].write_bytes(data[: len(data) // 3])
        return paths["images"][0]
    if kind == "weights with wrong keys":
        import torch

        w = tmp_path / "wrong.pth"
        torch.save({"state_dict": {"fc.weight": torch.zeros(2, 2)}}, w)
        paths["weights"] = w
        return w
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing image", "different sizes", "pose line with 5 numbers", "non-rotation",
                                  "nan in pose", "K with 6 numbers", "corrupt png", "weights with wrong keys"])
def test_bad_input_one_line_error_and_nothing_written(scene_paths, tmp_path, kind, tiny_weights):
    named = _broken(kind, scene_paths, tmp_path)
    out = tmp_path / "out"
    weights = scene_paths.get("weights", tiny_weights)
    result = CliRunner().invoke(cli, _args(scene_paths, out, "--weights", str(weights)))
    assert_one_line_error(result, named)
    assert not out.exists() or not any(out.iterdir())


def test_version_says_whether_the_compiled_kernels_run(monkeypatch):
    from mvdepth_cli import __version__, native

    result = CliRunner().invoke(cli, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip().startswith(f"mvdepth {__version__} (compiled kernels: {native.status()}; bf16 on this CPU: ")
    if not native.available():
        assert native.status() == "not built"
        return
    with native.using(True):
        assert native.status() == "on"
    monkeypatch.setenv("MVDEPTH_NATIVE", "0")
    with native.using(False):
        assert native.status() == "off (MVDEPTH_NATIVE=0)" and native.kernels() is None


def _rewrite_poses(paths, transform):
    """The scene's pose file with every pose passed through `transform` (another convention's file)."""
    from mvdepth_cli.parsers import read_poses

    poses = read_poses(paths["poses"])
    paths["poses"].write_text("\n".join(" ".join(f"{v:.12f}" for v in transform(T).flatten()) for T in poses) + "\n")


@pytest.mark.parametrize("convention, direction", [("opencv", "w2c"), ("opengl", "c2w"), ("opengl", "w2c")])
def test_pose_conventions_are_converted_and_a_wrong_one_is_named(tmp_path, convention, direction):
    from mvdepth_cli.geometry import invert_pose

    F = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera axes <-> OpenCV's
    scene = plane_scene(DEPTH_M, height=96, width=128, baseline_m=0.15)
    paths = write_scene(tmp_path / "in", scene)
    assert _run(_args(paths, tmp_path / "cv", "--method", "planesweep")).exit_code == 0
    expected = read_exr(tmp_path / "cv" / "ref.invdepth.exr")

    def held(T):  # the OpenCV camera-to-world pose as a file of that convention holds it
        T = T @ F if convention == "opengl" else T
        return invert_pose(T) if direction == "w2c" else T

    _rewrite_poses(paths, held)
    given = _run(_args(paths, tmp_path / "given", "--method", "planesweep", "--pose-convention", convention,
                       "--pose-direction", direction))
    assert given.exit_code == 0 and "match far better" not in given.output, given.output
    np.testing.assert_allclose(read_exr(tmp_path / "given" / "ref.invdepth.exr"), expected, rtol=1e-4, atol=1e-5)
    if direction == "w2c":  # taken as camera-to-world, the cameras sit on the wrong side: the images say so
        wrong = _run(_args(paths, tmp_path / "wrong", "--method", "planesweep", "--pose-convention", convention))
        assert wrong.exit_code == 0
        assert "match far better with the poses read as if --pose-direction w2c" in wrong.output, wrong.output


def test_far_guard_option_switches_the_guard_and_is_refused_where_it_means_nothing(scene_paths, tmp_path, tiny_weights,
                                                                                  monkeypatch):
    """--far-guard auto (the default) runs `refine.far_guarded` with the rule's band, off does not;
    another method than the hybrid refuses it with a one-line error and writes nothing."""
    from mvdepth_cli import refine
    from mvdepth_cli.methods import HYBRID_RULE

    bands: list[float] = []
    guarded = refine.far_guarded
    monkeypatch.setattr(refine, "far_guarded", lambda out, prior, band: bands.append(band) or guarded(out, prior, band))
    outs = {}
    for mode in ("default", "auto", "off"):
        extra = () if mode == "default" else ("--far-guard", mode)
        result = _run(_args(scene_paths, tmp_path / mode, "--weights", str(tiny_weights), *extra))
        assert result.exit_code == 0, result.output
        outs[mode] = (tmp_path / mode / "ref.invdepth.exr").read_bytes()
        assert bands == ([] if mode == "off" else [HYBRID_RULE[0].far_band]), mode
        bands.clear()
    assert outs["default"] == outs["auto"]
    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.methods import far_guard_options

    assert far_guard_options("hybrid", "off") == {"hybrid_far_band": 0} and far_guard_options("sgm") == {}
    with pytest.raises(MvdepthError, match="--far-guard must be one of"):
        far_guard_options("hybrid", "on")
    bad = CliRunner().invoke(cli, _args(scene_paths, tmp_path / "bad", "--method", "network", "--far-guard", "off"))
    assert_one_line_error(bad, "--far-guard applies to the hybrid method")
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())


def test_occlusions_option_sets_the_fill_and_is_refused_where_it_means_nothing(scene_paths, tmp_path, tiny_weights):
    outs = {}
    for mode in ("auto", "fill", "off"):
        out = tmp_path / mode
        result = _run(_args(scene_paths, out, "--weights", str(tiny_weights), "--occlusions", mode))
        assert result.exit_code == 0, result.output
        outs[mode] = (out / "ref.invdepth.exr").read_bytes()
    assert outs["auto"] == outs["fill"]  # two measurement images: no left-right check to leave out
    assert outs["auto"] != outs["off"]  # the plane's borders leave the measurement images: filled
    ref, meas, K, world_T_ref, poses = plane_scene(DEPTH_M, height=96, width=128, baseline_m=0.15)
    one = write_scene(tmp_path / "one-in", (ref, meas[:1], K, world_T_ref, poses[:1]))
    checked = {}
    for mode in ("auto", "fill"):  # one measurement image: auto adds the left-right check
        result = _run(_args(one, tmp_path / f"one-{mode}", "--weights", str(tiny_weights), "--occlusions", mode))
        assert result.exit_code == 0, result.output
        checked[mode] = (tmp_path / f"one-{mode}" / "ref.invdepth.exr").read_bytes()
    assert checked["auto"] != checked["fill"]
    bad = CliRunner().invoke(cli, _args(scene_paths, tmp_path / "bad", "--method", "sgm", "--occlusions", "off"))
    assert_one_line_error(bad, "--occlusions applies to the hybrid method")
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())
