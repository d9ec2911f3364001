"""The residual gate of Section V.A and Eq. (9), and the stage that applies it.

``lambda = clip(min(clearance, goal distance) / scale, lambda_min, 1)`` per robot: the
residual is damped near obstacles and near the goal, where the guidance must dominate.
``clearance`` is the robot's smallest obstacle clearance ``||p - o_l|| - r_l - d_safe`` and
``goal distance`` is its formation centroid's distance to the goal (m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from formctl.errors import ConfigError
from formctl.kabsch import centroids
from formctl.world import World

__all__ = ["ResidualGate", "ConstantGate", "compose_residual", "reset_base"]


@dataclass(frozen=True)
class ResidualGate:
    """The paper's "min rule" gate.

    Parameters
    ----------
    scale : float
        Distance at which the gate opens fully, metres (paper: 2.5).
    lambda_min : float
        Floor of the gate (paper: 0.2).
    """

    scale: float = 2.5
    lambda_min: float = 0.2
    name: str = "min-rule"

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ConfigError(f"gate.scale must be > 0, got {self.scale}")
        if not 0.0 <= self.lambda_min <= 1.0:
            raise ConfigError(f"gate.lambda_min must be in [0, 1], got {self.lambda_min}")

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)`` (compiled; equal bit for bit to `gate_reference`)."""
        fs = world.formations
        goal = np.linalg.norm(centroids(poses, fs) - world.goals, axis=-1)[:, fs.group]
        out = np.empty(goal.shape)
        _min_rule(np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]), goal,
                  np.ascontiguousarray(world.obstacles, dtype=np.float64), float(world.d_safe), float(self.scale),
                  float(self.lambda_min), out)
        return out

    def gate_reference(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)``, in plain numpy."""
        fs = world.formations
        goal = np.linalg.norm(centroids(poses, fs) - world.goals, axis=-1)[:, fs.group]
        if world.obstacles.shape[1]:
            d = np.linalg.norm(poses[:, :, None, :2] - world.obstacles[:, None, :, :2], axis=-1)
            clearance = (d - world.obstacles[:, None, :, 2] - world.d_safe).min(-1)
            nearest = np.minimum(clearance, goal)
        else:
            nearest = goal
        return np.clip(nearest / self.scale, self.lambda_min, 1.0)


@njit(cache=True)
def _min_rule(x, y, goal, obst, d_safe, scale, lambda_min, out):  # pragma: no cover - compiled
    nb, n = x.shape
    for b in range(nb):
        for i in range(n):
            nearest = np.inf
            for m in range(obst.shape[1]):
                dx = x[b, i] - obst[b, m, 0]
                dy = y[b, i] - obst[b, m, 1]
                nearest = min(nearest, np.sqrt(dx * dx + dy * dy) - obst[b, m, 2] - d_safe)
            nearest = min(nearest, goal[b, i])
            out[b, i] = min(max(nearest / scale, lambda_min), 1.0)


@dataclass(frozen=True)
class ConstantGate:
    """``lambda`` fixed (``value = 1`` is the paper's "no adaptive gating" ablation)."""

    value: float = 1.0
    name: str = "constant"

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)``."""
        return np.full(poses.shape[:2], float(self.value))


def compose_residual(u_guide: np.ndarray, u_res: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``u = u_guide + lambda * u_res`` (Eq. 6 with the gate of Eq. 9); ``lam`` is ``(B, N)``."""
    return u_guide + lam[..., None] * u_res


def reset_base(gate: object) -> None:
    """Reset ``gate``'s per-run state when it has any (stateless gates have no ``reset``)."""
    reset = getattr(gate, "reset", None)
    if reset is not None:
        reset()
