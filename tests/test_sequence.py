"""`mvdepth sequence` / `run_sequence` on synthetic camera paths over a textured plane made here:
files written, measurement frames against a hand-checked path, resume after an interruption and
after SIGKILL (byte-identical results), point clouds, bad folders."""
from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli import __version__
from mvdepth_cli.cameras_io import read_cameras
from mvdepth_cli.cli import cli
from mvdepth_cli.confidence import read_confidence_png
from mvdepth_cli.datasets import open_sequence
from mvdepth_cli.depth_io import read_depth_png, read_exr
from mvdepth_cli.geometry import make_K, plane_homographies, pose_from_tq, relative_pose, rot_to_quat
from mvdepth_cli.metrics import FRAME_KEYS, depth_metrics, mean_metrics
from mvdepth_cli.outputs import LOCK_NAME
from mvdepth_cli.parsers import read_trajectory
from mvdepth_cli.pointcloud import PlyStream, frame_points, world_points
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.sequence import RUN_STATE, Job, Prefetcher, mean_of_rows, remove_stale_temps, run_sequence

from conftest import assert_one_line_error, textured_image

W, H = 128, 96  # the tiny model's network size: no resizing
K = make_K(0.8 * W, 0.8 * W, W / 2 - 0.5, H / 2 - 0.5)
PLANE_Z_M = 2.0  # a textured plane z = 2 m in the world (= camera 0) frame
NAMES = [f"{k:05d}" for k in range(100)]


def yaw_pose(x_m: float, yaw_deg: float) -> np.ndarray:
    half = math.radians(yaw_deg) / 2
    return pose_from_tq([x_m, 0.0, 0.0], [0.0, math.sin(half), 0.0, math.cos(half)])


def hand_path() -> list[np.ndarray]:
    """A camera standing still for one frame, 0.12 m steps along x, then 0.02 m + 6 degree yaw steps."""
    xs = [0.0, 0.0, 0.12, 0.24, 0.36, 0.48, 0.60, 0.72] + [0.72 + 0.02 * k for k in range(1, 7)]
    yaws = [0.0] * 8 + [6.0 * k for k in range(1, 7)]
    return [yaw_pose(x, yaw) for x, yaw in zip(xs, yaws)]


