"""One call from images + poses + intrinsics to inverse depth: `Predictor.predict`.

The network's preparation for inference is `inference.optimize_for_inference`; what is done with
the cost volume (network, hybrid, plane sweep, SGM) is a `methods.DepthMethod`."""
from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from .checkpoint import ModelSettings, load_model, shipped_weights
from .confidence import confidence_map
from .cost_volume import cost_volume_fast, cost_volume_torch
from .errors import MvdepthError, NoBaselineWarning
from .geometry import baseline_m, inverse_depth_planes, is_intrinsics, is_rotation
from .hardware import PRECISIONS, resolve_precision
from .inference import InferenceNetwork, optimize_for_inference
from .methods import (DEFAULT_METHOD, HYBRID_CLEAN, HYBRID_NOISY, HYBRID_RULE, HYBRID_SIZE, METHODS, NETWORK_METHODS,
                      DepthMethod, Hybrid, make_method)
from .quantize import OnnxNetwork, int8_model
from .views import prepare_views

# the names importers take from here (the methods' constants live in `methods`)
__all__ = ["DEFAULT_METHOD", "HYBRID_CLEAN", "HYBRID_NOISY", "HYBRID_RULE", "HYBRID_SIZE",
           "METHODS", "MIN_BASELINE_M", "NETWORK_METHODS", "Predictor", "resolve_device"]
MIN_BASELINE_M = 1e-4
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16, "int8": torch.float32}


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
        if not is_intrinsics(K):
            raise MvdepthError(f"intrinsics {i} must be a finite 3x3 matrix with positive focal lengths")
    for i, T in enumerate(poses):
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rotation(T[:3, :3]):
            raise MvdepthError(f"pose {i} must be a finite 4x4 camera-to-world transform with a rotation block")


