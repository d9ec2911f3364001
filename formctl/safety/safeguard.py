"""No-regret safeguards for a learned residual: gates that hand control back to the guidance law.

formctl's extension to the paper (off in the paper preset). A residual trained on one
distribution of layouts can, on another, keep a formation orbiting its goal or pushing against
a blockage that the guidance alone would clear. Two composable gates bound that regret:

* `GoalFadeGate` multiplies a base gate by a ramp that reaches 0 inside the goal region, so the
  last metres are the guidance law's (a converging law then settles instead of orbiting);
* `ProximityFadeGate` multiplies a base gate by a ramp that reaches 0 as a robot comes within
  ``d_safe`` of an obstacle's edge or ``d_min`` of a robot of another formation, so contacts
  are approached under the guidance law's own repulsion, not the residual's;
* `ProgressMonitorGate` watches every formation's distance to its goal and switches the residual
  off for a formation (for the rest of the episode) when, over a window, it stops making the
  progress the guidance law is designed to make.

Both are `formctl.pipeline.Gate` stages (``gate(poses, world) -> lambda (B, N)``); the monitor
keeps a little state per environment and formation, cleared by ``reset()`` (which
`formctl.pipeline.Pipeline.reset` calls at the start of every run).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from formctl.errors import ConfigError
from formctl.kabsch import centroids
from formctl.pipeline import Gate
from formctl.world import World

__all__ = ["GoalFadeGate", "ProximityFadeGate", "ProgressMonitorGate", "no_regret_gate"]


def _goal_distance(poses: np.ndarray, world: World) -> np.ndarray:
    """Centroid-to-goal distance of every formation, ``(B, M)`` metres."""
    return np.linalg.norm(centroids(poses, world.formations) - world.goals, axis=-1)


@dataclass(frozen=True)
class GoalFadeGate:
    """``lambda = base * clip((d_goal - goal_radius) / fade, 0, 1)`` per robot.

    Parameters
    ----------
    base : Gate
        The gate being faded (e.g. the paper's min rule).
    fade : float
        Width of the ramp outside the goal radius, metres: the residual is fully on beyond
        ``goal_radius + fade`` from the goal and off inside the goal radius.
    """

    base: Gate
    fade: float = 1.0
    name: str = "goal-fade"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fade) and self.fade > 0):
            raise ConfigError(f"gate.fade: must be a finite distance > 0 (m), got {self.fade}")

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)`` in [0, 1]."""
        ramp = np.clip((_goal_distance(poses, world) - world.goal_radius) / self.fade, 0.0, 1.0)
        return self.base.gate(poses, world) * ramp[:, world.formations.group]

    def reset(self) -> None:
        """Reset the base gate's state, if it has any."""
        reset = getattr(self.base, "reset", None)
        if reset is not None:
            reset()


@dataclass(frozen=True)
class ProximityFadeGate:
    """``lambda = base * clip(clearance / ramp, 0, 1)`` per robot.

    ``clearance`` is the robot's smallest margin: ``||p - o_l|| - r_l - d_safe`` to every obstacle
    and ``||p - p_j|| - d_min`` to every robot ``j`` of another formation (its own formation's
    geometry is the projection's job), metres.

    Parameters
    ----------
    base : Gate
    ramp : float
        Margin at which the residual is fully on, metres; at zero margin it is off.
    """

    base: Gate
    ramp: float = 0.5
    name: str = "proximity-fade"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.ramp) and self.ramp > 0):
            raise ConfigError(f"gate.ramp: must be a finite distance > 0 (m), got {self.ramp}")

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)`` in [0, 1]."""
        p = poses[..., :2]
        clearance = np.full(p.shape[:2], np.inf)
        if world.obstacles.shape[1]:
            d = np.linalg.norm(p[:, :, None] - world.obstacles[:, None, :, :2], axis=-1)
            clearance = (d - world.obstacles[:, None, :, 2]).min(-1) - world.d_safe
        group = world.formations.group
        if world.formations.n_formations > 1:
            d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
            d = np.where(group[:, None] == group[None, :], np.inf, d)
            clearance = np.minimum(clearance, d.min(-1) - world.d_min)
        return self.base.gate(poses, world) * np.clip(clearance / self.ramp, 0.0, 1.0)

    def reset(self) -> None:
        """Reset the base gate's state, if it has any."""
        reset = getattr(self.base, "reset", None)
        if reset is not None:
            reset()


@dataclass
class ProgressMonitorGate:
    """Switch a formation's residual off once it stops approaching its goal.

    Every call records each formation's goal distance. When, over the last ``window`` calls, a
    formation has come closer by less than ``min_progress`` metres while it is still outside
    ``goal_radius + settle`` of the goal, its robots get ``lambda = 0`` from then on (until
    `reset`). The guidance law alone then finishes the episode: the closed loop is never left
    in a regime the guidance would not have entered by itself for longer than the window.

    Parameters
    ----------
    base : Gate
        The gate used while a formation makes progress.
    window : int
        Calls (control steps) over which progress is measured.
    min_progress : float
        Metres the goal distance must shrink over ``window`` steps.
    settle : float
        Within ``goal_radius + settle`` of the goal the monitor always hands over (metres):
        settling is the guidance's job.
    """

    base: Gate
    window: int = 50
    min_progress: float = 0.25
    settle: float = 0.3
    name: str = "progress-monitor"
    _history: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _off: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ConfigError(f"gate.window: must be a positive number of steps, got {self.window!r}")
        for key in ("min_progress", "settle"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"gate.{key}: must be a finite distance >= 0 (m), got {value}")

    def reset(self) -> None:
        """Forget the history: a new run starts with the residual on everywhere."""
        self._history = []
        self._off = None
        reset = getattr(self.base, "reset", None)
        if reset is not None:
            reset()

    @property
    def switched_off(self) -> np.ndarray | None:
        """Formations handed back to the guidance, ``(B, M)`` bool (None before the first call)."""
        return self._off

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)``: the base gate's, 0 for handed-back formations."""
        dist = _goal_distance(poses, world)
        if self._off is None or self._off.shape != dist.shape:
            self._history, self._off = [], np.zeros(dist.shape, dtype=bool)
        self._history.append(dist)
        if len(self._history) > self.window:
            old = self._history.pop(0)
            stalled = (old - dist < self.min_progress) & (dist > world.goal_radius + self.settle)
            self._off |= stalled
        self._off |= dist <= world.goal_radius + self.settle
        lam = self.base.gate(poses, world)
        return np.where(self._off[:, world.formations.group], 0.0, lam)


def no_regret_gate(base: Gate, *, fade: float = 1.0, window: int = 50, min_progress: float = 0.25,
                   settle: float = 0.3, proximity: float | None = 1.0) -> ProgressMonitorGate:
    """The full safeguard: the progress monitor over the goal fade over the proximity fade over ``base``.

    Parameters
    ----------
    base : Gate
        E.g. `formctl.safety.gate.ResidualGate` (the paper's min rule).
    fade : float
        `GoalFadeGate` ramp width, metres.
    window, min_progress, settle
        `ProgressMonitorGate` parameters (steps, m, m).
    proximity : float or None
        `ProximityFadeGate` ramp, metres (None: no proximity fade).
    """
    inner = base if proximity is None else ProximityFadeGate(base, proximity)
    return ProgressMonitorGate(GoalFadeGate(inner, fade), window, min_progress, settle)
