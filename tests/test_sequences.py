"""`mvdepth sequence A B C --out DIR` / `run_sequences`: several generated sequences (64x48) into
DIR/<name>/ as single runs write them, the merged summary.json and sequences.csv, the same files
from 1 process and from 2 (torchrun, Gloo, CPU), a rank stopped and the rerun, folders that are
not sequences, name collisions, the share of each rank and the launchers' variables."""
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

from mvdepth_cli.cli import cli
from mvdepth_cli.geometry import make_K, plane_homographies, pose_from_tq, relative_pose
from mvdepth_cli.sequence_plan import SequenceConfig
from mvdepth_cli.sequences import find_sequences, launch_info, run_sequences, shares, unique_names

from conftest import textured_image

W, H = 64, 48
K = make_K(0.8 * W, 0.8 * W, W / 2 - 0.5, H / 2 - 0.5)
PLANE_Z_M = 2.0
LENGTHS = {"alpha": 5, "beta": 9, "gamma": 7}  # frames per generated sequence
TIMING_COLUMN = "frames_per_second"


def write_sequence(root: Path, n: int, seed: int) -> Path:
    """A DeepVideoMVS folder of n frames moving 0.1 m along x before a textured plane at 2 m."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    canvas = textured_image(3 * H, 3 * W, seed=seed)
    offset = np.array([[1.0, 0.0, -W], [0.0, 1.0, -H], [0.0, 0.0, 1.0]])
    poses = [pose_from_tq([0.1 * k, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) for k in range(n)]
    for k, T in enumerate(poses):
        H_0k = plane_homographies(K, K, relative_pose(np.eye(4), T), [1.0 / PLANE_Z_M])[0]
        rgb = cv2.warpPerspective(canvas, H_0k @ offset, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        cv2.imwrite(str(root / "images" / f"{k:05d}.png"), rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / f"{k:05d}.png"), np.full((H, W), PLANE_Z_M * 1000, np.uint16))
    (root / "poses.txt").write_text("".join(" ".join(f"{v:.12g}" for v in T.flatten()) + "\n" for T in poses))
    (root / "K.txt").write_text("\n".join(" ".join(f"{v:.9g}" for v in row) for row in K) + "\n")
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of three sequences and one folder that is not a sequence."""
    root = tmp_path_factory.mktemp("dataset")
    for seed, (name, n) in enumerate(LENGTHS.items()):
        write_sequence(root / name, n, seed)
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("not a sequence")
    return root


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from mvdepth_cli.checkpoint import ModelSettings, save_model
    from mvdepth_cli.model import MVDepthNet

    torch.manual_seed(0)
    return save_model(tmp_path_factory.mktemp("w") / "tiny.safetensors", MVDepthNet(64, 0.0625),
                      ModelSettings(width=0.0625, net_width_px=64, net_height_px=64))


def options(weights: Path) -> list[str]:
    return ["--weights", str(weights), "--method", "network", "--min-baseline", "0.15", "--precision", "fp32",
            "--quiet"]


def invoke(*args: object):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture(autouse=True)
def one_cost_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MVDEPTH_COST_PATH", "native")  # no per-process timing choice between equal paths
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT",
                 "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_STEP", "SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture(scope="module")
def reference(dataset: Path, weights: Path, tmp_path_factory: pytest.TempPathFactory):
    """One process over the dataset (--recursive) -> (output folder, CliRunner result)."""
    before = os.environ.get("MVDEPTH_COST_PATH")
    os.environ["MVDEPTH_COST_PATH"] = "native"
    try:
        out = tmp_path_factory.mktemp("ref") / "out"
        result = invoke("sequence", dataset, "--recursive", "--out", out, *options(weights))
    finally:
        if before is None:
            del os.environ["MVDEPTH_COST_PATH"]
        else:
            os.environ["MVDEPTH_COST_PATH"] = before
    assert result.exit_code == 0, result.output
    return out, result


def files_of(folder: Path) -> dict[str, bytes]:
    """Every file below `folder` but timing.json and the lock, by relative path (cameras.json with
    its image paths resolved: they are relative to where it is)."""
    return {str(p.relative_to(folder)): _contents(p) for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in ("timing.json", ".mvdepth.lock")}


def _contents(path: Path) -> bytes:
    if path.name != "cameras.json":
        return path.read_bytes()
    doc = json.loads(path.read_text())
    for frame in doc["frames"]:
        frame["image"] = str((path.parent / frame["image"]).resolve())
    return json.dumps(doc).encode()


