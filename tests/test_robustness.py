"""Bad input and faults across every subcommand, through the CLI: one `Error:` line naming the file
(and line) and the problem, no traceback, nothing written; conversions and suspicious input warn;
a full disk leaves no partial file; outputs are byte-identical across runs; large images fit in memory."""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mvdepth_cli.checkpoint import SETTINGS_KEY, ModelSettings, save_model
from mvdepth_cli.cli import cli
from mvdepth_cli.depth_io import write_exr
from mvdepth_cli.geometry import pose_from_tq, rot_to_quat, scale_intrinsics
from mvdepth_cli.model import MVDepthNet
from mvdepth_cli.outputs import OUTPUT_SUFFIXES

from conftest import assert_one_line_error, plane_scene, write_scene

W, H = 32, 24  # TUM test frames (the tiny model runs them at its 128x96)
T0 = 1305031102.0


def invoke(*args: object):
    return CliRunner().invoke(cli, [str(a) for a in args])


def assert_nothing_in(folder: Path) -> None:
    assert not folder.exists() or not any(folder.iterdir()), sorted(p.name for p in folder.iterdir())


def warnings_of(result) -> list[str]:
    return [ln for ln in result.output.splitlines() if ln.startswith("Warning")]


# --- predict --------------------------------------------------------------------------------------

@pytest.fixture
def scene(tmp_path: Path) -> dict:
    return write_scene(tmp_path / "in", plane_scene(2.0, height=96, width=128, baseline_m=0.15))


def predict_args(paths: dict, out: Path, weights: Path | None, *extra: object) -> list[object]:
    w = ["--weights", weights] if weights is not None else ["--method", "planesweep"]
    return ["predict", *paths["images"], "--poses", paths["poses"], "--intrinsics", paths["K"], "--out", out, *w, *extra]


def _tq_pose_file(paths: dict, line_2: str) -> None:
    """Rewrite the pose file as `tx ty tz qx qy qz qw` lines; line 2 replaced by `line_2`."""
    Ts = [np.array(ln.split(), float).reshape(4, 4) for ln in paths["poses"].read_text().splitlines()[1:]]
    lines = [" ".join(f"{v:.9g}" for v in [*T[:3, 3], *rot_to_quat(T[:3, :3])]) for T in Ts]
    lines[1] = line_2
    paths["poses"].write_text("\n".join(lines) + "\n")


def _3x4_pose_file(paths: dict, line_2: str) -> None:
    Ts = [np.array(ln.split(), float).reshape(4, 4) for ln in paths["poses"].read_text().splitlines()[1:]]
    lines = [" ".join(f"{v:.9g}" for v in T[:3].flatten()) for T in Ts]
    lines[1] = line_2
    paths["poses"].write_text("\n".join(lines) + "\n")


