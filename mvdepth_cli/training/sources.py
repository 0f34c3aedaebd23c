"""Where training samples come from: the procedural generator (and real posed RGB-D folders)."""
from __future__ import annotations

import cv2
import numpy as np

from ..synthetic.cameras import WIDE_BASELINE_SCALE
from ..synthetic.generator import HANDHELD_JPEG, HANDHELD_MOTION_PX
from ..synthetic.scenes import GLOSSY_SURFACES
from .data import PosedSample

SYNTHETIC_VAL_SEED_OFFSET = 1_000_000_000


class SyntheticSource:
    """index -> PosedSample from `mvdepth_cli.synthetic.SceneGenerator`, seeded by index (+ offset).

    `clean_share`: the share of indices (a seeded draw per index) rendered clean (no sensor noise,
    blur, vignetting or exposure change; `SceneGenerator(clean=True)`) and left out of photometric
    augmentation: the samples that teach the network to use a precise cost volume. `wide_share`:
    the share of indices (another seeded draw) whose measurement frames have `wide_scale` x the
    baselines (WIDE_BASELINE_SCALE by default: several pixels of image motion between neighbouring
    planes, as stereo rigs and long lenses give). `gloss_share`: the share of indices (a third draw)
    whose scenes have GLOSSY_SURFACES of their surfaces glossy (`SceneGenerator(gloss=...)`:
    reflections that match behind the surface); the scene, cameras and depth stay the index's.
    `motion_share`: the share of indices (a fourth draw) rendered as a handheld camera records them
    (`SceneGenerator(motion_px=..., jpeg=...)`: each frame with a motion streak of up to
    HANDHELD_MOTION_PX per 320 pixels of width, stored as JPEG); clean samples stay clean. The
    generators are built lazily so the object pickles cheaply into data-loader workers.
    """

    def __init__(self, height: int, width: int, seed_offset: int = 0, n_meas: tuple[int, int] = (1, 3),
                 aspect_stretch: tuple[float, float] = (0.95, 1.25), clean_share: float = 0.0,
                 wide_share: float = 0.0, wide_scale: float = WIDE_BASELINE_SCALE, gloss_share: float = 0.0,
                 motion_share: float = 0.0) -> None:
        for name, share in (("clean_share", clean_share), ("wide_share", wide_share), ("gloss_share", gloss_share),
                            ("motion_share", motion_share)):
            if not 0.0 <= share <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {share}")
        if not (np.isfinite(wide_scale) and wide_scale > 0):
            raise ValueError(f"wide_scale must be finite and > 0, got {wide_scale}")
        self.wide_scale = float(wide_scale)
        self.height, self.width, self.seed_offset, self.n_meas = height, width, seed_offset, n_meas
        self.aspect_stretch, self.clean_share, self.wide_share = aspect_stretch, clean_share, wide_share
        self.gloss_share, self.motion_share = gloss_share, motion_share
        self._gens: dict[tuple[bool, bool, bool, bool], object] = {}

    def _drawn(self, index: int, stream: int, share: float) -> bool:
        """A seeded draw of sample `index` (its own `stream` per property) below `share`."""
        return share > 0 and float(np.random.default_rng([self.seed_offset + index, stream]).random()) < share

    def is_clean(self, index: int) -> bool:
        """Whether sample `index` is rendered clean (fixed by the index and the share)."""
        return self._drawn(index, 101, self.clean_share)

    def is_wide(self, index: int) -> bool:
        """Whether sample `index` has the wide baselines (fixed by the index and the share)."""
        return self._drawn(index, 103, self.wide_share)

    def is_glossy(self, index: int) -> bool:
        """Whether sample `index` has glossy surfaces (fixed by the index and the share)."""
        return self._drawn(index, 105, self.gloss_share)

    def is_handheld(self, index: int) -> bool:
        """Whether sample `index` is rendered with handheld motion blur and JPEG (fixed by the index
        and the share; never a clean one)."""
        return self._drawn(index, 107, self.motion_share) and not self.is_clean(index)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_gens": {}}

    def __call__(self, index: int) -> PosedSample:
        key = clean, wide, glossy, handheld = (self.is_clean(index), self.is_wide(index), self.is_glossy(index),
                                               self.is_handheld(index))
        if key not in self._gens:
            from ..synthetic import SceneGenerator

            self._gens[key] = SceneGenerator(height=self.height, width=self.width, n_meas=self.n_meas, clean=clean,
                                             baseline_scale=self.wide_scale if wide else 1.0,
                                             gloss=GLOSSY_SURFACES if glossy else 0.0,
                                             motion_px=HANDHELD_MOTION_PX * self.width / 320 if handheld else 0.0,
                                             jpeg=HANDHELD_JPEG if handheld else None)
        s = self._gens[key].sample(self.seed_offset + index)
        sample = PosedSample(s.ref_rgb, list(s.meas_rgbs), s.K, [s.K] * len(s.meas_rgbs), s.world_T_ref,
                             list(s.world_T_meas), s.depth_m, clean)
        stretch = float(np.random.default_rng([self.seed_offset + index, 99]).uniform(*self.aspect_stretch))
        return stretch_vertically(sample, stretch)


def stretch_vertically(s: PosedSample, factor: float) -> PosedSample:
    """Crop the central 1/factor of the rows and resize back: pixels become non-square (fy = factor fx),
    as when a 540x360 or 640x480 image is resized to the network's 320x256."""
    if abs(factor - 1.0) < 1e-3:
        return s
    h, w = s.depth_m.shape
    hc = int(round(h / factor))
    y0 = (h - hc) // 2

    def img(a: np.ndarray, interp: int) -> np.ndarray:
        return cv2.resize(a[y0:y0 + hc], (w, h), interpolation=interp)

    def K(k: np.ndarray) -> np.ndarray:
        k = k.copy()
        k[1, 2] -= y0
        k[1] *= h / hc
        return k

    return PosedSample(img(s.ref_rgb, cv2.INTER_LINEAR), [img(m, cv2.INTER_LINEAR) for m in s.meas_rgbs], K(s.K_ref),
                       [K(k) for k in s.K_meas], s.world_T_ref, s.world_T_meas, img(s.depth_m, cv2.INTER_NEAREST),
                       s.clean)
