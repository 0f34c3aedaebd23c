"""What a training run is made of before its first step: the process's place in a torchrun group,
its device, the data sets, and the initial model (fresh, or from --init, factored where asked)."""
from __future__ import annotations

import os
from dataclasses import asdict

import torch

from ..checkpoint import ModelSettings, load_model
from ..errors import MvdepthError
from ..model import MVDepthNet, factor_cost_input, scale_cost_input
from .config import TrainConfig
from .data import SampleConfig, SampleSet
from .sources import SYNTHETIC_VAL_SEED_OFFSET, SyntheticSource


def dist_info() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def pick_device(name: str, local_rank: int) -> torch.device:
    """auto|cpu|cuda -> the device (this process's GPU under torchrun); cuda without one is an error."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise MvdepthError("--device cuda: no CUDA device is available")
        return torch.device("cuda", local_rank)
    return torch.device(name)


def worker_init(_: int) -> None:
    """A data-loading worker computes on one thread (torch and OpenCV): the workers run side by side."""
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def datasets(cfg: TrainConfig, settings: ModelSettings) -> tuple[SampleSet, SampleSet]:
    """(training, validation) sample sets: the --data folders, else --synthetic scenes (a share held out)."""
    w, h = cfg.size
    scfg = SampleConfig(w, h, cfg.planes, settings.min_depth, settings.max_depth, settings.color_order, cfg.augment,
                        settings.mean, settings.std, settings.sampling, settings.cost_images)
    if cfg.data:
        from .real import real_datasets  # noqa: PLC0415 (reads folders only when asked)

        return real_datasets(cfg, scfg)
    if cfg.synthetic <= 0:
        raise MvdepthError("no training data: give --data FOLDER and/or --synthetic N")
    n_val = max(1, int(round(cfg.synthetic * cfg.val_fraction)))
    train = SampleSet(SyntheticSource(h, w, 0, cfg.synthetic_meas, clean_share=cfg.synthetic_clean,
                                      wide_share=cfg.synthetic_wide, wide_scale=cfg.synthetic_wide_scale,
                                      gloss_share=cfg.synthetic_gloss, motion_share=cfg.synthetic_motion),
                      cfg.synthetic - n_val, scfg, cfg.seed, repeats=cfg.repeats)
    val = SampleSet(SyntheticSource(h, w, SYNTHETIC_VAL_SEED_OFFSET, cfg.synthetic_meas,
                                    clean_share=cfg.synthetic_clean, wide_share=cfg.synthetic_wide,
                                    wide_scale=cfg.synthetic_wide_scale, gloss_share=cfg.synthetic_gloss,
                                    motion_share=cfg.synthetic_motion),
                    min(n_val, cfg.val_max),
                    scfg, cfg.seed, augment=False)
    return train, val


def cost_samples(cfg: TrainConfig, settings: ModelSettings, n_samples: int = 32,
                 every: int = 7) -> torch.Tensor:
    """(N, planes) per-pixel plane costs of the first `n_samples` training samples (every `every`-th
    pixel): what `factor_cost_input` takes its principal directions from."""
    train_set, _ = datasets(cfg, settings)
    rows = [train_set[(0, i * train_set.repeats)]["cost"].float().flatten(1).T[::every]
            for i in range(min(n_samples, len(train_set)))]
    return torch.cat(rows)


def initial_model(cfg: TrainConfig) -> tuple[MVDepthNet, ModelSettings]:
    """The network a run starts from and the settings it is saved with: fresh (initialised from torch's
    RNG, seeded by the caller), or `cfg.init`'s weights (not when resuming), factored to `cfg.cost_rank`
    from the training cost volumes where the checkpoint is unfactored."""
    w, h = cfg.size
    if w % 32 or h % 32:
        raise MvdepthError(f"--size {w}x{h}: width and height must be multiples of 32")
    settings = ModelSettings(width=cfg.width, n_planes=cfg.planes, net_width_px=w, net_height_px=h,
                             cost_rank=cfg.cost_rank, cost_images=cfg.cost_images or "raw")
    model = MVDepthNet(cfg.planes, cfg.width, cfg.cost_rank)
    if cfg.init is None or cfg.resume:
        return model, settings
    init_model, init_settings = load_model(cfg.init)
    if (init_settings.n_planes, init_settings.width) != (cfg.planes, cfg.width):
        raise MvdepthError(f"{cfg.init}: checkpoint has planes={init_settings.n_planes}, width={init_settings.width}; "
                           f"the run asks for planes={cfg.planes}, width={cfg.width}")
    init_costs = None  # the training volumes' plane costs under the checkpoint's settings, where needed
    if init_settings.cost_rank != cfg.cost_rank:
        if init_settings.cost_rank is not None or cfg.cost_rank is None:
            raise MvdepthError(f"{cfg.init}: checkpoint has cost_rank={init_settings.cost_rank}; the run asks for "
                               f"{cfg.cost_rank} (a factored network is not unfactored)")
        init_costs = cost_samples(cfg, init_settings)
        init_model = factor_cost_input(init_model, init_costs, cfg.cost_rank)
    cost_images = cfg.cost_images or init_settings.cost_images
    if cost_images != init_settings.cost_images:
        # a new cost input: scaled so that the entry convolution sees costs of the size it was trained on
        before = (init_costs if init_costs is not None else cost_samples(cfg, init_settings)).mean()
        after = cost_samples(cfg, ModelSettings(**{**asdict(init_settings), "cost_images": cost_images})).mean()
        init_model = scale_cost_input(init_model, float(before / after))
    model.load_state_dict(init_model.state_dict())
    return model, ModelSettings(**{**asdict(init_settings), "net_width_px": w, "net_height_px": h,
                                   "cost_rank": cfg.cost_rank, "cost_images": cost_images})