def _damage(kind: str, paths: dict, tmp_path: Path) -> tuple[object, ...]:
    """Break one input as `kind` says; return what the error line must contain."""
    meas0, poses, K = paths["images"][1], paths["poses"], paths["K"]
    if kind == "empty image":
        meas0.write_bytes(b"")
        return meas0, "empty"
    if kind == "text as image":
        meas0.write_text("a text file called .png")
        return meas0, "not a readable image"
    if kind == "truncated jpeg":
        data = cv2.imencode(".jpg", cv2.imread(str(meas0)))[1].tobytes()
        meas0.write_bytes(data[: len(data) // 2])
        return meas0, "truncated JPEG"
    if kind == "image too large to decode":
        png = cv2.imencode(".png", np.zeros((2, 2, 3), np.uint8))[1].tobytes()
        meas0.write_bytes(png[:16] + (40000).to_bytes(4, "big") * 2 + png[24:])  # IHDR says 40000x40000
        return meas0, "40000x40000"
    if kind == "non-numeric pose field":
        _tq_pose_file(paths, "0.1 0 0 0 0 zero 1")
        return f"{poses}:2", "'zero' is not a number"
    if kind == "inf in pose":
        _tq_pose_file(paths, "0.1 inf 0 0 0 0 1")
        return f"{poses}:2", "not a finite number"
    if kind == "zero quaternion":
        _tq_pose_file(paths, "0.1 0 0 0 0 0 0")
        return f"{poses}:2", "quaternion qx qy qz qw is zero"
    if kind == "quaternion of length 2":
        _tq_pose_file(paths, "0.1 0 0 0 0 0 2")
        return f"{poses}:2", "length 2, not 1"
    if kind == "pose line of 9 numbers":
        _tq_pose_file(paths, "0.1 0 0 0 0 0 1 2 3")
        return f"{poses}:2", "has 9 numbers; a pose line needs 7"
    if kind == "reflection as rotation":
        _3x4_pose_file(paths, "-1 0 0 0.1 0 1 0 0 0 0 1 0")
        return f"{poses}:2", "not a rotation"
    if kind == "absurd translation":
        _tq_pose_file(paths, "1e200 0 0 0 0 0 1")
        return f"{poses}:2", "too large to be a camera position"
    if kind == "K of 2x2":
        K.write_text("100 0\n0 100\n")
        return K, "focal length fy = 0 must be positive"
    if kind == "K of 6 numbers":
        K.write_text("100 100 64 48 0 1\n")
        return K, "has 6 numbers; expected 9 (a 3x3 K) or 4"
    if kind == "zero focal length":
        K.write_text("0 0 63.5\n0 100 47.5\n0 0 1\n")
        return f"{K}:1", "focal length fx = 0 must be positive"
    if kind == "negative focal length":
        K.write_text("100 -100 63.5 47.5\n")
        return f"{K}:1", "fy = -100 must be positive"
    if kind == "principal point outside":
        K.write_text("100 100 63.5 96\n")
        return f"{K}:1", "principal point (63.5, 96) lies outside the 128x96 image"
    if kind == "normalised K":
        K.write_text("0.8 0.8 0.5 0.5\n")
        return f"{K}:1", "far too short for a 128x96 image"
    if kind == "missing pose file":
        poses.unlink()
        return poses, "file not found"
    if kind == "checkpoint of other shapes":
        paths["weights"] = save_model(tmp_path / "wide.safetensors", MVDepthNet(64, 0.125), ModelSettings(width=0.0625))
        return paths["weights"], "has shape (16, 67, 7, 7), expected (8, 67, 7, 7)"
    if kind == "checkpoint with bad settings":
        from safetensors.torch import save_file

        paths["weights"] = tmp_path / "bad.safetensors"
        save_file({"x": torch.zeros(1)}, str(paths["weights"]), metadata={SETTINGS_KEY: '{"net_width_px": 100}'})
        return paths["weights"], "network size 100x256 must be positive multiples of 32"
    if kind == "checkpoint of a list":
        paths["weights"] = tmp_path / "list.pth"
        torch.save([torch.zeros(2)], paths["weights"])
        return paths["weights"], "expected a dict of tensors"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", [
    "empty image", "text as image", "truncated jpeg", "image too large to decode", "non-numeric pose field",
    "inf in pose", "zero quaternion", "quaternion of length 2", "pose line of 9 numbers", "reflection as rotation",
    "absurd translation", "K of 2x2", "K of 6 numbers", "zero focal length", "negative focal length",
    "principal point outside", "normalised K", "missing pose file", "checkpoint of other shapes",
    "checkpoint with bad settings", "checkpoint of a list"])
def test_predict_bad_input(scene: dict, tmp_path: Path, tiny_weights: Path, kind: str) -> None:
    needles = _damage(kind, scene, tmp_path)
    out = tmp_path / "out"
    assert_one_line_error(invoke(*predict_args(scene, out, scene.get("weights", tiny_weights))), *needles)
    assert_nothing_in(out)


def test_predict_converts_grey_and_16bit_and_warns(scene: dict, tmp_path: Path, tiny_weights: Path) -> None:
    ref, meas0 = scene["images"][:2]
    cv2.imwrite(str(ref), cv2.imread(str(ref), cv2.IMREAD_GRAYSCALE))
    cv2.imwrite(str(meas0), cv2.imread(str(meas0)).astype(np.uint16) * 257)
    result = invoke(*predict_args(scene, tmp_path / "out", tiny_weights))
    assert result.exit_code == 0, result.output
    said = warnings_of(result)
    assert any(str(ref) in w and "greyscale image replicated to 3 channels" in w for w in said), said
    assert any(str(meas0) in w and "converted 16-bit to 8-bit" in w for w in said), said


