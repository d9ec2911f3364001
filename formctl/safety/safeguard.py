"""No-regret safeguards for a learned residual: gates that hand control back to the guidance law.

formctl's extension to the paper (off in the paper preset). A residual trained on one
distribution of layouts can, on another, keep a formation orbiting its goal or pushing against
a blockage that the guidance alone would clear, or bring it into contacts the guidance alone
would not make. Four composable gates bound that regret:

* `GoalFadeGate` multiplies a base gate by a ramp that reaches 0 inside the goal region, so the
  last metres are the guidance law's (the ``goal-fade`` gate, not part of ``no-regret``);
* `ProximityFadeGate` (the ``fade`` gate; not part of ``no-regret`` any more) multiplies a base
  gate by a ramp that reaches 0 as a robot comes within ``d_safe`` of an obstacle's edge or
  ``d_min`` of a robot of another formation, optionally extrapolating shrinking margins;
* `ProgressMonitorGate` watches every formation's distance to its goal and switches the residual
  off for a formation when, over a window, it stops making progress (which also ends an orbit
  around the goal); re-armed (as in ``no-regret``), it switches the residual back on when the
  formation stalls under the guidance law as well, so a deadlock of the guidance is not made
  permanent;
* `ClearanceShieldGate` (`formctl.safety.shield`, re-exported here; an
  `formctl.pipeline.ActionGate`: it sees the controls) predicts the
  guidance alone and the gated residual (one step, then the guidance law as the backup for 4 s;
  or the control held for 1 s), and zeroes a formation's residual when it would bring the
  formation closer to a contact than the guidance would.

``no-regret`` (`no_regret_gate`) is the shield over the re-arming monitor over the paper's min
rule. The monitor and the look-ahead keep a little state per environment (goal distances, the
last margins), cleared by ``reset()`` (which `formctl.pipeline.Pipeline.reset` calls at the
start of every run). They expect one call per control step; the training environments, whose
environments restart one by one, refuse ``no-regret``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from formctl.errors import ConfigError
from formctl.kabsch import centroids
from formctl.pipeline import Gate, Guidance, Projection
from formctl.safety.gate import reset_base
from formctl.safety.shield import ClearanceShieldGate
from formctl.world import World

__all__ = ["GoalFadeGate", "ProximityFadeGate", "ProgressMonitorGate", "ClearanceShieldGate", "no_regret_gate"]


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
        reset_base(self.base)


@dataclass
class ProximityFadeGate:
    """``lambda = base * clip(min(clearance, predicted) / ramp, 0, 1)`` per robot.

    ``clearance`` is the robot's smallest margin: ``||p - o_l|| - r_l - d_safe`` to every obstacle
    and ``||p - p_j|| - d_min`` to every robot ``j`` of another formation (its own formation's
    geometry is the projection's job), metres. ``predicted`` is each of those margins
    extrapolated ``lookahead`` seconds at the rate it shrank over the last step (growing margins
    are not extrapolated): a pair closing fast is handed to the guidance law early enough for
    its repulsion to act, while pairs passing side by side keep the residual.

    Parameters
    ----------
    base : Gate
    ramp : float
        Margin at which the residual is fully on, metres; at zero margin it is off.
    lookahead : float
        Seconds over which shrinking margins are extrapolated (0: the margin itself only; then
        the gate is stateless).
    """

    base: Gate
    ramp: float = 0.5
    lookahead: float = 0.0
    name: str = "proximity-fade"
    _previous: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.ramp) and self.ramp > 0):
            raise ConfigError(f"gate.ramp: must be a finite distance > 0 (m), got {self.ramp}")
        if not (np.isfinite(self.lookahead) and self.lookahead >= 0):
            raise ConfigError(f"gate.lookahead: must be a finite time >= 0 (s), got {self.lookahead}")

    @staticmethod
    def margins(poses: np.ndarray, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle margins ``(B, N, L)`` and other-formation robot margins ``(B, N, N)``, metres (inf: not counted)."""
        p = poses[..., :2]
        obs = np.linalg.norm(p[:, :, None] - world.obstacles[:, None, :, :2], axis=-1) \
            - world.obstacles[:, None, :, 2] - world.d_safe
        group = world.formations.group
        rob = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) - world.d_min
        rob = np.where(group[:, None] == group[None, :], np.inf, rob)
        return obs, rob

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)`` in [0, 1]."""
        obs, rob = self.margins(poses, world)
        clearance = np.full(poses.shape[:2], np.inf)
        for m in (obs, rob):
            if m.shape[-1]:
                clearance = np.minimum(clearance, m.min(-1))
        if self.lookahead > 0:
            prev = self._previous
            if prev is not None and prev[0].shape == obs.shape and prev[1].shape == rob.shape:
                steps = self.lookahead / world.dt
                for now, before in ((obs, prev[0]), (rob, prev[1])):
                    if now.shape[-1]:
                        with np.errstate(invalid="ignore"):  # inf - inf: a pair that is not counted
                            shrink = np.nan_to_num(np.minimum(now - before, 0.0), nan=0.0)
                        clearance = np.minimum(clearance, (now + steps * shrink).min(-1))
            self._previous = (obs, rob)
        return self.base.gate(poses, world) * np.clip(clearance / self.ramp, 0.0, 1.0)

    def reset(self) -> None:
        """Forget the last margins; reset the base gate's state, if it has any."""
        self._previous = None
        reset_base(self.base)


