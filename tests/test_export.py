"""`mvdepth export --onnx`: the exported network equals torch's to 1e-4 under onnxruntime (where it is
installed: the `onnx` extra, in `test`), at the export size and another, fed by the library's cost
volume; errors are one line and leave no file."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mvdepth_cli.checkpoint import NETWORK_WEIGHTS, load_model
from mvdepth_cli.cli import cli
from mvdepth_cli.export import onnx_feed
from mvdepth_cli.predictor import Predictor

from conftest import assert_one_line_error, plane_scene

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "mvdepth.onnx"
    result = CliRunner().invoke(cli, ["export", "--onnx", str(path)])
    assert result.exit_code == 0, result.output
    assert "64 planes" in result.output and "local contrast" in result.output  # the network alone's own weights
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_onnxruntime_equals_torch_on_the_librarys_cost_volume(exported):
    ref, meas, K, T_ref, T_meas = plane_scene(2.0, height=96, width=128)
    predictor = Predictor(method="network")
    ref_norm, cost = predictor.cost_volume(ref, meas, K, T_ref, T_meas)
    feed = onnx_feed(ref_norm, cost)
    assert feed["reference"].shape == (1, 3, 128, 160) and feed["cost_volume"].shape == (1, 64, 128, 160)
    onnx_inv = exported.run(["inverse_depth"], feed)[0]
    model, _ = load_model(NETWORK_WEIGHTS)  # what the export takes by default: --method network's
    with torch.no_grad():
        torch_inv = model.eval()(torch.from_numpy(feed["reference"]), torch.from_numpy(feed["cost_volume"]))[0].numpy()
    assert onnx_inv.shape == (1, 1, 128, 160)
    np.testing.assert_allclose(onnx_inv, torch_inv, atol=1e-4, rtol=0)
    # and the predictor's own (fused, traced) network agrees as closely
    np.testing.assert_allclose(onnx_inv[0, 0], predictor.infer(ref_norm, cost), atol=1e-4, rtol=0)


def test_other_sizes_run_too(exported):
    g = np.random.default_rng(1)
    ref = g.normal(size=(1, 3, 64, 96)).astype(np.float32)
    cost = g.uniform(0, 3, size=(1, 64, 64, 96)).astype(np.float32)
    model, _ = load_model(NETWORK_WEIGHTS)  # what the export takes by default: --method network's
    with torch.no_grad():
        torch_inv = model.eval()(torch.from_numpy(ref), torch.from_numpy(cost))[0].numpy()
    np.testing.assert_allclose(exported.run(None, {"reference": ref, "cost_volume": cost})[0], torch_inv, atol=1e-4)


def test_bad_weights_and_paths_give_one_line_and_no_file(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    result = CliRunner().invoke(cli, ["export", "--onnx", str(tmp_path / "m.onnx"), "--weights", str(bad)])
    assert_one_line_error(result, "bad.safetensors")
    result = CliRunner().invoke(cli, ["export", "--onnx", str(tmp_path / "none" / "m.onnx")])
    assert_one_line_error(result, "m.onnx: cannot write")
    assert not list(tmp_path.glob("*.onnx")) and not list(tmp_path.glob(".m.onnx*"))
