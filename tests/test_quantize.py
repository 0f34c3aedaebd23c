"""`--precision int8` (`quantize`): the network quantized statically and run by onnxruntime equals
the fp32 network to a stated tolerance, is made once per weights file and cached, is the same file
when made again, and where it cannot run the user gets one line naming the extra."""
from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli import quantize
from mvdepth_cli.cli import cli
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.hardware import resolve_precision
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.synthetic import SceneGenerator

from conftest import assert_one_line_error, plane_scene, write_scene

needs_ort = pytest.mark.skipif(not quantize.available(), reason="needs the onnx extra (onnxruntime, onnx)")


CALIBRATION_SCENES = 4  # enough for the tolerance below; fast


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """(a small random model's weights, its cache folder holding its int8 model), quantized once."""
    import torch

    from mvdepth_cli.checkpoint import ModelSettings, save_model
    from mvdepth_cli.model import MVDepthNet

    if not quantize.available():
        pytest.skip("needs the onnx extra (onnxruntime, onnx)")
    folder = tmp_path_factory.mktemp("int8")
    torch.manual_seed(0)
    weights = save_model(folder / "tiny.safetensors", MVDepthNet(64, 0.0625, cost_rank=4),
                         ModelSettings(width=0.0625, net_width_px=128, net_height_px=96, cost_rank=4))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MVDEPTH_CACHE_DIR", str(folder / "cache"))
        mp.setattr(quantize, "CALIBRATION_SCENES", CALIBRATION_SCENES)
        mp.setattr(quantize, "CALIBRATION_SIZE", (128, 96))  # the tiny model's own size: cheaper scenes
        quantize.int8_model(weights)
    return weights, folder / "cache"


@pytest.fixture
def cache(made, monkeypatch):
    monkeypatch.setenv("MVDEPTH_CACHE_DIR", str(made[1]))
    monkeypatch.setattr(quantize, "CALIBRATION_SCENES", CALIBRATION_SCENES)
    monkeypatch.setattr(quantize, "CALIBRATION_SIZE", (128, 96))
    return made[1]


def test_int8_is_a_precision_asked_for_not_chosen():
    assert resolve_precision("int8") == ("int8", "as asked")
    assert resolve_precision("auto")[0] in ("fp32", "bf16")


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("MVDEPTH_CACHE_DIR", str(tmp_path / "a"))
    assert quantize.cache_dir() == tmp_path / "a"
    monkeypatch.delenv("MVDEPTH_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert quantize.cache_dir() == tmp_path / "xdg" / "mvdepth"


def test_without_onnxruntime_one_line_names_the_extra(monkeypatch, tmp_path, tiny_weights):
    monkeypatch.setattr(quantize, "available", lambda: False)
    with pytest.raises(MvdepthError, match=r"mvdepth\[onnx\]"):
        Predictor(weights=tiny_weights, method="network", precision="int8")
    paths = write_scene(tmp_path / "in", plane_scene(2.0, height=96, width=128, baseline_m=0.15))
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["predict", *map(str, paths["images"]), "--poses", str(paths["poses"]),
                                      "--intrinsics", str(paths["K"]), "--out", str(out), "--weights",
                                      str(tiny_weights), "--precision", "int8"])
    assert_one_line_error(result, "onnx")
    assert not out.exists() or not any(out.iterdir())


