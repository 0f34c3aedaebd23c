"""`mvdepth train`: a thin wrapper over `mvdepth_cli.training.loop.train`."""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import click

from ..errors import MvdepthError, MvdepthWarning, file_error
from ..training.augment import AugmentConfig


def parse_size(value: str) -> tuple[int, int]:
    """'320x256' -> (320, 256)."""
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"'{value}' is not WIDTHxHEIGHT (e.g. 320x256)") from None
    if w <= 0 or h <= 0 or w % 32 or h % 32:
        raise click.BadParameter(f"'{value}': width and height must be positive multiples of 32")
    return w, h


def _finite(ctx: click.Context, param: click.Parameter, value: float) -> float:
    if not math.isfinite(value):
        raise click.BadParameter(f"{value} is not a finite number")
    return value


def _finite_or_none(ctx: click.Context, param: click.Parameter, value: float | None) -> float | None:
    return None if value is None else _finite(ctx, param, value)


RUN_FILES = ("last.pt", "last.safetensors", "best.safetensors", "config.json", "log.jsonl", "loss.png")


def run_files(out: Path) -> list[Path]:
    """The files of a training run in `out` (its state, models, config, log, curve and checkpoints)."""
    found = [out / name for name in RUN_FILES if (out / name).is_file()]
    checkpoints = out / "checkpoints"
    return found + (sorted(checkpoints.glob("iter-*.safetensors")) if checkpoints.is_dir() else [])


def check_before_writing(data: list[Path], synthetic: int, init: Path | None, out: Path, resume: bool,
                         planes: int, width: float, cost_rank: int | None = None, overwrite: bool = False) -> None:
    """Refuse bad inputs before the run folder is made: no data, --synthetic without scikit-image,
    --init weights that cannot be read or do not fit the network asked for, a --resume state that
    cannot be read, --data folders that cannot be read, have no ground-truth depth or hold a bad
    image or depth file (headers checked),
    and a run folder that already holds a run unless it is resumed or `overwrite` is given.
    The folders' warnings (poses that look like millimetres, a static camera) are given here."""
    from ..checkpoint import load_model, read_torch_file
    from ..datasets import open_sequence

    if not data and synthetic <= 0:
        raise MvdepthError("no training data: give --data FOLDER and/or --synthetic N")
    if synthetic > 0:
        from ..synthetic.textures import check_photos_available

        check_photos_available()  # here, not in a data-loading worker
    existing = next(p for p in (out, *out.absolute().parents) if p.exists())
    if not existing.is_dir():
        raise file_error(out, f"cannot create the run folder: {existing} is not a folder")
    if resume and overwrite:
        raise MvdepthError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    if not resume and not overwrite and (found := run_files(out)):
        raise file_error(out, f"already holds a training run ({len(found)} files, e.g. {found[0].name}): give --resume "
                              "to continue it, another --out, or --overwrite to replace it")
    if init is not None and not resume:
        _, settings = load_model(init)
        if (settings.n_planes, settings.width) != (planes, width):
            raise file_error(init, f"checkpoint has planes={settings.n_planes}, width={settings.width}; the run "
                                   f"asks for planes={planes}, width={width} (give --planes and --width to match)")
        if settings.cost_rank is not None and settings.cost_rank != cost_rank:
            raise file_error(init, f"checkpoint has cost_rank={settings.cost_rank}; the run asks for {cost_rank} "
                                   f"(give --cost-rank {settings.cost_rank}: a factored network is not unfactored)")
    if resume:
        state_path = out / "last.pt"
        if not state_path.is_file():
            raise file_error(state_path, f"nothing to resume (no training state in {out})")
        if "model" not in read_torch_file(state_path):  # readable, no pickled code, and holds a model
            raise file_error(state_path, "not a training state of mvdepth (it holds no 'model')")
    for folder in data:
        seq = open_sequence(folder)
        for message in seq.warnings:  # millimetre-looking poses, a static camera
            warnings.warn(message, MvdepthWarning, stacklevel=2)
        with_depth = [i for i, f in enumerate(seq.frames) if f.depth_path is not None]
        if not with_depth:
            raise MvdepthError(f"{folder}: no ground-truth depth, so it cannot be used for training")
        seq.check_files(range(len(seq)), with_depth)


