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
* `ClearanceShieldGate` (an `formctl.pipeline.ActionGate`: it sees the controls) predicts the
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

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from formctl.dynamics import clip_controls, unicycle_step
from formctl.errors import ConfigError
from formctl.kabsch import centroids
from formctl.pipeline import Gate, Guidance, Projection
from formctl.world import World

__all__ = ["GoalFadeGate", "ProximityFadeGate", "ProgressMonitorGate", "ClearanceShieldGate", "no_regret_gate"]


def _goal_distance(poses: np.ndarray, world: World) -> np.ndarray:
    """Centroid-to-goal distance of every formation, ``(B, M)`` metres."""
    return np.linalg.norm(centroids(poses, world.formations) - world.goals, axis=-1)


def _reset_base(gate: Gate) -> None:
    """Reset ``gate``'s per-run state when it has any (stateless gates have no ``reset``)."""
    reset = getattr(gate, "reset", None)
    if reset is not None:
        reset()


def _smallest_margins(poses: np.ndarray, world: World, same: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every robot's smallest margin to other formations' robots and to obstacles, two ``(B, N)`` arrays, metres.

    Their minimum is the row minimum of `ProximityFadeGate.margins`. ``same`` is ``(N, N)``:
    ``inf`` for pairs of one formation (not counted), 0 otherwise. The smallest squared distance
    is taken first, so there is one square root per robot, not per pair.
    """
    x, y = poses[..., 0], poses[..., 1]
    robots = np.full(x.shape, np.inf)
    if np.isfinite(same).any():
        d2 = (x[:, :, None] - x[:, None, :]) ** 2 + (y[:, :, None] - y[:, None, :]) ** 2 + same
        robots = np.sqrt(d2.min(-1)) - world.d_min
    obstacles = np.full(x.shape, np.inf)
    obs = world.obstacles
    if obs.shape[1]:
        obstacles = (np.sqrt((x[:, :, None] - obs[:, None, :, 0]) ** 2 + (y[:, :, None] - obs[:, None, :, 1]) ** 2)
                     - obs[:, None, :, 2] - world.d_safe).min(-1)
    return robots, obstacles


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
        _reset_base(self.base)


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
        _reset_base(self.base)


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
        _reset_base(self.base)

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


@dataclass
class ClearanceShieldGate:
    """Keep a formation's residual only where it leaves the formation's predicted clearance no worse.

    Every call predicts each robot's path from the guidance law's ``u_g`` and from the gated
    proposal ``u_g + lambda * u_res``, holding the control constant for ``horizon`` seconds (in
    ``substeps`` steps); with a ``backup`` law (the loop's guidance, as
    `formctl.builder.make_gate` builds it for a stateless guidance) also applying the control for
    one step of ``world.dt`` and then running the backup law in closed loop for
    ``backup_horizon`` seconds. Every predicted step is the unicycle of Eq. (1) followed by
    ``projection`` when one is given. A formation's clearance along a prediction is the smallest margin
    any of its robots meets on it: ``||p - o_l|| - r_l - d_safe`` to an obstacle, ``||p - p_j|| -
    d_min`` to a robot of another formation (`ProximityFadeGate.margins`), metres. A formation
    keeps ``lambda`` where, in every prediction, its clearance under the proposal is at least
    ``min(clearance under the guidance, ramp)`` (``backup_ramp`` in the backup's prediction);
    otherwise its robots get ``lambda = 0`` for that step. Once the guidance
    alone has stalled too (see ``floor``), only the margins to other formations' robots count,
    and a clearance of at least ``floor`` is enough.

    The selection that is applied is the one that was checked: a formation's residual can move
    the others (their guidance reacts to it), so after the first decision the kept residuals
    are predicted together, with the cut formations under the guidance, and every formation,
    with or without a residual, must still pass; kept formations that fail are cut, and if only
    formations without a residual fail, the environment's residuals are all cut; this repeats
    until the selection passes (the empty selection is the guidance alone and always passes).

    Why the backup prediction: a residual judged by the held prediction alone can lead, step by
    step, each step no worse than the guidance from where it stands, into a state from which
    the guidance law itself makes a contact (crossings near walls: 14 contact episodes in 1000
    against the guidance's 0, ablation (o) in docs/rl.md). Judged as "one step of the proposal,
    then the guidance", a kept step leaves the guidance's own prediction from the next state at
    least min(as clear as it was, ``backup_ramp``) (that prediction is the tail of the one just
    checked, in the nominal model, but for its last step), so the residual does not spend the
    clearance that the guidance would keep (model predictive shielding with the guidance as
    the backup). The held prediction stays:
    alone, the backup's 4 s minimum is often a contact the guidance makes later whatever the
    next step, which hides what the residual does now (rings: TD3 60 contacts per episode
    against the guidance's 48). ``backup_ramp`` is small because a backup prediction within
    1 m of a contact is common where formations meet (rings), and holding every such residual
    step to "no worse" handed the rings back to the guidance law (TD3 50 contacts per episode).

    The decision is per formation, not per robot, and the prediction runs the loop's state
    projection, because the projection moves a formation rigidly: a robot whose own residual is
    off is still carried into a contact by its formation mates' (seen on grid crossings). A
    residual that steers away from an obstacle is kept, however close the obstacle is.

    It is a `formctl.pipeline.ActionGate`: `formctl.pipeline.Pipeline.control` hands it the
    guidance's controls and the residual. Stateless apart from ``base``.

    Parameters
    ----------
    base : Gate
        The gate whose ``lambda`` is kept or zeroed (e.g. the progress monitor over the min rule).
    horizon : float
        Length of the held-control prediction, seconds.
    ramp : float
        Clearance beyond which a formation's residual is never cut, metres.
    substeps : int
        Euler steps of the held-control prediction.
    projection : Projection or None
        The state projection the loop applies after the plant (`formctl.builder.build_pipeline`
        passes its own); ``None`` predicts each robot on its own.
    floor : float or None
        For a formation that ``base`` reports as ``rearmed`` (`ProgressMonitorGate.rearmed`: it
        stalled under the guidance law alone, so the guidance's clearance is the clearance of a
        deadlock), only the margins to other formations' robots count, and the residual is also
        kept while they stay at least ``floor`` metres (None: re-armed formations are shielded
        like the others). Obstacles stop counting for them because a formation the guidance
        holds against an obstacle stays there: the shield cut the residuals that would have
        taken it past (clutter), and the contact-steps of those episodes were most of the
        residual's excess over the guidance alone.
    backup : Guidance or None
        A stateless guidance law (its ``command`` takes ``None`` for its state) for the second
        prediction; None: the held prediction only.
    backup_horizon : float
        Length of the backup law's part of the second prediction, seconds.
    backup_ramp : float
        Clearance of the backup's prediction beyond which it never cuts, metres.
    isolate : bool
        In an environment where the joint prediction cuts a formation, judge each formation's
        residual with the other formations under the guidance, keep those that leave every
        formation no worse off, and keep that selection if all together they still do
        (otherwise the joint decision stands). Judged only jointly, a formation whose residual
        brakes is cut with one whose residual closes in (crossings near walls). Off by default:
        on three blocks of seeds it did not lower the contacts overall and raised them on
        rings (ablation (n) in docs/rl.md).
    """

    base: Gate
    horizon: float = 1.0
    ramp: float = 1.0
    substeps: int = 5
    projection: Projection | None = None
    floor: float | None = 0.25
    isolate: bool = False
    backup: Guidance | None = None
    backup_horizon: float = 4.0
    backup_ramp: float = 0.1
    name: str = "clearance-shield"

    def __post_init__(self) -> None:
        for key, unit in (("horizon", "time > 0 (s)"), ("ramp", "distance > 0 (m)"),
                          ("backup_horizon", "time > 0 (s)"), ("backup_ramp", "distance > 0 (m)")):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"gate.{key}: must be a finite {unit}, got {value}")
        if self.floor is not None and not np.isfinite(self.floor):
            raise ConfigError(f"gate.floor: must be a finite distance (m) or None, got {self.floor}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ConfigError(f"gate.substeps: must be a positive number of steps, got {self.substeps!r}")
        if not isinstance(self.isolate, (bool, np.bool_)):
            raise ConfigError(f"gate.isolate: must be true or false, got {self.isolate!r}")
        if self.backup is not None and not callable(getattr(self.backup, "command", None)):
            raise ConfigError(f"gate.backup: must be a guidance law (with a command method) or None, got {self.backup!r}")

    def reset(self) -> None:
        """Reset the base gate's state, if it has any."""
        _reset_base(self.base)

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """The base gate's ``lambda`` ``(B, N)``: without the controls there is nothing to predict."""
        return self.base.gate(poses, world)

    def predicted_clearance(self, poses: np.ndarray, controls: np.ndarray, world: World) -> np.ndarray:
        """Smallest margin of every robot along its ``horizon``-second held-control prediction, ``(B, N)`` metres.

        Parameters
        ----------
        poses : ndarray, shape (B, N, 3)
            Current poses (m, rad).
        controls : ndarray, shape (B, N, 2)
            Controls held over the horizon (m/s, rad/s; clipped to the bounds first).
        world : World
        """
        return np.minimum(*self._held_margins(poses, controls, world))

    def backup_clearance(self, poses: np.ndarray, controls: np.ndarray, world: World) -> np.ndarray:
        """Smallest margin of every robot along one step of ``controls`` and ``backup_horizon`` s of the backup, ``(B, N)`` m.

        Raises
        ------
        ConfigError
            Without a ``backup``.
        """
        if self.backup is None:
            raise ConfigError("gate.backup: this shield has no backup law to predict with")
        return np.minimum(*self._backup_margins(poses, controls, world))

    def _held_margins(self, poses: np.ndarray, controls: np.ndarray, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Smallest margins to other formations' robots and to obstacles, held control, two ``(B, N)``."""
        u = clip_controls(controls, world.v_max, world.omega_max)
        return self._rollout(poses, world, self.substeps, self.horizon / self.substeps, lambda k, p: u)

    def _backup_margins(self, poses: np.ndarray, controls: np.ndarray, world: World) -> tuple[np.ndarray, np.ndarray]:
        """The same along one step of ``controls`` (``world.dt``) and then the backup law in closed loop."""
        u = clip_controls(controls, world.v_max, world.omega_max)
        backup = self.backup

        def control(k: int, p: np.ndarray) -> np.ndarray:
            return u if k == 0 else clip_controls(backup.command(p, world, None)[0], world.v_max, world.omega_max)

        return self._rollout(poses, world, 1 + max(1, round(self.backup_horizon / world.dt)), world.dt, control)

    def _rollout(self, poses: np.ndarray, world: World, steps: int, h: float,
                 control: Callable[[int, np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        group = world.formations.group
        same = np.where(group[:, None] == group[None, :], np.inf, 0.0)  # own formation: not counted
        robots = np.full(poses.shape[:2], np.inf)
        obs = np.full(poses.shape[:2], np.inf)
        p = poses
        for k in range(steps):
            p = unicycle_step(p, control(k, p), h)
            if self.projection is not None:
                p = self.projection.project(p, world)
            r, o = _smallest_margins(p, world, same)
            robots, obs = np.minimum(robots, r), np.minimum(obs, o)
        return robots, obs

    def _predicted_margins(self, poses: np.ndarray, controls: np.ndarray, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Held-control margins, then (with a backup) the backup prediction's, side by side: two ``(B, kN)``."""
        robots, obs = self._held_margins(poses, controls, world)
        if self.backup is None:
            return robots, obs
        r, o = self._backup_margins(poses, controls, world)
        return np.concatenate([robots, r], axis=-1), np.concatenate([obs, o], axis=-1)

    def gate_actions(self, poses: np.ndarray, world: World, u_guide: np.ndarray, u_res: np.ndarray) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)``: the base gate's, 0 in formations the residual would bring closer to contact.

        Parameters
        ----------
        poses : ndarray, shape (B, N, 3)
        world : World
        u_guide, u_res : ndarray, shape (B, N, 2)
            The guidance law's controls and the residual before the gate (m/s, rad/s).
        """
        lam = self.base.gate(poses, world)
        group = world.formations.group
        b, m = poses.shape[0], world.formations.n_formations
        proposal = u_guide + lam[..., None] * u_res
        rearmed = getattr(self.base, "rearmed", None)
        if self.floor is None or rearmed is None or rearmed.shape != (b, m):
            rearmed = np.zeros((b, m), dtype=bool)

        k = 1 if self.backup is None else 2  # predictions judged: held, and the backup's
        ramps = np.repeat([self.ramp, self.backup_ramp][:k], m)
        blocks = np.concatenate([group + j * m for j in range(k)])

        def per_formation(margins: np.ndarray) -> np.ndarray:
            out = np.full((margins.shape[0], k * m), np.inf)
            np.minimum.at(out, (slice(None), blocks), margins)
            return out

        def predict(envs: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
            """Per-formation clearance, and its robot-margin part where the re-armed rule needs it."""
            robots, obs = self._predicted_margins(poses[envs], controls, world.take(envs))
            return per_formation(np.minimum(robots, obs)), per_formation(robots) if rearmed.any() else None

        # both predictions in one batch of 2B environments: half the per-call overhead
        every = np.arange(b)
        clear, robots = predict(np.concatenate([every, every]), np.concatenate([u_guide, proposal]))
        alone = clear[:b]
        alone_robots = None if robots is None else robots[:b]

        def no_worse(envs: np.ndarray, clear: np.ndarray, robots: np.ndarray | None,
                     lenient: np.ndarray | None = None) -> np.ndarray:
            keep = clear >= np.minimum(alone[envs], ramps)
            lenient = rearmed[envs] if lenient is None else lenient
            if lenient.any():
                # The guidance stalled there by itself: against an obstacle that is a local minimum of
                # its field, which it does not leave, so obstacles stop counting (docs/rl.md).
                keep |= np.tile(lenient, k) & ((robots >= np.minimum(alone_robots[envs], ramps))
                                               | (robots >= self.floor))
            return keep.reshape(len(envs), k, m).all(1)  # every prediction must pass

        keep = no_worse(every, clear[b:], None if robots is None else robots[b:])
        moved = np.where(np.abs(u_res).max(-1) > 0, lam, 0.0)  # a cut changes only these robots
        if self.isolate:
            keep = self._isolated(keep, moved, proposal, u_guide, group, predict, no_worse)
        return np.where(self._verified(keep, moved, rearmed, proposal, u_guide, group, predict, no_worse)[:, group],
                        lam, 0.0)

    @staticmethod
    def _verified(keep: np.ndarray, moved: np.ndarray, rearmed: np.ndarray, proposal: np.ndarray, u_guide: np.ndarray,
                  group: np.ndarray, predict: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None]],
                  no_worse: Callable[..., np.ndarray]) -> np.ndarray:
        """Cut residuals until the selection that is applied passes for every formation of its environment.

        A formation without a residual is judged like a re-armed one while a re-armed formation's
        residual is selected beside it: a re-armed formation may close in on other formations'
        robots down to ``floor``, and that margin is theirs too.
        """
        b, m = keep.shape
        on = np.zeros((b, m))
        np.maximum.at(on, (slice(None), group), moved)
        on = on > 0
        chosen = keep & on
        envs = np.flatnonzero(chosen.any(-1) & (~keep).any(-1))  # elsewhere the selection was judged as it will run
        for _ in range(m):
            if not envs.size:
                break
            clear, robots = predict(envs, np.where(chosen[envs][:, group][..., None], proposal[envs], u_guide[envs]))
            sel = chosen[envs]
            fail = ~no_worse(envs, clear, robots, rearmed[envs] | (~sel & (sel & rearmed[envs]).any(-1, keepdims=True)))
            guilty = fail & sel
            bad = fail.any(-1)
            chosen[envs[bad]] &= ~np.where(guilty[bad].any(-1, keepdims=True), guilty[bad], True)
            envs = envs[bad & chosen[envs].any(-1)]
        chosen[envs] = False  # not settled within m rounds: the guidance alone
        return chosen | (keep & ~on)

    @staticmethod
    def _isolated(keep: np.ndarray, moved: np.ndarray, proposal: np.ndarray, u_guide: np.ndarray, group: np.ndarray,
                  predict: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None]],
                  no_worse: Callable[[np.ndarray, np.ndarray, np.ndarray | None], np.ndarray]) -> np.ndarray:
        """Where the joint rule cut a formation, judge each residual with the other formations under the guidance.

        A formation whose residual alone leaves every formation no worse off is selected; the
        selection replaces the joint decision of its environment when, all selected residuals
        together, every formation is still no worse off.
        """
        b, m = keep.shape
        on = np.zeros((b, m))
        np.maximum.at(on, (slice(None), group), moved)
        on = on > 0
        envs = np.flatnonzero((~keep & on).any(-1))
        if not envs.size:
            return keep
        pair_env, pair_form = np.nonzero(on[envs])
        pe = envs[pair_env]
        alone_one = (group[None, :] == pair_form[:, None])[..., None]  # (pairs, N, 1): that formation's robots
        clear, robots = predict(pe, np.where(alone_one, proposal[pe], u_guide[pe]))
        harmless = no_worse(pe, clear, robots).all(-1)
        chosen = keep & ~on  # formations without a residual: nothing to judge
        chosen[pe[harmless], pair_form[harmless]] = True
        clear, robots = predict(envs, np.where(chosen[envs][:, group][..., None], proposal[envs], u_guide[envs]))
        together = no_worse(envs, clear, robots).all(-1)
        keep = keep.copy()
        keep[envs[together]] = chosen[envs[together]]
        return keep


def no_regret_gate(base: Gate, *, fade: float | None = None, window: int = 50, min_progress: float = 2.0,
                   settle: float = 0.0, rearm: bool = True, proximity: float | None = None, lookahead: float = 1.0,
                   shield: float | None = 1.0, ramp: float = 1.0, floor: float | None = 0.25,
                   projection: Projection | None = None, backup: Guidance | None = None,
                   backup_horizon: float = 4.0, backup_ramp: float = 0.1) -> Gate:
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
    """
    inner: Gate = base if proximity is None else ProximityFadeGate(base, proximity, lookahead)
    if fade is not None:
        inner = GoalFadeGate(inner, fade)
    monitor = ProgressMonitorGate(inner, window, min_progress, settle, rearm=rearm)
    return monitor if shield is None else ClearanceShieldGate(monitor, shield, ramp, projection=projection, floor=floor,
                                                              backup=backup, backup_horizon=backup_horizon,
                                                              backup_ramp=backup_ramp)
