"""Many sequences into one output folder, on one process or sharded over many: `run_sequences`.

Each sequence goes into `OUT/<name>/` exactly as `run_sequence(folder, OUT/<name>)` writes it; then
`OUT/summary.json` and `OUT/sequences.csv` (`sequences_report`) list every sequence with its
counts and metrics, and the means over sequences and over frames.

Under torchrun (RANK / WORLD_SIZE, a process group: Gloo on CPUs, NCCL on GPUs) or a Slurm job
(SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT, or SLURM_PROCID / SLURM_NTASKS; no process group),
every rank finds the same sequences, takes its share (`shares`: balanced by frame count,
deterministic) and uses GPU LOCAL_RANK where the device is a GPU. With a process group, rank 0
writes the merged summary once all ranks have finished; without one, the rank that finds every
sequence finished writes it (the last to finish), or a rerun does. Every frame is written
atomically and each sequence resumes by its own record (`sequence_resume`), so a rank that dies
leaves its sequences resumable, and rerunning the same command finishes only what is missing
(sequences found finished are not run again).
"""
from __future__ import annotations

import datetime
import os
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

from tqdm import tqdm

from .errors import MvdepthError
from .outputs import ensure_out_dir
from .methods import cost_options, far_guard_options, occlusion_options
from .predictor import Predictor
from .sequence import SequenceResult, run_sequence
from .sequence_plan import SUMMARY_JSON, SequenceConfig
from .sequence_report import model_info
from .sequences_find import find_sequences, shares, unique_names
from .sequences_report import SEQUENCES_CSV, Entry, merge_summary, sequence_done

__all__ = ["SEQUENCES_CSV", "SUMMARY_JSON", "Entry", "Launch", "MultiSequenceResult", "find_sequences",
           "launch_info", "run_sequences", "shares", "unique_names"]

GROUP_TIMEOUT = datetime.timedelta(days=7)  # ranks done early wait for the others at the end


