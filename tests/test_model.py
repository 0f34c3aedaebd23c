import pytest
import torch

from mvdepth_cli.model import MVDepthNet, count_parameters

# Key names and shapes of the authors' released checkpoint (REFERENCE.md).
AUTHORS_SHAPES = {
    "conv1.0.weight": (128, 67, 7, 7), "conv1.3.weight": (128, 128, 7, 7),
    "conv2.0.weight": (256, 128, 5, 5), "conv3.0.weight": (512, 256, 3, 3),
    "conv5.3.weight": (512, 512, 3, 3), "upconv5.1.weight": (512, 512, 3, 3),
    "upconv3.1.weight": (256, 512, 3, 3), "upconv1.1.weight": (64, 128, 3, 3),
    "iconv5.0.weight": (512, 1024, 3, 3), "iconv4.0.weight": (512, 1024, 3, 3),
    "iconv3.0.weight": (256, 513, 3, 3), "iconv2.0.weight": (128, 257, 3, 3),
    "iconv1.0.weight": (64, 65, 3, 3), "disp4.0.weight": (1, 512, 3, 3), "disp4.0.bias": (1,),
    "disp1.0.weight": (1, 64, 3, 3), "conv1.1.running_var": (128,),
}


def test_parameter_count_matches_the_paper():
    assert count_parameters(MVDepthNet(64, 1.0)) == 33_898_500


def test_authors_key_names_and_shapes():
    state = MVDepthNet().state_dict()
    for key, shape in AUTHORS_SHAPES.items():
        assert tuple(state[key].shape) == shape, key
    assert not any(k.startswith("module.") for k in state)


@pytest.mark.parametrize("size", [(256, 320), (480, 640)])
def test_output_scales(size):
    h, w = size
    model = MVDepthNet(64, 0.125).eval()
    with torch.inference_mode():
        out = model(torch.zeros(1, 3, h, w), torch.zeros(1, 64, h, w))
    assert [tuple(o.shape) for o in out] == [(1, 1, h // s, w // s) for s in (1, 2, 4, 8)]
    for o in out:  # 2 sigmoid: inverse depth in (0, 2), depth >= 0.5 m
        assert (o > 0).all() and (o < 2).all()


def test_full_model_runs_at_320x256():
    model = MVDepthNet().eval()
    with torch.inference_mode():
        out = model(torch.randn(1, 3, 256, 320), torch.rand(1, 64, 256, 320))
    assert out[0].shape == (1, 1, 256, 320)


def test_size_must_be_a_multiple_of_32():
    with pytest.raises(ValueError, match="multiple of 32"):
        MVDepthNet(64, 0.125)(torch.zeros(1, 3, 100, 128), torch.zeros(1, 64, 100, 128))


def test_width_scales_channels():
    small = MVDepthNet(64, 0.25)
    assert small.conv1[0].out_channels == 32 and small.iconv3[0].in_channels == 64 + 64 + 1
    assert count_parameters(small) < count_parameters(MVDepthNet(64, 0.5)) < 33_898_500


def test_folding_batchnorm_keeps_the_output():
    torch.manual_seed(0)
    model = MVDepthNet(64, 0.125)
    for m in model.modules():  # non-trivial statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    model.eval()
    x, c = torch.randn(1, 3, 64, 96), torch.rand(1, 64, 64, 96)
    with torch.inference_mode():
        ref = model(x, c)
    from mvdepth_cli.model import fold_batchnorm

    folded = fold_batchnorm(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    with torch.inference_mode():
        out = folded(x, c)
    for a, b in zip(ref, out):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_factored_cost_input_at_full_rank_gives_the_same_outputs() -> None:
    from mvdepth_cli.model import MVDepthNet, factor_cost_input

    torch.manual_seed(0)
    net = MVDepthNet(n_planes=16, width=0.125).eval()
    ref, cost = torch.randn(1, 3, 64, 64), torch.rand(1, 16, 64, 64)
    samples = cost.flatten(2)[0].T  # (N, planes)
    full = factor_cost_input(net, samples, 16)
    assert full.cost_rank == 16 and full.cost_reduce.weight.shape == (16, 16, 1, 1)
    with torch.no_grad():
        for a, b in zip(net(ref, cost), full(ref, cost)):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_factored_cost_input_is_exact_for_costs_in_its_subspace() -> None:
    from mvdepth_cli.model import MVDepthNet, factor_cost_input

    torch.manual_seed(1)
    net = MVDepthNet(n_planes=16, width=0.125).eval()
    basis = torch.randn(16, 3)  # costs that live in 3 dimensions: rank 3 loses nothing
    cost = torch.einsum("pr,brhw->bphw", basis, torch.rand(1, 3, 32, 32))
    small = factor_cost_input(net, cost.flatten(2)[0].T, 3)
    ref = torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(net(ref, cost)[0], small(ref, cost)[0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="already factored"):
        factor_cost_input(small, cost.flatten(2)[0].T, 2)
    with pytest.raises(ValueError, match="cost_rank"):
        MVDepthNet(n_planes=16, width=0.125, cost_rank=17)


@pytest.mark.parametrize("cost_rank", [None, 4])
def test_scaled_cost_input_on_a_scaled_volume_gives_the_same_outputs(cost_rank) -> None:
    from mvdepth_cli.model import MVDepthNet, scale_cost_input

    torch.manual_seed(2)
    net = MVDepthNet(n_planes=16, width=0.125, cost_rank=cost_rank).eval()
    ref, cost = torch.randn(1, 3, 32, 32), torch.rand(1, 16, 32, 32)
    with torch.no_grad():
        before = net(ref, cost)
        scaled = scale_cost_input(net, 0.25)
        after = scaled(ref, 4.0 * cost)
    for a, b in zip(before, after):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="finite and > 0"):
        scale_cost_input(net, 0.0)
