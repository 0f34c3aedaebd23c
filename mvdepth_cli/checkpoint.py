"""Model weights in and out.

Two formats are read:
- the project's own: a safetensors file whose metadata key `mvdepth_settings` holds the model's
  settings as JSON (`ModelSettings`): width, planes, depth range, resolution, colour order,
  normalisation, sampling convention;
- the authors' released `opensource_model.pth.tar` (a dict with a `state_dict`), recognised by its
  keys and run with their pre-processing (BGR, (x - 81) / 35, their sampling convention).
Nothing is ever fully unpickled: torch files go through `torch.load(weights_only=True)`.
"""
from __future__ import annotations

import hashlib
import json
import math
import pickle
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from .atomic import atomic_path
from .errors import MvdepthError, file_error
from .model import MVDepthNet

SETTINGS_KEY = "mvdepth_settings"
# what the network's cost volume is made of: absolute differences of the normalised images as they
# are (the paper), or of their local contrast (`contrast.local_contrast`, as the hybrid matches)
COST_IMAGES = ("raw", "contrast")
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "mvdepth-default.safetensors"  # the hybrid's (the default's)
# the network alone's own weights (`--method network`): better alone, but not the prior the hybrid's
# rule was chosen with (MODEL_CARD.md, "Stage 9")
NETWORK_WEIGHTS = Path(__file__).parent / "weights" / "mvdepth-network.safetensors"
# what each file is called where outputs name the weights they came from
SHIPPED_NAMES = {DEFAULT_WEIGHTS: "default", NETWORK_WEIGHTS: "default-network"}


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes, hex (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def shipped_weights(method: str) -> Path:
    """The shipped weights a method runs when no weights are given: the network alone its own, every
    other method that runs the network (the hybrid, a user's) the default's."""
    return NETWORK_WEIGHTS if method == "network" else DEFAULT_WEIGHTS


def weights_name(path: Path) -> str:
    """How outputs name a weights file: "default" / "default-network" for the shipped ones, else its file name."""
    return SHIPPED_NAMES.get(Path(path), Path(path).name)


@dataclass(frozen=True)
class ModelSettings:
    """Everything needed to run a checkpoint as it was trained."""

    width: float = 1.0
    n_planes: int = 64
    min_depth: float = 0.5
    max_depth: float = 50.0
    net_width_px: int = 320
    net_height_px: int = 256
    color_order: str = "rgb"  # "bgr" for the authors' weights
    mean: float = 81.0
    std: float = 35.0
    sampling: str = "pixel"  # "authors": their (u - W/2)/(W/2) + align_corners=True convention
    source: str = "mvdepth"
    cost_rank: int | None = None  # planes mixed into this many channels before the entry convolution
    cost_images: str = "raw"  # the images the cost volume differences: "raw" (normalised) | "contrast" (COST_IMAGES)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelSettings":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def problem(self) -> str | None:
        """What makes these settings unusable (a wrong type or value), else None."""
        def number(v: object) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("width", "min_depth", "max_depth", "mean", "std"):
            if not number(getattr(self, name)):
                return f"'{name}' is {getattr(self, name)!r}, expected a finite number"
        for name in ("n_planes", "net_width_px", "net_height_px"):
            if not isinstance(getattr(self, name), int) or isinstance(getattr(self, name), bool):
                return f"'{name}' is {getattr(self, name)!r}, expected a whole number"
        checks = ((self.width > 0, f"width {self.width} must be positive"),
                  (self.n_planes >= 2, f"n_planes {self.n_planes} must be at least 2"),
                  (0 < self.min_depth < self.max_depth, f"depth range {self.min_depth}-{self.max_depth} m "
                                                         "must satisfy 0 < min < max"),
                  (self.net_width_px > 0 and self.net_height_px > 0 and not self.net_width_px % 32
                   and not self.net_height_px % 32, f"network size {self.net_width_px}x{self.net_height_px} "
                                                    "must be positive multiples of 32"),
                  (self.std > 0, f"std {self.std} must be positive"),
                  (self.cost_rank is None or (isinstance(self.cost_rank, int) and not isinstance(self.cost_rank, bool)
                                              and 1 <= self.cost_rank <= self.n_planes),
                   f"cost_rank {self.cost_rank!r} must be empty or a whole number in 1..n_planes"),
                  (self.color_order in ("rgb", "bgr"), f"color_order {self.color_order!r} must be 'rgb' or 'bgr'"),
                  (self.sampling in ("pixel", "authors"), f"sampling {self.sampling!r} must be 'pixel' or 'authors'"),
                  (self.cost_images in COST_IMAGES,
                   f"cost_images {self.cost_images!r} must be one of {', '.join(map(repr, COST_IMAGES))}"))
        return next((why for ok, why in checks if not ok), None)


def settings_from(path: Path, d: object) -> ModelSettings:
    """Checked `ModelSettings` from a checkpoint's settings dict, else an error naming `path`."""
    if not isinstance(d, dict):
        raise file_error(path, f"model settings are a {type(d).__name__}, expected a JSON object")
    settings = ModelSettings.from_dict(d)
    why = settings.problem()
    if why is not None:
        raise file_error(path, f"bad model settings: {why}")
    return settings


AUTHORS_SETTINGS = ModelSettings(color_order="bgr", sampling="authors", source="authors (opensource_model.pth.tar)")


def _expected_state(settings: ModelSettings) -> dict[str, torch.Size]:
    model = MVDepthNet(settings.n_planes, settings.width, settings.cost_rank)
    return {k: v.shape for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}


def _check_state(path: Path, state: dict[str, torch.Tensor], settings: ModelSettings) -> None:
    expected = _expected_state(settings)
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} keys (e.g. '{missing[0]}')")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys (e.g. '{unexpected[0]}')")
        raise file_error(path, f"not an MVDepthNet checkpoint: {', '.join(parts)}; expected the keys of "
                               f"MVDepthNet(width={settings.width}, planes={settings.n_planes}, cost_rank={settings.cost_rank})")
    for k, shape in expected.items():
        if not isinstance(state[k], torch.Tensor):
            raise file_error(path, f"'{k}' is a {type(state[k]).__name__}, expected a tensor of shape {tuple(shape)}")
        if tuple(state[k].shape) != tuple(shape):
            raise file_error(path, f"tensor '{k}' has shape {tuple(state[k].shape)}, expected {tuple(shape)} "
                                   f"for width={settings.width}, planes={settings.n_planes}")
        if state[k].is_floating_point() and not bool(torch.isfinite(state[k]).all()):
            raise file_error(path, f"tensor '{k}' holds NaN or infinite weights (a diverged training run?)")


