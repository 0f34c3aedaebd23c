"""The pieces of the fast inference path: counted FLOPs against hand-computed convolutions, the
threaded cost volume and the planes-last transpose against plain ones, oneDNN conv + activation
fusion against the unfused network, and the predictor's channels_last network input."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from mvdepth_cli.cost_volume import cost_volume_fast, normalize_image, planes_last_copy
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.flops import count_flops, layer_macs
from mvdepth_cli.geometry import inverse_depth_planes, plane_homographies, relative_pose
from mvdepth_cli.model import MVDepthNet, fold_batchnorm
from mvdepth_cli.inference import FusedConv2d, fuse_activations, onednn_fusion_works
from mvdepth_cli.predictor import Predictor

from conftest import plane_scene

needs_fusion = pytest.mark.skipif(not onednn_fusion_works(torch.float32), reason="torch has no oneDNN pointwise conv")


def test_conv_macs_by_hand():
    # 3 -> 8 channels, 3x3, stride 2, padding 1 on 10 x 12: output 5 x 6, 3*9 MACs per output value
    conv = nn.Conv2d(3, 8, 3, stride=2, padding=1)
    count = count_flops(conv, torch.zeros(2, 3, 10, 12))
    assert [layer.out_shape for layer in count.layers] == [(2, 8, 5, 6)]
    assert count.macs == 2 * 8 * 5 * 6 * 3 * 9 and count.flops == 2 * count.macs


def test_grouped_transposed_and_linear_macs_by_hand():
    grouped = nn.Conv2d(8, 4, (3, 5), padding=(1, 2), groups=2)  # each output sees 4 inputs
    x = torch.zeros(1, 8, 6, 7)
    assert layer_macs(grouped, x, grouped(x)) == 4 * 6 * 7 * 4 * 15
    up = nn.ConvTranspose2d(4, 6, 2, stride=2)  # every input pixel feeds 6 * 2 * 2 outputs
    y = torch.zeros(1, 4, 5, 5)
    assert layer_macs(up, y, up(y)) == 5 * 5 * 4 * 6 * 4
    lin = nn.Linear(10, 3)
    z = torch.zeros(7, 10)
    assert layer_macs(lin, z, lin(z)) == 7 * 30


def test_mvdepthnet_flops_match_table_1_shapes():
    with torch.device("meta"):  # shapes only: no arithmetic
        model = MVDepthNet(64, 1.0)
        count = count_flops(model, torch.empty(1, 3, 256, 320), torch.empty(1, 64, 256, 320))
    by_name = {layer.name: layer for layer in count.layers}
    assert len(count.layers) == 24  # 10 encoder, 5 upconv, 5 iconv, 4 disp convolutions
    assert by_name["conv1.0"].macs == 67 * 128 * 7 * 7 * 256 * 320  # stride 1, full resolution
    assert by_name["conv1.3"].macs == 128 * 128 * 7 * 7 * 128 * 160  # stride 2
    assert by_name["disp1.0"].macs == 64 * 1 * 9 * 256 * 320
    assert by_name["iconv1.0"].macs == (64 + 1) * 64 * 9 * 256 * 320  # upconv1 + upsampled inv2
    assert count.flops == 269_050_183_680


def _volume_inputs(n_meas: int = 2):
    inv_depths = inverse_depth_planes(16, 0.5, 50.0)
    ref, meas, K, world_T_ref, poses = plane_scene(2.0, height=40, width=56, n_meas=n_meas, seed=5)
    homs = [plane_homographies(K, K, relative_pose(world_T_ref, T), inv_depths) for T in poses]
    return normalize_image(ref), [normalize_image(m) for m in meas], homs


@pytest.mark.parametrize("path", ["native", "opencv"])
@pytest.mark.parametrize("n_meas", [1, 3])
def test_threaded_cost_volume_equals_serial(n_meas, path, monkeypatch):
    # one path for every thread count: the run-time choice between them is a timing, and their
    # numbers agree to float32 rounding only
    monkeypatch.setenv("MVDEPTH_COST_PATH", path)
    ref_n, meas_n, homs = _volume_inputs(n_meas)
    serial = cost_volume_fast(ref_n, meas_n, homs, threads=1)
    for threads in (2, 3, 64):
        np.testing.assert_array_equal(cost_volume_fast(ref_n, meas_n, homs, threads=threads), serial)
    # and both are Eq. 2: mean over frames of the channel-summed absolute differences
    direct = np.mean([cost_volume_fast(ref_n, [m], [h], threads=1) for m, h in zip(meas_n, homs)], axis=0)
    np.testing.assert_allclose(serial, direct, rtol=1e-6, atol=1e-6)


def test_cost_volume_fills_the_given_buffer_and_rejects_a_bad_one():
    ref_n, meas_n, homs = _volume_inputs()
    out = np.full((16, 40, 56), np.nan, np.float32)
    assert cost_volume_fast(ref_n, meas_n, homs, out_dhw=out, threads=2) is out
    assert np.isfinite(out).all()
    with pytest.raises(ValueError, match="out_dhw"):
        cost_volume_fast(ref_n, meas_n, homs, out_dhw=np.zeros((16, 40, 56), np.float64))
    with pytest.raises(ValueError, match="out_dhw"):
        cost_volume_fast(ref_n, meas_n, homs, out_dhw=np.zeros((40, 56, 16), np.float32).transpose(2, 0, 1))


@pytest.mark.parametrize("shape", [(64, 24, 40), (5, 7, 3), (3, 1, 9)])
def test_planes_last_copy_is_a_transpose(shape):
    cost = np.random.default_rng(1).random(shape, dtype=np.float32)
    for threads in (1, 2, 3):
        out = planes_last_copy(cost, threads)
        assert out.flags.c_contiguous and out.shape == (shape[1], shape[2], shape[0])
        np.testing.assert_array_equal(out, cost.transpose(1, 2, 0))


def _small_net() -> MVDepthNet:
    torch.manual_seed(0)
    model = MVDepthNet(64, 0.0625).eval()
    for m in model.modules():  # non-trivial folded BatchNorm
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    return fold_batchnorm(model).to(memory_format=torch.channels_last)


@needs_fusion
def test_fused_network_equals_unfused():
    plain = _small_net()
    fused = _small_net()
    assert fuse_activations(fused) == 24  # 20 conv + ReLU, 4 conv + sigmoid
    assert sum(isinstance(m, FusedConv2d) for m in fused.modules()) == 24
    assert not any(isinstance(m, (nn.ReLU, nn.Sigmoid)) for m in fused.modules())
    g = torch.Generator().manual_seed(2)
    ref = torch.randn(1, 3, 64, 96, generator=g).contiguous(memory_format=torch.channels_last)
    cost = (3 * torch.rand(1, 64, 64, 96, generator=g)).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        for a, b in zip(plain(ref, cost), fused(ref, cost)):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    assert fuse_activations(fused) == 0  # nothing left to fuse


@needs_fusion
def test_predictor_fused_and_plain_agree_and_feed_channels_last(tiny_weights):
    ref, meas, K, world_T_ref, poses = plane_scene(1.5, height=96, width=128, baseline_m=0.15)
    fused, plain = Predictor(tiny_weights, trace=False), Predictor(tiny_weights, fuse=False, trace=False)
    assert fused.n_fused == 24 and plain.n_fused == 0 and not fused.traced  # eager: hooks see the layers
    strides = []
    fused.model.conv1[0].register_forward_pre_hook(lambda _m, args: strides.append(args[0].stride()))
    a = fused.predict(ref, meas, K, world_T_ref, poses)
    b = plain.predict(ref, meas, K, world_T_ref, poses)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # the reference + cost volume concatenation reached conv1 as channels_last, batch stride included
    assert strides == [(96 * 128 * 67, 1, 128 * 67, 67)]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("fuse", [True, False])
def test_traced_network_gives_the_eager_modules_numbers_bit_for_bit(tiny_weights, precision, fuse):
    ref, meas, K, world_T_ref, poses = plane_scene(1.5, height=96, width=128, baseline_m=0.15)
    traced = Predictor(tiny_weights, precision=precision, fuse=fuse)
    eager = Predictor(tiny_weights, precision=precision, fuse=fuse, trace=False)
    assert traced.traced and not eager.traced and traced.n_fused == eager.n_fused
    assert isinstance(traced._net, torch.jit.ScriptModule)
    a = traced.predict(ref, meas, K, world_T_ref, poses)
    b = eager.predict(ref, meas, K, world_T_ref, poses)
    assert np.array_equal(a, b)
    g = torch.Generator().manual_seed(3)  # all four scales, at sizes other than the trace's 32 x 32 zeros
    for h, w in ((96, 128), (64, 160)):
        x = torch.randn(1, 3, h, w, generator=g).to(traced.dtype).contiguous(memory_format=torch.channels_last)
        c = (3 * torch.rand(1, 64, h, w, generator=g)).to(traced.dtype).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            assert all(torch.equal(u, v) for u, v in zip(traced._net(x, c), eager._net(x, c)))


def test_predictor_runs_eagerly_where_tracing_fails(tiny_weights, monkeypatch):
    def broken(*_args, **_kwargs):
        raise RuntimeError("this torch cannot trace")

    monkeypatch.setattr(torch.jit, "trace", broken)
    ref, meas, K, world_T_ref, poses = plane_scene(1.5, height=96, width=128, baseline_m=0.15)
    p = Predictor(tiny_weights)
    assert not p.traced and p._net is p.model
    monkeypatch.undo()
    assert np.array_equal(p.predict(ref, meas, K, world_T_ref, poses),
                          Predictor(tiny_weights).predict(ref, meas, K, world_T_ref, poses))


def test_predictor_rejects_zero_threads(tiny_weights):
    with pytest.raises(MvdepthError, match="threads"):
        Predictor(tiny_weights, threads=0)


def test_spans_cut_a_range_into_near_equal_pieces():
    from mvdepth_cli.native import spans

    assert spans(5, 3) == [(0, 2), (2, 3), (3, 5)]
    assert spans(3, 8) == [(0, 1), (1, 2), (2, 3)]  # never more pieces than items
    assert spans(0, 2) == [(0, 0)] and spans(7, 0) == [(0, 7)]


def test_native_switch_is_restored_after_an_error():
    from mvdepth_cli import native

    before = native.kernels()
    with pytest.raises(RuntimeError), native.using(False):
        assert native.kernels() is None
        raise RuntimeError
    assert native.kernels() is before