@dataclass
class ProgressMonitorGate:
    """Switch a formation's residual off once it stops approaching its goal.

    Every call records each formation's goal distance. When, over the last ``window`` calls, a
    formation has come closer by less than ``min_progress`` metres while it is still outside
    ``goal_radius + settle`` of the goal, its robots get ``lambda = 0`` from then on (until
    `reset`, or, with ``rearm``, until it stalls again under the guidance). The closed loop is
    never left in a regime the guidance would not have entered by itself for longer than the
    window.

    Parameters
    ----------
    base : Gate
        The gate used while a formation makes progress.
    window : int
        Calls (control steps) over which progress is measured.
    min_progress : float
        Metres the goal distance must shrink over ``window`` steps.
    settle : float
        Within ``goal_radius + settle`` of the goal the monitor always hands over (metres; 0: only
        at the goal). A settle region makes the last metres the guidance's, which costs success
        where the guidance cannot settle by itself (goals near walls and obstacles).
    rearm : bool
        Give a handed-back formation its residual again when it then stalls for a whole window
        under the guidance law too (and take it back after the next stalled window, and so on):
        a formation is switched at most once per ``window`` steps. Without it the hand-over is
        final. A formation that reached the goal region stays with the guidance either way.
    """

    base: Gate
    window: int = 50
    min_progress: float = 0.25
    settle: float = 0.0
    rearm: bool = False
    name: str = "progress-monitor"
    _history: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _off: np.ndarray | None = field(default=None, init=False, repr=False)
    _since: np.ndarray | None = field(default=None, init=False, repr=False)
    _home: np.ndarray | None = field(default=None, init=False, repr=False)
    _rearmed: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ConfigError(f"gate.window: must be a positive number of steps, got {self.window!r}")
        for key in ("min_progress", "settle"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"gate.{key}: must be a finite distance >= 0 (m), got {value}")
        if not isinstance(self.rearm, (bool, np.bool_)):
            raise ConfigError(f"gate.rearm: must be true or false, got {self.rearm!r}")

    def reset(self) -> None:
        """Forget the history: a new run starts with the residual on everywhere."""
        self._history = []
        self._off = None
        self._since = None
        self._home = None
        self._rearmed = None
        reset_base(self.base)

    @property
    def rearmed(self) -> np.ndarray | None:
        """Formations given their residual back after stalling under the guidance too, ``(B, M)`` bool."""
        return self._rearmed

    @property
    def switched_off(self) -> np.ndarray | None:
        """Formations handed back to the guidance, ``(B, M)`` bool (None before the first call)."""
        return self._off

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)``: the base gate's, 0 for handed-back formations."""
        dist = _goal_distance(poses, world)
        if self._off is None or self._off.shape != dist.shape:  # a new run or another batch: start afresh
            self._history = []
            self._off, self._home, self._rearmed = (np.zeros(dist.shape, dtype=bool) for _ in range(3))
            self._since = np.zeros(dist.shape, dtype=np.int64)
        self._history.append(dist)
        self._since += 1
        if len(self._history) > self.window:
            old = self._history.pop(0)
            stalled = (old - dist < self.min_progress) & (dist > world.goal_radius + self.settle) \
                & (self._since > self.window) & ~self._home
            if not self.rearm:
                stalled &= ~self._off
            self._rearmed = (self._rearmed & ~stalled) | (stalled & self._off)
            self._off ^= stalled
            self._since[stalled] = 0
        home = dist <= world.goal_radius + self.settle
        self._home |= home
        self._off |= home
        lam = self.base.gate(poses, world)
        return np.where(self._off[:, world.formations.group], 0.0, lam)


