"""MVDepthNet (paper Table 1, module names of the authors' code, see REFERENCE.md).

Input: the reference image (3 channels) stacked with the cost volume (n_planes channels);
output: inverse depth (1/m) = 2 sigmoid(.) at 1, 1/2, 1/4 and 1/8 of the input size.
Height and width must be multiples of 32. `width` scales every channel count (1.0 = the paper's
33,898,500 parameters at 64 planes). `cost_rank` r (ours, not the paper's): a 1x1 convolution first
mixes the cost volume's planes into r channels, so that the 7x7 entry convolution (most of the
network's FLOPs) reads 3 + r channels instead of 3 + 64; `factor_cost_input` makes such a network
from a trained one with the same outputs to within the cost volume's energy outside r dimensions.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

ENCODER_CHANNELS = (128, 256, 512, 512, 512)
ENCODER_KERNELS = (7, 5, 3, 3, 3)
UPCONV_CHANNELS = (512, 512, 256, 128, 64)  # upconv5 .. upconv1


def scaled_channels(channels: int, width: float) -> int:
    """Channel count of a width-scaled network (at least 4)."""
    return max(4, int(round(channels * width)))


def _conv_bn_relu(c_in: int, c_out: int, k: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]


def _down_block(c_in: int, c_out: int, k: int) -> nn.Sequential:
    return nn.Sequential(*_conv_bn_relu(c_in, c_out, k, 1), *_conv_bn_relu(c_out, c_out, k, 2))


def _up_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True), *_conv_bn_relu(c_in, c_out, 3))


def _disp_block(c_in: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, 1, 3, 1, 1, bias=True), nn.Sigmoid())


class MVDepthNet(nn.Module):
    """Encoder-decoder of Table 1: forward(ref_b3hw, cost_bdhw) -> [inv1, inv2, inv3, inv4] (B,1,h,w) in 1/m."""

    def __init__(self, n_planes: int = 64, width: float = 1.0, cost_rank: int | None = None) -> None:
        super().__init__()
        self.n_planes = n_planes
        self.width = width
        self.cost_rank = cost_rank
        enc = [scaled_channels(c, width) for c in ENCODER_CHANNELS]
        up = [scaled_channels(c, width) for c in UPCONV_CHANNELS]
        if cost_rank is not None:
            if not 1 <= cost_rank <= n_planes:
                raise ValueError(f"cost_rank must be in 1..{n_planes}, got {cost_rank}")
            self.cost_reduce = nn.Conv2d(n_planes, cost_rank, 1, bias=False)
        c_in = 3 + (n_planes if cost_rank is None else cost_rank)
        for i, (c, k) in enumerate(zip(enc, ENCODER_KERNELS), start=1):
            setattr(self, f"conv{i}", _down_block(c_in, c, k))
            c_in = c
        # Decoder: upconv5 takes conv5, the others the iconv above them.
        self.upconv5 = _up_block(enc[4], up[0])
        self.iconv5 = nn.Sequential(*_conv_bn_relu(up[0] + enc[3], up[0], 3))
        self.upconv4 = _up_block(up[0], up[1])
        self.iconv4 = nn.Sequential(*_conv_bn_relu(up[1] + enc[2], up[1], 3))
        self.disp4 = _disp_block(up[1])
        self.upconv3 = _up_block(up[1], up[2])
        self.iconv3 = nn.Sequential(*_conv_bn_relu(up[2] + enc[1] + 1, up[2], 3))
        self.disp3 = _disp_block(up[2])
        self.upconv2 = _up_block(up[2], up[3])
        self.iconv2 = nn.Sequential(*_conv_bn_relu(up[3] + enc[0] + 1, up[3], 3))
        self.disp2 = _disp_block(up[3])
        self.upconv1 = _up_block(up[3], up[4])
        self.iconv1 = nn.Sequential(*_conv_bn_relu(up[4] + 1, up[4], 3))
        self.disp1 = _disp_block(up[4])

    def forward(self, ref_b3hw: torch.Tensor, cost_bdhw: torch.Tensor) -> list[torch.Tensor]:
        h, w = ref_b3hw.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"network input {w}x{h} is not a multiple of 32")
        cost = cost_bdhw.to(ref_b3hw.dtype)
        if self.cost_rank is not None:
            cost = self.cost_reduce(cost)
        x = torch.cat([ref_b3hw, cost], dim=1)
        c1 = self.conv1(x)
        c2 = self.conv2(c1)
        c3 = self.conv3(c2)
        c4 = self.conv4(c3)
        c5 = self.conv5(c4)
        i5 = self.iconv5(torch.cat([self.upconv5(c5), c4], 1))
        i4 = self.iconv4(torch.cat([self.upconv4(i5), c3], 1))
        inv4 = 2.0 * self.disp4(i4)
        # The authors upsample the coarse inverse depths with nearest neighbour.
        i3 = self.iconv3(torch.cat([self.upconv3(i4), c2, F.interpolate(inv4, scale_factor=2.0, mode="nearest")], 1))
        inv3 = 2.0 * self.disp3(i3)
        i2 = self.iconv2(torch.cat([self.upconv2(i3), c1, F.interpolate(inv3, scale_factor=2.0, mode="nearest")], 1))
        inv2 = 2.0 * self.disp2(i2)
        i1 = self.iconv1(torch.cat([self.upconv1(i2), F.interpolate(inv2, scale_factor=2.0, mode="nearest")], 1))
        inv1 = 2.0 * self.disp1(i1)
        return [inv1, inv2, inv3, inv4]


@torch.no_grad()
def factor_cost_input(model: MVDepthNet, cost_samples_nd: torch.Tensor, rank: int) -> MVDepthNet:
    """A `cost_rank`-`rank` copy of an unfactored `model` (eval mode): the 1x1 reduction is the top
    `rank` principal directions U (uncentred) of the cost vectors `cost_samples_nd` (N, n_planes: one
    pixel's plane costs each, from the data the network sees), and the entry convolution's cost
    weights W become W U, so that W x ~ (W U)(U^T x) for every x near that subspace."""
    if model.cost_rank is not None:
        raise ValueError("the network's cost input is already factored")
    x = cost_samples_nd.double()
    if x.ndim != 2 or x.shape[1] != model.n_planes:
        raise ValueError(f"cost samples must be (N, {model.n_planes}), got {tuple(x.shape)}")
    _, vectors = torch.linalg.eigh(x.T @ x / len(x))
    u = vectors[:, -rank:].flip(1)  # (n_planes, rank), largest first
    out = MVDepthNet(model.n_planes, model.width, rank)
    state = {k: v for k, v in model.state_dict().items()}
    w = state["conv1.0.weight"].double()  # (C, 3 + n_planes, k, k)
    state["conv1.0.weight"] = torch.cat([w[:, :3], torch.einsum("oikl,ir->orkl", w[:, 3:], u)], 1).float()
    state["cost_reduce.weight"] = u.T.float()[:, :, None, None].contiguous()
    out.load_state_dict(state)
    return out.eval()


@torch.no_grad()
def scale_cost_input(model: MVDepthNet, factor: float) -> MVDepthNet:
    """`model` (in place) computing on `factor` x its cost volume what it computed on the volume
    before: the weights that read the cost (the 1x1 reduction where factored, else the entry
    convolution's cost channels) times `factor`. For a network moved to a new cost input, scaled
    by the ratio of the inputs' mean costs."""
    if not (math.isfinite(factor) and factor > 0):
        raise ValueError(f"the cost scale must be finite and > 0, got {factor}")
    if model.cost_rank is not None:
        model.cost_reduce.weight.mul_(factor)
    else:
        model.conv1[0].weight[:, 3:].mul_(factor)
    return model


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


@torch.no_grad()
def fold_batchnorm(model: MVDepthNet) -> MVDepthNet:
    """Fold every eval-mode BatchNorm into the convolution before it (inference only; in place).

    y = gamma (conv(x) - mean) / sqrt(var + eps) + beta  ==  conv'(x) with scaled weights and a bias.
    """
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        children = list(module.children())
        for i in range(len(children) - 1):
            conv, bn = children[i], children[i + 1]
            if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                continue
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            conv.weight.mul_(scale.reshape(-1, 1, 1, 1))
            bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
            conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias)
            module[i + 1] = nn.Identity()
    return model
