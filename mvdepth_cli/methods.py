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
    from .checkpoint import ModelSettings
    from .predictor import Predictor

METHODS = ("network", "hybrid", "planesweep", "sgm")
NETWORK_METHODS = ("network", "hybrid")  # the methods that run the network (and need weights)
DEFAULT_METHOD = "hybrid"  # the most accurate on generated scenes, ordinary and clean (MODEL_CARD.md)


@dataclass(frozen=True)
class HybridTier:
    """One tier of the hybrid's rule: for images whose network cost volume has a residual below
    `below` (`classical.hybrid_statistics`), refine within +-`window` planes with SGM penalties P1 =
    `p1` and P2 = `p2` x the cost spread, keeping the network's value where the refined one is more
    than `band` x it away (None: no band). Window 0: the network's estimate as it is. `cost`: what
    the refinement matches (`HYBRID_COSTS`): "ad", the network's absolute differences of the
    normalised images (spread: that of the network's volume), or "contrast", the absolute
    differences of locally contrast-normalised images (`contrast.local_contrast`; spread 1, their
    unit of contrast). `coarse`: first refine at half the size within +-coarse planes of the
    network's estimate, then within +-window of that (`refine.hybrid_refine_coarse_to_fine`; the
    band against the network's estimate); 0: one refinement. `sub_px`: in the (last) refinement,
    labels between neighbouring planes where those are more than sub_px pixels apart in the
    measurement images (`refine.labels_per_plane`: wide baselines, long focal lengths); None: the
    planes only. `fill_tol`: after the refinement, the pixels no measurement frame sees at their
    refined depth (outside its image, or hidden by more than fill_tol x the depth:
    `occlusion.unseen`) take the inverse depth of the farther surface beside them
    (`occlusion.fill_from_background`, the `fill_rank`-th lowest of 8 paths' nearest seen pixels);
    None: no fill. `lr_px`: with the fill and one measurement frame, that view is estimated as the
    reference is, and the pixels whose round trip through its estimate misses by more than lr_px
    pixels count as unseen too (`occlusion.inconsistent`, a left-right check: twice the work for
    one-frame inputs); None: no check. `far_band`: last, the network's value is kept wherever the
    result's inverse depth is below (1 - far_band) x the network's (`refine.far_guarded`: more than
    1 / (1 - far_band) times farther than the network says, as matches of reflections behind glossy
    surfaces are); None: no guard."""

    below: float
    window: int
    p2: float
    band: float | None
    p1: float = 2.0
    cost: str = "ad"
    coarse: int = 0
    sub_px: float | None = None
    fill_tol: float | None = None
    fill_rank: int = 1
    lr_px: float | None = None
    far_band: float | None = None


# the hybrid's rule, tiers in order (the first whose `below` the residual is under); chosen on
# generated scenes only (MODEL_CARD.md, benchmarks/hybrid_selection.py): one tier for every image,
# +-15 planes at half the size, then +-3 at 320x256, over contrast-normalised images, with labels
# between planes that are more than 3 px apart in the images (wide baselines), then the pixels no
# measurement frame sees (z-buffer tolerance 1 %; with one measurement frame also those failing a
# 1 px left-right check) filled from the second-farthest of 8 paths; last, the network's estimate
# kept where the result is more than 10 times farther than it says (far_band 0.9: matches of
# reflections behind glossy surfaces; benchmarks/far_guard.py)
HYBRID_RULE = (HybridTier(float("inf"), 3, 8.0, None, cost="contrast", coarse=15, sub_px=3.0, fill_tol=0.01,
                          fill_rank=1, lr_px=1.0, far_band=0.9),)
HYBRID_COSTS = ("ad", "contrast")
CONTRAST_SPREAD = 1.0  # the penalty scale of the "contrast" cost: locally normalised images have unit contrast
HYBRID_CLEAN = (HYBRID_RULE[0].window, HYBRID_RULE[0].p2)  # (window, P2) of the cleanest images
HYBRID_NOISY = (HYBRID_RULE[-1].window, HYBRID_RULE[-1].p2)  # and of the noisiest
HYBRID_SIZE = (320, 256)  # (W, H) at which the hybrid refines: SGM's and the accuracy protocol's resolution


