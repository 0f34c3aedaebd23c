"""The network in int8 through onnxruntime: `Predictor(precision="int8")`, `--precision int8`.

On a CPU without native bf16 (AVX2 only: most laptops, AMD Zen 2/3) int8 convolutions are the
cheaper arithmetic. On a 2-core AMD EPYC (Zen 3) onnxruntime's u8 x s8 kernels ran the network in
0.75x of torch's fp32 time and the default end to end in 0.84x, the hybrid's figures on six
generated kinds within 1 % of fp32's (README, `benchmarks/int8_onnx.py`). The model is quantized
statically: the network's entry equalized so that one scale suits the image and the costs
(`equalize_entry`), exported to ONNX (`export.export_onnx`), QDQ nodes with per-channel int8
weights and uint8 activations whose ranges are calibrated on the cost volumes of
`CALIBRATION_SCENES` generated scenes (seeds from `CALIBRATION_SEED`, which no training or choice
uses), the output head left in float (`output_head`). That takes 9-15 s (2-core Zen 3 EPYC) once per weights file; the
result is cached (`cache_dir()`), keyed by the weights' sha256, onnxruntime's version and `RECIPE`.
Needs the `onnx` extra.
"""
from __future__ import annotations

import contextlib
import importlib.util
import os
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .atomic import atomic_path
from .checkpoint import file_sha256
from .errors import MvdepthError
from .model import MVDepthNet

CALIBRATION_SEED = 50_000_000
CALIBRATION_SCENES = 32
# the calibration scenes' size: the network's input is the image resized to its own size anyway
CALIBRATION_SIZE = (320, 256)
# in the cache's file names: a model quantized by another recipe is made again
RECIPE = 3
MISSING = "precision int8 needs onnxruntime and onnx: pip install \"mvdepth[onnx]\""


def available() -> bool:
    """Whether onnxruntime (with its quantization tools) and onnx can be imported."""
    return all(importlib.util.find_spec(name) is not None for name in ("onnxruntime", "onnx"))


def require() -> None:
    """Raise the one-line `MvdepthError` naming the extra where int8 cannot run here."""
    if not available():
        raise MvdepthError(MISSING)