# what a run is made of: on --resume these come from the run's config.json; given on the command
# line with another value they are refused (--iterations, --set-lr, --precision, --device, --workers,
# --checkpoint-every, --val-every and --quiet may change)
# and these, on --resume, keep the run's values unless given again (a resumed run checkpoints and
# validates as it did)
KEPT_ON_RESUME = ("checkpoint_every", "val_every")
FIXED_ON_RESUME = ("data", "synthetic", "batch_size", "lr", "planes", "width", "size", "val_fraction", "val_max",
                   "seed", "plateau_after", "patience", "synthetic_meas", "repeats", "synthetic_clean",
                   "synthetic_wide", "synthetic_wide_scale", "synthetic_gloss", "synthetic_motion", "cost_rank",
                   "cost_images")
AUGMENT_FLAGS = {"no_photometric": "photometric", "no_depth_range": "depth_range", "no_flip": "flips",
                 "no_zoom": "zoom"}


def _comparable(name: str, value):
    if name == "data":
        return tuple(str(Path(v)) for v in value)
    if isinstance(value, (list, tuple)):
        return tuple(value)
    return value


def resume_options(out: Path, given: dict, explicit: set[str]) -> dict:
    """The options of the run in `out` (its config.json) for the names of FIXED_ON_RESUME and the
    augmentation flags, `given` where the run has no record; refuses any given on the command line
    (`explicit`) with another value, naming each. KEPT_ON_RESUME's: the run's unless `explicit`."""
    config_path = out / "config.json"
    if not config_path.is_file():
        return given
    try:
        saved = json.loads(config_path.read_text())
    except (OSError, ValueError) as e:
        raise file_error(config_path, f"cannot be read as the run's options ({e})") from None
    chosen, conflicts = dict(given), []
    recorded = {name: saved[name] for name in FIXED_ON_RESUME if name in saved}
    recorded.update({flag: not saved["augment"][key] for flag, key in AUGMENT_FLAGS.items()
                     if key in saved.get("augment", {})})
    if "pose_noise" in saved.get("augment", {}):
        recorded["pose_noise"] = saved["augment"]["pose_noise"]
    for name in KEPT_ON_RESUME:
        if name in saved and name in given and name not in explicit:
            chosen[name] = saved[name]
    for name, value in recorded.items():
        if name == "data":
            value = [Path(v) for v in value]
        elif isinstance(value, list):
            value = tuple(value)
        if name in explicit and _comparable(name, given[name]) != _comparable(name, value):
            flag = "--" + name.replace("_", "-")
            conflicts.append(f"{flag} {given[name]!r} (the run has {value!r})")
        chosen[name] = value
    if conflicts:
        raise file_error(out, "--resume continues the run as it was made, but " + "; ".join(conflicts) +
                         ": drop them, or start another run (a new --out); --set-lr changes the learning rate")
    return chosen


def _range(value: str) -> tuple[int, int]:
    try:
        lo, _, hi = value.partition("-")
        r = (int(lo), int(hi or lo))
    except ValueError:
        raise click.BadParameter(f"'{value}' is not N or N-M") from None
    if r[0] < 1 or r[1] < r[0]:
        raise click.BadParameter(f"'{value}': need 1 <= N <= M")
    return r


