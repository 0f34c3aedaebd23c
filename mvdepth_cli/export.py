"""The network alone as an ONNX model, for runtimes without torch (onnxruntime, TensorRT, OpenVINO).

The cost volume stays in the library (`Predictor.cost_volume`); the exported graph takes what the
network takes: `reference` (1, 3, H, W) float32, the reference image resized to the network size
and normalised ((x - 81) / 35, in the checkpoint's colour order), and `cost_volume` (1, D, H, W)
float32, and returns `inverse_depth` (1, 1, H, W) in 1/m (the finest of the four scales). H and W
are dynamic (multiples of 32); the graph is exported at the checkpoint's size, BatchNorm folded.
`onnx_feed` lays out `Predictor.cost_volume`'s output as these inputs.
"""
from __future__ import annotations

import importlib.util
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .atomic import atomic_path
from .checkpoint import ModelSettings, load_model, shipped_weights
from .errors import MvdepthError
from .model import fold_batchnorm

INPUT_NAMES, OUTPUT_NAMES = ("reference", "cost_volume"), ("inverse_depth",)
OPSET = 17


class FinestScale(nn.Module):
    """The network's finest-scale output alone: forward(ref_b3hw, cost_bdhw) -> inv_b1hw (1/m)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, ref_b3hw: torch.Tensor, cost_bdhw: torch.Tensor) -> torch.Tensor:
        return self.model(ref_b3hw, cost_bdhw)[0]


@dataclass
class ExportInfo:
    """What `export_onnx` wrote: the file, the model's settings, the size it was traced at (W, H)."""

    path: Path
    settings: ModelSettings
    size: tuple[int, int]


def onnx_feed(ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray) -> dict[str, np.ndarray]:
    """`Predictor.cost_volume`'s (normalised reference (H, W, 3), cost volume (D, H, W)) as the
    exported graph's inputs: {"reference": (1, 3, H, W), "cost_volume": (1, D, H, W)} float32."""
    return {"reference": np.ascontiguousarray(np.asarray(ref_norm_hw3, np.float32).transpose(2, 0, 1))[None],
            "cost_volume": np.ascontiguousarray(np.asarray(cost_dhw, np.float32))[None]}


def export_onnx(path: str | Path, weights: str | Path | None = None, opset: int = OPSET) -> ExportInfo:
    """Export the network of `weights` (None: the shipped weights of `--method network`, as
    `Predictor(method="network")` runs them) to ONNX at `path`, atomically."""
    if importlib.util.find_spec("onnx") is None:  # torch's exporter needs it
        raise MvdepthError("ONNX export needs the onnx package: pip install -e \".[onnx]\"")
    model, settings = load_model(shipped_weights("network") if weights is None else weights)
    net = FinestScale(fold_batchnorm(model.eval()).float().eval())
    w, h = settings.net_width_px, settings.net_height_px
    inputs = (torch.zeros(1, 3, h, w), torch.zeros(1, settings.n_planes, h, w))
    dims = {0: "batch", 2: "height", 3: "width"}
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's notes on the shape check and on its deprecation
        torch.onnx.export(net, inputs, str(tmp), input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                          dynamic_axes={"reference": dims, "cost_volume": dims, "inverse_depth": dims},
                          opset_version=opset, dynamo=False)
    return ExportInfo(Path(path), settings, (w, h))
