"""mvdepth: MVDepthNet multi-view depth estimation from posed images."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from .mapper import Mapper
    from .predictor import Predictor


def __getattr__(name: str) -> Any:
    # Lazy so that `mvdepth --help` and the pure-geometry modules do not import torch.
    if name == "Predictor":
        from .predictor import Predictor

        return Predictor
    if name == "Mapper":
        from .mapper import Mapper

        return Mapper
    raise AttributeError(name)


__all__ = ["Mapper", "Predictor", "__version__"]
