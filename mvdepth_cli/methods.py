"""The depth methods a `Predictor` runs over its cost volume, one small object each: the network
(MVDepthNet alone), the hybrid (the network's estimate refined by windowed SGM at `size`), and the
two classical baselines (winner-take-all after box aggregation, semi-global matching). A method
says whether it needs the network, turns a cost volume into inverse depth (`infer`), may refine
that at its own resolution (`refine`), and lists its settings as `summary.json` records them."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import cv2
import numpy as np
import torch

from .errors import MvdepthError

if TYPE_CHECKING:
    from .predictor import Predictor

METHODS = ("network", "hybrid", "planesweep", "sgm")
NETWORK_METHODS = ("network", "hybrid")  # the methods that run the network (and need weights)
DEFAULT_METHOD = "hybrid"  # the most accurate on generated scenes, ordinary and clean (MODEL_CARD.md)


@dataclass(frozen=True)
class HybridTier:
    """One tier of the hybrid's rule: for images whose network cost volume has a residual below
    `below` (`classical.hybrid_statistics`), refine within +-`window` planes with SGM penalties P1 =
    `p1` and P2 = `p2` x the cost spread, keeping the network's value where the refined one is more
    than `band` x it away (None: no band). Window 0: the network's estimate as it is."""

    below: float
    window: int
    p2: float
    band: float | None
    p1: float = 2.0


# the hybrid's rule, tiers in order (the first whose `below` the residual is under): a wide window
# where the images match exactly, a narrower one with a tighter band where they match less well,
# none elsewhere; chosen on generated scenes only (MODEL_CARD.md, benchmarks/hybrid_selection.py)
HYBRID_RULE = (HybridTier(0.25, 7, 8.0, 0.5), HybridTier(0.5, 5, 8.0, 0.3), HybridTier(float("inf"), 0, 16.0, None))
HYBRID_CLEAN = (HYBRID_RULE[0].window, HYBRID_RULE[0].p2)  # (window, P2) of the cleanest images
HYBRID_NOISY = (HYBRID_RULE[-1].window, HYBRID_RULE[-1].p2)  # and of the noisiest: the network alone
HYBRID_SIZE = (320, 256)  # (W, H) at which the hybrid refines: SGM's and the accuracy protocol's resolution


def _numpy_cost(cost_dhw: np.ndarray | torch.Tensor) -> np.ndarray:
    return cost_dhw.float().cpu().numpy() if isinstance(cost_dhw, torch.Tensor) else cost_dhw


class DepthMethod:
    """What every method has. options: `Predictor` keyword -> this object's field."""

    name: ClassVar[str]
    uses_network: ClassVar[bool] = False  # needs weights; its cost volume is made planes-last for the network
    refines: ClassVar[bool] = False  # `refine` does something
    options: ClassVar[dict[str, str]] = {}

    def infer(self, predictor: Predictor, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None) -> np.ndarray:
        """Inverse depth (H, W) float32 (1/m) at the network size from the normalised reference and its volume."""
        raise NotImplementedError

    def refine(self, predictor: Predictor, rgbs: Sequence[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray],
               prior_inv_hw: np.ndarray, cost_dhw: np.ndarray | torch.Tensor, threads: int | None) -> np.ndarray:
        """A second stage on `infer`'s estimate (checked inputs, reference first); none: the estimate."""
        return prior_inv_hw

    def info(self) -> dict[str, Any]:
        """This method's settings as `summary.json` records them."""
        return {}


@dataclass
class Network(DepthMethod):
    """MVDepthNet alone, as in the paper."""

    name: ClassVar[str] = "network"
    uses_network: ClassVar[bool] = True

    def infer(self, predictor: Predictor, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None) -> np.ndarray:
        return predictor.network(ref_norm_hw3, cost_dhw, threads)