def test_predict_warns_of_millimetre_poses_and_an_off_centre_principal_point(scene: dict, tmp_path: Path) -> None:
    Ts = [np.array(ln.split(), float).reshape(4, 4) for ln in scene["poses"].read_text().splitlines()[1:]]
    for T in Ts:
        T[:3, 3] *= 1000.0
    scene["poses"].write_text("\n".join(" ".join(f"{v:.9g}" for v in T.flatten()) for T in Ts) + "\n")
    scene["K"].write_text("102.4 102.4 20 47.5\n")  # cx 20 of 128: K of another image size?
    result = invoke(*predict_args(scene, tmp_path / "out", None))
    assert result.exit_code == 0, result.output
    said = " | ".join(warnings_of(result))
    assert str(scene["poses"]) in said and "looks like millimetres; metres are expected" in said, said
    assert str(scene["K"]) in said and "far from the centre of the 128x96 image" in said, said


def test_predict_warns_of_too_small_a_baseline_and_a_camera_facing_away(scene: dict, tmp_path: Path) -> None:
    Ts = [np.array(ln.split(), float).reshape(4, 4) for ln in scene["poses"].read_text().splitlines()[1:]]
    small = [Ts[0]] + [np.vstack([np.hstack([T[:3, :3], (Ts[0][:3, 3] + 0.02 * (T[:3, 3] - Ts[0][:3, 3]))[:, None]]),
                                  T[3:]]) for T in Ts[1:]]
    scene["poses"].write_text("\n".join(" ".join(f"{v:.9g}" for v in T.flatten()) for T in small) + "\n")
    said = " | ".join(warnings_of(invoke(*predict_args(scene, tmp_path / "a", None))))
    assert "px of parallax over the 0.5-50 m planes" in said and "too little to tell depths apart" in said, said
    turned = Ts[2] @ pose_from_tq([0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0])  # 180 degrees about y
    scene["poses"].write_text("\n".join(" ".join(f"{v:.9g}" for v in T.flatten()) for T in (*Ts[:2], turned)) + "\n")
    said = " | ".join(warnings_of(invoke(*predict_args(scene, tmp_path / "b", None))))
    assert f"{scene['poses']}: meas1.png (0%) of the measurement images barely see the reference view" in said, said


