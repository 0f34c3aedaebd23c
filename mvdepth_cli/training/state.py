"""A run's resume state (`last.pt`: model, optimiser, scheduler, iteration, best validation loss,
settings, torch's RNG, loss history), written atomically, and its log cut back to a checkpoint."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import torch

from ..atomic import atomic_path, write_text
from ..checkpoint import ModelSettings
from ..errors import MvdepthError
from ..model import MVDepthNet

STATE_FILE = "last.pt"
LOG_FILE = "log.jsonl"


def save_state(path: Path, model: MVDepthNet, opt: torch.optim.Optimizer, sched, iteration: int, best: float,
               settings: ModelSettings, history: dict) -> None:
    """Everything `load_state` needs to go on exactly where the run stands, written atomically."""
    state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "iteration": iteration, "best": best, "settings": asdict(settings),
             "torch_rng": torch.get_rng_state(), "history": history}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_state(path: Path, model: MVDepthNet, opt: torch.optim.Optimizer,
               sched) -> tuple[int, float, dict, ModelSettings]:
    """Load a `save_state` file into model, optimiser and scheduler and restore torch's RNG ->
    (iteration, best validation loss, history, settings)."""
    if not path.exists():
        raise MvdepthError(f"{path}: nothing to resume (no training state in {path.parent})")
    state = torch.load(path, map_location="cpu", weights_only=True)
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["torch_rng"])
    return int(state["iteration"]), float(state["best"]), state["history"], ModelSettings.from_dict(state["settings"])


def log_until(log_path: Path, iteration: int) -> list[str]:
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


def trim_log(log_path: Path, iteration: int) -> None:
    """A run stopped after its last checkpoint logged steps it will now redo: keep the log as it stood
    at the checkpoint, so that a resumed run's log equals an uninterrupted one's."""
    if log_path.exists():
        write_text(log_path, "".join(line + "\n" for line in log_until(log_path, iteration)))
