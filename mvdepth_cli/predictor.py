"""One call from images + poses + intrinsics to inverse depth: `Predictor.predict`."""
from __future__ import annotations

import functools
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import List, Optional, Union  # noqa: UP035 - TorchScript reads these annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .checkpoint import ModelSettings, load_model
from .cost_volume import cost_volume_fast, cost_volume_torch, planes_last_copy
from .errors import MvdepthError, MvdepthWarning
from .hardware import PRECISIONS, resolve_precision
from .model import fold_batchnorm
from .views import prepare_views
from .geometry import baseline_m, inverse_depth_planes, is_rotation

METHODS = ("network", "hybrid", "planesweep", "sgm")
NETWORK_METHODS = ("network", "hybrid")  # the methods that run the network (and need weights)
DEFAULT_METHOD = "hybrid"  # the most accurate on generated scenes, ordinary and clean (MODEL_CARD.md)
# the hybrid's window (planes either side of the network's estimate) and SGM penalty P2 (x the cost
# spread): a wide one where the images match exactly (the residual of the network's cost volume,
# `classical.hybrid_statistics`, below HYBRID_CLEAN_BELOW), none elsewhere (window 0: the network's
# estimate as it is); chosen on generated scenes only (MODEL_CARD.md, benchmarks/hybrid_selection.py)
HYBRID_CLEAN = (7, 8.0)
HYBRID_NOISY = (0, 16.0)
HYBRID_CLEAN_BELOW = 0.35
HYBRID_BAND = 0.5  # the network's value kept where the refined one is more than 50 % (of inverse depth) off it
HYBRID_SIZE = (320, 256)  # (W, H) at which the hybrid refines: SGM's and the accuracy protocol's resolution
MIN_BASELINE_M = 1e-4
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


