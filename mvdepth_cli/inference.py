"""The network made ready for inference: BatchNorm folded, channels_last, each convolution and its
activation fused into one oneDNN call, traced to a TorchScript graph on a CPU. One entry point,
`optimize_for_inference(model, device, dtype, ...) -> InferenceNetwork`; every step gives the same
numbers as the plain module (tests compare them, bit for bit where the step promises it)."""
from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from typing import List, Optional, Union  # noqa: UP035 - TorchScript reads these annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .cost_volume import planes_last_copy
from .model import fold_batchnorm

_FUSABLE = {nn.ReLU: "relu", nn.Sigmoid: "sigmoid"}


class FusedConv2d(nn.Module):
    """A Conv2d with the activation after it run inside the same oneDNN call (CPU inference only).

    Saves one pass over every activation map; the weights are the original module's tensors. Its
    forward is TorchScript-compatible, so that `trace_network` can put it in a graph.
    """

    def __init__(self, conv: nn.Conv2d, activation: str) -> None:
        super().__init__()
        self.weight, self.bias, self.activation = conv.weight, conv.bias, activation
        self.padding: list[int] = list(conv.padding)
        self.stride: list[int] = list(conv.stride)
        self.dilation: list[int] = list(conv.dilation)
        self.groups: int = conv.groups

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scalars: List[Optional[Union[int, float, complex]]] = []  # the op's Scalar?[]: none for relu / sigmoid
        return torch.ops.mkldnn._convolution_pointwise(
            x.contiguous(memory_format=torch.channels_last), self.weight, self.bias, self.padding, self.stride,
            self.dilation, self.groups, self.activation, scalars, None)


@functools.cache
def onednn_fusion_works(dtype: torch.dtype) -> bool:
    """Whether this torch build runs `FusedConv2d` in `dtype` and matches conv + ReLU on a small probe."""
    if not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")):
        return False
    g = torch.Generator().manual_seed(0)
    conv = nn.Conv2d(4, 8, 3, padding=1).to(dtype)
    x = torch.randn(1, 4, 8, 8, generator=g).to(dtype)
    try:
        with torch.inference_mode():
            fused, plain = FusedConv2d(conv, "relu")(x), F.relu(conv(x))
    except (RuntimeError, NotImplementedError):
        return False
    return bool(torch.allclose(fused.float(), plain.float(), rtol=1e-2, atol=1e-2))


def fuse_activations(model: nn.Module) -> int:
    """Replace each Conv2d followed (past Identity, e.g. a folded BatchNorm) by ReLU or Sigmoid in an
    nn.Sequential with a `FusedConv2d`, and the activation by Identity; in place. Returns how many."""
    n_fused = 0
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        children = list(seq.children())
        for i, conv in enumerate(children):
            if type(conv) is not nn.Conv2d or conv.padding_mode != "zeros" or isinstance(conv.padding, str):
                continue
            j = i + 1
            while j < len(children) and isinstance(children[j], nn.Identity):
                j += 1
            if j < len(children) and type(children[j]) in _FUSABLE:
                seq[i], seq[j] = FusedConv2d(conv, _FUSABLE[type(children[j])]), nn.Identity()
                n_fused += 1
    return n_fused


def trace_network(model: nn.Module, ref_b3hw: torch.Tensor, cost_bdhw: torch.Tensor) -> nn.Module | None:
    """`model` as a TorchScript graph traced on these inputs (its `FusedConv2d`s scripted first), or
    None where this torch cannot trace it. Same numbers as the module (tests compare them bit for
    bit); faster on a CPU (no Python between layers), and the whole forward pass runs without the
    GIL, so frames predicted on parallel threads do not stall each other or the threads that read
    and write files. Shares the module's weights."""
    try:
        with warnings.catch_warnings():  # torch.jit's deprecation notes and the tracer's notes on the shape check
            warnings.simplefilter("ignore")
            for parent in list(model.modules()):
                for name, child in list(parent.named_children()):
                    if isinstance(child, FusedConv2d):
                        setattr(parent, name, torch.jit.script(child))
            with torch.no_grad():
                return torch.jit.trace(model, (ref_b3hw, cost_bdhw), check_trace=False)
    except Exception:  # noqa: BLE001 - any failure: the eager module still runs
        return None