@click.command("train")
@click.option("--data", "data", multiple=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A posed RGB-D folder with ground-truth depth (TUM, 7-Scenes, DeepVideoMVS/ScanNet, folder); repeatable.")
@click.option("--synthetic", type=click.IntRange(min=0), default=0, show_default=True,
              help="Add N procedurally generated samples (made on the fly, seeded).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path), help="Run folder.")
@click.option("--iterations", type=click.IntRange(min=1), default=1_140_000, show_default=True)
@click.option("--batch-size", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=1e-4, show_default=True, callback=_finite)
@click.option("--planes", type=click.IntRange(min=2), default=64, show_default=True)
@click.option("--width", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True, callback=_finite,
              help="Channel-count multiplier (1.0 = the paper's network).")
@click.option("--size", type=str, default="320x256", show_default=True, callback=lambda c, p, v: parse_size(v),
              help="Network input WIDTHxHEIGHT (multiples of 32).")
@click.option("--init", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Start from these weights (project checkpoint or the authors' opensource_model.pth.tar).")
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly where it stopped.")
@click.option("--overwrite", is_flag=True,
              help="Replace a run already in --out (its state, models, log and checkpoints are deleted first).")
@click.option("--set-lr", type=click.FloatRange(min=0, min_open=True), default=None, callback=_finite_or_none,
              help="Continue at this learning rate (with --resume: a final low-rate stage; the plateau rule goes on "
                   "from it).")
@click.option("--val-fraction", type=click.FloatRange(0, 1, max_open=True), default=0.02, show_default=True)
@click.option("--val-max", type=click.IntRange(min=1), default=64, show_default=True, help="At most this many validation samples.")
@click.option("--precision", type=click.Choice(["fp32", "bf16", "fp16"]), default="fp32", show_default=True,
              help="Autocast precision (bf16 is several times faster on CPUs with AMX).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--workers", type=click.IntRange(min=0), default=1, show_default=True, help="Data-loading worker processes.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=1000, show_default=True)
@click.option("--val-every", type=click.IntRange(min=1), default=1000, show_default=True)
@click.option("--plateau-after", type=click.IntRange(min=0), default=300_000, show_default=True,
              help="Hold the learning rate this many iterations, then halve it on validation plateaus.")
@click.option("--patience", type=click.IntRange(min=0), default=3, show_default=True, help="Validations without improvement before halving.")
@click.option("--synthetic-meas", type=str, default="1-3", show_default=True, callback=lambda c, p, v: _range(v),
              help="Measurement frames per synthetic sample, N or N-M.")
@click.option("--repeats", type=click.IntRange(min=1), default=1, show_default=True,
              help="Augment each generated/loaded scene this many ways (divides the data cost by it).")
@click.option("--synthetic-clean", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Share of generated samples rendered without noise, blur, vignetting or exposure change "
                   "(and left out of photometric augmentation): teaches precision where photometry is good.")
@click.option("--synthetic-wide", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Share of generated samples with --synthetic-wide-scale times the baselines (several pixels "
                   "of image motion between neighbouring planes, as stereo rigs and long lenses give).")
# default: synthetic.WIDE_BASELINE_SCALE, not imported here (it would load the generator at every start)
@click.option("--synthetic-wide-scale", type=click.FloatRange(min=1.0), default=3.0, show_default=True,
              help="The baseline factor of the --synthetic-wide samples.")
@click.option("--synthetic-gloss", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Share of generated samples with half their surfaces glossy (reflections of lights that match "
                   "behind the surface, as on cabinets and polished floors).")
@click.option("--synthetic-motion", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Share of generated samples rendered as a handheld camera records them: each frame with a "
                   "motion streak of its own (up to 4 px per 320 px of width) and stored as JPEG (quality 70-95). "
                   "Clean samples stay clean.")
@click.option("--cost-rank", type=click.IntRange(min=1), default=None,
              help="Mix the cost volume's planes into this many channels (a 1x1 convolution) before the 7x7 entry "
                   "convolution: ~40 %% fewer FLOPs at 16. With --init of an unfactored checkpoint, starts from its "
                   "weights factored by the principal directions of the training cost volumes.")
@click.option("--cost-images", type=click.Choice(["raw", "contrast"]), default=None,
              help="What the network's cost volume differences: the normalised images as they are (the paper's), "
                   "or their local contrast (what the hybrid matches; gain and offset changes cancel). Default: "
                   "the --init checkpoint's, else raw. A change from the --init's starts from its weights with "
                   "the cost input scaled to the new volume's mean.")
@click.option("--pose-noise", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Share of samples whose measurement poses carry a tracker's error when the cost volume is "
                   "built (sigmas up to 0.6 degrees and 15 mm per axis, drawn per sample; the images stay those of "
                   "the true poses): teaches the network the poses of SLAM and VIO systems.")
@click.option("--no-photometric", is_flag=True, help="Switch off photometric augmentation.")
@click.option("--no-depth-range", is_flag=True, help="Switch off depth-range augmentation.")
@click.option("--no-flip", is_flag=True, help="Switch off flip augmentation.")
@click.option("--no-zoom", is_flag=True, help="Switch off zoom augmentation.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def command(data, synthetic, out, iterations, batch_size, lr, planes, width, size, init, resume, overwrite, set_lr,
            val_fraction, val_max,
            precision, device, workers, seed, checkpoint_every, val_every, plateau_after, patience, synthetic_meas, repeats,
            synthetic_clean, synthetic_wide, synthetic_wide_scale, synthetic_gloss, synthetic_motion, cost_rank,
            cost_images, pose_noise, no_photometric, no_depth_range, no_flip, no_zoom, quiet) -> None:
    """Train MVDepthNet with the paper's recipe (multi-scale L1 on inverse depth, geometric augmentation).

    Example: mvdepth train --synthetic 200000 --out runs/small --width 0.25 --size 160x128 --precision bf16
    """
    from ..training.loop import TrainConfig, train

    if resume:
        ctx = click.get_current_context()
        names = (*FIXED_ON_RESUME, *AUGMENT_FLAGS, "pose_noise", *KEPT_ON_RESUME)
        given = {name: ctx.params[name] for name in names}
        explicit = {name for name in names if ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE}
        chosen = resume_options(out, given, explicit)
        data, synthetic, batch_size, lr, planes, width, size, val_fraction, val_max, seed, plateau_after, patience, \
            synthetic_meas, repeats, synthetic_clean, synthetic_wide, synthetic_wide_scale, synthetic_gloss, \
            synthetic_motion, cost_rank, cost_images, no_photometric, no_depth_range, no_flip, no_zoom, pose_noise, \
            checkpoint_every, val_every = \
            (chosen[name] for name in names)
    check_before_writing(list(data), synthetic, init, out, resume, planes, width, cost_rank, overwrite)
    if overwrite:
        for path in run_files(out):
            path.unlink()
    cfg = TrainConfig(out=out, data=list(data), synthetic=synthetic, iterations=iterations, batch_size=batch_size,
                      lr=lr, planes=planes, width=width, size=size, init=init, resume=resume, set_lr=set_lr,
                      val_fraction=val_fraction, val_max=val_max, precision=precision, device=device, workers=workers,
                      seed=seed, checkpoint_every=checkpoint_every, val_every=val_every, plateau_after=plateau_after,
                      patience=patience, synthetic_meas=synthetic_meas, repeats=repeats,
                      synthetic_clean=synthetic_clean, synthetic_wide=synthetic_wide,
                      synthetic_wide_scale=synthetic_wide_scale, synthetic_gloss=synthetic_gloss,
                      synthetic_motion=synthetic_motion, cost_rank=cost_rank,
                      cost_images=cost_images,
                      augment=AugmentConfig(photometric=not no_photometric, depth_range=not no_depth_range,
                                            flips=not no_flip, zoom=not no_zoom, pose_noise=pose_noise),
                      progress=not quiet)
    best = train(cfg)
    click.echo(f"best model: {best}")
