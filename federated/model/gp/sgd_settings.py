"""The optimiser settings of Algorithm 2 (no torch here: the config's defaults are read from them)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SGDSettings:
    """Optimiser settings of Algorithm 2 (η = ``lr``, b = ``batch_size``)."""

    lr: float = 0.05
    batch_size: int = 128
    optimizer: str = "adam"  # "adam" | "sgd"