def test_predict_output_folder_that_cannot_be_made(scene: dict, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert_one_line_error(invoke(*predict_args(scene, blocker / "out", None)), blocker / "out", "cannot create")


@pytest.mark.parametrize("fail_at", [1, 2, 3])
def test_predict_disk_full_leaves_no_file(scene: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          fail_at: int) -> None:
    real_replace, calls = os.replace, []

    def replace(src, dst):  # noqa: ANN001 - os.replace's signature
        calls.append(dst)
        if len(calls) == fail_at:
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "out"
    assert_one_line_error(invoke(*predict_args(scene, out, None)), Path(calls[fail_at - 1]).name,
                          "cannot write: No space left on device")
    assert out.is_dir() and list(out.iterdir()) == []  # no temporary file, no frame file of a failed frame


def test_predict_read_only_folder_and_out_of_memory(scene: dict, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import mvdepth_cli.depth_io as depth_io
    import mvdepth_cli.predict_files as predict_files

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    out = tmp_path / "out"
    with monkeypatch.context() as m:  # a read-only folder (the tests run as root, so chmod cannot make one)
        m.setattr(depth_io.tempfile, "mkstemp", denied)
        assert_one_line_error(invoke(*predict_args(scene, out, None)), out / "ref.depth.png",
                              "cannot write: Permission denied")
    assert list(out.iterdir()) == []

    def no_memory(path):  # noqa: ANN001
        raise MemoryError

    monkeypatch.setattr(predict_files, "read_rgb", no_memory)
    assert_one_line_error(invoke(*predict_args(scene, tmp_path / "o2", None)), "out of memory")


def test_predict_outputs_are_byte_identical_across_runs(scene: dict, tmp_path: Path, tiny_weights: Path) -> None:
    for label, extra in (("net", ["--weights", tiny_weights]), ("sgm", ["--method", "sgm"])):
        runs = []
        for k in range(2):
            out = tmp_path / f"{label}{k}"
            args = ["predict", *scene["images"], "--poses", scene["poses"], "--intrinsics", scene["K"],
                    "--out", out, *extra]
            assert invoke(*args).exit_code == 0
            runs.append({p.name: p.read_bytes() for p in sorted(out.iterdir())})
        assert sorted(runs[0]) == ["cameras.json", "ref.confidence.png", "ref.depth.png", "ref.invdepth.exr",
                                   "ref.preview.png", "trajectory.txt"]
        assert runs[0] == runs[1], label


_PEAK = """import json, resource, sys
from mvdepth_cli.cli import cli
for args in json.loads(sys.argv[1]):
    cli(args, prog_name="mvdepth", standalone_mode=False)
print("peak_mb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


@pytest.mark.slow
def test_a_4000x3000_pair_is_resized_and_fits_in_memory(tmp_path: Path, tiny_weights: Path) -> None:
    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=96, width=128, baseline_m=0.15, n_meas=1)
    big = [cv2.resize(im, (4000, 3000), interpolation=cv2.INTER_LINEAR) for im in (ref, *meas)]
    paths = write_scene(tmp_path / "in", (big[0], big[1:], scale_intrinsics(K, 4000 / 128, 3000 / 96), world_T_ref,
                                          poses))
    base = ["predict", *map(str, paths["images"]), "--poses", str(paths["poses"]), "--intrinsics", str(paths["K"])]
    runs = [base + ["--out", str(tmp_path / "sweep"), "--method", "planesweep"],
            base + ["--out", str(tmp_path / "net"), "--weights", str(tiny_weights)]]
    run = subprocess.run([sys.executable, "-c", _PEAK, json.dumps(runs)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    peak_mb = float(run.stdout.split("peak_mb")[-1])
    assert peak_mb < 2048, peak_mb  # two 36 MB images and 48 MB maps, not gigabytes
    for name in ("sweep", "net"):
        assert cv2.imread(str(tmp_path / name / "ref.depth.png"), cv2.IMREAD_UNCHANGED).shape == (3000, 4000)
    # the classical sweep finds the plane at full size too
    depth = cv2.imread(str(tmp_path / "sweep" / "ref.depth.png"), cv2.IMREAD_UNCHANGED)[500:-500, 700:-700] / 5000.0
    assert np.median(np.abs(depth - 2.0)) < 0.1


# --- a real process: the console output itself ---------------------------------------------------

@pytest.mark.slow
def test_real_process_prints_one_line_and_debug_a_traceback(scene: dict, tmp_path: Path) -> None:
    _tq_pose_file(scene, "0.1 0 0 0 0 0 0")
    args = [sys.executable, "-m", "mvdepth_cli", "predict", *map(str, scene["images"]), "--poses",
            str(scene["poses"]), "--intrinsics", str(scene["K"]), "--method", "planesweep", "--out", str(tmp_path / "o")]
    run = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and run.stdout == ""
    assert run.stderr.strip().splitlines() == [f"Error: {scene['poses']}:2: quaternion qx qy qz qw is zero"]
    debug = subprocess.run(args[:3] + ["--debug"] + args[3:], capture_output=True, text=True, timeout=60)
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "MvdepthError" in debug.stderr
    assert not (tmp_path / "o").exists()


# --- sequence -------------------------------------------------------------------------------------

def write_tum(root: Path, n: int = 6) -> Path:
    """A TUM folder: rgb/ and depth/ at 30 Hz (depth 5 ms later, uint16 / 5000), groundtruth.txt, K.txt."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb_lines, depth_lines, gt_lines = ["# rgb"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(n):
        t = T0 + k / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t + 0.005:.6f}.png"), np.full((H, W), 10000, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        T = pose_from_tq([0.1 * k, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
        gt_lines.append(f"{t + 0.001:.6f} " + " ".join(f"{v:.9g}" for v in [*T[:3, 3], *rot_to_quat(T[:3, :3])]))
    for name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines), ("groundtruth.txt", gt_lines)):
        (root / name).write_text("\n".join(lines) + "\n")
    (root / "K.txt").write_text(f"30 29 {W / 2 - 0.5} {H / 2 - 0.5}\n")
    return root