def resolve_device(device: str) -> torch.device:
    """'auto' | 'cpu' | 'cuda' | 'cuda:N' -> torch.device (clear error when CUDA is absent)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise MvdepthError(f"--device {device}: no CUDA device is available on this machine")
    try:
        return torch.device(device)
    except RuntimeError:
        raise MvdepthError(f"unknown device '{device}' (use auto, cpu or cuda)") from None


def _check_inputs(ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], Ks: list[np.ndarray],
                  poses: list[np.ndarray]) -> None:
    for i, img in enumerate([ref_rgb, *meas_rgbs]):
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise MvdepthError(f"image {i} must be an RGB uint8 H x W x 3 array, got "
                               f"{getattr(img, 'dtype', type(img))} {getattr(img, 'shape', '')}")
    for i, K in enumerate(Ks):
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise MvdepthError(f"intrinsics {i} must be a finite 3x3 matrix with positive focal lengths")
    for i, T in enumerate(poses):
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rotation(T[:3, :3]):
            raise MvdepthError(f"pose {i} must be a finite 4x4 camera-to-world transform with a rotation block")


class Predictor:
    """Inverse depth of a reference image from measurement images with known poses and intrinsics.

    weights: a checkpoint path (the project's safetensors or the authors' .pth.tar), None = the
    default model shipped with the package. method: "hybrid" (the default: the network's estimate,
    upsampled to `hybrid_size`, refined there by semi-global matching over the cost volume of the
    +-window planes around it, P1 = `sgm_p1` s, P2 = p2 s with s the spread of the network's cost
    volume; `refine.hybrid_refine`. `hybrid_window` / `hybrid_p2` None: chosen per image by
    `hybrid_choice`, else fixed; the network's value kept where the refined one is more than
    `hybrid_band` x it away, None = no band), "network"
    (MVDepthNet alone), "planesweep" (winner-take-all after box aggregation) or "sgm" (semi-global
    matching over the planes); the classical methods need no weights. precision: fp32 | bf16 | fp16 for the network, or auto (bf16 where the device
    computes it natively, else fp32: `hardware.resolve_precision`); `precision` then holds the one
    chosen and `precision_reason` why.
    threads: torch intra-op and cost-volume threads (process-wide torch setting; None = leave as is).
    fuse: on CPU, run each convolution and its activation as one oneDNN call where this torch can.
    compile: torch.compile the network (faster, but the first call compiles for ~20 s or more).
    trace: on CPU, run the network as a TorchScript graph (`trace_network`: same numbers, faster,
    GIL-free); `traced` says whether it does.
    """

    def __init__(self, weights: str | Path | None = None, device: str = "cpu", precision: str = "fp32",
                 method: str = DEFAULT_METHOD, net_size: tuple[int, int] | None = None,
                 sgm_p1: float = 2.0, sgm_p2: float = 64.0, box: int = 5, threads: int | None = None,
                 fuse: bool = True, compile: bool = False, trace: bool = True,
                 hybrid_window: int | None = None, hybrid_p2: float | None = None,
                 hybrid_size: tuple[int, int] = HYBRID_SIZE, hybrid_band: float | None = HYBRID_BAND) -> None:
        if method not in METHODS:
            raise MvdepthError(f"unknown method '{method}' (use one of {', '.join(METHODS)})")
        if precision not in PRECISIONS:
            raise MvdepthError(f"unknown precision '{precision}' (use {', '.join(PRECISIONS)})")
        self.device = resolve_device(device)
        precision, self.precision_reason = resolve_precision(precision, self.device)
        self.method, self.precision = method, precision
        self.sgm_p1, self.sgm_p2, self.box = sgm_p1, sgm_p2, box
        if hybrid_window is not None and (int(hybrid_window) != hybrid_window or hybrid_window < 0):
            raise MvdepthError(f"hybrid window must be an integer >= 0, got {hybrid_window}")
        if hybrid_p2 is not None and not (np.isfinite(hybrid_p2) and hybrid_p2 >= 0):
            raise MvdepthError(f"hybrid P2 must be finite and >= 0, got {hybrid_p2}")
        self.hybrid_window = None if hybrid_window is None else int(hybrid_window)
        self.hybrid_p2 = None if hybrid_p2 is None else float(hybrid_p2)
        if hybrid_band is not None and not (np.isfinite(hybrid_band) and hybrid_band >= 0):
            raise MvdepthError(f"hybrid band must be finite and >= 0, got {hybrid_band}")
        self.hybrid_band = None if hybrid_band is None else float(hybrid_band)
        self.hybrid_size = (int(hybrid_size[0]), int(hybrid_size[1]))
        if min(self.hybrid_size) < 1:
            raise MvdepthError(f"hybrid size must be positive, got {hybrid_size}")
        if threads is not None:
            if int(threads) < 1:
                raise MvdepthError(f"threads must be at least 1, got {threads}")
            torch.set_num_threads(int(threads))
        self.threads = threads
        self.model: nn.Module | None = None
        self.n_fused = 0
        if method in NETWORK_METHODS:
            model, self.settings = load_model(weights)
            self.dtype = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
            model = fold_batchnorm(model.eval())  # inference only: fewer passes over memory
            self.model = model.to(self.device, self.dtype).to(memory_format=torch.channels_last).eval()
            if fuse and not compile and self.device.type == "cpu" and self.dtype != torch.float16 \
                    and onednn_fusion_works(self.dtype):
                self.n_fused = fuse_activations(self.model)
            if self.device.type == "cuda":  # fixed input sizes: let cuDNN time its algorithms once (process-wide)
                torch.backends.cudnn.benchmark = True
            self._net = torch.compile(self.model) if compile else self.model
        else:
            self.settings = ModelSettings(source=method)
            self.dtype = torch.float32
        w, h = net_size or (self.settings.net_width_px, self.settings.net_height_px)
        if w % 32 or h % 32:
            raise MvdepthError(f"network size {w}x{h} must be a multiple of 32")
        self.net_width, self.net_height = w, h
        self.traced = False
        if self.model is not None and trace and not compile and self.device.type == "cpu":
            # traced at the smallest size the network takes (32 x 32: cheap, ~0.1 s even for the full
            # model): the graph has no sizes in it (upsampling by factors) and runs at any
            shapes = ((1, 3, 32, 32), (1, self.settings.n_planes, 32, 32))
            inputs = [torch.zeros(s, dtype=self.dtype).contiguous(memory_format=torch.channels_last) for s in shapes]
            graph = trace_network(self.model, *inputs)
            self._net, self.traced = (graph, True) if graph is not None else (self._net, False)
        self.inv_depths = inverse_depth_planes(self.settings.n_planes, self.settings.min_depth, self.settings.max_depth)
        self.last_timings: dict[str, float] = {}

    def cost_volume(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                    ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray],
                    threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Resize to the network size and build the cost volume -> (ref normalised hw3, cost_dhw).

        For the network, cost_dhw is a (D, H, W) view of (H, W, D) memory (the network's
        channels_last input, so that `infer` copies nothing); C-contiguous for the classical methods.
        threads: this call's cost-volume threads (None = the predictor's)."""
        Ks, poses = self._inputs(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws)
        if max(baseline_m(poses[0], T) for T in poses[1:]) < MIN_BASELINE_M:
            warnings.warn("the measurement cameras sit where the reference camera is (no baseline): depth is "
                          "unobservable and the result is a guess", MvdepthWarning, stacklevel=3)
        w, h = self.net_width, self.net_height
        imgs, homs = self.views([ref_rgb, *meas_rgbs], Ks, poses, w, h, self.settings.sampling)
        if self.device.type == "cuda":
            to_t = lambda a: torch.from_numpy(a).to(self.device).permute(2, 0, 1)  # noqa: E731
            cost = cost_volume_torch(to_t(imgs[0])[None], torch.stack([to_t(m) for m in imgs[1:]])[None],
                                     torch.from_numpy(np.stack(homs)).to(self.device)[None])[0]
            return imgs[0], cost
        return imgs[0], cost_volume_fast(imgs[0], imgs[1:], homs, threads=threads or self.threads,
                                         planes_last=self.method in NETWORK_METHODS)

    def _inputs(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Checked intrinsics (one per image, reference first) and poses (reference first), float64."""
        Ks = [np.asarray(k, np.float64) for k in K] if isinstance(K, (list, tuple)) else \
            [np.asarray(K, np.float64)] * (1 + len(meas_rgbs))
        if len(meas_rgbs) == 0:
            raise MvdepthError("at least one measurement image is needed")
        if len(Ks) != 1 + len(meas_rgbs):
            raise MvdepthError(f"got {len(Ks)} intrinsics for {1 + len(meas_rgbs)} images (give one, or one per image)")
        if len(meas_c2ws) != len(meas_rgbs):
            raise MvdepthError(f"got {len(meas_c2ws)} measurement poses for {len(meas_rgbs)} measurement images")
        poses = [np.asarray(ref_c2w, np.float64), *[np.asarray(T, np.float64) for T in meas_c2ws]]
        _check_inputs(ref_rgb, meas_rgbs, Ks, poses)
        return Ks, poses

    def views(self, rgbs: Sequence[np.ndarray], Ks: Sequence[np.ndarray], poses: Sequence[np.ndarray], w: int, h: int,
              sampling: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """`views.prepare_views` with this predictor's settings and planes at w x h."""
        return prepare_views(self.settings, rgbs, Ks, poses, (w, h), sampling, self.inv_depths)

    def refine(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
               ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray], prior_inv_hw: np.ndarray,
               cost_dhw: np.ndarray | torch.Tensor, threads: int | None = None) -> np.ndarray:
        """The hybrid's second stage -> inverse depth (1/m) at `hybrid_size`: the prior (the network's
        estimate, any size, resized bilinearly) refined by `refine.hybrid_refine` at that size, its
        penalties scaled by the spread of `cost_dhw` (the network's volume). Inputs as `predict`."""
        from . import classical, refine  # noqa: PLC0415

        Ks, poses = self._inputs(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws)
        w, h = self.hybrid_size
        threads = threads or self.threads
        cost = cost_dhw.float().cpu().numpy() if isinstance(cost_dhw, torch.Tensor) else cost_dhw
        spread, residual = classical.hybrid_statistics(cost)
        window, p2 = self.hybrid_choice(residual)
        prior = np.asarray(prior_inv_hw, np.float32)
        if prior.shape != (h, w):
            prior = cv2.resize(prior, (w, h), interpolation=cv2.INTER_LINEAR)
        if window == 0:  # no window: the prior as it is
            return prior
        imgs, homs = self.views([ref_rgb, *meas_rgbs], Ks, poses, w, h, "pixel")
        return refine.hybrid_refine(imgs[0], imgs[1:], homs, self.inv_depths, prior, spread, window,
                                    self.sgm_p1, p2, band=self.hybrid_band, threads=threads)

    def hybrid_choice(self, residual: float) -> tuple[int, float]:
        """(window in planes, P2 factor) of the hybrid for an image whose network cost volume has this
        residual (`classical.hybrid_statistics`): `HYBRID_CLEAN` below `HYBRID_CLEAN_BELOW`, else
        `HYBRID_NOISY` (window 0: no refinement); `hybrid_window` / `hybrid_p2`, where given, instead."""
        window, p2 = HYBRID_CLEAN if residual < HYBRID_CLEAN_BELOW else HYBRID_NOISY
        return (window if self.hybrid_window is None else self.hybrid_window,
                p2 if self.hybrid_p2 is None else self.hybrid_p2)

    def hybrid_info(self) -> dict:
        """The hybrid's settings as `summary.json` records them."""
        rule = {"clean": {"window": HYBRID_CLEAN[0], "p2": HYBRID_CLEAN[1]},
                "noisy": {"window": HYBRID_NOISY[0], "p2": HYBRID_NOISY[1]},
                "clean_below_residual": HYBRID_CLEAN_BELOW, "band": self.hybrid_band}
        return {"hybrid_window": "auto" if self.hybrid_window is None else self.hybrid_window,
                "hybrid_p2": "auto" if self.hybrid_p2 is None else self.hybrid_p2,
                "hybrid_rule": rule, "hybrid_size_px": list(self.hybrid_size), "sgm_p1": self.sgm_p1}

    @torch.inference_mode()
    def infer(self, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None = None) -> np.ndarray:
        """Network-resolution inverse depth (1/m) from a normalised reference and its cost volume; for the
        hybrid, the network's estimate, which `refine` takes on (`estimate` runs both).
        threads: this call's copy / SGM threads (None = the predictor's; torch's own are process-wide)."""
        threads = threads or self.threads
        if self.method in NETWORK_METHODS:
            cl = torch.channels_last
            # a 1 x H x W x C array seen as (1, C, H, W) has channels_last strides (batch stride
            # included: torch.cat falls back to NCHW for a tensor made by permute(2, 0, 1)[None])
            ref = torch.from_numpy(np.ascontiguousarray(ref_norm_hw3))[None].permute(0, 3, 1, 2)
            if isinstance(cost_dhw, np.ndarray):
                cost_hwd = cost_dhw.transpose(1, 2, 0)  # `cost_volume` makes it in this layout
                if not cost_hwd.flags.c_contiguous or cost_hwd.dtype != np.float32:
                    cost_hwd = planes_last_copy(cost_dhw, threads)  # beats torch's transposing copy ~2x
                cost = torch.from_numpy(cost_hwd)[None].permute(0, 3, 1, 2)
            else:
                cost = cost_dhw[None]
            # .to keeps the channels_last strides; asking for them in .to is ~3x slower on CPU
            ref, cost = (t.to(self.device, self.dtype).contiguous(memory_format=cl) for t in (ref, cost))
            return self._net(ref, cost)[0][0, 0].float().cpu().numpy()
        from . import classical  # noqa: PLC0415

        cost = cost_dhw.float().cpu().numpy() if isinstance(cost_dhw, torch.Tensor) else cost_dhw
        if self.method == "sgm":
            return classical.sgm_inverse_depth(cost, self.inv_depths, self.sgm_p1, self.sgm_p2,
                                               threads=threads).astype(np.float32)
        return classical.planesweep_inverse_depth(cost, self.inv_depths, box=self.box).astype(np.float32)

    def predict(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray]) -> np.ndarray:
        """-> (H, W) float32 inverse depth (1/m) at the reference image's own resolution.

        Images: RGB uint8 H x W x 3 (measurement images may have their own size when K is a list);
        K: one 3x3 for all images or a list (reference first); poses: 4x4 camera-to-world, metres.
        Sets `last_timings` (ms: cost_volume_ms, network_ms, total_ms).
        """
        inv, self.last_timings = self.predict_timed(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws)
        return inv

    def predict_timed(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                      ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray],
                      threads: int | None = None) -> tuple[np.ndarray, dict[str, float]]:
        """`predict` -> (inverse depth, its timings in ms), touching no state of the predictor: several
        threads may call it at once (what `run_sequence`'s frame-parallel workers do). threads: this
        call's cost-volume / SGM threads (None = the predictor's)."""
        t0 = time.perf_counter()
        inv, timings = self.estimate(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, threads)
        h, w = ref_rgb.shape[:2]
        if inv.shape != (h, w):
            inv = cv2.resize(inv, (w, h), interpolation=cv2.INTER_LINEAR)
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return inv.astype(np.float32, copy=False), timings

    def estimate(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                 ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray],
                 threads: int | None = None) -> tuple[np.ndarray, dict[str, float]]:
        """`predict_timed` at the method's own resolution (the network's, or `hybrid_size` for the
        hybrid), not resized to the reference image -> (inverse depth (1/m), timings in ms:
        cost_volume_ms, network_ms (the network or the classical method), refine_ms (the hybrid's
        refinement, else 0), total_ms). Thread-safe as `predict_timed`."""
        t0 = time.perf_counter()
        ref_norm, cost = self.cost_volume(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, threads)
        if self.device.type == "cuda":  # kernels run asynchronously: wait, or the split below is wrong
            torch.cuda.synchronize(self.device)
        t1 = time.perf_counter()
        inv = self.infer(ref_norm, cost, threads)
        t2 = time.perf_counter()
        if self.method == "hybrid":
            inv = self.refine(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, inv, cost, threads)
        t3 = time.perf_counter()
        return inv, {"cost_volume_ms": (t1 - t0) * 1e3, "network_ms": (t2 - t1) * 1e3, "refine_ms": (t3 - t2) * 1e3,
                     "total_ms": (t3 - t0) * 1e3}