def matched_images(imgs_hw3: list[np.ndarray], cost: str) -> list[np.ndarray]:
    """The images (normalised, reference first) whose absolute differences make the cost `cost`
    (`HYBRID_COSTS`): as they are for "ad", `contrast.local_contrast` of each for "contrast"."""
    if cost == "ad":
        return imgs_hw3
    from . import contrast  # noqa: PLC0415

    # one thread each: two were slower inside `predict` (three 320x256 images 4.9 against 2.6 ms a
    # call, interleaved, on the 2-core Zen 5 EPYC, 2026-12-21), though faster alone
    return [contrast.local_contrast(img) for img in imgs_hw3]


def _numpy_cost(cost_dhw: np.ndarray | torch.Tensor) -> np.ndarray:
    return cost_dhw.float().cpu().numpy() if isinstance(cost_dhw, torch.Tensor) else cost_dhw


def _spread(tier: HybridTier, cost_dhw: np.ndarray | torch.Tensor, stats: tuple[float, float] | None = None) -> float:
    """The unit of the tier's penalties: 1 for the "contrast" cost (its images' unit of contrast),
    else the spread of the network's volume `cost_dhw` (`stats`: its `classical.hybrid_statistics`,
    where already made)."""
    if tier.cost == "contrast":
        return CONTRAST_SPREAD
    from . import classical  # noqa: PLC0415

    return (stats or classical.hybrid_statistics(_numpy_cost(cost_dhw)))[0]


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

    def matched_images(self, imgs_hw3: list[np.ndarray], settings: ModelSettings) -> list[np.ndarray]:
        """The images (normalised, reference first) whose absolute differences make this method's
        cost volume (`settings`: the predictor's model settings): as they are, unless the method
        matches something else."""
        return imgs_hw3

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

    def matched_images(self, imgs_hw3: list[np.ndarray], settings: ModelSettings) -> list[np.ndarray]:
        """The network's: what its checkpoint was trained on (`views.network_cost_images`)."""
        from .views import network_cost_images  # noqa: PLC0415

        return network_cost_images(settings, imgs_hw3)

    def infer(self, predictor: Predictor, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None) -> np.ndarray:
        return predictor.network(ref_norm_hw3, cost_dhw, threads)