def sequence_args(folder: Path, out: Path, weights: Path, *extra: object) -> list[object]:
    return ["sequence", folder, "--out", out, "--weights", weights, "--intrinsics", folder / "K.txt", "--quiet",
            "--min-baseline", "0.1", *extra]


def _edit_line(path: Path, index: int, new: str | None = None, copy_from: int | None = None) -> None:
    lines = path.read_text().splitlines()
    lines[index] = lines[copy_from] if copy_from is not None else new
    path.write_text("\n".join(lines) + "\n")


def _break_tum(kind: str, root: Path) -> tuple[object, ...]:
    depths, rgbs = sorted((root / "depth").iterdir()), sorted((root / "rgb").iterdir())
    if kind == "no rgb.txt":
        (root / "rgb.txt").unlink()
        return root / "rgb.txt", "file not found"
    if kind == "no groundtruth.txt":
        (root / "groundtruth.txt").unlink()
        return root / "groundtruth.txt", "not found"
    if kind == "image list names a missing file":
        rgbs[2].unlink()
        return f"{root / 'rgb.txt'}:4", "which does not exist"
    if kind == "duplicate timestamp":
        _edit_line(root / "rgb.txt", 3, copy_from=2)
        return f"{root / 'rgb.txt'}:4", "repeats line 3"
    if kind == "unsorted trajectory":
        lines = (root / "groundtruth.txt").read_text().splitlines()
        lines[2], lines[3] = lines[3], lines[2]
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        return f"{root / 'groundtruth.txt'}:4", "must be sorted by time"
    if kind == "8-bit depth":
        cv2.imwrite(str(depths[4]), np.zeros((H, W), np.uint8))
        return depths[4], "a depth PNG must be 16-bit single-channel"
    if kind == "truncated depth":
        depths[4].write_bytes(depths[4].read_bytes()[:60])
        return depths[4], "truncated PNG"
    if kind == "depth of another aspect ratio":
        cv2.imwrite(str(depths[4]), np.full((H, H), 10000, np.uint16))
        return depths[4], "another aspect ratio"
    if kind == "corrupt last image":
        rgbs[-1].write_bytes(b"not an image")
        return rgbs[-1], "not a readable image"
    if kind == "last image of another size":
        cv2.imwrite(str(rgbs[-1]), np.zeros((H * 2, W * 2, 3), np.uint8))
        return rgbs[-1], f"is {2 * W}x{2 * H}", "must share a size"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", [
    "no rgb.txt", "no groundtruth.txt", "image list names a missing file", "duplicate timestamp",
    "unsorted trajectory", "8-bit depth", "truncated depth", "depth of another aspect ratio", "corrupt last image",
    "last image of another size"])
def test_sequence_bad_tum_folder_is_refused_before_anything_is_written(tmp_path: Path, tiny_weights: Path,
                                                                       kind: str) -> None:
    root = write_tum(tmp_path / "tum")
    needles = _break_tum(kind, root)
    out = tmp_path / "out"
    extra = ["--format", "tum"] if kind == "no rgb.txt" else []
    assert_one_line_error(invoke(*sequence_args(root, out, tiny_weights, *extra)), *needles)
    assert not out.exists()


def test_sequence_checkpoint_of_other_shapes(tmp_path: Path) -> None:
    root = write_tum(tmp_path / "tum")
    wide = save_model(tmp_path / "wide.safetensors", MVDepthNet(64, 0.125), ModelSettings(width=0.0625))
    assert_one_line_error(invoke(*sequence_args(root, tmp_path / "out", wide)), wide, "expected (8, 67, 7, 7)")
    assert not (tmp_path / "out").exists()


