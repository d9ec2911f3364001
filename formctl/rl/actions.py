"""Residual actions in [-1, 1] to physical units: the one place the scaling happens (numpy only).

`scale_action` is shared by the training environments (`formctl.rl.env`), the torch policy
(`formctl.rl.residual.ResidualPolicy`) and the exported torch-free policies
(`formctl.rl.exported`), so every form of a policy bounds its residual identically.
"""

from __future__ import annotations

import numpy as np

from formctl.world import World

__all__ = ["scale_action"]


def scale_action(action: np.ndarray, world: World, residual_scale: float = 1.0) -> np.ndarray:
    """Map an action in [-1, 1] to the residual ``(B, N, 2)`` in m/s and rad/s (the one place it happens)."""
    return np.clip(action, -1.0, 1.0) * (world.bounds * residual_scale)