def assert_same_files(out: Path, ref: Path) -> None:
    """The same files below both, byte for byte but timing.json and sequences.csv's frames per second."""
    mine, theirs = files_of(out), files_of(ref)
    assert mine.keys() == theirs.keys()
    for name, data in theirs.items():
        if name != "sequences.csv":
            assert mine[name] == data, (name, mine[name][:3000], data[:3000])
    assert csv_rows(out / "sequences.csv") == csv_rows(ref / "sequences.csv")


def csv_rows(path: Path, drop: str = TIMING_COLUMN) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k != drop} for row in csv.DictReader(f)]


def test_each_sequence_is_written_as_a_single_run_writes_it(reference, dataset: Path, weights: Path,
                                                            tmp_path: Path) -> None:
    out, _ = reference
    assert {p.name for p in out.iterdir()} == {*LENGTHS, "summary.json", "sequences.csv"}
    single = tmp_path / "single"
    assert invoke("sequence", dataset / "beta", "--out", single, *options(weights)).exit_code == 0
    assert files_of(single) == files_of(out / "beta")


def test_merged_summary_and_csv_list_every_sequence(reference, dataset: Path) -> None:
    out, result = reference
    summary = json.loads((out / "summary.json").read_text())
    rows = {r["name"]: r for r in csv_rows(out / "sequences.csv", drop="")}
    assert list(rows) == ["alpha", "beta", "gamma", "notes"]  # sorted order of the search
    assert rows["notes"]["status"] == "skipped" and "unknown layout" in rows["notes"]["note"]
    assert summary["skipped"] == [{"folder": str(dataset / "notes"), "reason": rows["notes"]["note"]}]
    assert summary["counts"]["done"] == 3 and summary["counts"]["skipped"] == 1 and summary["counts"]["failed"] == 0
    per_seq = {n: json.loads((out / n / "summary.json").read_text()) for n in LENGTHS}
    for name, n in LENGTHS.items():
        counts = per_seq[name]["counts"]
        assert rows[name]["status"] == "done" and rows[name]["layout"] == "dvmvs"
        assert int(rows[name]["frames"]) == n == counts["frames"]
        assert int(rows[name]["processed"]) == counts["processed"]
        assert int(rows[name]["processed"]) + int(rows[name]["skipped"]) == n
        assert float(rows[name]["l1_rel"]) == pytest.approx(per_seq[name]["metrics"]["l1_rel"], rel=1e-5)
        assert float(rows[name][TIMING_COLUMN]) > 0
    assert summary["counts"]["processed"] == sum(s["counts"]["processed"] for s in per_seq.values())
    over_seq = summary["mean_over_sequences"]
    assert over_seq["n_sequences"] == 3
    assert over_seq["l1_rel"] == pytest.approx(np.mean([s["metrics"]["l1_rel"] for s in per_seq.values()]))
    # over frames: each sequence weighted by its scored frames
    n_frames = [s["metrics"]["n_frames"] for s in per_seq.values()]
    weighted = sum(s["metrics"]["l1_rel"] * k for s, k in zip(per_seq.values(), n_frames)) / sum(n_frames)
    assert summary["mean_over_frames"]["n_frames"] == sum(n_frames)
    assert summary["mean_over_frames"]["l1_rel"] == pytest.approx(weighted, rel=1e-4)
    assert "3 sequences: 3 done" in result.output and "mean over frames" in result.output


@pytest.mark.slow
def test_two_processes_under_torchrun_give_the_same_files(reference, dataset: Path, weights: Path,
                                                          tmp_path: Path) -> None:
    out = tmp_path / "two"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MVDEPTH_COST_PATH": "native"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "mvdepth_cli",
           "sequence", str(dataset), "--recursive", "--out", str(out), *options(weights)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert_same_files(out, reference[0])
    assert "3 sequences: 3 done" in proc.stdout  # rank 0 merged, once