def no_regret_gate(base: Gate, *, fade: float | None = None, window: int = 50, min_progress: float = 2.0,
                   settle: float = 0.0, rearm: bool = True, proximity: float | None = None, lookahead: float = 1.0,
                   shield: float | None = 1.0, ramp: float = 1.0, floor: float | None = 0.25,
                   projection: Projection | None = None, backup: Guidance | None = None,
                   backup_horizon: float = 4.0, backup_ramp: float = 0.1, hold: float | None = 0.0,
                   fewer_contacts: bool = True, full_weight: bool = True) -> Gate:
    """The safeguard of ``--gate no-regret``: the clearance shield over the re-arming progress monitor over ``base``.

    The defaults leave the last metres to the residual: handing them to the guidance law (a goal
    fade, or a monitor that hands over within ``settle`` of the goal radius) cost success where
    the guidance cannot settle by itself (goals near walls and obstacles), while a formation that
    orbits its goal instead of settling is caught by the stall rule. The re-arming monitor gives
    the residual back to a formation that stalls under the guidance too (a deadlock the
    guidance does not clear by itself). A formation counts as stalled when it comes closer by
    less than 2 m in 50 steps (0.2 m/s, a fifth of the guidance's cruise speed): with 0.25 m,
    a residual that crawled towards a gap at 0.07 m/s kept its formation for the whole approach
    (TD3 took 44-46 s on gaps against the guidance's 27 s; with 2 m 34-37 s, docs/rl.md). The
    clearance shield replaced the proximity fade of
    earlier versions: it cuts a residual only where it would bring a formation closer to a
    contact than the guidance alone, so it keeps residuals that steer away from obstacles
    (the ablation is in docs/rl.md).

    Parameters
    ----------
    base : Gate
        E.g. `formctl.safety.gate.ResidualGate` (the paper's min rule).
    fade : float or None
        `GoalFadeGate` ramp width, metres, inside the monitor (None: no goal fade).
    window, min_progress, settle, rearm
        `ProgressMonitorGate` parameters (steps, m, m, bool).
    proximity : float or None
        `ProximityFadeGate` ramp, metres, inside the monitor (None: no proximity fade).
    lookahead : float
        `ProximityFadeGate` look-ahead, seconds.
    shield : float or None
        `ClearanceShieldGate` horizon, seconds, around the monitor (None: no shield).
    ramp, floor : float
        `ClearanceShieldGate` ramp and floor, metres.
    projection : Projection or None
        The loop's state projection, for the shield's prediction.
    backup : Guidance or None
        The shield's backup law (`ClearanceShieldGate`; `formctl.builder.make_gate` passes the
        loop's guidance when it is stateless).
    backup_horizon, backup_ramp : float
        Seconds of the backup law in the shield's second prediction, and its ramp (m).
    hold : float or None
        `ClearanceShieldGate` ``hold``: the obstacle margin (m) within which the guidance must hold
        a re-armed formation for the re-armed rule to apply (None: wherever it stalled).
    fewer_contacts, full_weight : bool
        `ClearanceShieldGate` contact-step rules, where the guidance alone is predicted to touch:
        keep a residual predicted to make fewer contact-steps, and offer a faded residual at
        full weight.
    """
    inner: Gate = base if proximity is None else ProximityFadeGate(base, proximity, lookahead)
    if fade is not None:
        inner = GoalFadeGate(inner, fade)
    monitor = ProgressMonitorGate(inner, window, min_progress, settle, rearm=rearm)
    return monitor if shield is None else ClearanceShieldGate(monitor, shield, ramp, projection=projection, floor=floor,
                                                              backup=backup, backup_horizon=backup_horizon,
                                                              backup_ramp=backup_ramp, hold=hold,
                                                              fewer_contacts=fewer_contacts, full_weight=full_weight)
