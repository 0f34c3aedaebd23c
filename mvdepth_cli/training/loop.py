"""The training loop (paper sec. 6.1): Adam (0.9, 0.999), multi-scale L1 on inverse depth, lr halved
on validation plateaus, atomic checkpoints, exact resume, JSON-lines log, optional DDP (torchrun)."""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..atomic import atomic_path, write_text
from ..checkpoint import ModelSettings, load_model, save_model
from ..errors import MvdepthError
from ..model import MVDepthNet, factor_cost_input
from .augment import AugmentConfig
from .data import ResumableSampler, SampleConfig, SampleSet
from .loss import multiscale_l1
from .report import plot_loss_curves
from .sources import SYNTHETIC_VAL_SEED_OFFSET, SyntheticSource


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
    cost_rank: int | None = None  # MVDepthNet(cost_rank=): planes mixed into r channels before conv1
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    progress: bool = True


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def _device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise MvdepthError("--device cuda: no CUDA device is available")
        return torch.device("cuda", local_rank)
    return torch.device(name)


def _worker_init(_: int) -> None:
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def _datasets(cfg: TrainConfig, settings: ModelSettings) -> tuple[SampleSet, SampleSet]:
    w, h = cfg.size
    scfg = SampleConfig(w, h, cfg.planes, settings.min_depth, settings.max_depth, settings.color_order, cfg.augment,
                        settings.mean, settings.std, settings.sampling)
    if cfg.data:
        from .real import real_datasets  # noqa: PLC0415 (reads folders only when asked)

        return real_datasets(cfg, scfg)
    if cfg.synthetic <= 0:
        raise MvdepthError("no training data: give --data FOLDER and/or --synthetic N")
    n_val = max(1, int(round(cfg.synthetic * cfg.val_fraction)))
    train = SampleSet(SyntheticSource(h, w, 0, cfg.synthetic_meas, clean_share=cfg.synthetic_clean),
                      cfg.synthetic - n_val, scfg, cfg.seed, repeats=cfg.repeats)
    val = SampleSet(SyntheticSource(h, w, SYNTHETIC_VAL_SEED_OFFSET, cfg.synthetic_meas, clean_share=cfg.synthetic_clean),
                    min(n_val, cfg.val_max),
                    scfg, cfg.seed, augment=False)
    return train, val


def _cost_samples(cfg: TrainConfig, settings: ModelSettings, n_samples: int = 32,
                  every: int = 7) -> torch.Tensor:
    """(N, planes) per-pixel plane costs of the first `n_samples` training samples (every `every`-th
    pixel): what `factor_cost_input` takes its principal directions from."""
    train_set, _ = _datasets(cfg, settings)
    rows = [train_set[(0, i * train_set.repeats)]["cost"].float().flatten(1).T[::every]
            for i in range(min(n_samples, len(train_set)))]
    return torch.cat(rows)


def _log_until(log_path: Path, iteration: int) -> list[str]:
    """The lines of a run's log.jsonl up to and including `iteration` (a cut-off last line dropped)."""
    kept = []
    for line in log_path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and int(row.get("it", iteration + 1)) <= iteration:
            kept.append(line)
    return kept


def _save_state(path: Path, model: MVDepthNet, opt, sched, iteration: int, best: float, settings: ModelSettings,
                history: dict) -> None:
    state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "iteration": iteration, "best": best, "settings": asdict(settings),
             "torch_rng": torch.get_rng_state(), "history": history}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


@torch.no_grad()
def validate(model: MVDepthNet, val: list[dict[str, torch.Tensor]], device: torch.device, autocast_dtype) -> dict[str, float]:
    """Mean multi-scale loss and depth metrics (metrics.depth_metrics, averaged) on the validation set."""
    from ..metrics import depth_metrics, mean_metrics

    model.eval()
    losses, rows = [], []
    for item in val:
        ref = item["ref"][None].to(device).contiguous(memory_format=torch.channels_last)
        cost = item["cost"][None].to(device).float().contiguous(memory_format=torch.channels_last)
        gt = item["gt_inv"][None].to(device)
        with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            preds = model(ref, cost)
        losses.append(float(multiscale_l1(preds, gt)[0]))
        inv = preds[0][0, 0].float().cpu().numpy()
        g = gt[0, 0].cpu().numpy()
        rows.append(depth_metrics(1.0 / np.maximum(inv, 1e-6), np.where(g > 0, 1.0 / np.maximum(g, 1e-12), 0.0)))
    model.train()
    summary = mean_metrics(rows)
    return {"loss": float(np.mean(losses)), **{k: float(v) for k, v in summary.items()}}