def descendants(pid: int) -> list[int]:
    """The processes below `pid` (from /proc)."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        frontier = [p for p, parent in parents.items() if parent in frontier]
        found += frontier
    return found


def rank_of(pid: int) -> str | None:
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    return next((v.split(b"=", 1)[1].decode() for v in env if v.startswith(b"RANK=")), None)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds the ranks' processes through /proc")
def test_a_rank_killed_under_torchrun_and_the_rerun_completes(weights: Path, tmp_path: Path) -> None:
    root = tmp_path / "data"
    for seed, (name, n) in enumerate({"long": 24, "short": 4, "tiny": 4}.items()):
        write_sequence(root / name, n, seed)
    ref = tmp_path / "ref"
    assert run_sequences([root], ref, recursive=True, weights=weights, method="network", min_baseline=0.15,
                         precision="fp32", progress=False).merged
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MVDEPTH_COST_PATH": "native"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "mvdepth_cli",
           "sequence", str(root), "--recursive", "--out", str(out), *options(weights)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (out / "long").is_dir() or not any((out / "long").glob("*.invdepth.exr")):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.005)
        # "long" (24 frames) is rank 0's share, "short" and "tiny" rank 1's: rank 0 dies mid-sequence
        victim = next(p for p in descendants(proc.pid) if rank_of(p) == "0")
        os.kill(victim, signal.SIGKILL)
        assert proc.wait(timeout=120) != 0  # torchrun stops the other rank and fails
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (out / "summary.json").exists() and not (out / "long" / "summary.json").exists()
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert_same_files(out, ref)
    assert json.loads((out / "long" / "timing.json").read_text())["n_resumed"] >= 1  # what was done stays done


def test_a_stopped_rank_leaves_its_share_resumable_and_a_rerun_finishes(reference, dataset: Path, weights: Path,
                                                                         tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "ranks"
    folders = [dataset / n for n in LENGTHS] + [dataset / "notes"]
    settings = dict(weights=weights, method="network", min_baseline=0.15, precision="fp32", progress=False)
    stopped = run_sequences(folders, out, rank=1, world_size=2, max_frames=2, **settings)  # "dies" after 2 frames
    assert stopped.mine == ["alpha", "gamma"] and not stopped.merged  # beta (9 frames) against alpha + gamma (12)
    assert set(stopped.failed) == {"alpha", "gamma"}
    first = run_sequences(folders, out, rank=0, world_size=2, **settings)
    assert first.mine == ["beta"] and not first.merged  # rank 1's share is not finished: no summary yet
    assert not (out / "summary.json").exists()
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "1")  # the same rank again, as a Slurm array task
    monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "2")
    rerun = run_sequences(folders, out, **settings)
    assert rerun.launch.rank == 1 and rerun.merged  # the last to finish merges
    ref = reference[0]
    assert (out / "summary.json").read_bytes() == (ref / "summary.json").read_bytes()
    assert csv_rows(out / "sequences.csv") == csv_rows(ref / "sequences.csv")
    for name in LENGTHS:
        assert files_of(out / name) == files_of(ref / name), name
    # a rerun of a finished rank runs nothing again: its timing.json is left as it was
    before = (out / "beta" / "timing.json").read_bytes()
    monkeypatch.delenv("SLURM_ARRAY_TASK_ID")
    monkeypatch.delenv("SLURM_ARRAY_TASK_COUNT")
    lines: list[str] = []
    again = run_sequences(folders, out, log=lines.append, **settings)
    assert again.merged and (out / "beta" / "timing.json").read_bytes() == before
    assert sum("already finished" in line for line in lines) == 3
    lines.clear()  # --no-resume: made again
    assert run_sequences(folders[:1], out, log=lines.append, resume=False, **settings).merged
    assert not any("already finished" in line for line in lines)
    assert json.loads((out / "alpha" / "timing.json").read_text())["n_resumed"] == 0


def test_folders_that_are_not_sequences_are_skipped_and_names_are_made_unique(dataset: Path, weights: Path,
                                                                            tmp_path: Path) -> None:
    other = write_sequence(tmp_path / "elsewhere" / "alpha", 4, seed=7)  # the same name as dataset/alpha
    broken = write_sequence(tmp_path / "broken", 4, seed=8)
    (broken / "images" / "00002.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    result = invoke("sequence", dataset / "alpha", other, tmp_path / "missing", dataset / "notes", broken, "--out", out,
                    *options(weights))
    assert result.exit_code == 1 and "1 sequences not finished: broken (" in result.output  # after the others
    rows = csv_rows(out / "sequences.csv")
    assert [(r["name"], r["status"]) for r in rows] == [("alpha", "done"), ("alpha-2", "done"),
                                                        ("missing", "skipped"), ("notes", "skipped"),
                                                        ("broken", "failed")]
    assert rows[1]["folder"] == str(other) and int(rows[1]["frames"]) == 4
    assert "folder not found" in rows[2]["note"] and "00002.png" in rows[4]["note"]
    assert {p.name for p in out.iterdir() if p.is_dir()} == {"alpha", "alpha-2"}  # refused before any write
    assert json.loads((out / "summary.json").read_text())["counts"]["failed"] == 1
    assert unique_names([Path("a/x"), Path("b/x"), Path("x-2"), Path("c/x")]) == ["x", "x-3", "x-2", "x-4"]


def test_recursive_search_finds_sequences_at_any_depth(tmp_path: Path) -> None:
    root = tmp_path / "root"
    for k, rel in enumerate(("chess/seq-01", "office/seq-01", "office/seq-02", ".hidden/seq-09")):
        write_sequence(root / rel, 2, seed=k)
    (root / "office" / "calib").mkdir()
    (root / "empty" / "deeper").mkdir(parents=True)
    (root / "office" / "up").symlink_to(root, target_is_directory=True)  # a link back up: not followed again
    out = root / "out"
    write_sequence(out / "old", 2, seed=9)  # the output folder (here inside the root) is not searched
    entries = find_sequences([root], SequenceConfig(), recursive=True, out=out)
    found = [(e.name, Path(e.folder).relative_to(root).as_posix(), e.frames) for e in entries if e.reason is None]
    assert found == [("seq-01", "chess/seq-01", 2), ("seq-01-2", "office/seq-01", 2), ("seq-02", "office/seq-02", 2)]
    skipped = {Path(e.folder).relative_to(root).as_posix(): e.reason for e in entries if e.reason is not None}
    assert list(skipped) == ["empty", "office/calib"]  # "empty" once, not "empty/deeper"
    assert skipped["empty"].startswith("unknown layout") and skipped["empty"].endswith("no sequence below it either")


def test_shares_balance_frames_deterministically() -> None:
    assert shares([5, 9, 7], 2) == [[1], [0, 2]]
    assert shares([5, 9, 7], 1) == [[0, 1, 2]]
    assert shares([10, 10, 10, 10], 3) == [[0, 3], [1], [2]]
    assert shares([1], 3) == [[0], [], []]
    parts = shares(list(range(1, 40)), 4)
    loads = [sum(i + 1 for i in p) for p in parts]
    assert sorted(i for p in parts for i in p) == list(range(39)) and max(loads) - min(loads) <= 1


def test_launch_reads_torchrun_and_slurm_variables(monkeypatch: pytest.MonkeyPatch) -> None:
    assert (launch_info().rank, launch_info().world_size) == (0, 1)
    monkeypatch.setenv("SLURM_PROCID", "2")
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert (launch_info().rank, launch_info().world_size, launch_info().group) == (2, 4, False)
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "7")
    monkeypatch.setenv("SLURM_ARRAY_TASK_MIN", "1")
    monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "8")
    assert (launch_info().rank, launch_info().world_size) == (6, 8)
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("MASTER_ADDR", "localhost")
    launch = launch_info()
    assert (launch.rank, launch.world_size, launch.local_rank, launch.group) == (1, 3, 1, True)
    assert (launch_info(rank=0, world_size=2).rank, launch_info(rank=0, world_size=2).group) == (0, False)
    monkeypatch.setenv("RANK", "3")
    with pytest.raises(Exception, match="outside a world of 3"):
        launch_info()


def test_one_folder_without_recursive_writes_straight_into_out(dataset: Path, weights: Path, tmp_path: Path) -> None:
    out = tmp_path / "one"
    result = invoke("sequence", dataset / "alpha", "--out", out, *options(weights))
    assert result.exit_code == 0, result.output
    assert (out / "frames.csv").is_file() and not (out / "sequences.csv").exists()
    assert not math.isnan(json.loads((out / "summary.json").read_text())["metrics"]["l1_rel"])


def test_one_folder_under_several_ranks_runs_on_rank_0_only(dataset: Path, weights: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "one"
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    result = invoke("sequence", dataset / "alpha", "--out", out, *options(weights))
    assert result.exit_code == 0, result.output
    assert "rank 1 of 2" in result.output and "run by rank 0" in result.output and not out.exists()
    monkeypatch.setenv("RANK", "0")
    result = invoke("sequence", dataset / "alpha", "--out", out, *options(weights))
    assert result.exit_code == 0, result.output
    assert (out / "frames.csv").is_file()
