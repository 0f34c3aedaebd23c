"""The training loop (paper sec. 6.1): Adam (0.9, 0.999), multi-scale L1 on inverse depth, lr halved
on validation plateaus, atomic checkpoints, exact resume, JSON-lines log, optional DDP (torchrun).

`train` in parts: `_start` (devices, model, optimiser, resume), `_data` (sample sets and loader),
`_write_config`, then per iteration `_step`, `_log_step`, `_validate` and `_checkpoint`."""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..atomic import write_text
from ..checkpoint import ModelSettings, save_model
from ..errors import MvdepthError
from ..model import MVDepthNet
from .config import TrainConfig
from .data import ResumableSampler
from .loss import multiscale_l1
from .prepare import datasets, dist_info, initial_model, pick_device, worker_init
from .report import plot_loss_curves
from .state import LOG_FILE, STATE_FILE, load_state, save_state, trim_log

# the names this module had before its parts moved (`sequences` takes the first two)
_dist_info, _device, _worker_init = dist_info, pick_device, worker_init

__all__ = ["TrainConfig", "train", "validate"]


@dataclass
class _Run:
    """A run in progress: its place in a torchrun group, the model and its optimiser, and the state
    `state.save_state` keeps (iteration, best validation loss, history)."""
    cfg: TrainConfig
    rank: int
    world: int
    local_rank: int
    device: torch.device
    model: MVDepthNet
    ddp_model: torch.nn.Module
    settings: ModelSettings
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.ReduceLROnPlateau
    iteration: int = 0
    best: float = math.inf
    history: dict = field(default_factory=lambda: {"train": [], "val": []})

    @property
    def main(self) -> bool:
        """Whether this process writes the run folder (rank 0)."""
        return self.rank == 0

    @property
    def out(self) -> Path:
        return Path(self.cfg.out)

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.cfg.precision)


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
    run = _start(cfg)
    loader, val_items = _data(run)
    if run.main:
        _write_config(run)
    log = open(run.out / LOG_FILE, "a") if run.main else None
    bar = tqdm(total=cfg.iterations, initial=run.iteration, disable=not (cfg.progress and run.main), unit="it",
               dynamic_ncols=True)
    data_iter = iter(loader)
    wait_s = step_s = 0.0
    run.ddp_model.train()
    try:
        while run.iteration < cfg.iterations:
            t0 = time.perf_counter()
            batch = next(data_iter)
            t1 = time.perf_counter()
            loss_value, scale_values = _step(run, batch)
            t2 = time.perf_counter()
            wait_s, step_s = wait_s + (t1 - t0), step_s + (t2 - t0)
            if run.main:
                _log_step(run, log, bar, loss_value, scale_values, t2 - t0, wait_s / max(step_s, 1e-9))
            bar.update(1)
            last = run.iteration == cfg.iterations
            if run.iteration % cfg.val_every == 0 or last:
                _validate(run, val_items, log)
            if run.main and (run.iteration % cfg.checkpoint_every == 0 or last):
                _checkpoint(run, log)
        if run.world > 1:
            spread = _weight_spread(run.model)
            if run.main:
                log.write(json.dumps({"it": run.iteration, "ddp_weight_spread": spread, "world_size": run.world}) + "\n")
    finally:
        bar.close()
        if log:
            log.close()
        if run.world > 1 and dist.is_initialized():
            dist.barrier()
    return run.out / "best.safetensors"


def _start(cfg: TrainConfig) -> _Run:
    """The process group (under torchrun), the device, the seeded model (`prepare.initial_model`), the
    optimiser and plateau schedule, and the resume state of `cfg.out` where `cfg.resume`."""
    rank, world, local_rank = dist_info()
    device = pick_device(cfg.device, local_rank)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    torch.manual_seed(cfg.seed)
    model, settings = initial_model(cfg)
    model = model.to(device).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=cfg.patience)
    run = _Run(cfg, rank, world, local_rank, device, model, model, settings, opt, sched)
    if cfg.resume:
        run.iteration, run.best, run.history, run.settings = load_state(run.out / STATE_FILE, model, opt, sched)
    for g in opt.param_groups:  # a resumed run keeps its learning rate unless given set_lr
        g.setdefault("initial_lr", cfg.lr)
        if cfg.set_lr is not None:
            g["lr"] = cfg.set_lr
    if world > 1:
        run.ddp_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.type == "cuda" else None)
    return run