def cache_dir() -> Path:
    """Where quantized models are kept: $MVDEPTH_CACHE_DIR, else $XDG_CACHE_HOME/mvdepth, else
    ~/.cache/mvdepth."""
    if os.environ.get("MVDEPTH_CACHE_DIR"):
        return Path(os.environ["MVDEPTH_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mvdepth"


@torch.no_grad()
def equalize_entry(model: MVDepthNet, feeds: list[dict[str, np.ndarray]]) -> MVDepthNet:
    """`model` (modified in place) with its cost reduction's output channels scaled to the reference
    image's range and the first convolution's weights for them scaled back: the same function (a
    linear map and its inverse), but one int8 scale now suits every channel of the tensor they are
    concatenated into. Unscaled, the reduction's first channel spans ~0-105 and the image ~-2-5, so
    the image got about 12 of the 256 levels (C.P. on clean generated scenes 0.6 points lower). Ranges
    from the calibration feeds (`export.onnx_feed`'s). A model without a cost reduction is returned
    as it is."""
    if model.cost_rank is None:
        return model
    weight = model.cost_reduce.weight  # (rank, D, 1, 1), no bias
    reduced_max = torch.zeros(weight.shape[0])
    ref_max = 0.0
    for feed in feeds:
        reduced = model.cost_reduce(torch.from_numpy(feed["cost_volume"]).float())
        reduced_max = torch.maximum(reduced_max, reduced.abs().amax(dim=(0, 2, 3)))
        ref_max = max(ref_max, float(np.abs(feed["reference"]).max()))
    scale = ref_max / reduced_max.clamp(min=1e-6)
    weight.mul_(scale[:, None, None, None])
    model.conv1[0].weight[:, 3:].div_(scale[None, :, None, None])
    return model


def quantize_int8(weights: str | Path, out: str | Path, scenes: int | None = None,
                  seed: int = CALIBRATION_SEED) -> Path:
    """Write the int8 (QDQ) ONNX model of the network of `weights` to `out`, atomically: the entry
    equalized (`equalize_entry`), activation ranges calibrated on the cost volumes of `scenes` (None:
    `CALIBRATION_SCENES`) generated scenes from `seed`, the output head left in float
    (`output_head`). The same inputs give the same file. -> out."""
    require()
    scenes = CALIBRATION_SCENES if scenes is None else int(scenes)
    if scenes < 1:
        raise MvdepthError(f"calibration needs at least one scene, got {scenes}")
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process
    from tqdm import tqdm

    from .checkpoint import load_model, save_model
    from .export import export_onnx, onnx_feed
    from .predictor import Predictor
    from .synthetic import SceneGenerator

    # only its cost volumes are used: the network is neither fused nor traced
    predictor = Predictor(weights=weights, method="network", precision="fp32", fuse=False, trace=False)
    generator = SceneGenerator(width=CALIBRATION_SIZE[0], height=CALIBRATION_SIZE[1], n_meas=(2, 2))
    feeds = []
    for s in tqdm(range(seed, seed + scenes), desc="int8 calibration", unit="scene", leave=False, disable=None):
        sample = generator.sample(s)
        feeds.append(onnx_feed(*predictor.cost_volume(sample.ref_rgb, sample.meas_rgbs, sample.K,
                                                      sample.world_T_ref, list(sample.world_T_meas))))

    class Calibration(CalibrationDataReader):
        def __init__(self) -> None:
            self.feeds = iter(feeds)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.feeds, None)

    model, settings = load_model(weights)
    with tempfile.TemporaryDirectory() as tmp:
        equalized, fp32_path, pre_path = Path(tmp) / "eq.safetensors", Path(tmp) / "net.onnx", Path(tmp) / "pre.onnx"
        save_model(equalized, equalize_entry(model.eval(), feeds), settings)
        export_onnx(fp32_path, equalized)
        with contextlib.chdir(tmp):  # the pre-processing leaves scratch files in the working folder
            quant_pre_process(str(fp32_path), str(pre_path), skip_symbolic_shape=True)
        with atomic_path(out) as staged:
            quantize_static(str(pre_path), str(staged), Calibration(), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            nodes_to_exclude=output_head(pre_path))
    return Path(out)


def output_head(onnx_path: str | Path) -> list[str]:
    """The nodes from the graph's output back to its last convolution, inclusive (the finest scale's
    3x3 convolution, sigmoid and scale): left in float, since 256 levels of a sigmoid over the
    planes' whole inverse-depth range are steps of 0.4 % of it, several % of a far depth."""
    import onnx

    graph = onnx.load(str(onnx_path)).graph
    producer = {out: node for node in graph.node for out in node.output}
    head, frontier = [], [o.name for o in graph.output]
    while frontier:
        node = producer.get(frontier.pop())
        if node is None or node.name in head:
            continue
        head.append(node.name)
        if node.op_type != "Conv":
            frontier.extend(i for i in node.input if i in producer)
    return head


def int8_model(weights: str | Path) -> Path:
    """The cached int8 model of `weights` (quantized now where there is none yet, `quantize_int8`)."""
    require()
    import onnxruntime

    weights = Path(weights)
    path = cache_dir() / f"{file_sha256(weights)[:20]}-ort{onnxruntime.__version__}-r{RECIPE}-int8.onnx"
    if not path.is_file():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise MvdepthError(f"{path.parent}: cannot make the int8 cache folder: {e.strerror or e} "
                               "(set MVDEPTH_CACHE_DIR)") from None
        quantize_int8(weights, path)
    return path


@dataclass
class OnnxNetwork:
    """The network run by onnxruntime, called as `inference.InferenceNetwork`: (normalised reference
    (H, W, 3), cost volume (D, H, W)) -> finest-scale inverse depth (H, W) float32 (1/m). model: the
    torch network it was made from (fp32; for its settings and introspection, not run); path: the
    ONNX file; threads: onnxruntime's intra-op threads (None: its own choice). A call's own `threads`
    (a sequence's frames predicted at once get a share of the cores each) runs on a session of that
    many threads, made the first time it is asked for."""

    model: nn.Module
    path: Path
    threads: int | None = None
    n_fused: int = 0
    traced: bool = False
    _sessions: dict = field(default_factory=dict, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def __post_init__(self) -> None:
        require()
        self.session = self._session(self.threads)

    def _session(self, threads: int | None) -> Any:
        with self._lock:
            if threads not in self._sessions:
                import onnxruntime

                options = onnxruntime.SessionOptions()
                if threads is not None:
                    options.intra_op_num_threads = int(threads)
                # its worker threads would spin after each run, taking the cores from the refinement after it
                options.add_session_config_entry("session.intra_op.allow_spinning", "0")
                try:
                    self._sessions[threads] = onnxruntime.InferenceSession(str(self.path), options,
                                                                           providers=["CPUExecutionProvider"])
                except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types for a bad file
                    raise MvdepthError(f"{self.path}: not a model onnxruntime can run ({str(e).splitlines()[0]}); "
                                       "delete it to quantize again") from None
            return self._sessions[threads]

    net = property(lambda self: self.session)

    def __call__(self, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray, threads: int | None = None) -> np.ndarray:
        from .export import onnx_feed

        session = self.session if threads is None or threads == self.threads else self._session(threads)
        return np.asarray(session.run(None, onnx_feed(ref_norm_hw3, np.asarray(cost_dhw)))[0][0, 0], np.float32)