class Predictor:
    """Inverse depth of a reference image from measurement images with known poses and intrinsics.

    weights: a checkpoint path (the project's safetensors or the authors' .pth.tar), None = the
    weights shipped with the package for the method (`checkpoint.shipped_weights`: the network alone
    has its own, the hybrid the default's); `weights_path` holds the file run. method: a name,
    "hybrid" (the default: the network's estimate refined by semi-global matching at
    `hybrid_size`, `methods.Hybrid`), "network"
    (MVDepthNet alone), "planesweep" (winner-take-all after box aggregation) or "sgm" (semi-global
    matching over the planes), or a `methods.DepthMethod` object; the classical methods need no
    weights. method_options, with a name: the method's settings, hybrid_window / hybrid_p2 (None:
    chosen per image by `hybrid_choice`), hybrid_size (W, H), hybrid_band ("auto": the rule's, None:
    no band), hybrid_cost ("ad" | "contrast"; None: the rule's), hybrid_coarse (None: the rule's),
    hybrid_sub_px (pixels of image motion between labels before labels go between planes; None: the
    rule's, 0: never), hybrid_fill (the tolerance of the fill of pixels no measurement image sees,
    `occlusion.fill_unseen`; None: the rule's, False: no fill), hybrid_lr_px (the tolerance, px, of
    the left-right check for one measurement image, `occlusion.inconsistent`; None: the rule's, 0: none),
    hybrid_far_band (the network's estimate kept where the result's inverse depth is below 1 -
    far_band times it, `refine.far_guarded`; None: the rule's, 0: none),
    sgm_p1 (also the hybrid's P1; for it None, the default: the rule's), sgm_p2, sgm_cost ("ad" | "contrast"), box (see
    `methods`); those of other methods are checked, unused.
    precision: fp32 | bf16 | fp16 for the network, int8 (a CPU only: the network quantized and run by
    onnxruntime, `quantize.OnnxNetwork`; the `onnx` extra; quantized once per weights file and
    cached), or auto (bf16 where the device computes it natively, else fp32:
    `hardware.resolve_precision`); `precision` then holds the one chosen and `precision_reason` why.
    net_size: (W, H), multiples of 32 (None: the checkpoint's).
    threads: torch intra-op and cost-volume threads (process-wide torch setting; None = leave as is).
    fuse, compile, trace: how the network is run (`inference.optimize_for_inference`); `traced` says
    whether it runs as a TorchScript graph, `n_fused` how many convolutions were fused.
    """

    def __init__(self, weights: str | Path | None = None, device: str = "cpu", precision: str = "fp32",
                 method: str | DepthMethod = DEFAULT_METHOD, net_size: tuple[int, int] | None = None,
                 threads: int | None = None, fuse: bool = True, compile: bool = False, trace: bool = True,
                 **method_options: Any) -> None:
        self.depth_method = make_method(method, **method_options)
        self.method = self.depth_method.name
        if precision not in PRECISIONS:
            raise MvdepthError(f"unknown precision '{precision}' (use {', '.join(PRECISIONS)})")
        self.device = resolve_device(device)
        self.precision, self.precision_reason = resolve_precision(precision, self.device)
        if self.precision == "int8" and self.device.type != "cpu":
            raise MvdepthError("precision int8 runs on a CPU (onnxruntime); on CUDA use fp16 or bf16")
        if threads is not None:
            if int(threads) < 1:
                raise MvdepthError(f"threads must be at least 1, got {threads}")
            torch.set_num_threads(int(threads))
        self.threads = threads
        model = None
        # the weights file the network runs (None for the classical methods)
        self.weights_path: Path | None = None
        if self.depth_method.uses_network:
            self.weights_path = shipped_weights(self.method) if weights is None else Path(weights)
            model, self.settings = load_model(self.weights_path)
            self.dtype = _DTYPES[self.precision]
        else:
            self.settings, self.dtype = ModelSettings(source=self.method), torch.float32
        w, h = net_size or (self.settings.net_width_px, self.settings.net_height_px)
        if w % 32 or h % 32:
            raise MvdepthError(f"network size {w}x{h} must be a multiple of 32")
        self.net_width, self.net_height = w, h
        self.network: InferenceNetwork | OnnxNetwork | None = None
        if model is not None and self.precision == "int8":
            self.network = OnnxNetwork(model.eval(), int8_model(self.weights_path), threads)
        elif model is not None:
            self.network = optimize_for_inference(model, self.device, self.dtype, self.settings.n_planes, fuse=fuse,
                                                  compile=compile, trace=trace)
        self.inv_depths = inverse_depth_planes(self.settings.n_planes, self.settings.min_depth, self.settings.max_depth)
        self.last_timings: dict[str, float] = {}

    # the prepared network, as before the split (None / 0 / False for the classical methods)
    model = property(lambda self: None if self.network is None else self.network.model)
    _net = property(lambda self: None if self.network is None else self.network.net)
    n_fused = property(lambda self: 0 if self.network is None else self.network.n_fused)
    traced = property(lambda self: self.network is not None and self.network.traced)
    # the classical methods' settings (None where the method has none)
    sgm_p1 = property(lambda self: getattr(self.depth_method, "p1", None))
    sgm_p2 = property(lambda self: self.depth_method.p2 if self.method == "sgm" else None)
    box = property(lambda self: getattr(self.depth_method, "box", None))

    def method_info(self) -> dict[str, Any]:
        """The method's settings as `summary.json` records them (`methods.DepthMethod.info`)."""
        return self.depth_method.info()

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
                          "unobservable and the result is a guess", NoBaselineWarning, stacklevel=3)
        w, h = self.net_width, self.net_height
        imgs, homs = self.views([ref_rgb, *meas_rgbs], Ks, poses, w, h, self.settings.sampling)
        cost_imgs = self.depth_method.matched_images(imgs, self.settings)
        ref = imgs[0] if self.depth_method.uses_network else cost_imgs[0]  # the network reads the image as it is
        if self.device.type == "cuda":
            to_t = lambda a: torch.from_numpy(a).to(self.device).permute(2, 0, 1)  # noqa: E731
            cost = cost_volume_torch(to_t(cost_imgs[0])[None], torch.stack([to_t(m) for m in cost_imgs[1:]])[None],
                                     torch.from_numpy(np.stack(homs)).to(self.device)[None])[0]
            return ref, cost
        return ref, cost_volume_fast(cost_imgs[0], cost_imgs[1:], homs, threads=threads or self.threads,
                                     planes_last=self.depth_method.uses_network)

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
        """The method's second stage (the hybrid's: `methods.Hybrid.refine` -> inverse depth (1/m) at
        `hybrid_size`; the others': the prior as it is) on a prior (its estimate) and the cost volume
        it came from. Inputs as `predict`."""
        Ks, poses = self._inputs(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws)
        return self.depth_method.refine(self, [ref_rgb, *meas_rgbs], Ks, poses, prior_inv_hw, cost_dhw,
                                        threads or self.threads)

    def _hybrid(self) -> Hybrid:
        return self.depth_method if isinstance(self.depth_method, Hybrid) else Hybrid()

    def hybrid_choice(self, residual: float) -> tuple[int, float]:
        """(window in planes, P2 factor) of the hybrid for this residual (`methods.Hybrid.choice`)."""
        return self._hybrid().choice(residual)

    def hybrid_info(self) -> dict[str, Any]:
        """The hybrid's settings as `summary.json` records them (`methods.Hybrid.info`)."""
        return self._hybrid().info()

    @torch.inference_mode()
    def infer(self, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None = None) -> np.ndarray:
        """Network-resolution inverse depth (1/m) from a normalised reference and its cost volume; for the
        hybrid, the network's estimate, which `refine` takes on (`estimate` runs both).
        threads: this call's copy / SGM threads (None = the predictor's; torch's own are process-wide)."""
        return self.depth_method.infer(self, ref_norm_hw3, cost_dhw, threads or self.threads)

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
        inv, _, timings = self._at_reference(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, threads, False)
        return inv, timings

    def predict_with_confidence(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray],
                                K: np.ndarray | Sequence[np.ndarray], ref_c2w: np.ndarray,
                                meas_c2ws: Sequence[np.ndarray], threads: int | None = None,
                                ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """`predict_timed` with each pixel's confidence -> (inverse depth (H, W) float32 1/m, the
        same inverse depth as `predict`; confidence (H, W) float32 in [0, 1] (`confidence.confidence_map`:
        how clearly the cost volume supports the estimate, 0 where it says nothing); timings in ms,
        with confidence_ms), both at the reference image's resolution. Thread-safe as `predict_timed`."""
        return self._at_reference(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, threads, True)

    def _at_reference(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                      ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray], threads: int | None,
                      with_confidence: bool) -> tuple[np.ndarray, np.ndarray | None, dict[str, float]]:
        """`_estimate` resized to the reference image (bilinear) -> (inv, confidence or None, timings)."""
        t0 = time.perf_counter()
        inv, conf, timings = self._estimate(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, threads, with_confidence)
        h, w = ref_rgb.shape[:2]
        if inv.shape != (h, w):
            inv = cv2.resize(inv, (w, h), interpolation=cv2.INTER_LINEAR)
            if conf is not None:
                conf = np.clip(cv2.resize(conf, (w, h), interpolation=cv2.INTER_LINEAR), 0.0, 1.0)
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return inv.astype(np.float32, copy=False), conf, timings

    def estimate(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                 ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray],
                 threads: int | None = None) -> tuple[np.ndarray, dict[str, float]]:
        """`predict_timed` at the method's own resolution (the network's, or `hybrid_size` for the
        hybrid), not resized to the reference image -> (inverse depth (1/m), timings in ms:
        cost_volume_ms, network_ms (the network or the classical method), refine_ms (the hybrid's
        refinement, else 0), total_ms). Thread-safe as `predict_timed`."""
        inv, _, timings = self._estimate(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, threads, False)
        return inv, timings

    def _estimate(self, ref_rgb: np.ndarray, meas_rgbs: Sequence[np.ndarray], K: np.ndarray | Sequence[np.ndarray],
                  ref_c2w: np.ndarray, meas_c2ws: Sequence[np.ndarray], threads: int | None,
                  with_confidence: bool) -> tuple[np.ndarray, np.ndarray | None, dict[str, float]]:
        """`estimate`, and with_confidence the estimate's confidence from its cost volume at the same resolution."""
        t0 = time.perf_counter()
        ref_norm, cost = self.cost_volume(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, threads)
        if self.device.type == "cuda":  # kernels run asynchronously: wait, or the split below is wrong
            torch.cuda.synchronize(self.device)
        t1 = time.perf_counter()
        inv = self.infer(ref_norm, cost, threads)
        t2 = time.perf_counter()
        if self.depth_method.refines:
            inv = self.refine(ref_rgb, meas_rgbs, K, ref_c2w, meas_c2ws, inv, cost, threads)
        t3 = time.perf_counter()
        conf = confidence_map(cost, self.inv_depths, inv) if with_confidence else None
        t4 = time.perf_counter()
        timings = {"cost_volume_ms": (t1 - t0) * 1e3, "network_ms": (t2 - t1) * 1e3, "refine_ms": (t3 - t2) * 1e3,
                   "total_ms": (t4 - t0) * 1e3}
        if with_confidence:
            timings["confidence_ms"] = (t4 - t3) * 1e3
        return inv, conf, timings
