import os
import pickle

import pytest
import torch

from mvdepth_cli.checkpoint import AUTHORS_SETTINGS, ModelSettings, average_models, load_model, save_model
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.model import MVDepthNet


def _authors_state() -> dict:
    torch.manual_seed(0)
    state = MVDepthNet(64, 1.0).state_dict()
    return {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}  # saved under PyTorch 0.3


def test_own_format_round_trip(tmp_path):
    torch.manual_seed(1)
    model = MVDepthNet(64, 0.125)
    settings = ModelSettings(width=0.125, net_width_px=160, net_height_px=128)
    path = save_model(tmp_path / "m.safetensors", model, settings)
    loaded, s = load_model(path)
    assert s == settings
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        if not k.endswith("num_batches_tracked"):
            assert torch.equal(a.float(), b), k
    assert not list(tmp_path.glob(".*tmp*"))
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # readable by others, as a shipped model must be


@pytest.mark.slow
@pytest.mark.parametrize("legacy", [False, True])
@pytest.mark.parametrize("prefix", ["", "module."])
def test_authors_checkpoint_loads_and_runs(tmp_path, legacy, prefix):
    state = {prefix + k: v for k, v in _authors_state().items()}
    path = tmp_path / "opensource_model.pth.tar"
    torch.save({"state_dict": state, "epoch": 3}, path, _use_new_zipfile_serialization=not legacy)
    model, settings = load_model(path)
    assert settings == AUTHORS_SETTINGS and settings.color_order == "bgr" and settings.sampling == "authors"
    with torch.inference_mode():
        out = model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 64, 64, 64))
    assert out[0].shape == (1, 1, 64, 64)
    assert torch.equal(model.state_dict()["conv1.0.weight"], state[prefix + "conv1.0.weight"])


def test_wrong_keys_say_what_was_expected(tmp_path):
    path = tmp_path / "bad.pth"
    torch.save({"state_dict": {"encoder.weight": torch.zeros(3)}}, path)
    with pytest.raises(MvdepthError) as e:
        load_model(path)
    msg = str(e.value)
    assert str(path) in msg and "missing" in msg and "conv1.0.weight" in msg and "\n" not in msg


def test_wrong_shapes_say_what_was_expected(tmp_path):
    state = _authors_state()
    state["conv1.0.weight"] = torch.zeros(128, 35, 7, 7)  # a 32-plane network
    path = tmp_path / "bad.pth"
    torch.save({"state_dict": state}, path)
    with pytest.raises(MvdepthError, match=r"conv1.0.weight.*\(128, 35, 7, 7\).*expected \(128, 67, 7, 7\)"):
        load_model(path)


class _Payload:
    def __init__(self, target: str) -> None:
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_pickle_payload_is_refused_without_running(tmp_path):
    target = tmp_path / "pwned"
    path = tmp_path / "evil.pth.tar"
    with open(path, "wb") as f:
        pickle.dump({"state_dict": _Payload(str(target))}, f)
    with pytest.raises(MvdepthError, match="refused"):
        load_model(path)
    assert not target.exists()
    # the same payload inside a zip-format torch file
    torch.save({"state_dict": _Payload(str(target))}, tmp_path / "evil2.pth")
    with pytest.raises(MvdepthError, match="refused"):
        load_model(tmp_path / "evil2.pth")
    assert not target.exists()


@pytest.mark.parametrize("content", [b"", b"not a checkpoint at all", b"PK\x03\x04garbage"])
def test_unreadable_files(tmp_path, content):
    path = tmp_path / "w.pth"
    path.write_bytes(content)
    with pytest.raises(MvdepthError, match=str(path)):
        load_model(path)


def test_missing_file(tmp_path):
    with pytest.raises(MvdepthError, match="not found"):
        load_model(tmp_path / "nope.safetensors")


def test_safetensors_without_settings(tmp_path):
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(2)}, str(tmp_path / "x.safetensors"))
    with pytest.raises(MvdepthError, match="mvdepth_settings"):
        load_model(tmp_path / "x.safetensors")