def _build(path: Path, state: dict[str, torch.Tensor], settings: ModelSettings) -> MVDepthNet:
    _check_state(path, state, settings)
    model = MVDepthNet(settings.n_planes, settings.width, settings.cost_rank)
    model.load_state_dict({k: v.float() for k, v in state.items() if not k.endswith("num_batches_tracked")}, strict=False)
    return model.eval()


def read_torch_file(path: str | Path) -> dict:
    """A torch file (checkpoint or training state) as a dict, loaded with `weights_only=True` so no
    code runs; anything else (pickled objects, corrupt or truncated files) is an error naming it."""
    path = Path(path)
    try:
        with warnings.catch_warnings():  # torch's notes on pickle protocols say nothing to a user
            warnings.simplefilter("ignore")
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        detail = text.split("WeightsUnpickler error:", 1)[-1].split("Check the documentation", 1)[0]
        detail = " ".join(detail.split())[:120] or "unreadable"
        raise file_error(path, "refused: not a plain tensor checkpoint (it holds other Python objects, possibly "
                               f"code, or is corrupt); nothing in it was run ({detail})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as e:
        raise file_error(path, f"cannot read as a PyTorch checkpoint: {str(e).splitlines()[0][:160]}") from None
    if not isinstance(obj, dict):
        raise file_error(path, f"expected a dict of tensors, found {type(obj).__name__}")
    return obj


def _authors_state(obj: dict) -> dict[str, torch.Tensor]:
    state = obj.get("state_dict", obj)
    if not isinstance(state, dict):
        return {}
    return {k.removeprefix("module."): v for k, v in state.items() if isinstance(v, torch.Tensor)}


def load_model(path: str | Path | None = None) -> tuple[MVDepthNet, ModelSettings]:
    """Load a checkpoint (None = the default model shipped in the package) -> (model in eval mode, settings)."""
    path = DEFAULT_WEIGHTS if path is None else Path(path)
    if not path.exists():
        if path in SHIPPED_NAMES:
            raise MvdepthError(f"{path}: the shipped model '{SHIPPED_NAMES[path]}' is not installed; "
                               "pass --weights FILE")
        raise file_error(path, "weights file not found")
    if path.stat().st_size == 0:
        raise file_error(path, "weights file is empty")
    with open(path, "rb") as f:
        head = f.read(8)
    if path.suffix == ".safetensors" or (len(head) == 8 and not head.startswith(b"PK") and head[:1] != b"\x80"):
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
            state = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as e:
            what = "" if path.suffix == ".safetensors" else "not a PyTorch file (zip or pickle) and "
            raise file_error(path, f"{what}cannot read as safetensors: {str(e).splitlines()[0][:160]}") from None
        if SETTINGS_KEY not in meta:
            raise file_error(path, f"safetensors file has no '{SETTINGS_KEY}' metadata (not an mvdepth checkpoint)")
        try:
            raw = json.loads(meta[SETTINGS_KEY])
        except json.JSONDecodeError as e:
            raise file_error(path, f"bad '{SETTINGS_KEY}' metadata: {e}") from None
        settings = settings_from(path, raw)
        return _build(path, state, settings), settings
    obj = read_torch_file(path)
    if "model" in obj and isinstance(obj.get("settings"), dict):  # a training state of this project
        settings = settings_from(path, obj["settings"])
        if not isinstance(obj["model"], dict):
            raise file_error(path, "training state has no model weights (its 'model' is not a dict of tensors)")
        return _build(path, obj["model"], settings), settings
    return _build(path, _authors_state(obj), AUTHORS_SETTINGS), AUTHORS_SETTINGS


def save_model(path: str | Path, model: MVDepthNet, settings: ModelSettings) -> Path:
    """Write weights + settings as one safetensors file, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().float().contiguous().cpu() for k, v in model.state_dict().items()
             if not k.endswith("num_batches_tracked")}
    with atomic_path(path) as tmp:  # with the usual permissions: a shipped or shared model must be readable
        save_file(state, str(tmp), metadata={SETTINGS_KEY: json.dumps(asdict(settings))})
    return path


def average_models(paths: Sequence[str | Path]) -> tuple[MVDepthNet, ModelSettings]:
    """The mean of several checkpoints' weights (BatchNorm statistics included) -> (model, settings).

    Averaging the checkpoints along the end of one training run (stochastic weight averaging) often
    gives a model as good as the best of them or better, at no cost at run time, though not always
    (MODEL_CARD.md: compare on generated scenes before choosing). All must share their settings
    (network width, planes, depth range, size, pre-processing).
    """
    if len(paths) < 2:
        raise MvdepthError(f"need at least two checkpoints to average, got {len(paths)}")
    seen: dict[Path, Path] = {}
    for path in map(Path, paths):
        key = path.resolve()
        if key in seen:
            raise file_error(path, f"is given twice (as {seen[key]} too): each checkpoint is averaged once")
        seen[key] = path
    first_path = Path(paths[0])
    model, settings = load_model(first_path)
    sums = {k: v.double().clone() for k, v in model.state_dict().items() if v.is_floating_point()}
    for path in paths[1:]:
        other, other_settings = load_model(path)
        if other_settings != settings:
            raise file_error(Path(path), f"has other settings than {first_path.name} ({other_settings} vs {settings}); "
                                         "only checkpoints of one network can be averaged")
        for k, v in other.state_dict().items():
            if k in sums:
                sums[k] += v.double()
    state = model.state_dict()
    model.load_state_dict({k: (sums[k] / len(paths)).to(v.dtype) if k in sums else v for k, v in state.items()})
    return model.eval(), settings