def test_equalized_entry_is_the_same_function():
    import torch

    from mvdepth_cli.model import MVDepthNet

    torch.manual_seed(1)
    model = MVDepthNet(64, 0.0625, cost_rank=4).eval()
    for p in model.parameters():  # away from the initial values, so that every channel is scaled differently
        p.data.add_(0.05 * torch.randn_like(p))
    rng = np.random.default_rng(0)
    feeds = [{"reference": rng.normal(0, 2, (1, 3, 64, 96)).astype(np.float32),
              "cost_volume": (rng.random((1, 64, 64, 96)) * 10).astype(np.float32)} for _ in range(2)]
    ref, cost = (torch.from_numpy(feeds[0][k]) for k in ("reference", "cost_volume"))
    costs = torch.cat([torch.from_numpy(f["cost_volume"]) for f in feeds])
    with torch.no_grad():
        before = model(ref, cost)[0]
        reduced = model.cost_reduce(costs).abs().amax(dim=(0, 2, 3))
        quantize.equalize_entry(model, feeds)
        after = model(ref, cost)[0]
        reduced_after = model.cost_reduce(costs).abs().amax(dim=(0, 2, 3))
    np.testing.assert_allclose(after.numpy(), before.numpy(), rtol=1e-4, atol=1e-6)
    assert reduced.max() / reduced.min() > 1.5  # the channels had different ranges...
    np.testing.assert_allclose(reduced_after.numpy(), float(max(np.abs(f["reference"]).max() for f in feeds)),
                               rtol=1e-5)  # ...and now each has the image's


@needs_ort
def test_int8_network_equals_fp32_within_its_tolerance(cache, made):
    tiny_weights = made[0]
    fp32 = Predictor(weights=tiny_weights, method="network", precision="fp32")
    int8 = Predictor(weights=tiny_weights, method="network", precision="int8")
    assert int8.precision == "int8" and isinstance(int8.network, quantize.OnnxNetwork)
    s = SceneGenerator(width=128, height=96, n_meas=(2, 2)).sample(10_000_777)
    ref, cost = fp32.cost_volume(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, list(s.world_T_meas))
    a, b = fp32.infer(ref, cost), int8.infer(ref, cost)
    assert a.shape == b.shape and b.dtype == np.float32 and np.isfinite(b).all()
    # int8 activations and weights: ~1 % of the inverse depth on average (measured 0.3-1 %)
    assert np.abs(b - a).mean() / np.abs(a).mean() < 0.03
    inv = int8.predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, list(s.world_T_meas))
    assert inv.shape == (96, 128) and np.isfinite(inv).all()
    # a call's own thread count (a sequence's frames at once) runs on a session of its own, the same numbers
    np.testing.assert_allclose(int8.network(ref, cost, threads=1), b, rtol=0, atol=1e-6)
    assert 1 in int8.network._sessions


@needs_ort
def test_quantized_once_per_weights_file_and_the_same_when_made_again(cache, made, monkeypatch, tmp_path):
    tiny_weights = made[0]
    (first,) = cache.glob("*-int8.onnx")
    calls = []
    with monkeypatch.context() as mp:
        mp.setattr(quantize, "quantize_int8", lambda *a, **k: calls.append(a))
        assert quantize.int8_model(tiny_weights) == first and not calls  # cached: not quantized again
    again = quantize.quantize_int8(tiny_weights, tmp_path / "again.onnx", scenes=CALIBRATION_SCENES)
    assert again.read_bytes() == first.read_bytes()  # deterministic: the same scenes, the same ranges


@needs_ort
def test_a_broken_cached_model_is_named(made, monkeypatch, tmp_path):
    import shutil

    broken = tmp_path / "cache"
    shutil.copytree(made[1], broken)
    (path,) = broken.glob("*-int8.onnx")
    path.write_bytes(b"not a model")
    monkeypatch.setenv("MVDEPTH_CACHE_DIR", str(broken))
    with pytest.raises(MvdepthError, match=f"{path.name}.*delete it"):
        Predictor(weights=made[0], method="network", precision="int8")


@needs_ort
def test_cli_predict_in_int8(cache, made, tmp_path):
    tiny_weights = made[0]
    from mvdepth_cli.depth_io import read_exr

    paths = write_scene(tmp_path / "in", plane_scene(2.0, height=96, width=128, baseline_m=0.15))
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["predict", *map(str, paths["images"]), "--poses", str(paths["poses"]),
                                      "--intrinsics", str(paths["K"]), "--out", str(out), "--weights",
                                      str(tiny_weights), "--precision", "int8", "--method", "network"],
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output
    inv = read_exr(out / "ref.invdepth.exr")
    assert inv.shape == (96, 128) and np.isfinite(inv).all()
    assert len(list(cache.glob("*-int8.onnx"))) == 1