@dataclass
class InferenceNetwork:
    """The network as inference runs it. model: the prepared module (its weights); net: what is
    called (the module, its TorchScript graph, or torch.compile's wrapper); n_fused: convolutions
    fused with their activation; traced: whether `net` is a TorchScript graph."""

    model: nn.Module
    net: nn.Module
    device: torch.device
    dtype: torch.dtype
    n_fused: int = 0
    traced: bool = False

    @torch.inference_mode()
    def __call__(self, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
                 threads: int | None = None) -> np.ndarray:
        """Finest-scale inverse depth (H, W) float32 (1/m) from a normalised reference (H, W, 3) and its
        cost volume (D, H, W): best a view of (H, W, D) memory, which is then not copied. threads: the
        planes-last copy's threads where one is needed."""
        cl = torch.channels_last
        # a 1 x H x W x C array seen as (1, C, H, W) has channels_last strides (batch stride
        # included: torch.cat falls back to NCHW for a tensor made by permute(2, 0, 1)[None])
        ref = torch.from_numpy(np.ascontiguousarray(ref_norm_hw3))[None].permute(0, 3, 1, 2)
        if isinstance(cost_dhw, np.ndarray):
            cost_hwd = cost_dhw.transpose(1, 2, 0)  # `Predictor.cost_volume` makes it in this layout
            if not cost_hwd.flags.c_contiguous or cost_hwd.dtype != np.float32:
                cost_hwd = planes_last_copy(cost_dhw, threads)  # faster than torch's transposing copy
            cost = torch.from_numpy(cost_hwd)[None].permute(0, 3, 1, 2)
        else:
            cost = cost_dhw[None]
        # .to keeps the channels_last strides; asking for them in .to is slower on CPU
        ref, cost = (t.to(self.device, self.dtype).contiguous(memory_format=cl) for t in (ref, cost))
        return self.net(ref, cost)[0][0, 0].float().cpu().numpy()


def optimize_for_inference(model: nn.Module, device: torch.device, dtype: torch.dtype, n_planes: int,
                           fuse: bool = True, compile: bool = False, trace: bool = True) -> InferenceNetwork:
    """`model` (its weights; modified in place) made ready to run on `device` in `dtype`: BatchNorm
    folded, channels_last; on a CPU (fp32 / bf16) each convolution fused with its activation where
    oneDNN can (`fuse`), and the whole network traced to a TorchScript graph (`trace`); or wrapped by
    torch.compile (`compile`: faster, but the first call compiles for a long while; neither fusion
    nor tracing then). On CUDA, cuDNN times its algorithms once (process-wide). n_planes: the cost
    volume's planes (the trace's input)."""
    model = fold_batchnorm(model.eval())  # inference only: fewer passes over memory
    model = model.to(device, dtype).to(memory_format=torch.channels_last).eval()
    cpu = device.type == "cpu"
    n_fused = 0
    if fuse and not compile and cpu and dtype != torch.float16 and onednn_fusion_works(dtype):
        n_fused = fuse_activations(model)
    if device.type == "cuda":  # fixed input sizes: let cuDNN time its algorithms once (process-wide)
        torch.backends.cudnn.benchmark = True
    net: nn.Module = torch.compile(model) if compile else model
    graph = None
    if trace and not compile and cpu:
        # traced at the smallest size the network takes (32 x 32: cheap even for the full model):
        # the graph has no sizes in it (upsampling by factors) and runs at any
        shapes = ((1, 3, 32, 32), (1, n_planes, 32, 32))
        inputs = [torch.zeros(s, dtype=dtype).contiguous(memory_format=torch.channels_last) for s in shapes]
        graph = trace_network(model, *inputs)
    return InferenceNetwork(model, graph if graph is not None else net, device, dtype, n_fused, graph is not None)