def _saved(path, seed: int, width: float = 0.125, **settings) -> MVDepthNet:
    torch.manual_seed(seed)
    model = MVDepthNet(64, width)
    for module in model.modules():  # BatchNorm statistics are averaged too: make them differ
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-1, 1)
            module.running_var.uniform_(0.5, 2)
    save_model(path, model, ModelSettings(width=width, **settings))
    return model


@pytest.mark.slow
def test_average_models_is_the_mean_of_the_weights(tmp_path):
    models = [_saved(tmp_path / f"{k}.safetensors", k) for k in range(3)]
    averaged, settings = average_models([tmp_path / f"{k}.safetensors" for k in range(3)])
    assert settings == ModelSettings(width=0.125)
    states = [m.state_dict() for m in models]
    for key, value in averaged.state_dict().items():
        if key.endswith("num_batches_tracked"):
            continue
        expected = (states[0][key].double() + states[1][key].double() + states[2][key].double()) / 3
        torch.testing.assert_close(value.double(), expected, rtol=0, atol=1e-6)


def test_average_cli_writes_a_loadable_model_and_refuses_mixed_networks(tmp_path):
    from click.testing import CliRunner

    from mvdepth_cli.cli import cli

    for k in range(2):
        _saved(tmp_path / f"{k}.safetensors", k)
    out = tmp_path / "avg.safetensors"
    r = CliRunner().invoke(cli, ["average", str(tmp_path / "0.safetensors"), str(tmp_path / "1.safetensors"),
                                 "--out", str(out)])
    assert r.exit_code == 0 and "averaged 2 checkpoints" in r.output, r.output
    assert load_model(out)[1] == ModelSettings(width=0.125)
    _saved(tmp_path / "wide.safetensors", 5, width=0.25)
    r = CliRunner().invoke(cli, ["average", str(tmp_path / "0.safetensors"), str(tmp_path / "wide.safetensors"),
                                 "--out", str(tmp_path / "bad.safetensors")])
    assert r.exit_code != 0 and "wide.safetensors" in r.output and "other settings" in r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "bad.safetensors").exists()
    r = CliRunner().invoke(cli, ["average", str(tmp_path / "0.safetensors"), "--out", str(tmp_path / "one.safetensors")])
    assert r.exit_code != 0 and "at least two" in r.output


def test_average_refuses_a_file_twice_nan_weights_and_an_out_among_its_inputs(tmp_path):
    from click.testing import CliRunner

    from mvdepth_cli.cli import cli

    for k in range(2):
        _saved(tmp_path / f"{k}.safetensors", k)
    a, b = str(tmp_path / "0.safetensors"), str(tmp_path / "1.safetensors")
    r = CliRunner().invoke(cli, ["average", a, a, "--out", str(tmp_path / "avg.safetensors")])
    assert r.exit_code != 0 and "given twice" in r.output and not (tmp_path / "avg.safetensors").exists()
    before = (tmp_path / "1.safetensors").read_bytes()
    r = CliRunner().invoke(cli, ["average", a, b, "--out", b])
    assert r.exit_code != 0 and "would overwrite it" in r.output
    assert (tmp_path / "1.safetensors").read_bytes() == before
    model = MVDepthNet(64, 0.125)
    with torch.no_grad():
        model.conv1[0].weight[0, 0, 0, 0] = float("nan")
    save_model(tmp_path / "nan.safetensors", model, ModelSettings(width=0.125))
    with pytest.raises(MvdepthError, match=r"nan.safetensors: tensor 'conv1.0.weight' holds NaN"):
        load_model(tmp_path / "nan.safetensors")
    r = CliRunner().invoke(cli, ["average", a, str(tmp_path / "nan.safetensors"), "--out", str(tmp_path / "x.safetensors")])
    assert r.exit_code != 0 and "NaN" in r.output and "Traceback" not in r.output
