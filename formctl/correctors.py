"""Correctors that need no training: a bounded random residual (for analysis and ablations)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from formctl.errors import ConfigError
from formctl.world import World

__all__ = ["RandomResidual", "ZeroResidual"]


@dataclass
class RandomResidual:
    """Uniform random residual in ``[-bound * v_max, bound * v_max] x [-bound * omega_max, ...]``.

    Parameters
    ----------
    bound : float
        Fraction of the input bounds, in [0, 1] (1 is the paper's residual bound).
    seed : int
        Seed of its own generator (the same seed gives the same residual sequence).
    """

    bound: float = 1.0
    seed: int = 0
    name: str = "random"
    rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.bound <= 1.0:
            raise ConfigError(f"bound: must be in [0, 1] (a fraction of the input bounds), got {self.bound}")
        self.rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        """Restart the residual sequence from ``seed`` (every run of a pipeline starts here)."""
        self.rng = np.random.default_rng(self.seed)

    def residual(self, poses: np.ndarray, world: World, u_guide: np.ndarray) -> np.ndarray:
        """Residual ``(B, N, 2)`` in m/s and rad/s."""
        return self.rng.uniform(-1.0, 1.0, u_guide.shape) * self.bound * world.bounds


@dataclass(frozen=True)
class ZeroResidual:
    """A residual that is always zero (the pipeline then equals guidance only)."""

    name: str = "zero"

    def residual(self, poses: np.ndarray, world: World, u_guide: np.ndarray) -> np.ndarray:
        """Zeros ``(B, N, 2)``."""
        return np.zeros_like(u_guide)
