"""The clearance shield: a gate that cuts a formation's residual where it would bring the formation closer to a contact.

`ClearanceShieldGate` predicts the guidance law alone and the gated residual (the control held
for 1 s; with a stateless guidance law as the backup, also one step of it and then the backup
in closed loop) and keeps a formation's residual only where no prediction is worse than the
guidance's: by the smallest margin, and where the guidance alone is predicted to touch, by the
contact-steps of the backup prediction (where it may also raise a faded residual to full
weight). It is the outer stage of `formctl.safety.safeguard.no_regret_gate`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from formctl._kernels import accumulate_smallest_margins
from formctl.dynamics import clip_controls, unicycle_step
from formctl.errors import ConfigError
from formctl.pipeline import Gate, Guidance, Projection, take_guidance_state
from formctl.safety.gate import reset_base
from formctl.world import World

__all__ = ["ClearanceShieldGate"]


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

    Where the guidance alone is predicted to touch (its backup prediction has contact-steps: a
    robot within ``d_min`` of another formation's robot, or an obstacle's edge within
    ``robot_radius``), the smallest margin is the wrong measure: a residual that ends a contact
    sooner but a centimetre deeper is cut, one that prolongs it at the same depth is kept. There
    a formation's residual is also kept where it is predicted to make fewer contact-steps than
    the guidance alone (``fewer_contacts``), and a formation whose base gate faded the residual
    (``lambda < 1``, the min rule's fade near obstacles) is offered it at full weight, taken where
    that predicts fewer contact-steps than the faded one (``full_weight``). The paper's gate
    fades the residual near obstacles so that it does not cause contacts; where the guidance is
    about to make one anyway, that reason is gone, and on rings (the guidance alone grazes the
    central obstacles in 92 of 100 episodes) this turned the residual from no worse into fewer
    contacts (ablation (r) in docs/rl.md).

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
        like the others), where the guidance holds it against an obstacle (see ``hold``).
        Obstacles stop counting for them because a formation the guidance holds against an
        obstacle stays there: the shield cut the residuals that would have taken it past
        (clutter), and the contact-steps of those episodes were most of the residual's excess
        over the guidance alone.
    backup : Guidance or None
        The guidance law for the second prediction; None: the held prediction only. A stateless
        law (class attribute ``stateless = True``) is run from ``None``; any other from the
        state `formctl.pipeline.Pipeline.control` hands over (`takes_guidance_state`), sliced per
        environment by `formctl.pipeline.take_guidance_state`, so its ``command`` must return a
        new state and leave the given one as it is (``pure_command = True``, as
        `formctl.guidance.VirtualStructureGuidance` declares).
    backup_horizon : float
        Length of the backup law's part of the second prediction, seconds (2 s left contacts
        near walls that 4 s removes, ablation (o)).
    backup_ramp : float
        Clearance of the backup's prediction beyond which it never cuts, metres.
    hold : float or None
        The re-armed rule of ``floor`` applies only while the guidance's own prediction holds
        the formation within this obstacle margin (metres; 0: closer than ``d_safe`` to an
        obstacle's edge), the deadlock it was made for; a formation re-armed in the open (it
        stalled among other formations, or a guidance law that waits, like the virtual
        structure's yielding) is shielded like any other (None: the rule wherever it stalled).
        With None a re-armed formation that had stalled 0.4 m clear of an obstacle was driven
        into it (virtual structure, ring seed 190060: 80 contact-steps against the guidance's
        0), ablation (q) in docs/rl.md.
    fewer_contacts : bool
        Where the guidance alone's backup prediction has contact-steps, also keep a formation's
        residual that is predicted to make fewer of them (without a ``backup``: off).
    full_weight : bool
        Where the guidance alone's backup prediction has contact-steps, offer a formation whose
        ``lambda`` the base gate lowered the residual at ``lambda = 1``, and take it where its
        backup prediction makes fewer contact-steps than the lowered one; it is then judged like
        any proposal (without a ``backup``: off).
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
    hold: float | None = 0.0
    fewer_contacts: bool = True
    full_weight: bool = True
    name: str = "clearance-shield"

    def __post_init__(self) -> None:
        for key, unit in (("horizon", "time > 0 (s)"), ("ramp", "distance > 0 (m)"),
                          ("backup_horizon", "time > 0 (s)"), ("backup_ramp", "distance > 0 (m)")):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"gate.{key}: must be a finite {unit}, got {value}")
        if self.hold is not None and not np.isfinite(self.hold):
            raise ConfigError(f"gate.hold: must be a finite obstacle margin (m) or None, got {self.hold}")
        if self.floor is not None and not np.isfinite(self.floor):
            raise ConfigError(f"gate.floor: must be a finite distance (m) or None, got {self.floor}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ConfigError(f"gate.substeps: must be a positive number of steps, got {self.substeps!r}")
        for key in ("isolate", "fewer_contacts", "full_weight"):
            if not isinstance(getattr(self, key), (bool, np.bool_)):
                raise ConfigError(f"gate.{key}: must be true or false, got {getattr(self, key)!r}")
        if self.backup is not None and not callable(getattr(self.backup, "command", None)):
            raise ConfigError(f"gate.backup: must be a guidance law (with a command method) or None, got {self.backup!r}")

    def reset(self) -> None:
        """Reset the base gate's state, if it has any."""
        reset_base(self.base)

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

    @property
    def takes_guidance_state(self) -> bool:
        """True for a backup law with state: `formctl.pipeline.Pipeline.control` then hands over the guidance's next state."""
        return self.backup is not None and not getattr(self.backup, "stateless", False)

    def backup_clearance(self, poses: np.ndarray, controls: np.ndarray, world: World,
                         guidance_state: Any = None) -> np.ndarray:
        """Smallest margin of every robot along one step of ``controls`` and ``backup_horizon`` s of the backup, ``(B, N)`` m.

        ``guidance_state`` is the backup law's state after this step's command (what
        `formctl.pipeline.Guidance.command` returned), for a law with state; it is not changed.

        Raises
        ------
        ConfigError
            Without a ``backup``, or without ``guidance_state`` for a backup law with state.
        """
        if self.backup is None:
            raise ConfigError("gate.backup: this shield has no backup law to predict with")
        robots, obs, _ = self._backup_margins(poses, controls, world, guidance_state)
        return np.minimum(robots, obs)

    def _held_margins(self, poses: np.ndarray, controls: np.ndarray, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Smallest margins to other formations' robots and to obstacles, held control, two ``(B, N)``."""
        u = clip_controls(controls, world.v_max, world.omega_max)
        robots, obs, _ = self._rollout(poses, world, self.substeps, self.horizon / self.substeps, lambda k, p: u)
        return robots, obs

    def _backup_margins(self, poses: np.ndarray, controls: np.ndarray, world: World,
                        state: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The same along one step of ``controls`` (``world.dt``) and then the backup law in closed loop from ``state``.

        The third array is every robot's contact-steps along it (None unless a contact-step rule is on).
        """
        u = clip_controls(controls, world.v_max, world.omega_max)
        backup = self.backup
        if self.takes_guidance_state and state is None:
            raise ConfigError(f"gate.backup: the {getattr(backup, 'name', 'backup')} law keeps state; "
                              "pass the guidance state (Pipeline.control does)")

        def control(k: int, p: np.ndarray) -> np.ndarray:
            nonlocal state
            if k == 0:
                return u
            out, state = backup.command(p, world, state)  # a law with state returns a new one: ours is not changed
            return clip_controls(out, world.v_max, world.omega_max)

        return self._rollout(poses, world, 1 + max(1, round(self.backup_horizon / world.dt)), world.dt, control,
                             self.fewer_contacts or self.full_weight)

    def _rollout(self, poses: np.ndarray, world: World, steps: int, h: float,
                 control: Callable[[int, np.ndarray], np.ndarray],
                 count: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Smallest margins to other formations' robots and to obstacles along ``steps`` steps of ``h`` s, two ``(B, N)``.

        Their minimum is the row minimum of `ProximityFadeGate.margins` at every predicted step.
        With ``count``, also every robot's contact-steps ``(B, N)`` (int; else None).
        """
        group = world.formations.group
        robots = np.full(poses.shape[:2], np.inf)
        obs = np.full(poses.shape[:2], np.inf)
        contacts = np.zeros(poses.shape[:2], dtype=np.int64) if count else None
        p = poses
        for k in range(steps):
            p = unicycle_step(p, control(k, p), h)
            if self.projection is not None:
                p = self.projection.project(p, world)
            accumulate_smallest_margins(p[..., 0], p[..., 1], group, world.obstacles, world.d_min, world.d_safe,
                                        robots, obs, contacts, world.robot_radius - world.d_safe)
        return robots, obs, contacts

    def _predicted_margins(self, poses: np.ndarray, controls: np.ndarray, world: World,
                           state: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Held-control margins, then (with a backup) the backup prediction's, side by side: two ``(B, kN)``; the backup's contact-steps."""
        robots, obs = self._held_margins(poses, controls, world)
        if self.backup is None:
            return robots, obs, None
        r, o, contacts = self._backup_margins(poses, controls, world, state)
        return np.concatenate([robots, r], axis=-1), np.concatenate([obs, o], axis=-1), contacts

    def gate_actions(self, poses: np.ndarray, world: World, u_guide: np.ndarray, u_res: np.ndarray,
                     guidance_state: Any = None) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)``: the base gate's, 0 in formations the residual would bring closer to contact.

        Parameters
        ----------
        poses : ndarray, shape (B, N, 3)
        world : World
        u_guide, u_res : ndarray, shape (B, N, 2)
            The guidance law's controls and the residual before the gate (m/s, rad/s).
        guidance_state : any
            The guidance's state after this step's command, for a ``backup`` law with state
            (`takes_guidance_state`); not changed.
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

        def predict(envs: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
            """Per-formation clearance, its robot- and obstacle-margin parts (stacked) where the re-armed rule needs them, contact-steps."""
            state = None if guidance_state is None else take_guidance_state(guidance_state, envs, b)
            robots, obs, contacts = self._predicted_margins(poses[envs], controls, world.take(envs), state)
            parts = np.stack([per_formation(robots), per_formation(obs)]) if rearmed.any() else None
            steps = None
            if contacts is not None:
                steps = np.zeros((len(envs), m), dtype=np.int64)
                np.add.at(steps, (slice(None), group), contacts)
            return per_formation(np.minimum(robots, obs)), parts, steps

        # both predictions in one batch of 2B environments: half the per-call overhead
        every = np.arange(b)
        clear, robots, steps = predict(np.concatenate([every, every]), np.concatenate([u_guide, proposal]))
        alone = clear[:b]
        alone_robots = None if robots is None else robots[0, :b]
        alone_steps = None if steps is None else steps[:b]
        # Obstacles stop counting for a re-armed formation only where the guidance's own prediction
        # holds it against one (within `hold` of its margin): elsewhere it stalled in the open
        held = None if robots is None or self.hold is None else robots[1, :b] < self.hold
        clear, robots, steps = clear[b:], None if robots is None else robots[:, b:], None if steps is None else steps[b:]
        if self.full_weight and alone_steps is not None:
            lam, proposal, clear, robots, steps = self._offer_full_weight(
                lam, u_guide, u_res, group, alone_steps, (proposal, clear, robots, steps), predict)

        def no_worse(envs: np.ndarray, clear: np.ndarray, robots: np.ndarray | None,
                     lenient: np.ndarray | None = None, steps: np.ndarray | None = None) -> np.ndarray:
            keep = clear >= np.minimum(alone[envs], ramps)
            lenient = rearmed[envs] if lenient is None else lenient
            if lenient.any():
                # The guidance stalled there by itself: against an obstacle that is a local minimum of
                # its field, which it does not leave, so obstacles stop counting (docs/rl.md).
                eased = np.tile(lenient, k) & (True if held is None else held[envs])
                keep |= eased & ((robots[0] >= np.minimum(alone_robots[envs], ramps)) | (robots[0] >= self.floor))
            keep = keep.reshape(len(envs), k, m).all(1)  # every prediction must pass
            if self.fewer_contacts and steps is not None:
                keep |= (alone_steps[envs] > 0) & (steps < alone_steps[envs])
            return keep

        keep = no_worse(every, clear, robots, steps=steps)
        moved = np.zeros((b, m))  # formations whose residual is on: a cut changes only these
        np.maximum.at(moved, (slice(None), group), np.where(np.abs(u_res).max(-1) > 0, lam, 0.0))
        on = moved > 0
        if self.isolate:
            keep = self._isolated(keep, on, proposal, u_guide, group, predict, no_worse)
        return np.where(self._verified(keep, on, rearmed, proposal, u_guide, group, predict, no_worse)[:, group],
                        lam, 0.0)

    @staticmethod
    def _offer_full_weight(lam: np.ndarray, u_guide: np.ndarray, u_res: np.ndarray, group: np.ndarray,
                           alone_steps: np.ndarray, proposed: tuple[Any, ...], predict: Callable[..., tuple[Any, ...]],
                           ) -> tuple[Any, ...]:
        """Raise a faded residual to ``lambda = 1`` where the guidance alone touches and full weight touches less.

        ``proposed`` is the proposal and its prediction (per-formation clearance, margin parts,
        contact-steps); returns ``lambda`` and ``proposed``, updated where raised.
        """
        b, m = alone_steps.shape
        proposal, clear, robots, steps = proposed
        faded = np.zeros((b, m), dtype=bool)
        np.logical_or.at(faded, (slice(None), group), (np.abs(u_res).max(-1) > 0) & (lam < 1))
        need = faded & (alone_steps > 0)
        envs = np.flatnonzero(need.any(-1))
        if not envs.size:
            return lam, proposal, clear, robots, steps
        full = np.where(need[envs][:, group], 1.0, lam[envs])
        f_clear, f_robots, f_steps = predict(envs, u_guide[envs] + full[..., None] * u_res[envs])
        better = need[envs] & (f_steps < steps[envs])
        raised = better.any(-1)
        if not raised.any():
            return lam, proposal, clear, robots, steps
        lam = lam.copy()
        lam[envs[raised]] = np.where(better[raised][:, group], 1.0, lam[envs[raised]])
        proposal = u_guide + lam[..., None] * u_res
        clear, steps = clear.copy(), steps.copy()
        robots = None if robots is None else robots.copy()
        # where every offered formation was raised, the proposal is the one just predicted
        whole = raised & (better == need[envs]).all(-1)
        clear[envs[whole]], steps[envs[whole]] = f_clear[whole], f_steps[whole]
        if robots is not None:
            robots[:, envs[whole]] = f_robots[:, whole]
        part = envs[raised & ~whole]
        if part.size:
            c, r, st = predict(part, proposal[part])
            clear[part], steps[part] = c, st
            if robots is not None:
                robots[:, part] = r
        return lam, proposal, clear, robots, steps

    @staticmethod
    def _verified(keep: np.ndarray, on: np.ndarray, rearmed: np.ndarray, proposal: np.ndarray, u_guide: np.ndarray,
                  group: np.ndarray, predict: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None, np.ndarray | None]],
                  no_worse: Callable[..., np.ndarray]) -> np.ndarray:
        """Cut residuals until the selection that is applied passes for every formation of its environment.

        A formation without a residual is judged like a re-armed one while a re-armed formation's
        residual is selected beside it: a re-armed formation may close in on other formations'
        robots down to ``floor``, and that margin is theirs too.
        """
        m = keep.shape[1]
        chosen = keep & on
        envs = np.flatnonzero(chosen.any(-1) & (~keep).any(-1))  # elsewhere the selection was judged as it will run
        for _ in range(m):
            if not envs.size:
                break
            clear, robots, steps = predict(envs, np.where(chosen[envs][:, group][..., None], proposal[envs], u_guide[envs]))
            sel = chosen[envs]
            fail = ~no_worse(envs, clear, robots, rearmed[envs] | (~sel & (sel & rearmed[envs]).any(-1, keepdims=True)),
                             steps)
            guilty = fail & sel
            bad = fail.any(-1)
            chosen[envs[bad]] &= ~np.where(guilty[bad].any(-1, keepdims=True), guilty[bad], True)
            envs = envs[bad & chosen[envs].any(-1)]
        chosen[envs] = False  # not settled within m rounds: the guidance alone
        return chosen | (keep & ~on)

    @staticmethod
    def _isolated(keep: np.ndarray, on: np.ndarray, proposal: np.ndarray, u_guide: np.ndarray, group: np.ndarray,
                  predict: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None, np.ndarray | None]],
                  no_worse: Callable[..., np.ndarray]) -> np.ndarray:
        """Where the joint rule cut a formation, judge each residual with the other formations under the guidance.

        A formation whose residual alone leaves every formation no worse off is selected; the
        selection replaces the joint decision of its environment when, all selected residuals
        together, every formation is still no worse off.
        """
        envs = np.flatnonzero((~keep & on).any(-1))
        if not envs.size:
            return keep
        pair_env, pair_form = np.nonzero(on[envs])
        pe = envs[pair_env]
        alone_one = (group[None, :] == pair_form[:, None])[..., None]  # (pairs, N, 1): that formation's robots
        clear, robots, steps = predict(pe, np.where(alone_one, proposal[pe], u_guide[pe]))
        harmless = no_worse(pe, clear, robots, steps=steps).all(-1)
        chosen = keep & ~on  # formations without a residual: nothing to judge
        chosen[pe[harmless], pair_form[harmless]] = True
        clear, robots, steps = predict(envs, np.where(chosen[envs][:, group][..., None], proposal[envs], u_guide[envs]))
        together = no_worse(envs, clear, robots, steps=steps).all(-1)
        keep = keep.copy()
        keep[envs[together]] = chosen[envs[together]]
        return keep
