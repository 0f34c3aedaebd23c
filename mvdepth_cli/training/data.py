"""Training samples: a posed reference/measurement set -> (reference image, cost volume, inverse depth).

Every random choice of a sample is drawn from a generator seeded by (seed, epoch, index), so a
sample is the same whichever worker makes it, and a resumed run sees exactly the same data.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..checkpoint import ModelSettings
from ..cost_volume import IMAGE_MEAN, IMAGE_STD, cost_volume_fast
from ..geometry import scale_intrinsics
from ..views import network_cost_images, prepare_views
from .augment import AugmentConfig, geometric, noisy_poses, photometric, scale_depth_range


@dataclass
class PosedSample:
    """One training example before the cost volume: RGB uint8 images, K per image, c2w poses, depth (m, 0 invalid)."""

    ref_rgb: np.ndarray
    meas_rgbs: list[np.ndarray]
    K_ref: np.ndarray
    K_meas: list[np.ndarray]
    world_T_ref: np.ndarray
    world_T_meas: list[np.ndarray]
    depth_m: np.ndarray
    clean: bool = False  # rendered without sensor effects: photometric augmentation would undo that


def resize_sample(s: PosedSample, width: int, height: int) -> PosedSample:
    """Bring images (area), K (per axis) and depth (nearest) to the network size."""

    def img(rgb: np.ndarray) -> np.ndarray:
        if rgb.shape[:2] == (height, width):
            return rgb
        return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)

    def K(K: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        return scale_intrinsics(K, width / shape[1], height / shape[0])

    depth = s.depth_m
    if depth.shape != (height, width):
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    return PosedSample(img(s.ref_rgb), [img(m) for m in s.meas_rgbs], K(s.K_ref, s.ref_rgb.shape),
                       [K(k, m.shape) for k, m in zip(s.K_meas, s.meas_rgbs)], s.world_T_ref, s.world_T_meas, depth,
                       s.clean)


@dataclass(frozen=True)
class SampleConfig:
    width: int = 320
    height: int = 256
    n_planes: int = 64
    min_depth: float = 0.5
    max_depth: float = 50.0
    color_order: str = "rgb"
    augment: AugmentConfig = AugmentConfig()
    mean: float = IMAGE_MEAN  # the model's normalisation and sampling convention (`checkpoint.ModelSettings`)
    std: float = IMAGE_STD
    sampling: str = "pixel"
    cost_images: str = "raw"

    def settings(self) -> ModelSettings:
        """The model settings these samples are made for (what `views.prepare_views` reads)."""
        return ModelSettings(n_planes=self.n_planes, min_depth=self.min_depth, max_depth=self.max_depth,
                             net_width_px=self.width, net_height_px=self.height, color_order=self.color_order,
                             mean=self.mean, std=self.std, sampling=self.sampling,
                             cost_images=self.cost_images)


def make_training_tensors(s: PosedSample, cfg: SampleConfig, rng: np.random.Generator | None) -> dict[str, torch.Tensor]:
    """-> {"ref": (3,H,W) f32 normalised, "cost": (D,H,W) f16, "gt_inv": (1,H,W) f32 1/m, 0 invalid}.

    rng None: no augmentation (validation).
    """
    s = resize_sample(s, cfg.width, cfg.height)
    aug = cfg.augment
    depth_m, world_T_ref, world_T_meas = s.depth_m, s.world_T_ref, s.world_T_meas
    ref_rgb, meas_rgbs = s.ref_rgb, s.meas_rgbs
    if rng is not None and aug.depth_range:
        factor = float(rng.uniform(*aug.depth_scale_range))
        depth_m, poses = scale_depth_range(depth_m, [world_T_ref, *world_T_meas], factor)
        world_T_ref, world_T_meas = poses[0], poses[1:]
    if rng is not None and aug.pose_noise > 0 and rng.random() < aug.pose_noise:  # no draw when off: runs resume
        world_T_meas = noisy_poses(list(world_T_meas), rng, aug.pose_noise_max)
    if rng is not None and aug.photometric and not s.clean:
        ref_rgb = photometric(ref_rgb, rng)
        meas_rgbs = [photometric(m, rng) for m in meas_rgbs]
    # the same preparation as inference (`Predictor.cost_volume`): normalisation and sampling of the settings
    settings = cfg.settings()
    imgs, homs = prepare_views(settings, [ref_rgb, *meas_rgbs], [s.K_ref, *s.K_meas],
                               [world_T_ref, *world_T_meas])
    ref_n = imgs[0]
    cost_imgs = network_cost_images(settings, imgs)
    cost_dhw = torch.from_numpy(cost_volume_fast(cost_imgs[0], cost_imgs[1:], homs))
    valid = np.isfinite(depth_m) & (depth_m > 0)
    # The planes span [min_depth, max_depth]: ground truth outside is clamped to the range (paper supp. 2).
    gt_inv = np.where(valid, 1.0 / np.clip(np.where(valid, depth_m, 1.0), cfg.min_depth, cfg.max_depth), 0.0)
    ref_3hw = torch.from_numpy(ref_n).permute(2, 0, 1).contiguous()
    gt_1hw = torch.from_numpy(gt_inv.astype(np.float32))[None]
    if rng is not None:
        cost_dhw, ref_3hw, gt_1hw = geometric(cost_dhw, ref_3hw, gt_1hw, rng, aug)
    return {"ref": ref_3hw.contiguous().float(), "cost": cost_dhw.contiguous().half(), "gt_inv": gt_1hw.contiguous()}


class SampleSet(Dataset):
    """A map-style set of posed samples made by `source(index)`, turned into training tensors.

    Keys are (epoch, index); with `repeats` r, index = scene * r + repeat, and each scene is made
    once and augmented r ways (a small per-process cache keeps it while its repeats come by), which
    divides the cost of generating scenes by r.
    """

    def __init__(self, source: Callable[[int], PosedSample], length: int, cfg: SampleConfig, seed: int,
                 augment: bool = True, repeats: int = 1) -> None:
        self.source, self.length, self.cfg, self.seed, self.augment = source, length, cfg, seed, augment
        self.repeats = repeats
        self._cache: dict[int, PosedSample] = {}

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_cache": {}}

    def __len__(self) -> int:
        return self.length

    def scene(self, index: int) -> PosedSample:
        if self.repeats == 1:
            return self.source(index)
        if index not in self._cache:
            self._cache[index] = self.source(index)
            while len(self._cache) > 64:
                self._cache.pop(next(iter(self._cache)))
        return self._cache[index]

    def __getitem__(self, key: tuple[int, int] | int) -> dict[str, torch.Tensor]:
        epoch, index = key if isinstance(key, tuple) else (0, key * self.repeats)
        rng = np.random.default_rng([self.seed, epoch, index]) if self.augment else None
        return make_training_tensors(self.scene(index // self.repeats), self.cfg, rng)


class ResumableSampler(Sampler):
    """Yields (epoch, index) keys: a fresh seeded permutation of the scenes each epoch, split across
    ranks, starting `start` keys into the stream so that a resumed run continues the same order.

    With `repeats` r > 1, blocks of `group * interleave` scenes are emitted r times in a row (index =
    scene * r + repeat), so that the data-loader worker that made a scene sees its repeats too
    (batches go to the `interleave` workers in turn).
    """

    def __init__(self, length: int, seed: int, start: int = 0, rank: int = 0, world_size: int = 1,
                 repeats: int = 1, group: int = 1, interleave: int = 1) -> None:
        self.length, self.seed, self.start, self.rank, self.world_size = length, seed, start, rank, world_size
        self.repeats, self.block = repeats, max(1, group * interleave)

    def epoch_keys(self, epoch: int) -> list[int]:
        per_rank = self.length // self.world_size
        perm = np.random.default_rng([self.seed, 7919, epoch]).permutation(self.length)
        mine = [int(i) for i in perm[self.rank::self.world_size][:per_rank]]
        if self.repeats == 1:
            return mine
        keys = []
        for b in range(0, len(mine), self.block):
            block = mine[b:b + self.block]
            keys += [scene * self.repeats + r for r in range(self.repeats) for scene in block]
        return keys

    def __iter__(self) -> Iterator[tuple[int, int]]:
        per_epoch = (self.length // self.world_size) * self.repeats
        if per_epoch == 0:
            raise ValueError("fewer samples than processes")
        epoch, pos = divmod(self.start, per_epoch)
        while True:
            for index in self.epoch_keys(epoch)[pos:]:
                yield epoch, index
            epoch, pos = epoch + 1, 0

    def __len__(self) -> int:  # an endless stream; the loop stops by iteration count
        return 2**62