@dataclass
class Hybrid(Network):
    """The network's estimate, upsampled to `size` (W, H), refined there by semi-global matching over
    the cost volume of the +-window planes around it (`refine.hybrid_refine`; P1 = p1 s, P2 = p2 s,
    s the spread of the network's cost volume). window / p1 / p2 / band "auto" (band) or None (the
    others): chosen per image by `tier` from `HYBRID_RULE`; band: the network's value kept where the
    refined one is more than band x it away (None: no band)."""

    window: int | None = None
    p2: float | None = None
    size: tuple[int, int] = HYBRID_SIZE
    band: float | str | None = "auto"
    p1: float | None = None
    name: ClassVar[str] = "hybrid"
    refines: ClassVar[bool] = True
    options: ClassVar[dict[str, str]] = {"hybrid_window": "window", "hybrid_p2": "p2", "hybrid_size": "size",
                                         "hybrid_band": "band", "sgm_p1": "p1"}

    def __post_init__(self) -> None:
        if self.window is not None and (int(self.window) != self.window or self.window < 0):
            raise MvdepthError(f"hybrid window must be an integer >= 0, got {self.window}")
        if self.p2 is not None and not (np.isfinite(self.p2) and self.p2 >= 0):
            raise MvdepthError(f"hybrid P2 must be finite and >= 0, got {self.p2}")
        if self.p1 is not None and not (np.isfinite(self.p1) and self.p1 >= 0):
            raise MvdepthError(f"hybrid P1 must be finite and >= 0, got {self.p1}")
        if self.band != "auto" and self.band is not None and not (
                not isinstance(self.band, str) and np.isfinite(self.band) and self.band >= 0):
            raise MvdepthError(f"hybrid band must be finite and >= 0, \"auto\" or None, got {self.band!r}")
        size = (int(self.size[0]), int(self.size[1]))
        if min(size) < 1:
            raise MvdepthError(f"hybrid size must be positive, got {self.size}")
        self.window = None if self.window is None else int(self.window)
        self.p2 = None if self.p2 is None else float(self.p2)
        self.p1 = None if self.p1 is None else float(self.p1)
        self.band = self.band if self.band is None or self.band == "auto" else float(self.band)
        self.size = size

    def tier(self, residual: float) -> HybridTier:
        """The tier of `HYBRID_RULE` for an image whose network cost volume has this residual
        (`classical.hybrid_statistics`), with `window` / `p1` / `p2` / `band`, where given, instead."""
        rule = next(t for t in HYBRID_RULE if residual < t.below)
        return HybridTier(rule.below, rule.window if self.window is None else self.window,
                          rule.p2 if self.p2 is None else self.p2, rule.band if self.band == "auto" else self.band,
                          rule.p1 if self.p1 is None else self.p1)

    def choice(self, residual: float) -> tuple[int, float]:
        """(window in planes, P2 factor) of `tier` (window 0: no refinement)."""
        tier = self.tier(residual)
        return tier.window, tier.p2

    def refine(self, predictor: Predictor, rgbs: Sequence[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray],
               prior_inv_hw: np.ndarray, cost_dhw: np.ndarray | torch.Tensor, threads: int | None) -> np.ndarray:
        """-> inverse depth (1/m) at `size`: the prior (any size, resized bilinearly) refined there by
        `refine.hybrid_refine`, its penalties scaled by the spread of `cost_dhw` (the network's volume)."""
        from . import classical, refine  # noqa: PLC0415

        w, h = self.size
        spread, residual = classical.hybrid_statistics(_numpy_cost(cost_dhw))
        tier = self.tier(residual)
        prior = np.asarray(prior_inv_hw, np.float32)
        if prior.shape != (h, w):
            prior = cv2.resize(prior, (w, h), interpolation=cv2.INTER_LINEAR)
        if tier.window == 0:  # no window: the prior as it is
            return prior
        imgs, homs = predictor.views(rgbs, Ks, poses, w, h, "pixel")
        return refine.hybrid_refine(imgs[0], imgs[1:], homs, predictor.inv_depths, prior, spread, tier.window,
                                    tier.p1, tier.p2, band=tier.band, threads=threads)

    def info(self) -> dict[str, Any]:
        tiers = [{"below_residual": t.below if np.isfinite(t.below) else None, "window": t.window, "p1": t.p1,
                  "p2": t.p2, "band": t.band} for t in HYBRID_RULE]
        rule = {"tiers": tiers, "clean": tiers[0], "noisy": tiers[-1], "clean_below_residual": HYBRID_RULE[0].below,
                "band": self.band}
        return {"hybrid_window": "auto" if self.window is None else self.window,
                "hybrid_p2": "auto" if self.p2 is None else self.p2,
                "hybrid_rule": rule, "hybrid_size_px": list(self.size),
                "sgm_p1": "auto" if self.p1 is None else self.p1}


@dataclass
class PlaneSweep(DepthMethod):
    """Winner-take-all over the planes after box x box aggregation (`classical.planesweep_inverse_depth`)."""

    box: int = 5
    name: ClassVar[str] = "planesweep"
    options: ClassVar[dict[str, str]] = {"box": "box"}

    def infer(self, predictor: Predictor, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None) -> np.ndarray:
        from . import classical  # noqa: PLC0415

        return classical.planesweep_inverse_depth(_numpy_cost(cost_dhw), predictor.inv_depths,
                                                  box=self.box).astype(np.float32)

    def info(self) -> dict[str, Any]:
        return {"box": self.box}


@dataclass
class SGM(DepthMethod):
    """Semi-global matching over the plane labels (`classical.sgm_inverse_depth`; P1 = p1 s, P2 = p2 s)."""

    p1: float = 2.0
    p2: float = 64.0
    name: ClassVar[str] = "sgm"
    options: ClassVar[dict[str, str]] = {"sgm_p1": "p1", "sgm_p2": "p2"}

    def infer(self, predictor: Predictor, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None) -> np.ndarray:
        from . import classical  # noqa: PLC0415

        return classical.sgm_inverse_depth(_numpy_cost(cost_dhw), predictor.inv_depths, self.p1, self.p2,
                                           threads=threads).astype(np.float32)

    def info(self) -> dict[str, Any]:
        return {"sgm_p1": self.p1, "sgm_p2": self.p2}


_CLASSES: dict[str, type[DepthMethod]] = {cls.name: cls for cls in (Network, Hybrid, PlaneSweep, SGM)}
OPTIONS = frozenset(kw for cls in _CLASSES.values() for kw in cls.options)


def make_method(method: str | DepthMethod, **options: Any) -> DepthMethod:
    """The method object for a name (with its `Predictor` keywords: hybrid_window, hybrid_p2,
    hybrid_size, hybrid_band, sgm_p1, sgm_p2, box), or `method` itself when it is one. Every option
    is checked, also those of other methods (which are otherwise unused)."""
    if isinstance(method, DepthMethod):
        if options:
            raise TypeError(f"{', '.join(sorted(options))}: set these on the method object given")
        return method
    if method not in _CLASSES:
        raise MvdepthError(f"unknown method '{method}' (use one of {', '.join(METHODS)})")
    unknown = sorted(set(options) - OPTIONS)
    if unknown:
        raise TypeError(f"Predictor() got unexpected keyword argument(s) {', '.join(unknown)}")
    built = {name: cls(**{field: options[kw] for kw, field in cls.options.items() if kw in options})
             for name, cls in _CLASSES.items()}
    return built[method]