@dataclass(frozen=True)
class Launch:
    """Which share this process runs: rank of world_size, the GPU (local_rank) and whether a
    torch.distributed process group joins the ranks (torchrun) or none does (Slurm, given)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    group: bool = False
    source: str = "single process"


@dataclass
class MultiSequenceResult:
    """What `run_sequences` did. entries: every folder found (sequences and those skipped);
    mine: the names of this rank's share; results: the `SequenceResult` of each sequence this
    process ran (not those found finished); summary: OUT/summary.json's contents when this process
    wrote it (None when other ranks' sequences were not finished yet); failed: {name: why} of the
    sequences not finished (on all ranks where the summary was written)."""

    out_dir: Path
    launch: Launch
    entries: list[Entry]
    mine: list[str]
    results: dict[str, SequenceResult] = field(default_factory=dict)
    summary: dict | None = None
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def merged(self) -> bool:
        return self.summary is not None

    @property
    def skipped(self) -> list[tuple[str, str]]:
        """(folder, why) of the folders that are not sequences."""
        return [(e.folder, e.reason) for e in self.entries if e.reason is not None]


def launch_info(rank: int | None = None, world_size: int | None = None) -> Launch:
    """This process's place among the ranks: given, else torchrun's RANK / WORLD_SIZE / LOCAL_RANK
    (a process group where MASTER_ADDR is set), else a Slurm array (task id - min) / step of
    SLURM_ARRAY_TASK_COUNT, else Slurm tasks (SLURM_PROCID of SLURM_NTASKS), else rank 0 of 1."""
    env = os.environ
    if rank is not None or world_size is not None:
        launch = Launch(rank or 0, world_size or 1, int(env.get("LOCAL_RANK", "0")), False, "given")
    elif "WORLD_SIZE" in env and "RANK" in env:  # torchrun's variables, as `mvdepth train` reads them
        world = int(env["WORLD_SIZE"])
        launch = Launch(int(env["RANK"]), world, int(env.get("LOCAL_RANK", "0")), world > 1 and "MASTER_ADDR" in env,
                        "RANK/WORLD_SIZE")
    elif "SLURM_ARRAY_TASK_ID" in env and "SLURM_ARRAY_TASK_COUNT" in env:
        first, step = int(env.get("SLURM_ARRAY_TASK_MIN", "0")), int(env.get("SLURM_ARRAY_TASK_STEP", "1") or 1)
        launch = Launch((int(env["SLURM_ARRAY_TASK_ID"]) - first) // step, int(env["SLURM_ARRAY_TASK_COUNT"]),
                        0, False, "Slurm array")
    elif "SLURM_PROCID" in env and "SLURM_NTASKS" in env:
        launch = Launch(int(env["SLURM_PROCID"]), int(env["SLURM_NTASKS"]), int(env.get("SLURM_LOCALID", "0")),
                        False, "Slurm tasks")
    else:
        launch = Launch()
    if not 0 <= launch.rank < launch.world_size:
        raise MvdepthError(f"rank {launch.rank} is outside a world of {launch.world_size} processes ({launch.source})")
    return launch


def _predictor(config: SequenceConfig, launch: Launch) -> tuple[Predictor, SequenceConfig, dict]:
    """One predictor for this rank's sequences (GPU LOCAL_RANK for a GPU device); the config with
    the weights named so that the files record the model as a run of its own would; its model info."""
    import torch

    device = config.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        device = f"cuda:{launch.local_rank}"  # no CUDA: the predictor's one-line error
    predictor = Predictor(weights=config.weights, device=device, precision=config.precision, method=config.method,
                          **cost_options(config.method, config.cost),
                          **occlusion_options(config.method, config.occlusions),
                          **far_guard_options(config.method, config.far_guard))
    if config.weights is None and predictor.weights_path is not None:  # a method that runs the network
        config = replace(config, weights=predictor.weights_path)
    return predictor, config, model_info(predictor)


def _init_group(launch: Launch, device: str) -> bool:
    """Join torchrun's process group (Gloo on a CPU, NCCL on a GPU) -> whether this call made it."""
    import torch
    import torch.distributed as dist

    if not launch.group or dist.is_initialized():
        return False
    if device.startswith("cuda"):
        torch.cuda.set_device(launch.local_rank)
    dist.init_process_group("nccl" if device.startswith("cuda") else "gloo", timeout=GROUP_TIMEOUT)
    return True


def run_sequences(folders: Iterable[str | Path], out_dir: str | Path, config: SequenceConfig | None = None, *,
                  recursive: bool = False, rank: int | None = None, world_size: int | None = None,
                  log: Callable[[str], None] | None = None, **settings: object) -> MultiSequenceResult:
    """Every sequence of `folders` (with `recursive`, the sequence folders found below them) into
    `out_dir/<name>/`, this rank's share of them (`launch_info`: rank / world_size as given, else
    from the launcher), then OUT/summary.json and OUT/sequences.csv once all are finished (see the
    module docstring). config / settings: as `run_sequence`'s, for every sequence. log: the notes,
    one line per finished sequence and the result. A sequence whose run fails (a bad file) is
    listed as failed with its one-line error and the others go on."""
    config = replace(config or SequenceConfig(), **settings)
    config.check()
    say = log or (lambda _msg: None)
    launch = launch_info(rank, world_size)
    out = ensure_out_dir(Path(out_dir))
    entries = find_sequences(folders, config, recursive, out)
    runnable = [e for e in entries if e.reason is None]
    mine = [runnable[i] for i in shares([e.frames for e in runnable], launch.world_size)[launch.rank]]
    who = f"rank {launch.rank} of {launch.world_size} ({launch.source})" if launch.world_size > 1 else ""
    if who:
        say(f"{who}: {len(mine)} of {len(runnable)} sequences, {sum(e.frames for e in mine)} frames")
    predictor, config, model = _predictor(config, launch)
    made_group = _init_group(launch, str(predictor.device))
    try:
        results, failed = _run_share(mine, out, config, predictor, model, launch, say)
        done = _finish(entries, out, config, model, launch, failed, [e.name for e in mine], say)
        done.results = results
        return done
    finally:
        if made_group:
            import torch.distributed as dist

            dist.destroy_process_group()


def _run_share(mine: list[Entry], out: Path, config: SequenceConfig, predictor: Predictor, model: dict,
               launch: Launch, say: Callable[[str], None]) -> tuple[dict[str, SequenceResult], dict[str, str]]:
    """This rank's sequences, one after the other, under one progress bar -> (the results of those
    run, {name: why} of those not finished: failed, or stopped by max_frames)."""
    failed: dict[str, str] = {}
    results: dict[str, SequenceResult] = {}
    tag = f"[rank {launch.rank}] " if launch.world_size > 1 else ""
    bar = tqdm(total=sum(e.frames for e in mine), unit="frame", desc=f"rank {launch.rank}", position=launch.rank,
               disable=not config.progress, file=sys.stderr, dynamic_ncols=True)
    show = (lambda msg: bar.write(msg, file=sys.stderr)) if config.progress else say
    try:
        done_frames = 0
        for entry in mine:
            seq_out = out / entry.name
            if config.resume and sequence_done(seq_out, entry, config.settings(), model):
                show(f"{tag}{entry.name}: already finished")
            else:
                try:
                    result = run_sequence(entry.folder, seq_out, replace(config, progress=False), predictor=predictor,
                                          log=lambda msg, n=entry.name: show(f"{tag}{n}: {msg}"),
                                          on_frame=lambda: bar.update(1))
                except MvdepthError as e:
                    failed[entry.name] = str(e)
                    show(f"{tag}{entry.name}: failed: {e}")
                else:
                    results[entry.name] = result
                    if not result.complete:
                        failed[entry.name] = "stopped before its end (max_frames): rerun to finish it"
                    counts, fps = result.summary.get("counts", {}), result.timing.get("frames_per_second")
                    show(f"{tag}{entry.name}: " + (f"{counts['processed']} of {counts['frames']} frames processed, "
                                                   f"{len(result.skipped)} skipped, {fps or 0:.2f} frames/s"
                                                   if result.complete else "stopped before its end"))
            done_frames += entry.frames
            bar.update(done_frames - bar.n)
    finally:
        bar.close()
    return results, failed


def _finish(entries: list[Entry], out: Path, config: SequenceConfig, model: dict, launch: Launch,
            failed: dict[str, str], mine: list[str], say: Callable[[str], None]) -> MultiSequenceResult:
    """Merge once every rank has finished: with a process group, rank 0 after all ranks' failures
    are gathered; without one, whichever finds every sequence finished (or a single process)."""
    result = MultiSequenceResult(out, launch, entries, mine, failed=dict(failed))
    if not launch.group:
        return _merge(result, config, model, say)
    import torch.distributed as dist

    gathered: list[dict[str, str] | None] = [None] * launch.world_size
    dist.all_gather_object(gathered, failed)
    result.failed = {k: v for part in gathered for k, v in (part or {}).items()}
    if launch.rank == 0:
        _merge(result, config, model, say)
    dist.barrier()  # no rank ends (and makes torchrun stop the others) before the summary is written
    return result


def _merge(result: MultiSequenceResult, config: SequenceConfig, model: dict,
           say: Callable[[str], None]) -> MultiSequenceResult:
    """Write the merged summary unless, without a process group, other ranks are not finished."""
    launch, entries, out = result.launch, result.entries, result.out_dir
    unfinished = [e.name for e in entries if e.reason is None and e.name not in result.failed
                  and not sequence_done(out / e.name, e, config.settings(), model)]
    if unfinished and not launch.group and launch.world_size > 1:
        say(f"{len(unfinished)} sequences of other ranks are not finished yet ({', '.join(unfinished[:5])}"
            f"{', ...' if len(unfinished) > 5 else ''}): the last rank to finish writes {out / SUMMARY_JSON} "
            "(or rerun the same command)")
        return result
    for name in unfinished:  # a single process or a process group: every rank has ended
        result.failed.setdefault(name, "not finished: rerun the same command")
    result.summary = merge_summary(out, entries, config.settings(), model, result.failed)
    return result