def render(world_T_cam: np.ndarray, canvas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RGB image and depth (m) of the plane seen by a camera; canvas = camera 0's view, padded by W, H."""
    H_0i = plane_homographies(K, K, relative_pose(np.eye(4), world_T_cam), [1.0 / PLANE_Z_M])[0]
    offset = np.array([[1.0, 0.0, -W], [0.0, 1.0, -H], [0.0, 0.0, 1.0]])
    rgb = cv2.warpPerspective(canvas, H_0i @ offset, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_hw3 = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z component 1
    depth = (PLANE_Z_M - world_T_cam[2, 3]) / (rays_hw3 @ world_T_cam[:3, :3].T)[..., 2]
    return rgb, depth


def write_dvmvs(root: Path, poses: list[np.ndarray]) -> Path:
    """The path as a DeepVideoMVS folder: images/, depth/ (uint16 mm), poses.txt, K.txt."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    canvas = textured_image(3 * H, 3 * W, seed=3)
    for name, T in zip(NAMES, poses):
        rgb, depth = render(T, canvas)
        cv2.imwrite(str(root / "images" / f"{name}.png"), rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / f"{name}.png"), np.round(depth * 1000).astype(np.uint16))
    (root / "poses.txt").write_text("".join(" ".join(f"{v:.12g}" for v in T.flatten()) + "\n" for T in poses))
    (root / "K.txt").write_text("\n".join(" ".join(f"{v:.9g}" for v in row) for row in K) + "\n")
    return root


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from mvdepth_cli.checkpoint import ModelSettings, save_model
    from mvdepth_cli.model import MVDepthNet

    torch.manual_seed(0)
    return save_model(tmp_path_factory.mktemp("w") / "tiny.safetensors", MVDepthNet(64, 0.0625),
                      ModelSettings(width=0.0625, net_width_px=W, net_height_px=H))


@pytest.fixture(scope="module")
def hand_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dvmvs(tmp_path_factory.mktemp("hand") / "scene", hand_path())


def invoke(*args: object):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture(scope="module")
def reference(hand_folder: Path, weights: Path, tmp_path_factory: pytest.TempPathFactory):
    """An uninterrupted run with point clouds -> (output folder, CliRunner result)."""
    out = tmp_path_factory.mktemp("ref") / "out"
    result = invoke("sequence", hand_folder, "--out", out, "--weights", weights, "--point-cloud")
    assert result.exit_code == 0, result.output
    return out, result


def read_rows(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "frames.csv", newline="") as f:
        return {row["frame"]: row for row in csv.DictReader(f)}


def test_run_writes_every_expected_file(reference) -> None:
    out, result = reference
    assert "layout: dvmvs (auto-detected)" in result.output
    assert "metrics over 12 frames" in result.output
    per_frame = (".invdepth.exr", ".depth.png", ".preview.png", ".confidence.png", ".points.ply")
    expected = {f"{n}{s}" for n in NAMES[2:14] for s in per_frame}
    expected |= {"frames.csv", "summary.json", "timing.json", "sequence.points.ply", RUN_STATE, "cameras.json",
                 "trajectory.txt"}
    assert set(os.listdir(out)) == expected  # frames 0 and 1 skipped; no temporary file left
    inv = read_exr(out / "00005.invdepth.exr")
    assert inv.shape == (H, W) and np.isfinite(inv).all()
    assert cv2.imread(str(out / "00005.depth.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"] == {"frames": 14, "without_pose": 0, "posed": 14, "selected": 14, "processed": 12,
                                 "skipped_no_measurement_frame": 2, "measurement_frames": 5, "with_ground_truth": 12}
    assert summary["layout"] == "dvmvs" and summary["model"]["weights"] == "tiny.safetensors"
    assert [s["frame"] for s in summary["skipped"]] == ["00000", "00001"]
    assert str(out.parent) not in (out / "summary.json").read_text() + (out / "frames.csv").read_text()
    timing = json.loads((out / "timing.json").read_text())
    assert timing["n_predicted"] == 12 and timing["frames_per_second"] > 0
    assert set(timing["stages_ms"]) == {"load", "wait", "cost_volume", "network", "write", "metrics", "points"}


def test_cameras_describe_the_processed_frames_with_the_poses_and_K_used(reference, hand_folder: Path) -> None:
    out = reference[0]
    cams = read_cameras(out)
    assert [c.stem for c in cams] == NAMES[2:14]  # the frames with depth in the folder, in order
    poses = hand_path()
    for k, cam in enumerate(cams, start=2):
        assert (cam.width, cam.height) == (W, H)
        assert (out / cam.image).resolve() == next((hand_folder / "images").glob(f"{cam.stem}.*")).resolve()
        assert not cam.undistorted
        np.testing.assert_allclose(cam.K, K, atol=1e-9)
        np.testing.assert_allclose(cam.world_T_cam, poses[k], atol=1e-9)
    stamps, trajectory = read_trajectory(out / "trajectory.txt")
    assert list(stamps) == list(range(2, 14))  # their index in the recording
    np.testing.assert_allclose(trajectory[3], poses[5], atol=1e-7)


def test_measurement_frames_follow_the_thresholds(reference, hand_folder: Path, weights: Path, tmp_path: Path) -> None:
    # keyframes: 0; 4 (0.36 m from 0); 7 (0.36 m from 4); 10 and 13 (18 degrees of yaw from 7, 10)
    rows = read_rows(reference[0])
    assert list(rows) == NAMES[:14]
    assert rows["00000"]["status"] == "skipped" and rows["00000"]["note"] == "no measurement frame yet"
    assert rows["00001"]["status"] == "skipped" and "no baseline" in rows["00001"]["note"]
    expected = {2: [0], 3: [0], 4: [0], 5: [4, 0], 6: [4, 0], 7: [4, 0], 8: [7, 4], 9: [7, 4], 10: [7, 4],
                11: [10, 7], 12: [10, 7], 13: [10, 7]}
    for i, meas in expected.items():
        row = rows[NAMES[i]]
        got = [row[f"measurement_{k}"] for k in (1, 2) if row[f"measurement_{k}"]]
        assert got == [NAMES[m] for m in meas], i
    # baseline (m) and view angle (deg) to each, by hand from the path
    for i, k, base, angle in ((5, 1, 0.12, 0.0), (5, 2, 0.48, 0.0), (9, 1, 0.04, 12.0), (9, 2, 0.40, 12.0),
                              (12, 1, 0.04, 12.0), (12, 2, 0.10, 30.0)):
        row = rows[NAMES[i]]
        assert float(row[f"baseline_{k}_m"]) == pytest.approx(base, abs=1e-4)
        assert float(row[f"angle_{k}_deg"]) == pytest.approx(angle, abs=1e-3)
    # other thresholds and every 2nd frame: keyframes 0 and 6 (0.60 m); nothing reaches 100 degrees
    out = tmp_path / "out"
    result = invoke("sequence", hand_folder, "--out", out, "--weights", weights, "--min-baseline", 0.5,
                    "--min-angle", 100, "--measurements", 1, "--every", 2)
    assert result.exit_code == 0, result.output
    rows = read_rows(out)
    assert list(rows) == NAMES[0:14:2]
    assert {n: r["measurement_1"] for n, r in rows.items()} == {
        "00000": "", "00002": "00000", "00004": "00000", "00006": "00000", "00008": "00006",
        "00010": "00006", "00012": "00006"}
    assert not (out / "00001.invdepth.exr").exists() and (out / "00002.invdepth.exr").exists()


def test_metrics_are_those_of_the_written_depth_against_ground_truth(reference, hand_folder: Path) -> None:
    out = reference[0]
    rows, summary = read_rows(out), json.loads((out / "summary.json").read_text())
    per_frame = []
    for name in NAMES[2:14]:
        gt = read_depth_png(hand_folder / "depth" / f"{name}.png", 1000.0)
        m = depth_metrics(1.0 / read_exr(out / f"{name}.invdepth.exr"), gt)
        per_frame.append(m)
        assert float(rows[name]["l1_rel"]) == pytest.approx(m["l1_rel"], rel=1e-5)
        assert int(rows[name]["n_pixels"]) == m["n_pixels"] == H * W
    expected = mean_metrics(per_frame)
    for key, value in expected.items():
        assert summary["metrics"][key] == pytest.approx(value, rel=1e-12), key
    table = np.array([[m[k] for k in FRAME_KEYS] for m in per_frame])
    assert mean_of_rows(table) == expected


@pytest.mark.filterwarnings("ignore::mvdepth_cli.errors.DepthPngRangeWarning")
def test_interrupted_run_resumes_to_identical_files(reference, hand_folder: Path, weights: Path,
                                                     tmp_path: Path) -> None:
    out = tmp_path / "out"
    # precision auto, as the CLI's runs (bf16 on CPUs with AMX or AVX512-BF16): a frame made at
    # another precision is not reused
    predictor = Predictor(weights=weights, precision="auto")
    real_predict, calls = predictor.predict_with_confidence, []

    def crash_after_five(*args, **kwargs):
        if len(calls) == 5:
            raise RuntimeError("simulated crash")
        calls.append(1)
        return real_predict(*args, **kwargs)

    predictor.predict_with_confidence = crash_after_five  # what the sequence's workers call
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_sequence(hand_folder, out, weights=weights, predictor=predictor, point_cloud=True, progress=False)
    left = sorted(os.listdir(out))
    assert len([n for n in left if n.endswith(".invdepth.exr")]) == 5
    assert not any(n.endswith(".tmp") or n in ("frames.csv", "summary.json", "cameras.json") for n in left), left
    # max_frames stops the same way, without an exception
    stopped = run_sequence(hand_folder, out, weights=weights, point_cloud=True, progress=False, max_frames=2,
                           precision="auto")
    assert not stopped.complete and stopped.n_resumed == 5 and stopped.n_predicted == 2
    assert not (out / "frames.csv").exists()

    result = invoke("sequence", hand_folder, "--out", out, "--weights", weights, "--point-cloud")
    assert result.exit_code == 0, result.output
    assert "(7 already done)" in result.output
    for name in ("frames.csv", "summary.json", "sequence.points.ply", "00009.invdepth.exr", "00009.confidence.png",
                 "cameras.json", "trajectory.txt"):
        assert (out / name).read_bytes() == (reference[0] / name).read_bytes(), name
    # a run with another method does not take these frames as its own, nor keeps their cameras
    stopped = run_sequence(hand_folder, out, method="planesweep", progress=False, every=6, max_frames=1)
    assert not stopped.complete and not (out / "cameras.json").exists()
    again = run_sequence(hand_folder, out, method="planesweep", progress=False, every=6)
    assert again.n_resumed == 1 and again.n_predicted == 1
    assert [c.stem for c in read_cameras(out)] == ["00006", "00012"]  # the hybrid's frames were removed
    # the cameras describe every frame whose depth is in the folder, also those another --every made
    assert run_sequence(hand_folder, out, method="planesweep", progress=False, every=3).n_predicted == 2
    assert run_sequence(hand_folder, out, method="planesweep", progress=False, every=6).n_resumed == 2
    stems = sorted(p.name[:-len(".invdepth.exr")] for p in out.glob("*.invdepth.exr"))
    assert [c.stem for c in read_cameras(out)] == stems == ["00003", "00006", "00009", "00012"]
    redo = invoke("sequence", hand_folder, "--out", out, "--weights", weights, "--no-resume")
    assert redo.exit_code == 0 and json.loads((out / "timing.json").read_text())["n_resumed"] == 0


def test_min_confidence_masks_the_depth_pngs_and_clouds_not_the_exrs(hand_folder: Path, tmp_path: Path) -> None:
    # SGM: the tiny random network is sure of nothing (confidence 0 everywhere, as it should be)
    full, out, resumed = tmp_path / "full", tmp_path / "masked", tmp_path / "resumed"
    args = ("--method", "sgm", "--point-cloud")
    assert invoke("sequence", hand_folder, "--out", full, *args).exit_code == 0
    assert invoke("sequence", hand_folder, "--out", out, *args, "--min-confidence", 0.6).exit_code == 0
    n_masked = 0
    for name in NAMES[2:14]:
        for suffix in (".invdepth.exr", ".confidence.png", ".preview.png"):  # as estimated
            assert (out / f"{name}{suffix}").read_bytes() == (full / f"{name}{suffix}").read_bytes()
        codes = read_confidence_png(out / f"{name}.confidence.png")
        depth, depth_all = (read_depth_png(d / f"{name}.depth.png", 5000.0) for d in (out, full))
        low = codes / 255.0 < 0.6
        assert (depth[low] == 0).all() and np.array_equal(depth[~low], depth_all[~low])
        n_masked += int(low.sum())
    assert 0.05 * 12 * W * H < n_masked < 0.95 * 12 * W * H  # some pixels masked, not all
    assert len((out / "sequence.points.ply").read_bytes()) < len((full / "sequence.points.ply").read_bytes())
    assert json.loads((out / "summary.json").read_text())["settings"]["min_confidence"] == 0.6
    # resumed frames mask their points by the confidence read back: the same cloud
    stopped = run_sequence(hand_folder, resumed, method="sgm", point_cloud=True, min_confidence=0.6,
                           progress=False, max_frames=4)
    assert not stopped.complete
    result = invoke("sequence", hand_folder, "--out", resumed, *args, "--min-confidence", 0.6)
    assert result.exit_code == 0 and "(4 already done)" in result.output, result.output
    for name in ("sequence.points.ply", "00009.points.ply", "00003.points.ply", "00003.depth.png", "frames.csv"):
        assert (resumed / name).read_bytes() == (out / name).read_bytes(), name
    assert_one_line_error(invoke("sequence", hand_folder, "--out", tmp_path / "bad", "--min-confidence", 1.5),
                          "--min-confidence")


def _complete_file(path: Path) -> bool:
    if path.name.endswith(".exr"):
        return read_exr(path).shape == (H, W)
    if path.name.endswith(".png"):
        return cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is not None
    if path.name.endswith(".ply"):
        data = path.read_bytes()
        head, _, body = data.partition(b"end_header\n")
        n = int(head.split(b"element vertex ")[1].split(b"\n")[0])
        return len(body) == 15 * n
    if path.name.endswith(".json"):
        return isinstance(json.loads(path.read_text()), dict)
    return False


def test_frames_predicted_at_once_give_the_same_files_in_frame_order(reference, hand_folder: Path, weights: Path,
                                                                      tmp_path: Path) -> None:
    import random

    import torch

    threads_before = torch.get_num_threads()
    for workers in (1, 3):
        predictor = Predictor(weights=weights, precision="auto")  # as the CLI's reference run
        real_predict, rng, order = predictor.predict_with_confidence, random.Random(workers), []

        def late(*args, **kwargs):  # finishes out of order: later frames often before earlier ones
            time.sleep(rng.uniform(0.0, 0.03))
            result = real_predict(*args, **kwargs)
            order.append(float(result[0].sum()))
            return result

        predictor.predict_with_confidence = late
        out = tmp_path / f"w{workers}"
        run_sequence(hand_folder, out, predictor=predictor, weights=weights, point_cloud=True, progress=False,
                     workers=workers)
        assert torch.get_num_threads() == threads_before  # set to 1 per worker for the run, then restored
        assert len(order) == 12
        for name in ("frames.csv", "summary.json", "sequence.points.ply", *(f"{n}.invdepth.exr" for n in NAMES[2:14])):
            assert (out / name).read_bytes() == (reference[0] / name).read_bytes(), (workers, name)
    bad = invoke("sequence", hand_folder, "--out", tmp_path / "bad", "--weights", weights, "--workers", "0")
    assert bad.exit_code == 2 and "--workers" in bad.output and not (tmp_path / "bad").exists()


def test_plan_workers_splits_the_cpu_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    from mvdepth_cli.errors import MvdepthError
    from mvdepth_cli.sequence_stream import FrameWorkers, plan_workers

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.setattr(torch, "get_num_threads", lambda: 8)
    assert plan_workers(cpu) == (2, 4) and plan_workers(cpu, 3) == (3, 2) and plan_workers(cpu, 16) == (16, 1)
    assert plan_workers(cpu, 1) == (1, None)  # one frame at a time: the predictor's own threads
    assert plan_workers(cuda) == (1, None) and plan_workers(cuda, 2) == (2, None)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 1)
    assert plan_workers(cpu) == (1, None)
    for bad in (0, -1, 1.5):
        with pytest.raises(MvdepthError, match="workers"):
            plan_workers(cpu, bad)
    monkeypatch.undo()
    before = torch.get_num_threads()
    pool = FrameWorkers(2, 1)
    assert torch.get_num_threads() == 1 and pool.submit(torch.get_num_threads).result() == 1
    pool.close()
    pool.close()  # a second close does nothing
    assert torch.get_num_threads() == before


@pytest.mark.slow
def test_sigkill_leaves_only_complete_files_and_a_rerun_matches(weights: Path, tmp_path: Path) -> None:
    folder = write_dvmvs(tmp_path / "long", [yaw_pose(0.12 * k, 0.0) for k in range(30)])
    out = tmp_path / "killed"
    args = ["sequence", str(folder), "--out", str(out), "--weights", str(weights), "--point-cloud", "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "mvdepth_cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not (out.is_dir() and sum(p.name.endswith(".invdepth.exr") for p in out.iterdir()) >= 6):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    names = os.listdir(out)
    assert "frames.csv" not in names and "summary.json" not in names  # it did not get to the end
    for name in names:
        if name == LOCK_NAME:  # the killed run's lock file: its lock died with it, the rerun removes the file
            continue
        if name.startswith(".") and name != RUN_STATE:
            assert name.endswith(".tmp"), name  # a temporary file of the killed writer
        else:
            assert _complete_file(out / name), name
    # an unrelated hidden file of the user's is left alone; ours are cleaned
    (out / ".notes.abcd1234.tmp").write_text("mine")
    rerun = invoke(*args)
    assert rerun.exit_code == 0, rerun.output
    assert sorted(n for n in os.listdir(out) if n.startswith(".")) == [RUN_STATE, ".notes.abcd1234.tmp"]
    fresh = tmp_path / "fresh"
    assert invoke("sequence", folder, "--out", fresh, "--weights", weights, "--point-cloud", "--quiet").exit_code == 0
    assert sorted(os.listdir(fresh)) == sorted(n for n in os.listdir(out) if n != ".notes.abcd1234.tmp")
    for name in os.listdir(fresh):
        if name != "timing.json":
            assert (out / name).read_bytes() == (fresh / name).read_bytes(), name


def test_remove_stale_temps_only_touches_our_outputs(tmp_path: Path) -> None:
    for name in (".00001.invdepth.exr.ab_cd123.tmp", ".frames.csv.x1y2z3w4.tmp", ".sequence.points.ply.abcdefgh.tmp",
                 ".holiday.jpg.abcdefgh.tmp", ".00001.depth.png.short.tmp", "00001.depth.png"):
        (tmp_path / name).write_text("x")
    assert remove_stale_temps(tmp_path) == 3
    left = [".00001.depth.png.short.tmp", ".holiday.jpg.abcdefgh.tmp", "00001.depth.png"]
    assert sorted(os.listdir(tmp_path)) == left


def test_prefetcher_reads_each_image_once_and_releases_it_after_its_last_use(hand_folder: Path, tmp_path: Path) -> None:
    seq = open_sequence(hand_folder)
    loads: list[int] = []
    real_load = seq.load_image
    seq.load_image = lambda k: (loads.append(k), real_load(k))[1]
    jobs = [Job(i, tuple(m), False, (i, *m)) for i, m in [(2, [0]), (5, [4, 0]), (8, [7, 4]), (11, [10, 7])]]
    loader = Prefetcher(seq, jobs, tmp_path)
    loader.start()
    held: dict[int, np.ndarray] = {}
    most = 0
    for job in jobs:
        item = loader.get()
        assert item.job == job and item.gt_depth is not None and item.inv_depth is None
        held.update(item.images)
        assert set(job.needs) <= set(held)
        most = max(most, len(held))
        for k in item.release:
            del held[k]
    loader.close()
    assert sorted(loads) == [0, 2, 4, 5, 7, 8, 10, 11] and held == {}
    assert most == 3  # the frame and its two measurement frames; frame 0 is dropped after frame 5


def test_frame_points_back_project_by_the_pinhole_model(tmp_path: Path) -> None:
    inv = np.full((H, W), 0.5, np.float32)  # 2 m everywhere
    inv[0, 4] = 0.0  # invalid: no point
    rgb = textured_image(H, W)
    points, colors = frame_points(inv, rgb, K, stride=4)
    assert len(points) == (H // 4) * (W // 4) - 1
    np.testing.assert_allclose(points[:, 2], 2.0, rtol=1e-6)
    # the point of pixel (u, v) = (8, 4): x = (8 - cx) / fx * 2, y = (4 - cy) / fy * 2
    j = (W // 4) * 1 + 2 - 1  # row 1 of samples, column 2; one sample before it is missing
    np.testing.assert_allclose(points[j], [(8 - K[0, 2]) / K[0, 0] * 2, (4 - K[1, 2]) / K[1, 1] * 2, 2.0], rtol=1e-6)
    np.testing.assert_array_equal(colors[j], rgb[4, 8])
    T = yaw_pose(1.0, 90.0)  # camera z axis = world x axis
    world, _ = world_points(inv, rgb, K, T, stride=4)
    np.testing.assert_allclose(world[:, 0], 3.0, rtol=1e-6)  # 1 m + 2 m along the camera's axis
    with PlyStream(tmp_path / "all.ply") as stream:
        stream.add(points, colors)
        stream.add(world, colors)
    data = (tmp_path / "all.ply").read_bytes()
    head, _, body = data.partition(b"end_header\n")
    assert f"element vertex {2 * len(points)}".encode() in head and os.listdir(tmp_path) == ["all.ply"]
    vertices = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    np.testing.assert_array_equal(vertices["xyz"][len(points):], world)
    np.testing.assert_array_equal(vertices["rgb"][: len(points)], colors)


def test_tum_frames_without_pose_are_counted_and_listed(hand_folder: Path, weights: Path, tmp_path: Path) -> None:
    root = tmp_path / "tum"
    (root / "rgb").mkdir(parents=True)
    poses, rgb_lines, gt_lines = hand_path()[:6], [], []
    for k, T in enumerate(poses):
        t = 100.0 + k / 10
        (root / "rgb" / f"{t:.6f}.png").write_bytes((hand_folder / "images" / f"{NAMES[k]}.png").read_bytes())
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        if k not in (2, 3):  # no pose for these two
            gt_lines.append(f"{t:.4f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *rot_to_quat(T[:3, :3]))))
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    (root / "K.txt").write_text((hand_folder / "K.txt").read_text())
    out = tmp_path / "out"
    result = invoke("sequence", root, "--out", out, "--intrinsics", root / "K.txt", "--weights", weights)
    assert result.exit_code == 0, result.output
    assert "layout: tum (auto-detected)" in result.output and "(2 without a pose)" in result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["without_pose"] == 2 and summary["counts"]["posed"] == 4
    reasons = {s["frame"]: s["reason"] for s in summary["skipped"]}
    assert set(reasons) == {"100.000000", "100.100000", "100.200000", "100.300000"}
    assert "no pose" in reasons["100.200000"] and "no baseline" in reasons["100.100000"]
    # frames 4 and 5 of the path remain: 4 is 0.36 m from frame 0, so 5 uses it and frame 0
    rows = read_rows(out)
    assert rows["100.500000"]["measurement_1"] == "100.400000" and rows["100.500000"]["measurement_2"] == "100.000000"
    assert "l1_rel" not in rows["100.500000"]  # no depth.txt: no metrics columns
    np.testing.assert_allclose(read_trajectory(out / "trajectory.txt")[0], [100.4, 100.5], atol=1e-9)  # TUM times
    assert summary["metrics"] is None


def test_bad_folders_give_one_line_errors(hand_folder: Path, tmp_path: Path, weights: Path) -> None:
    images = tmp_path / "images_only"
    images.mkdir()
    for k in range(3):
        cv2.imwrite(str(images / f"{k}.png"), textured_image(H, W, seed=k))
    out = tmp_path / "out"
    assert_one_line_error(invoke("sequence", images, "--out", out), "no poses")
    (images / "poses.txt").write_text("\n".join(" ".join(["0"] * 3 + ["0", "0", "0", "1"]) for _ in range(2)) + "\n")
    (images / "K.txt").write_text("100 100 63.5 47.5\n")
    assert_one_line_error(invoke("sequence", images, "--out", out), "poses.txt", "2 poses but 3 images")
    unknown = tmp_path / "unknown"
    unknown.mkdir()
    (unknown / "notes.txt").write_text("hello\n")
    assert_one_line_error(invoke("sequence", unknown, "--out", out), "unknown layout")
    assert_one_line_error(invoke("sequence", tmp_path / "missing", "--out", out), "not found")
    assert_one_line_error(invoke("sequence", hand_folder, "--out", out, "--format", "tum"), "rgb.txt")
    assert not out.exists()  # nothing written before the input is known to be good
    # a frame of another size is found by the reading thread and reported the same way
    odd = write_dvmvs(tmp_path / "odd", hand_path()[:4])
    cv2.imwrite(str(odd / "images" / "00003.png"), textured_image(H // 2, W // 2))
    assert_one_line_error(invoke("sequence", odd, "--out", out, "--weights", weights), "00003.png", "64x48")


def test_summary_names_the_default_method_and_the_precision_chosen(reference) -> None:
    out, _ = reference
    model = json.loads((out / "summary.json").read_text())["model"]
    assert model["method"] == "hybrid" and model["hybrid_window"] == "auto"
    from mvdepth_cli.methods import HYBRID_RULE

    tiers = model["hybrid_rule"]["tiers"]
    assert [(t["window"], t["coarse"], t["cost"]) for t in tiers] == [(t.window, t.coarse, t.cost) for t in HYBRID_RULE]
    assert model["hybrid_cost"] == "auto" and model["hybrid_coarse"] == "auto" and model["hybrid_far_band"] == "auto"
    assert model["precision"] in ("fp32", "bf16") and model["precision_reason"].startswith("auto: ")
    assert model["mvdepth_version"] == __version__ and len(model["weights_sha256"]) == 16  # side by side
    from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS, load_model

    assert model["cost_images"] == load_model(DEFAULT_WEIGHTS)[1].cost_images  # what its cost volume differences


def test_summary_names_the_shipped_weights_each_method_ran(hand_folder: Path, tmp_path: Path) -> None:
    import hashlib

    from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS, NETWORK_WEIGHTS
    from mvdepth_cli.predictor import Predictor
    from mvdepth_cli.sequence_report import model_info

    result = invoke("sequence", hand_folder, "--out", tmp_path / "net", "--method", "network")
    assert result.exit_code == 0, result.output
    model = json.loads((tmp_path / "net" / "summary.json").read_text())["model"]
    assert model["method"] == "network" and model["weights"] == "default-network"
    assert model["weights_sha256"] == hashlib.sha256(NETWORK_WEIGHTS.read_bytes()).hexdigest()[:16]
    assert model["cost_images"] == "contrast"
    hybrid = model_info(Predictor())
    assert hybrid["weights"] == "default"
    assert hybrid["weights_sha256"] == hashlib.sha256(DEFAULT_WEIGHTS.read_bytes()).hexdigest()[:16]


def test_a_second_run_into_a_locked_folder_is_refused(hand_folder, tmp_path) -> None:
    from mvdepth_cli.outputs import folder_lock

    out = tmp_path / "out"
    out.mkdir()
    with folder_lock(out):  # what a run in another process holds while it writes
        assert_one_line_error(invoke("sequence", hand_folder, "--out", out, "--method", "planesweep"),
                               str(out), "another mvdepth run is writing into this folder")
        assert sorted(os.listdir(out)) == [LOCK_NAME]  # the refused run wrote nothing
    assert os.listdir(out) == []  # the lock file goes with the lock
    # the lock is the OS's: a process that dies holding it does not block the next run
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from mvdepth_cli.outputs import folder_lock; "
                               "ctx = folder_lock(Path(sys.argv[1])); ctx.__enter__(); print('held', flush=True); "
                               "time.sleep(60)", str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert_one_line_error(invoke("sequence", hand_folder, "--out", out, "--method", "planesweep"),
                               "another mvdepth run")
    finally:
        holder.kill()
        holder.wait()
    result = invoke("sequence", hand_folder, "--out", out, "--method", "planesweep")
    assert result.exit_code == 0, result.output
    assert LOCK_NAME not in os.listdir(out)


@pytest.mark.filterwarnings("ignore::mvdepth_cli.errors.DepthPngRangeWarning")  # planesweep's far outliers
def test_resume_reuses_a_frame_only_when_everything_that_made_it_is_the_same(tmp_path) -> None:
    from mvdepth_cli.sequence import run_sequence

    folder = write_dvmvs(tmp_path / "scene", hand_path())
    out = tmp_path / "out"
    kw = dict(method="planesweep", progress=False)
    first = run_sequence(folder, out, **kw)
    assert first.n_predicted > 0 and first.n_resumed == 0
    again = run_sequence(folder, out, **kw)
    assert again.n_predicted == 0 and again.n_resumed == first.n_predicted
    # a corrected pose file: every frame is made again, none is passed off as done
    poses = (folder / "poses.txt").read_text().splitlines()
    poses[3] = " ".join(f"{float(v) + (0.01 if k == 3 else 0.0):.12g}" for k, v in enumerate(poses[3].split()))
    (folder / "poses.txt").write_text("\n".join(poses) + "\n")
    moved = run_sequence(folder, out, **kw)
    assert moved.n_resumed == 0 and moved.n_predicted == first.n_predicted
    # other settings, stopped after two frames (as by Ctrl-C), then the same again: the frames of the
    # first settings are gone, so none of them can be resumed as the new settings'
    stopped = run_sequence(folder, out, min_baseline=0.1, max_frames=2, **kw)
    assert not stopped.complete
    exrs = sorted(p.name for p in out.glob("*.invdepth.exr"))
    assert len(exrs) == 2
    rerun = run_sequence(folder, out, min_baseline=0.1, **kw)
    assert rerun.n_resumed == 2 and rerun.complete


def _turning_path(n: int = 14) -> list[np.ndarray]:
    """A camera moving right and forward while it rolls, pitches and yaws a few degrees."""
    poses = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.deg2rad([2.0 * math.sin(k / 3), 12.0 * k / (n - 1), 1.5 * math.cos(k / 2)]))[0]
        T[:3, 3] = [0.06 * k, 0.02 * math.sin(k), 0.03 * k]
        poses.append(T)
    return poses


@pytest.mark.parametrize("order", ["xyzw", "wxyz"])
def test_quaternions_written_w_first_are_caught_by_the_images(tmp_path, order) -> None:
    poses = _turning_path()
    folder = write_dvmvs(tmp_path / "scene", poses)
    lines = []
    for T in poses:
        qx, qy, qz, qw = rot_to_quat(T[:3, :3])
        q = (qx, qy, qz, qw) if order == "xyzw" else (qw, qx, qy, qz)
        lines.append(" ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    result = invoke("sequence", folder, "--out", tmp_path / "out", "--method", "planesweep", "--min-baseline", "0.05")
    assert result.exit_code == 0, result.output
    warned = "match far better with the quaternions read as qw qx qy qz" in result.output
    assert warned == (order == "wxyz"), result.output


def test_cost_sets_what_sgm_matches_and_is_refused_where_it_means_nothing(hand_folder: Path, tmp_path: Path) -> None:
    ad, contrast = tmp_path / "ad", tmp_path / "contrast"
    assert invoke("sequence", hand_folder, "--out", ad, "--method", "sgm", "--quiet").exit_code == 0
    result = invoke("sequence", hand_folder, "--out", contrast, "--method", "sgm", "--cost", "contrast", "--quiet")
    assert result.exit_code == 0, result.output
    summaries = [json.loads((d / "summary.json").read_text()) for d in (ad, contrast)]
    assert [s["model"]["sgm_cost"] for s in summaries] == ["ad", "contrast"]
    name = f"{NAMES[5]}.invdepth.exr"
    assert (ad / name).read_bytes() != (contrast / name).read_bytes()
    assert_one_line_error(invoke("sequence", hand_folder, "--out", tmp_path / "bad", "--method", "planesweep",
                                 "--cost", "contrast"), "--cost applies to the hybrid and sgm")
    assert not (tmp_path / "bad" / "summary.json").exists()
    assert_one_line_error(invoke("sequence", hand_folder, "--out", tmp_path / "bad2", "--method", "sgm",
                                 "--occlusions", "off"), "--occlusions applies to the hybrid method")
    assert not (tmp_path / "bad2" / "summary.json").exists()
    assert_one_line_error(invoke("sequence", hand_folder, "--out", tmp_path / "bad3", "--method", "sgm",
                                 "--far-guard", "off"), "--far-guard applies to the hybrid method")
    assert not (tmp_path / "bad3" / "summary.json").exists()