@dataclass
class Hybrid(Network):
    """The network's estimate, upsampled to `size` (W, H), refined there by semi-global matching over
    the cost volume of the +-window planes around it (`refine.hybrid_refine`; P1 = p1 s, P2 = p2 s,
    s the spread of the network's cost volume). window / p1 / p2 / band "auto" (band) or None (the
    others): chosen per image by `tier` from `HYBRID_RULE`; band: the network's value kept where the
    refined one is more than band x it away (None: no band); cost: what the refinement matches
    (`HybridTier.cost`; None: the tier's); coarse: the window of a first refinement at half the
    size (`HybridTier.coarse`; None: the tier's, 0: none); sub_px: the largest image motion between
    labels before labels are added between planes (`HybridTier.sub_px`; None: the tier's, 0: never);
    fill: the tolerance of the fill of unseen pixels (`HybridTier.fill_tol`; None: the tier's,
    False: no fill); lr_px: the left-right check's tolerance for one-frame inputs
    (`HybridTier.lr_px`; None: the tier's, 0: none); far_band: the far guard (`HybridTier.far_band`;
    None: the tier's, 0: none)."""

    window: int | None = None
    p2: float | None = None
    size: tuple[int, int] = HYBRID_SIZE
    band: float | str | None = "auto"
    p1: float | None = None
    cost: str | None = None
    coarse: int | None = None
    sub_px: float | None = None
    fill: float | bool | None = None
    lr_px: float | None = None
    far_band: float | None = None
    name: ClassVar[str] = "hybrid"
    refines: ClassVar[bool] = True
    options: ClassVar[dict[str, str]] = {"hybrid_window": "window", "hybrid_p2": "p2", "hybrid_size": "size",
                                         "hybrid_band": "band", "sgm_p1": "p1", "hybrid_cost": "cost",
                                         "hybrid_coarse": "coarse", "hybrid_sub_px": "sub_px",
                                         "hybrid_fill": "fill", "hybrid_lr_px": "lr_px",
                                         "hybrid_far_band": "far_band"}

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
        if self.coarse is not None and (int(self.coarse) != self.coarse or self.coarse < 0):
            raise MvdepthError(f"hybrid coarse window must be an integer >= 0, got {self.coarse}")
        if self.cost is not None and self.cost not in HYBRID_COSTS:
            raise MvdepthError(f"hybrid cost must be one of {', '.join(HYBRID_COSTS)}, got {self.cost!r}")
        if self.sub_px is not None and (isinstance(self.sub_px, str) or not (np.isfinite(self.sub_px)
                                                                            and self.sub_px >= 0)):
            raise MvdepthError(f"hybrid sub-plane step must be finite and >= 0 pixels (0: none), got {self.sub_px!r}")
        if self.fill is not None and self.fill is not False and (
                isinstance(self.fill, (str, bool)) or not (np.isfinite(self.fill) and self.fill >= 0)):
            raise MvdepthError(f"hybrid fill tolerance must be finite and >= 0, None or False, got {self.fill!r}")
        if self.lr_px is not None and (isinstance(self.lr_px, (str, bool)) or not (np.isfinite(self.lr_px)
                                                                                 and self.lr_px >= 0)):
            raise MvdepthError(f"hybrid left-right tolerance must be finite and >= 0 pixels (0: none), got {self.lr_px!r}")
        if self.far_band is not None and (isinstance(self.far_band, (str, bool)) or not (
                np.isfinite(self.far_band) and 0 <= self.far_band < 1)):
            raise MvdepthError(f"hybrid far band must be in [0, 1) (0: none), got {self.far_band!r}")
        size = (int(self.size[0]), int(self.size[1]))
        if min(size) < 1:
            raise MvdepthError(f"hybrid size must be positive, got {self.size}")
        self.window = None if self.window is None else int(self.window)
        self.p2 = None if self.p2 is None else float(self.p2)
        self.p1 = None if self.p1 is None else float(self.p1)
        self.coarse = None if self.coarse is None else int(self.coarse)
        self.sub_px = None if self.sub_px is None else float(self.sub_px)
        self.fill = self.fill if self.fill is None or self.fill is False else float(self.fill)
        self.lr_px = None if self.lr_px is None else float(self.lr_px)
        self.far_band = None if self.far_band is None else float(self.far_band)
        self.band = self.band if self.band is None or self.band == "auto" else float(self.band)
        self.size = size

    def tier(self, residual: float) -> HybridTier:
        """The tier of `HYBRID_RULE` for an image whose network cost volume has this residual
        (`classical.hybrid_statistics`), with `window` / `p1` / `p2` / `band` / `cost` / `coarse` /
        `sub_px` / `fill` / `lr_px` / `far_band`, where given, instead (sub_px 0: None, no labels between
        planes; fill False: fill_tol None, no fill; lr_px 0: None, no left-right check; far_band 0:
        None, no far guard)."""
        rule = next(t for t in HYBRID_RULE if residual < t.below)
        sub_px = rule.sub_px if self.sub_px is None else (self.sub_px or None)
        return HybridTier(rule.below, rule.window if self.window is None else self.window,
                          rule.p2 if self.p2 is None else self.p2, rule.band if self.band == "auto" else self.band,
                          rule.p1 if self.p1 is None else self.p1, rule.cost if self.cost is None else self.cost,
                          rule.coarse if self.coarse is None else self.coarse, sub_px,
                          rule.fill_tol if self.fill is None else (None if self.fill is False else self.fill),
                          rule.fill_rank, rule.lr_px if self.lr_px is None else (self.lr_px or None),
                          rule.far_band if self.far_band is None else (self.far_band or None))

    def choice(self, residual: float) -> tuple[int, float]:
        """(window in planes, P2 factor) of `tier` (window 0: no refinement)."""
        tier = self.tier(residual)
        return tier.window, tier.p2

    def refine(self, predictor: Predictor, rgbs: Sequence[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray],
               prior_inv_hw: np.ndarray, cost_dhw: np.ndarray | torch.Tensor, threads: int | None) -> np.ndarray:
        """-> inverse depth (1/m) at `size`: the prior (any size, resized bilinearly) refined there by
        `refine.hybrid_refine` (coarse to fine where the tier says) over the tier's cost, its
        penalties scaled by the spread of `cost_dhw` (the network's volume; "ad") or by 1
        ("contrast": the images' unit of local contrast), with labels between planes further apart
        than the tier's sub_px in the images; then, where the tier has a fill_tol, the pixels no
        measurement image sees (`occlusion.unseen`; with one measurement image and the tier's lr_px,
        also those failing the left-right check, `occlusion.inconsistent`) filled from the background
        (`occlusion.fill_from_background`); last, with the tier's far_band, the prior kept where the
        result is far behind it (`refine.far_guarded`)."""
        from . import classical  # noqa: PLC0415

        w, h = self.size
        # the volume's statistics (a sort over its planes) only where something depends on them: the
        # residual where the rule has tiers to choose between, the spread for the "ad" cost
        stats = None
        if len(HYBRID_RULE) > 1:
            stats = classical.hybrid_statistics(_numpy_cost(cost_dhw))
        tier = self.tier(0.0 if stats is None else stats[1])
        spread = _spread(tier, cost_dhw, stats)
        prior = np.asarray(prior_inv_hw, np.float32)
        if prior.shape != (h, w):
            prior = cv2.resize(prior, (w, h), interpolation=cv2.INTER_LINEAR)
        if tier.window == 0:  # no window: the prior as it is
            return prior
        out, homs = self._refined(predictor, rgbs, Ks, poses, prior, spread, tier, threads)
        if tier.fill_tol is not None:
            out = self._filled(predictor, rgbs, Ks, poses, out, homs, tier, threads)
        if tier.far_band is None:
            return out
        from . import refine  # noqa: PLC0415

        return refine.far_guarded(out, prior, tier.far_band)

    def _filled(self, predictor: Predictor, rgbs: Sequence[np.ndarray], Ks: list[np.ndarray], poses: list[np.ndarray],
                out: np.ndarray, homs: list[np.ndarray], tier: HybridTier, threads: int | None) -> np.ndarray:
        """`out` (at `size`) with the pixels no measurement image sees (and, with one measurement
        image and the tier's lr_px, those failing the left-right check) filled from the background."""
        from . import occlusion  # noqa: PLC0415

        w, h = self.size
        unseen = occlusion.unseen(out, predictor.inv_depths, homs, [(h, w)] * len(homs), tier.fill_tol, threads)
        if tier.lr_px is not None and len(rgbs) == 2:
            # one measurement view: it is estimated as the reference is, and the pixels whose round
            # trip through its estimate misses count as unseen too (a left-right check)
            swapped = ([rgbs[1], rgbs[0]], [Ks[1], Ks[0]], [poses[1], poses[0]])
            ref_norm, cost = predictor.cost_volume(swapped[0][0], swapped[0][1:], swapped[1], swapped[2][0],
                                                   swapped[2][1:], threads)
            meas_prior = cv2.resize(np.asarray(self.infer(predictor, ref_norm, cost, threads), np.float32), (w, h),
                                    interpolation=cv2.INTER_LINEAR)
            meas_out, meas_homs = self._refined(predictor, *swapped, meas_prior, _spread(tier, cost), tier, threads)
            unseen |= occlusion.inconsistent(out, meas_out, predictor.inv_depths, homs[0], meas_homs[0], tier.lr_px)
        return occlusion.fill_from_background(out, unseen, tier.fill_rank)

    def _refined(self, predictor: Predictor, rgbs: Sequence[np.ndarray], Ks: list[np.ndarray],
                 poses: list[np.ndarray], prior: np.ndarray, spread: float, tier: HybridTier,
                 threads: int | None) -> tuple[np.ndarray, list[np.ndarray]]:
        """The tier's refinement of the prior (at `size`) -> (inverse depth at `size`, 1/m; the
        measurement frames' plane homographies at that size)."""
        from . import refine  # noqa: PLC0415

        w, h = self.size

        def views(width: int, height: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
            imgs, homs = predictor.views(rgbs, Ks, poses, width, height, "pixel")
            return matched_images(imgs, tier.cost), homs

        imgs, homs = views(w, h)
        if tier.coarse:
            small, small_homs = views(max(1, w // 2), max(1, h // 2))
            out = refine.hybrid_refine_coarse_to_fine((imgs[0], imgs[1:], homs), (small[0], small[1:], small_homs),
                                                      predictor.inv_depths, prior, spread, tier.coarse, tier.window,
                                                      tier.p1, tier.p2, band=tier.band, threads=threads,
                                                      sub_px=tier.sub_px)
        else:
            out = refine.hybrid_refine(imgs[0], imgs[1:], homs, predictor.inv_depths, prior, spread, tier.window,
                                       tier.p1, tier.p2, band=tier.band, threads=threads, sub_px=tier.sub_px)
        return out, homs

    def info(self) -> dict[str, Any]:
        tiers = [{"below_residual": t.below if np.isfinite(t.below) else None, "window": t.window, "p1": t.p1,
                  "p2": t.p2, "band": t.band, "cost": t.cost, "coarse": t.coarse, "sub_px": t.sub_px,
                  "fill_tol": t.fill_tol, "fill_rank": t.fill_rank, "lr_px": t.lr_px, "far_band": t.far_band}
                 for t in HYBRID_RULE]
        rule = {"tiers": tiers, "clean": tiers[0], "noisy": tiers[-1], "clean_below_residual": HYBRID_RULE[0].below,
                "band": self.band}
        return {"hybrid_window": "auto" if self.window is None else self.window,
                "hybrid_p2": "auto" if self.p2 is None else self.p2,
                "hybrid_rule": rule, "hybrid_size_px": list(self.size),
                "sgm_p1": "auto" if self.p1 is None else self.p1,
                "hybrid_cost": "auto" if self.cost is None else self.cost,
                "hybrid_coarse": "auto" if self.coarse is None else self.coarse,
                "hybrid_sub_px": "auto" if self.sub_px is None else self.sub_px,
                "hybrid_fill": "auto" if self.fill is None else ("off" if self.fill is False else self.fill),
                "hybrid_lr_px": "auto" if self.lr_px is None else self.lr_px,
                "hybrid_far_band": "auto" if self.far_band is None else self.far_band}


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
    """Semi-global matching over the plane labels (`classical.sgm_inverse_depth`; P1 = p1 s, P2 = p2 s,
    s the volume's cost spread). cost: "ad", the network's volume (absolute differences of the
    images), or "contrast", that of locally contrast-normalised images (`contrast.local_contrast`)."""

    p1: float = 2.0
    p2: float = 64.0
    cost: str = "ad"
    name: ClassVar[str] = "sgm"
    options: ClassVar[dict[str, str]] = {"sgm_p1": "p1", "sgm_p2": "p2", "sgm_cost": "cost"}

    def __post_init__(self) -> None:
        if self.cost not in HYBRID_COSTS:
            raise MvdepthError(f"sgm cost must be one of {', '.join(HYBRID_COSTS)}, got {self.cost!r}")

    def matched_images(self, imgs_hw3: list[np.ndarray], settings: ModelSettings) -> list[np.ndarray]:
        return matched_images(imgs_hw3, self.cost)

    def infer(self, predictor: Predictor, ref_norm_hw3: np.ndarray, cost_dhw: np.ndarray | torch.Tensor,
              threads: int | None) -> np.ndarray:
        from . import classical  # noqa: PLC0415

        return classical.sgm_inverse_depth(_numpy_cost(cost_dhw), predictor.inv_depths, self.p1, self.p2,
                                           threads=threads).astype(np.float32)

    def info(self) -> dict[str, Any]:
        return {"sgm_p1": self.p1, "sgm_p2": self.p2, "sgm_cost": self.cost}


_CLASSES: dict[str, type[DepthMethod]] = {cls.name: cls for cls in (Network, Hybrid, PlaneSweep, SGM)}
OPTIONS = frozenset(kw for cls in _CLASSES.values() for kw in cls.options)


def make_method(method: str | DepthMethod, **options: Any) -> DepthMethod:
    """The method object for a name (with its `Predictor` keywords: hybrid_window, hybrid_p2,
    hybrid_size, hybrid_band, hybrid_cost, hybrid_coarse, hybrid_sub_px, hybrid_fill, hybrid_lr_px,
    sgm_p1, sgm_p2, sgm_cost, box), or `method` itself when it is one. Every option is checked, also those of other methods
    (which are otherwise unused)."""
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


# `--occlusions`: what the hybrid does with the pixels no measurement frame sees; each value but
# "auto" (the rule's) and its `Predictor` keywords
OCCLUSIONS: dict[str, dict[str, Any]] = {"fill": {"hybrid_lr_px": 0}, "off": {"hybrid_fill": False}}


def _hybrid_option(flag: str, value: str, keywords: dict[str, dict[str, Any]], method: str) -> dict[str, Any]:
    """The `Predictor` keywords of a hybrid-only option `flag` set to `value`: none for "auto" (the
    rule's), else `keywords[value]`; a one-line error for an unknown value, and for another method
    than the hybrid unless the value is "auto"."""
    if value == "auto":
        return {}
    if value not in keywords:
        raise MvdepthError(f"{flag} must be one of {', '.join(['auto', *keywords])}, got {value!r}")
    if method != "hybrid":
        raise MvdepthError(f"{flag} applies to the hybrid method, not to {method}")
    return keywords[value]


def occlusion_options(method: str, occlusions: str = "auto") -> dict[str, Any]:
    """The `Predictor` keywords of `--occlusions`: "auto" (the rule's: the pixels no measurement frame
    sees filled from the background, with a left-right check where there is one measurement frame),
    "fill" (the fill without the check: it costs L1-rel on one-frame inputs, MODEL_CARD.md) or "off"
    (neither). Only the hybrid has them: a one-line error for another method."""
    return _hybrid_option("--occlusions", occlusions, OCCLUSIONS, method)


# `--far-guard`: whether the hybrid keeps the network's value where it refines far behind it; each
# value but "auto" (the rule's: it does) and its `Predictor` keywords
FAR_GUARDS: dict[str, dict[str, Any]] = {"off": {"hybrid_far_band": 0}}


def far_guard_options(method: str, far_guard: str = "auto") -> dict[str, Any]:
    """The `Predictor` keywords of `--far-guard`: "auto" (the rule's: the network's estimate kept
    where the refined depth is more than 10 times farther, `refine.far_guarded`) or "off" (the
    refinement as it is). Only the hybrid has it: a one-line error for another method."""
    return _hybrid_option("--far-guard", far_guard, FAR_GUARDS, method)


def cost_options(method: str, cost: str | None) -> dict[str, str]:
    """The `Predictor` keyword that sets what `method` matches (`--cost`): hybrid_cost for the
    hybrid, sgm_cost for SGM; none for None (the method's own). Other methods match nothing of
    their own choosing: a one-line error."""
    if cost is None:
        return {}
    if method == "hybrid":  # the value is checked where it is used (`Hybrid`, `SGM`)
        return {"hybrid_cost": cost}
    if method == "sgm":
        return {"sgm_cost": cost}
    raise MvdepthError(f"--cost applies to the hybrid and sgm methods, not to {method}")