def train(cfg: TrainConfig) -> Path:
    """Train (or resume) into cfg.out; returns the path of the best model (safetensors)."""
    rank, world, local_rank = _dist_info()
    device = _device(cfg.device, local_rank)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    out = Path(cfg.out)
    main_rank = rank == 0
    torch.manual_seed(cfg.seed)
    w, h = cfg.size
    if w % 32 or h % 32:
        raise MvdepthError(f"--size {w}x{h}: width and height must be multiples of 32")
    settings = ModelSettings(width=cfg.width, n_planes=cfg.planes, net_width_px=w, net_height_px=h,
                             cost_rank=cfg.cost_rank)
    model = MVDepthNet(cfg.planes, cfg.width, cfg.cost_rank)
    if cfg.init is not None and not cfg.resume:
        init_model, init_settings = load_model(cfg.init)
        if (init_settings.n_planes, init_settings.width) != (cfg.planes, cfg.width):
            raise MvdepthError(f"{cfg.init}: checkpoint has planes={init_settings.n_planes}, width={init_settings.width}; "
                               f"the run asks for planes={cfg.planes}, width={cfg.width}")
        if init_settings.cost_rank != cfg.cost_rank:
            if init_settings.cost_rank is not None or cfg.cost_rank is None:
                raise MvdepthError(f"{cfg.init}: checkpoint has cost_rank={init_settings.cost_rank}; the run asks for "
                                   f"{cfg.cost_rank} (a factored network is not unfactored)")
            init_model = factor_cost_input(init_model, _cost_samples(cfg, init_settings), cfg.cost_rank)
        model.load_state_dict(init_model.state_dict())
        settings = ModelSettings(**{**asdict(init_settings), "net_width_px": w, "net_height_px": h,
                                    "cost_rank": cfg.cost_rank})
    model = model.to(device).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=cfg.patience)
    iteration, best = 0, math.inf
    history: dict = {"train": [], "val": []}
    state_path = out / "last.pt"
    if cfg.resume:
        if not state_path.exists():
            raise MvdepthError(f"{state_path}: nothing to resume (no training state in {out})")
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        iteration, best, history = int(state["iteration"]), float(state["best"]), state["history"]
        settings = ModelSettings.from_dict(state["settings"])
        torch.set_rng_state(state["torch_rng"])
    for g in opt.param_groups:  # a resumed run keeps its learning rate unless given set_lr
        g.setdefault("initial_lr", cfg.lr)
        if cfg.set_lr is not None:
            g["lr"] = cfg.set_lr
    ddp_model = model
    if world > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None)

    train_set, val_set = _datasets(cfg, settings)
    if len(train_set) < world:  # before the run folder exists: a refused run leaves nothing behind
        held = f", {len(val_set)} held out for validation by --val-fraction {cfg.val_fraction:g}" if len(val_set) else ""
        raise MvdepthError(f"{len(train_set)} training samples{held}: too few to train"
                           f"{f' on {world} processes' if world > 1 else ''}; give more data or --synthetic "
                           "samples, or a smaller --val-fraction")
    if main_rank:
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    val_items = [val_set[i] for i in range(len(val_set))] if main_rank else []  # made once, reused
    sampler = ResumableSampler(len(train_set), cfg.seed, start=iteration * cfg.batch_size, rank=rank, world_size=world,
                               repeats=train_set.repeats, group=cfg.batch_size, interleave=max(1, cfg.workers))
    loader = DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.workers,
                        worker_init_fn=_worker_init if cfg.workers > 0 else None,
                        persistent_workers=cfg.workers > 0, prefetch_factor=4 if cfg.workers > 0 else None,
                        # fork after torch's OpenMP threads ran (the validation set) can hang the workers
                        multiprocessing_context="spawn" if cfg.workers > 0 else None,
                        pin_memory=device.type == "cuda")
    autocast_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(cfg.precision)
    log_path = out / "log.jsonl"
    if main_rank:
        write_text(out / "config.json", json.dumps({**asdict(cfg), "out": str(cfg.out), "data": [str(d) for d in cfg.data],
                                                     "init": str(cfg.init) if cfg.init else None, "world_size": world,
                                                     "settings": asdict(settings)}, indent=2, default=str))
    if main_rank and cfg.resume and log_path.exists():
        # a run stopped after its last checkpoint logged steps it will now redo: keep the log as it
        # stood at the checkpoint, so that a resumed run's log equals an uninterrupted one's
        write_text(log_path, "".join(line + "\n" for line in _log_until(log_path, iteration)))
    log = open(log_path, "a") if main_rank else None
    bar = tqdm(total=cfg.iterations, initial=iteration, disable=not (cfg.progress and main_rank), unit="it",
               dynamic_ncols=True)
    data_iter = iter(loader)
    wait_s = step_s = 0.0
    ddp_model.train()
    try:
        while iteration < cfg.iterations:
            t0 = time.perf_counter()
            batch = next(data_iter)
            t1 = time.perf_counter()
            ref = batch["ref"].to(device, non_blocking=True).contiguous(memory_format=torch.channels_last)
            cost = batch["cost"].to(device, non_blocking=True).float().contiguous(memory_format=torch.channels_last)
            gt = batch["gt_inv"].to(device, non_blocking=True)
            with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
                preds = ddp_model(ref, cost)
            loss, per_scale = multiscale_l1(preds, gt)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            iteration += 1
            loss_value, scale_values = float(loss.detach()), [float(x.detach()) for x in per_scale]
            t2 = time.perf_counter()
            wait_s, step_s = wait_s + (t1 - t0), step_s + (t2 - t0)
            if main_rank:
                sps = cfg.batch_size * world / max(t2 - t0, 1e-9)
                row = {"it": iteration, "loss": loss_value, "scales": scale_values,
                       "lr": opt.param_groups[0]["lr"], "samples_per_s": sps, "data_wait_share": wait_s / max(step_s, 1e-9)}
                log.write(json.dumps(row) + "\n")
                history["train"].append([iteration, loss_value])
                bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{row['lr']:.1e}", sps=f"{sps:.1f}",
                                wait=f"{row['data_wait_share']:.0%}")
            bar.update(1)
            last = iteration == cfg.iterations
            if iteration % cfg.val_every == 0 or last:
                metrics = validate(model, val_items, device, autocast_dtype) if main_rank else {}
                val_loss = torch.tensor([metrics.get("loss", 0.0)], dtype=torch.float64)
                if world > 1:
                    dist.broadcast(val_loss, 0)
                if iteration >= cfg.plateau_after:
                    sched.step(float(val_loss))
                if main_rank:
                    log.write(json.dumps({"it": iteration, "val": metrics}) + "\n")
                    log.flush()
                    history["val"].append([iteration, metrics["loss"]])
                    if metrics["loss"] < best:
                        best = metrics["loss"]
                        save_model(out / "best.safetensors", model, settings)
                    plot_loss_curves(history["train"], history["val"], out / "loss.png")
            if main_rank and (iteration % cfg.checkpoint_every == 0 or last):
                save_model(out / "checkpoints" / f"iter-{iteration:07d}.safetensors", model, settings)
                save_model(out / "last.safetensors", model, settings)
                _save_state(state_path, model, opt, sched, iteration, best, settings, history)
                log.flush()
        if world > 1:
            spread = _weight_spread(model)
            if main_rank:
                log.write(json.dumps({"it": iteration, "ddp_weight_spread": spread, "world_size": world}) + "\n")
    finally:
        bar.close()
        if log:
            log.close()
        if world > 1 and dist.is_initialized():
            dist.barrier()
    return out / "best.safetensors"


def _weight_spread(model: MVDepthNet) -> float:
    """Largest difference of any parameter between ranks (0 when DDP kept them in step)."""
    flat = torch.cat([p.detach().flatten().double() for p in model.parameters()])
    hi, lo = flat.clone(), flat.clone()
    dist.all_reduce(hi, dist.ReduceOp.MAX)
    dist.all_reduce(lo, dist.ReduceOp.MIN)
    return float((hi - lo).abs().max())