def _data(run: _Run) -> tuple[DataLoader, list[dict[str, torch.Tensor]]]:
    """The training loader (a `ResumableSampler` from the run's iteration on) and the validation
    samples (made once, on rank 0). Too few samples is refused before the run folder exists."""
    cfg, world = run.cfg, run.world
    train_set, val_set = datasets(cfg, run.settings)
    if len(train_set) < world:  # before the run folder exists: a refused run leaves nothing behind
        held = f", {len(val_set)} held out for validation by --val-fraction {cfg.val_fraction:g}" if len(val_set) else ""
        raise MvdepthError(f"{len(train_set)} training samples{held}: too few to train"
                           f"{f' on {world} processes' if world > 1 else ''}; give more data or --synthetic "
                           "samples, or a smaller --val-fraction")
    if run.main:
        (run.out / "checkpoints").mkdir(parents=True, exist_ok=True)
    val_items = [val_set[i] for i in range(len(val_set))] if run.main else []  # made once, reused
    sampler = ResumableSampler(len(train_set), cfg.seed, start=run.iteration * cfg.batch_size, rank=run.rank,
                               world_size=world, repeats=train_set.repeats, group=cfg.batch_size,
                               interleave=max(1, cfg.workers))
    loader = DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.workers,
                        worker_init_fn=worker_init if cfg.workers > 0 else None,
                        persistent_workers=cfg.workers > 0, prefetch_factor=4 if cfg.workers > 0 else None,
                        # fork after torch's OpenMP threads ran (the validation set) can hang the workers
                        multiprocessing_context="spawn" if cfg.workers > 0 else None,
                        pin_memory=run.device.type == "cuda")
    return loader, val_items


def _write_config(run: _Run) -> None:
    """config.json (the settings, the world size, the model settings) and, resuming, the log cut back
    to the checkpoint (`state.trim_log`)."""
    cfg = run.cfg
    write_text(run.out / "config.json", json.dumps({**asdict(cfg), "out": str(cfg.out), "data": [str(d) for d in cfg.data],
                                                    "init": str(cfg.init) if cfg.init else None, "world_size": run.world,
                                                    "settings": asdict(run.settings)}, indent=2, default=str))
    if cfg.resume:
        trim_log(run.out / LOG_FILE, run.iteration)


def _step(run: _Run, batch: dict[str, torch.Tensor]) -> tuple[float, list[float]]:
    """One optimiser step on a batch -> (loss, per-scale losses); counts the iteration."""
    device = run.device
    ref = batch["ref"].to(device, non_blocking=True).contiguous(memory_format=torch.channels_last)
    cost = batch["cost"].to(device, non_blocking=True).float().contiguous(memory_format=torch.channels_last)
    gt = batch["gt_inv"].to(device, non_blocking=True)
    with torch.autocast(device.type, dtype=run.autocast_dtype, enabled=run.autocast_dtype is not None):
        preds = run.ddp_model(ref, cost)
    loss, per_scale = multiscale_l1(preds, gt)
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    run.opt.step()
    run.iteration += 1
    return float(loss.detach()), [float(x.detach()) for x in per_scale]


def _log_step(run: _Run, log: IO[str], bar: tqdm, loss_value: float, scale_values: list[float], step_s: float,
              wait_share: float) -> None:
    """The step's log.jsonl row (loss, scales, lr, samples/s, the share of time spent waiting for
    data), its loss in the history and on the progress bar."""
    sps = run.cfg.batch_size * run.world / max(step_s, 1e-9)
    row = {"it": run.iteration, "loss": loss_value, "scales": scale_values,
           "lr": run.opt.param_groups[0]["lr"], "samples_per_s": sps, "data_wait_share": wait_share}
    log.write(json.dumps(row) + "\n")
    run.history["train"].append([run.iteration, loss_value])
    bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{row['lr']:.1e}", sps=f"{sps:.1f}",
                    wait=f"{row['data_wait_share']:.0%}")


def _validate(run: _Run, val_items: list[dict[str, torch.Tensor]], log: IO[str] | None) -> None:
    """Validation on rank 0, its loss shared with every rank for the plateau schedule; rank 0 logs
    it, keeps best.safetensors and redraws loss.png."""
    metrics = validate(run.model, val_items, run.device, run.autocast_dtype) if run.main else {}
    val_loss = torch.tensor([metrics.get("loss", 0.0)], dtype=torch.float64)
    if run.world > 1:
        dist.broadcast(val_loss, 0)
    if run.iteration >= run.cfg.plateau_after:
        run.sched.step(float(val_loss))
    if not run.main:
        return
    log.write(json.dumps({"it": run.iteration, "val": metrics}) + "\n")
    log.flush()
    run.history["val"].append([run.iteration, metrics["loss"]])
    if metrics["loss"] < run.best:
        run.best = metrics["loss"]
        save_model(run.out / "best.safetensors", run.model, run.settings)
    plot_loss_curves(run.history["train"], run.history["val"], run.out / "loss.png")


def _checkpoint(run: _Run, log: IO[str]) -> None:
    """checkpoints/iter-N.safetensors, last.safetensors and the resume state."""
    out = run.out
    save_model(out / "checkpoints" / f"iter-{run.iteration:07d}.safetensors", run.model, run.settings)
    save_model(out / "last.safetensors", run.model, run.settings)
    save_state(out / STATE_FILE, run.model, run.opt, run.sched, run.iteration, run.best, run.settings, run.history)
    log.flush()


def _weight_spread(model: MVDepthNet) -> float:
    """Largest difference of any parameter between ranks (0 when DDP kept them in step)."""
    flat = torch.cat([p.detach().flatten().double() for p in model.parameters()])
    hi, lo = flat.clone(), flat.clone()
    dist.all_reduce(hi, dist.ReduceOp.MAX)
    dist.all_reduce(lo, dist.ReduceOp.MIN)
    return float((hi - lo).abs().max())
