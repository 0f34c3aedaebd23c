"""The training loop on small generated data: overfitting, exact resume, DDP through torchrun."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from conftest import assert_one_line_error
from mvdepth_cli.cli import cli
from mvdepth_cli.model import MVDepthNet
from mvdepth_cli.training.data import SampleConfig, SampleSet
from mvdepth_cli.training.loss import multiscale_l1
from mvdepth_cli.training.sources import SyntheticSource

SMALL = ["--synthetic", "40", "--size", "64x64", "--width", "0.0625", "--batch-size", "2", "--workers", "0",
         "--val-fraction", "0.05", "--val-max", "2", "--quiet", "--seed", "3"]


def test_tiny_model_overfits_one_batch():
    torch.manual_seed(0)
    data = SampleSet(SyntheticSource(64, 64, 0, (1, 2)), 4, SampleConfig(width=64, height=64), seed=0, augment=False)
    batch = [data[i] for i in range(4)]
    ref = torch.stack([b["ref"] for b in batch])
    cost = torch.stack([b["cost"] for b in batch]).float()
    gt = torch.stack([b["gt_inv"] for b in batch])
    model = MVDepthNet(64, 0.0625)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(40):
        loss, _ = multiscale_l1(model(ref, cost), gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def _weights(path):
    return {k: v for k, v in load_file(str(path)).items()}


@pytest.mark.slow
def test_resume_equals_an_uninterrupted_run(tmp_path):
    torch.use_deterministic_algorithms(True)
    try:
        full, part = tmp_path / "full", tmp_path / "part"
        r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(full), "--iterations", "4", "--val-every", "2",
                                     "--checkpoint-every", "2"], catch_exceptions=False)
        assert r.exit_code == 0, r.output
        r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(part), "--iterations", "2", "--val-every", "2",
                                     "--checkpoint-every", "2"], catch_exceptions=False)
        assert r.exit_code == 0, r.output
        r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(part), "--iterations", "4", "--val-every", "2",
                                     "--checkpoint-every", "2", "--resume"], catch_exceptions=False)
        assert r.exit_code == 0, r.output
    finally:
        torch.use_deterministic_algorithms(False)
    a, b = _weights(full / "last.safetensors"), _weights(part / "last.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    for run in (full, part):
        assert (run / "best.safetensors").exists() and (run / "loss.png").exists()
        assert (run / "checkpoints" / "iter-0000004.safetensors").exists()
    rows = [json.loads(line) for line in (part / "log.jsonl").read_text().splitlines()]
    steps = [r for r in rows if "loss" in r]
    assert [r["it"] for r in steps] == [1, 2, 3, 4]
    assert all({"scales", "lr", "samples_per_s", "data_wait_share"} <= r.keys() for r in steps)
    assert any("val" in r and "l1_inv" in r["val"] for r in rows)


def test_resume_after_a_stop_past_the_checkpoint_logs_each_step_once(tmp_path):
    out = tmp_path / "run"
    args = ["train", *SMALL, "--out", str(out), "--val-every", "2", "--checkpoint-every", "2"]
    assert CliRunner().invoke(cli, [*args, "--iterations", "2"]).exit_code == 0
    with open(out / "log.jsonl", "a") as f:  # what a run stopped at iteration 3, after its checkpoint at 2, logged
        f.write(json.dumps({"it": 3, "loss": 9.0, "scales": [9.0], "lr": 1e-4}) + "\n" + '{"it": 4, "lo')
    assert CliRunner().invoke(cli, [*args, "--iterations", "4", "--resume"]).exit_code == 0
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["it"] for r in rows if "loss" in r] == [1, 2, 3, 4]
    assert all(r["loss"] != 9.0 for r in rows if "loss" in r)


def test_resume_with_set_lr_continues_at_that_rate(tmp_path):
    run = tmp_path / "run"
    common = [*SMALL, "--out", str(run), "--val-every", "2", "--checkpoint-every", "2", "--lr", "1e-3"]
    assert CliRunner().invoke(cli, ["train", *common, "--iterations", "2"]).exit_code == 0
    r = CliRunner().invoke(cli, ["train", *common, "--iterations", "4", "--resume", "--set-lr", "2.5e-4"])
    assert r.exit_code == 0, r.output
    steps = [row for row in map(json.loads, (run / "log.jsonl").read_text().splitlines()) if "loss" in row]
    assert [(row["it"], row["lr"]) for row in steps] == [(1, 1e-3), (2, 1e-3), (3, 2.5e-4), (4, 2.5e-4)]
    state = torch.load(run / "last.pt", weights_only=True)
    assert state["optimizer"]["param_groups"][0]["lr"] == 2.5e-4


def test_resume_without_a_run_is_a_one_line_error(tmp_path):
    r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(tmp_path / "none"), "--iterations", "2", "--resume"])
    assert r.exit_code != 0 and "nothing to resume" in r.output and "Traceback" not in r.output


def test_train_into_a_run_folder_needs_resume_or_overwrite(tmp_path):
    out = tmp_path / "run"
    args = ["train", *SMALL, "--out", str(out), "--iterations", "2", "--checkpoint-every", "2", "--val-every", "2"]
    assert CliRunner().invoke(cli, args).exit_code == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    log = (out / "log.jsonl").read_text()
    r = CliRunner().invoke(cli, args)
    assert r.exit_code != 0 and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    assert "already holds a training run" in r.output and "--resume" in r.output and "--overwrite" in r.output
    assert {p.name: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before  # nothing touched
    r = CliRunner().invoke(cli, [*args, "--resume", "--overwrite"])
    assert r.exit_code != 0 and "give one of them" in r.output
    r = CliRunner().invoke(cli, [*args[:-4], "--checkpoint-every", "1", "--val-every", "1", "--overwrite"])
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [row["it"] for row in rows if "loss" in row and "val" not in row] == [1, 2]  # one run, not appended
    assert (out / "log.jsonl").read_text() != log
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["iter-0000001.safetensors",
                                                                     "iter-0000002.safetensors"]


def test_too_few_samples_is_a_one_line_error_and_leaves_no_folder(tmp_path):
    for extra in (["--synthetic", "1"], ["--val-fraction", "0.99"]):
        out = tmp_path / f"run{len(extra[1])}"
        r = CliRunner().invoke(cli, ["train", *SMALL, *extra, "--out", str(out), "--iterations", "2"])
        assert r.exit_code != 0 and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output
        assert "too few to train" in r.output and not out.exists()


def test_resume_takes_the_runs_options_and_refuses_conflicting_ones(tmp_path):
    out = tmp_path / "run"
    args = ["train", *SMALL, "--out", str(out), "--iterations", "2", "--checkpoint-every", "2", "--val-every", "2"]
    assert CliRunner().invoke(cli, args).exit_code == 0
    config = (out / "config.json").read_text()
    for extra, needle in ((["--lr", "0.5"], "--lr 0.5"), (["--size", "96x64"], "--size (96, 64)"),
                          (["--width", "0.125"], "--width 0.125"), (["--no-flip"], "--no-flip True"),
                          (["--pose-noise", "0.5"], "--pose-noise 0.5"),
                          (["--cost-images", "contrast"], "--cost-images 'contrast'")):
        r = CliRunner().invoke(cli, [*args, "--resume", *extra])
        assert r.exit_code != 0 and "Traceback" not in r.output and needle in r.output, r.output
        assert "the run has" in r.output and len(r.output.strip().splitlines()) == 1
        assert (out / "config.json").read_text() == config  # refused before anything is written
    # only --out, --resume and what may change: the run's own options, not the defaults
    r = CliRunner().invoke(cli, ["train", "--out", str(out), "--resume", "--iterations", "3", "--quiet",
                                 "--workers", "0"])
    assert r.exit_code == 0, r.output
    saved = json.loads((out / "config.json").read_text())
    assert saved["size"] == [64, 64] and saved["width"] == 0.0625 and saved["synthetic"] == 40
    assert saved["checkpoint_every"] == 2 and saved["val_every"] == 2  # the run's cadence, not the defaults
    assert (out / "checkpoints" / "iter-0000002.safetensors").is_file()
    # given again, they may change
    r = CliRunner().invoke(cli, ["train", "--out", str(out), "--resume", "--iterations", "4", "--quiet",
                                 "--workers", "0", "--checkpoint-every", "4"])
    assert r.exit_code == 0, r.output
    saved = json.loads((out / "config.json").read_text())
    assert saved["checkpoint_every"] == 4 and saved["val_every"] == 2


@pytest.mark.slow
def test_two_process_gloo_run_keeps_ranks_identical(tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
           "-m", "mvdepth_cli", "train", *SMALL, "--out", str(out), "--iterations", "2", "--device", "cpu",
           "--val-every", "2", "--checkpoint-every", "2"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    spread = [r for r in rows if "ddp_weight_spread" in r]
    assert spread and spread[-1]["world_size"] == 2 and spread[-1]["ddp_weight_spread"] == 0.0
    assert (out / "last.safetensors").exists()


@pytest.mark.slow
def test_init_from_an_unfactored_checkpoint_factors_it_and_trains(tmp_path):
    from mvdepth_cli.checkpoint import load_model

    base = tmp_path / "base"
    r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(base), "--iterations", "1", "--val-every", "1",
                                 "--checkpoint-every", "1"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    small = tmp_path / "small"
    r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(small), "--iterations", "2", "--val-every", "2",
                                 "--checkpoint-every", "2", "--init", str(base / "last.safetensors"),
                                 "--cost-rank", "8", "--synthetic-clean", "0.5", "--synthetic-wide", "0.25",
                                 "--synthetic-wide-scale", "6"],
                            catch_exceptions=False)
    assert r.exit_code == 0, r.output
    model, settings = load_model(small / "last.safetensors")
    assert settings.cost_rank == 8 and model.cost_reduce.weight.shape == (8, 64, 1, 1)
    config = json.loads((small / "config.json").read_text())
    assert config["cost_rank"] == 8 and config["synthetic_clean"] == 0.5 and config["synthetic_wide"] == 0.25
    assert config["synthetic_wide_scale"] == 6.0
    # a new cost input from the same weights: saved with them, the run's volumes made of it
    contrast = tmp_path / "contrast"
    r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(contrast), "--iterations", "1", "--val-every", "1",
                                 "--checkpoint-every", "1", "--init", str(small / "last.safetensors"),
                                 "--cost-rank", "8", "--cost-images", "contrast"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert load_model(contrast / "last.safetensors")[1].cost_images == "contrast"
    assert json.loads((contrast / "config.json").read_text())["settings"]["cost_images"] == "contrast"
    # a factored checkpoint is not unfactored
    r = CliRunner().invoke(cli, ["train", *SMALL, "--out", str(tmp_path / "back"), "--iterations", "1",
                                 "--init", str(small / "last.safetensors")])
    assert r.exit_code != 0 and "cost_rank=8" in r.output and not (tmp_path / "back").exists()


def test_synthetic_without_scikit_image_is_one_line_naming_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage", None)  # `import skimage.data` now raises ImportError
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    out = tmp_path / "run"
    r = CliRunner().invoke(cli, ["train", "--synthetic", "16", "--out", str(out), "--iterations", "2",
                                 "--workers", "2", "--width", "0.0625", "--size", "64x64"])
    assert_one_line_error(r, "scikit-image", 'pip install "mvdepth[train]"')
    assert not out.exists()  # refused before the run folder, and before any worker started