def test_sequence_warns_of_millimetres_and_output_under_a_file(tmp_path: Path, tiny_weights: Path) -> None:
    root = write_tum(tmp_path / "tum")
    lines = (root / "groundtruth.txt").read_text().splitlines()
    scaled = [lines[0]] + [" ".join([f[0], *(f"{float(v) * 1000:.9g}" for v in f[1:4]), *f[4:]])
                           for f in (ln.split() for ln in lines[1:])]
    (root / "groundtruth.txt").write_text("\n".join(scaled) + "\n")
    result = invoke(*sequence_args(root, tmp_path / "out", tiny_weights))
    assert result.exit_code == 0, result.output
    assert any("looks like millimetres; metres are expected" in w for w in warnings_of(result))
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert_one_line_error(invoke(*sequence_args(root, blocker / "out", tiny_weights)), blocker / "out")


def test_sequence_disk_full_mid_run_leaves_only_whole_frames(tmp_path: Path, tiny_weights: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    root = write_tum(tmp_path / "tum")
    real_replace, calls = os.replace, []

    def replace(src, dst):  # noqa: ANN001
        calls.append(dst)
        if len(calls) == 7:  # run state, frame 1's four files, then frame 2's second file
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "out"
    assert_one_line_error(invoke(*sequence_args(root, out, tiny_weights)), "preview.png", "No space left on device")
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.endswith(".tmp")]
    stems = {n[: -len(suffix)] for n in names for suffix in OUTPUT_SUFFIXES if n.endswith(suffix)}
    for stem in stems:  # a frame has its three files or none
        assert {stem + suffix for suffix in OUTPUT_SUFFIXES} <= set(names), names
    assert len(stems) == 1
    monkeypatch.setattr(os, "replace", real_replace)
    rerun = invoke(*sequence_args(root, out, tiny_weights))
    assert rerun.exit_code == 0 and "(1 already done)" in rerun.output, rerun.output


# --- eval -----------------------------------------------------------------------------------------

def test_eval_bad_options_and_a_bad_file_among_good_ones(tmp_path: Path) -> None:
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir()
    gt.mkdir()
    for k in range(3):
        write_exr(pred / f"f{k}.invdepth.exr", np.full((H, W), 0.5, np.float32))
        cv2.imwrite(str(gt / f"f{k}.png"), np.full((H, W), 10000, np.uint16))
    assert_one_line_error(invoke("eval", pred, gt, "--gt-scale", "nan"), "--gt-scale nan")
    assert_one_line_error(invoke("eval", pred, gt, "--gt-invalid", "70000"), "--gt-invalid")
    cv2.imwrite(str(gt / "f1.png"), np.zeros((H, W), np.uint8))
    maps, report = tmp_path / "maps", tmp_path / "m.json"
    assert_one_line_error(invoke("eval", pred, gt, "--error-maps", maps, "--json", report),
                          gt / "f1.png", "16-bit single-channel, this one is 8-bit")
    assert not maps.exists() and not report.exists()  # f0's map was removed with the run


def test_eval_disk_full_and_unwritable_report(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_exr(tmp_path / "a.invdepth.exr", np.full((H, W), 0.5, np.float32))
    cv2.imwrite(str(tmp_path / "a.png"), np.full((H, W), 10000, np.uint16))
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert_one_line_error(invoke("eval", tmp_path / "a.invdepth.exr", tmp_path / "a.png", "--csv", blocker / "r.csv"),
                          blocker / "r.csv", "is not a folder")

    def full(src, dst):  # noqa: ANN001
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    before = sorted(os.listdir(tmp_path))
    assert_one_line_error(invoke("eval", tmp_path / "a.invdepth.exr", tmp_path / "a.png", "--json",
                                 tmp_path / "m.json"), tmp_path / "m.json", "No space left on device")
    assert sorted(os.listdir(tmp_path)) == before


# --- train ----------------------------------------------------------------------------------------

TRAIN = ["train", "--iterations", "1", "--workers", "0", "--quiet", "--device", "cpu", "--batch-size", "1",
         "--width", "0.0625", "--size", "64x64"]


def test_train_bad_size_and_numbers(tmp_path: Path) -> None:
    out = tmp_path / "run"
    for size, needle in (("100x64", "multiples of 32"), ("64", "WIDTHxHEIGHT"), ("0x64", "positive multiples")):
        assert_one_line_error(invoke(*TRAIN[:-2], "--size", size, "--synthetic", "4", "--out", out), "--size", needle)
    assert_one_line_error(invoke(*TRAIN, "--lr", "nan", "--synthetic", "4", "--out", out), "--lr", "not a finite")
    assert_one_line_error(invoke(*TRAIN, "--out", out), "no training data")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert_one_line_error(invoke(*TRAIN, "--synthetic", "4", "--out", blocker / "run"), blocker / "run",
                          "cannot create the run folder")
    assert not out.exists()


class _Payload:
    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self):  # noqa: ANN204 - unpickling this would create `target`
        return (open, (str(self.target), "w"))


