"""The model shipped inside the package: it is there, it is what the model card says, and it
does what it was trained for on generated scenes it never saw."""
from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import write_scene

from mvdepth_cli import Predictor
from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS, NETWORK_WEIGHTS, load_model, shipped_weights
from mvdepth_cli.cli import cli
from mvdepth_cli.depth_io import read_exr
from mvdepth_cli.metrics import depth_metrics
from mvdepth_cli.synthetic import SceneGenerator

UNSEEN_SEED = 10_000_000  # training used seeds below 400,000
N_SCENES = 6


def test_the_default_model_ships_with_the_package() -> None:
    assert DEFAULT_WEIGHTS.is_file()
    assert DEFAULT_WEIGHTS.stat().st_size <= 25 * 2**20
    model, settings = load_model(None)
    assert settings.source == "mvdepth" and settings.n_planes == 64
    assert (settings.min_depth, settings.max_depth) == (0.5, 50.0)
    assert settings.net_width_px % 32 == 0 and settings.net_height_px % 32 == 0
    assert sum(p.numel() for p in model.parameters()) < 33_898_500  # a reduced-width MVDepthNet


def test_the_network_alone_runs_its_own_shipped_weights_and_the_hybrid_the_defaults() -> None:
    assert NETWORK_WEIGHTS.is_file() and NETWORK_WEIGHTS != DEFAULT_WEIGHTS
    assert DEFAULT_WEIGHTS.stat().st_size + NETWORK_WEIGHTS.stat().st_size <= 25 * 2**20  # all shipped weights
    assert shipped_weights("network") == NETWORK_WEIGHTS
    assert shipped_weights("hybrid") == DEFAULT_WEIGHTS  # the prior its rule was chosen with
    assert Predictor(method="network").weights_path == NETWORK_WEIGHTS
    assert Predictor().weights_path == DEFAULT_WEIGHTS
    assert Predictor(method="sgm").weights_path is None
    _, settings = load_model(NETWORK_WEIGHTS)
    assert settings.cost_images == "contrast" and settings.n_planes == 64  # MODEL_CARD.md, stage 9


@pytest.fixture(scope="module")
def scenes() -> list:
    gen = SceneGenerator(height=256, width=320, n_meas=(2, 2))
    return [gen.sample(UNSEEN_SEED + k) for k in range(N_SCENES)]


def _mean_metrics(predictor: Predictor, scenes: list) -> dict[str, float]:
    rows = []
    for s in scenes:
        inv = predictor.predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas)
        assert inv.shape == s.depth_m.shape and np.isfinite(inv).all() and (inv > 0).all()
        rows.append(depth_metrics(1.0 / inv, s.depth_m))
    return {k: float(np.mean([r[k] for r in rows])) for k in ("l1_rel", "l1_inv", "cp")}


@pytest.mark.slow
def test_the_network_alones_weights_beat_the_hybrids_prior_alone_on_unseen_scenes(scenes: list) -> None:
    own = _mean_metrics(Predictor(method="network", threads=1), scenes)
    prior = _mean_metrics(Predictor(weights=DEFAULT_WEIGHTS, method="network", threads=1), scenes)
    assert own["l1_inv"] < prior["l1_inv"] and own["cp"] > prior["cp"], (own, prior)


@pytest.mark.slow
def test_default_model_beats_winner_take_all_on_unseen_generated_scenes(scenes: list) -> None:
    net = _mean_metrics(Predictor(weights=None, threads=1), scenes)
    wta = _mean_metrics(Predictor(method="planesweep", threads=1), scenes)
    assert net["l1_inv"] < 0.75 * wta["l1_inv"], (net, wta)
    assert net["l1_rel"] < 0.5 * wta["l1_rel"], (net, wta)


def test_bf16_matches_fp32_on_the_default_model(scenes: list) -> None:
    s = scenes[0]
    fp32 = Predictor(weights=None, threads=1).predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas)
    bf16 = Predictor(weights=None, precision="bf16", threads=1).predict(
        s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas)
    assert float(np.mean(np.abs(bf16 - fp32))) < 0.02 * float(np.mean(fp32))


def test_predict_without_weights_uses_the_default_model(tmp_path, scenes: list) -> None:
    s = scenes[1]
    files = write_scene(tmp_path, (s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas), stem="im0")
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["predict", *map(str, files["images"]), "--poses", str(files["poses"]),
                                      "--intrinsics", str(files["K"]), "--out", str(out), "--precision", "fp32"])
    # fp32 as the library's default: the command's own default, auto, is bf16 on CPUs with AMX or
    # AVX512-BF16, where the 9 and 6 decimals of the files move more pixels than the check allows
    assert result.exit_code == 0, result.output
    expected = Predictor(weights=None).predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, s.world_T_meas)
    assert Predictor(weights=None).method == "hybrid"
    # the files hold poses and K to 9 and 6 decimals: the hybrid's per-pixel minimum may flip at a
    # few pixels where two planes cost the same to that precision
    close = np.isclose(read_exr(out / "im0.invdepth.exr"), expected, rtol=1e-4, atol=1e-5)
    assert close.mean() > 0.995
    network = tmp_path / "network"
    assert CliRunner().invoke(cli, ["predict", *map(str, files["images"]), "--poses", str(files["poses"]),
                                    "--intrinsics", str(files["K"]), "--out", str(network),
                                    "--method", "network", "--precision", "fp32"]).exit_code == 0
    expected = Predictor(weights=None, method="network").predict(s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref,
                                                                 s.world_T_meas)
    np.testing.assert_allclose(read_exr(network / "im0.invdepth.exr"), expected, rtol=1e-4, atol=1e-5)
