"""Residual reinforcement learning: observations, environments, TD3/DDPG, residual correctors.

Importing ``formctl.rl`` imports neither torch nor gymnasium; the submodules that need them
(`formctl.rl.td3`, `formctl.rl.env`, `formctl.rl.residual`, `formctl.rl.train` with
`formctl.rl.trainconfig` and `formctl.rl.runstate`) import them themselves, so the numpy parts
(`formctl.rl.observations`, `formctl.rl.mismatch`, `formctl.rl.actions`, `formctl.rl.mixture`,
`formctl.rl.curves`, and the exported policies of `formctl.rl.exported`) run without the ``rl``
extra.
"""

from __future__ import annotations

__all__ = ["observations", "mismatch", "actions", "mixture", "curves", "env", "td3", "residual", "trainconfig",
           "runstate", "train"]