def test_train_refuses_bad_init_weights_before_making_the_run(tmp_path: Path, tiny_weights: Path) -> None:
    out = tmp_path / "run"
    wide = save_model(tmp_path / "wide.safetensors", MVDepthNet(64, 0.125), ModelSettings(width=0.0625))
    keys = tmp_path / "keys.pth"
    torch.save({"state_dict": {"fc.weight": torch.zeros(2, 2)}}, keys)
    evil, created = tmp_path / "evil.pth", tmp_path / "PWNED"
    evil.write_bytes(pickle.dumps({"state_dict": _Payload(created)}, protocol=2))
    for init, needles in ((wide, ("expected (8, 67, 7, 7)",)), (keys, ("missing 108 keys", "expected the keys of")),
                          (evil, ("refused", "nothing in it was run")),
                          (tiny_weights, ("planes=64", "planes=32"))):
        planes = ["--planes", "32"] if init == tiny_weights else []
        result = invoke(*TRAIN, *planes, "--synthetic", "4", "--init", init, "--out", out)
        assert_one_line_error(result, init, *needles)
    assert not created.exists() and not out.exists()
    (out).mkdir()
    (out / "last.pt").write_bytes(b"garbage")
    assert_one_line_error(invoke(*TRAIN, "--synthetic", "4", "--resume", "--out", out), out / "last.pt", "refused")


def test_train_data_without_depth_or_with_a_bad_depth_map(tmp_path: Path) -> None:
    root = write_tum(tmp_path / "rgbd_dataset_freiburg1_x")  # fr1's K by its name, but the images are 32x24
    (root / "K.txt").unlink()
    out = tmp_path / "run"
    assert_one_line_error(invoke(*TRAIN, "--data", root, "--out", out), "fr1", "640x480")
    plain = tmp_path / "plain"
    plain.mkdir()
    for k in range(3):
        cv2.imwrite(str(plain / f"{k}.png"), np.full((H, W, 3), 40 * k, np.uint8))
    (plain / "poses.txt").write_text("".join(f"{0.1 * k} 0 0 0 0 0 1\n" for k in range(3)))
    (plain / "K.txt").write_text(f"30 29 {W / 2 - 0.5} {H / 2 - 0.5}\n")
    assert_one_line_error(invoke(*TRAIN, "--data", plain, "--out", out), plain, "no ground-truth depth")
    dv = tmp_path / "dvmvs"
    (dv / "images").mkdir(parents=True)
    (dv / "depth").mkdir()
    for k in range(3):
        cv2.imwrite(str(dv / "images" / f"{k:05d}.png"), np.full((H, W, 3), 40 * k, np.uint8))
        cv2.imwrite(str(dv / "depth" / f"{k:05d}.png"), np.full((H, W), 2000 if k != 1 else 200, np.uint16 if k != 1 else np.uint8))
    (dv / "poses.txt").write_text("".join(" ".join(f"{v:g}" for v in pose_from_tq([0.1 * k, 0, 0], [0, 0, 0, 1]).flatten())
                                          + "\n" for k in range(3)))
    (dv / "K.txt").write_text(f"30 29 {W / 2 - 0.5} {H / 2 - 0.5}\n")
    assert_one_line_error(invoke(*TRAIN, "--data", dv, "--out", out), dv / "depth" / "00001.png", "16-bit")
    assert not out.exists()
