"""A training run's settings (`mvdepth train`'s options); written to the run folder as config.json."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..synthetic.cameras import WIDE_BASELINE_SCALE
from .augment import AugmentConfig


@dataclass
class TrainConfig:
    out: Path
    data: list[Path] = field(default_factory=list)
    synthetic: int = 0
    iterations: int = 1_140_000
    batch_size: int = 8
    lr: float = 1e-4
    planes: int = 64
    width: float = 1.0
    size: tuple[int, int] = (320, 256)  # (width, height) in pixels
    init: Path | None = None
    resume: bool = False
    set_lr: float | None = None  # continue at this learning rate (a resumed run's final low-rate stage)
    val_fraction: float = 0.02
    val_max: int = 64
    precision: str = "fp32"
    device: str = "auto"
    workers: int = 1
    seed: int = 0
    checkpoint_every: int = 1000
    val_every: int = 1000
    plateau_after: int = 300_000
    patience: int = 3
    synthetic_meas: tuple[int, int] = (1, 3)
    repeats: int = 1
    synthetic_clean: float = 0.0  # share of generated samples rendered without sensor effects
    synthetic_wide: float = 0.0  # share of generated samples with synthetic_wide_scale x the baselines
    synthetic_wide_scale: float = WIDE_BASELINE_SCALE  # their baseline factor
    synthetic_gloss: float = 0.0  # share of generated samples with glossy surfaces (view-dependent reflections)
    synthetic_motion: float = 0.0  # share of generated samples rendered handheld (motion streaks, JPEG)
    cost_rank: int | None = None  # MVDepthNet(cost_rank=): planes mixed into r channels before conv1
    cost_images: str | None = None  # ModelSettings.cost_images; None: the --init checkpoint's, else "raw"
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    progress: bool = True
