"""The stage protocols of one control step and the `Pipeline` that composes them.

::

    observe -> guidance u_g -> (+ gate lambda * residual) -> control terms -> safety filter
            -> clip -> plant step (+ disturbance) -> projection -> metrics

Each stage is a small protocol; a pipeline holds one object per stage and any stage except
the guidance can be ``None`` (switched off). Stages are composed, never subclassed into each
other. All arrays are batched: poses ``(B, N, 3)``, controls ``(B, N, 2)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from formctl.dynamics import GaussianDisturbance, check_finite, clip_controls, unicycle_step, wrap_angle
from formctl.world import World

__all__ = [
    "Guidance",
    "Corrector",
    "Gate",
    "ActionGate",
    "ControlTerm",
    "SafetyFilter",
    "FilterResult",
    "Plant",
    "UnicyclePlant",
    "Projection",
    "StageRecord",
    "StepResult",
    "Pipeline",
    "take_guidance_state",
]


@runtime_checkable
class Guidance(Protocol):
    """A guidance law: batched poses in, proposed ``(v, omega)`` out.

    ``reset`` returns the law's internal state (any small dataclass, or ``None`` for a
    stateless law); ``command`` takes and returns it, so one law object can serve many runs.
    """

    name: str

    def reset(self, world: World, poses: np.ndarray) -> Any:
        """Initial internal state for ``world`` starting at ``poses`` ``(B, N, 3)``."""
        ...

    def command(self, poses: np.ndarray, world: World, state: Any) -> tuple[np.ndarray, Any]:
        """Proposed controls ``(B, N, 2)`` (m/s, rad/s) and the next state."""
        ...


def take_guidance_state(state: Any, envs: np.ndarray, batch: int) -> Any:
    """The guidance state of environments ``envs`` out of ``batch``: every array field indexed by ``envs``.

    For laws whose state is ``None`` or a dataclass whose array fields all have the batch as their
    first axis (`formctl.guidance.VirtualStructureGuidance`); other fields are kept as they are.
    Used by the clearance shield to roll a stateful guidance law out from a copy of its state.

    Parameters
    ----------
    state : None or dataclass
        The state `Guidance.command` returned.
    envs : ndarray of int
        Environment indices (repeats allowed).
    batch : int
        Number of environments the state holds.

    Raises
    ------
    ValueError
        If ``state`` is neither, or an array field does not have ``batch`` rows.
    """
    if state is None:
        return None
    if not is_dataclass(state) or isinstance(state, type):
        raise ValueError(f"guidance state {type(state).__name__}: not a dataclass of per-environment arrays")
    out = {}
    for f in fields(state):
        value = getattr(state, f.name)
        if isinstance(value, np.ndarray):
            if value.ndim == 0 or value.shape[0] != batch:
                raise ValueError(f"guidance state field {f.name!r}: shape {value.shape}, expected {batch} environments first")
            out[f.name] = value[envs]
    return replace(state, **out)


@runtime_checkable
class Corrector(Protocol):
    """A residual corrector (e.g. a learned policy) acting on what each robot observes.

    Returns the residual in physical units ``(B, N, 2)``, bounded by ``(v_max, omega_max)``.
    """

    name: str

    def residual(self, poses: np.ndarray, world: World, u_guide: np.ndarray) -> np.ndarray:
        """Residual controls ``(B, N, 2)``."""
        ...


@runtime_checkable
class Gate(Protocol):
    """Scales the residual per robot: ``u = u_guide + lambda * u_res`` (Eq. 9)."""

    def gate(self, poses: np.ndarray, world: World) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)`` in [lambda_min, 1]."""
        ...


@runtime_checkable
class ActionGate(Protocol):
    """A gate that also sees the controls: ``lambda`` from the guidance's ``u_guide`` and the residual.

    `Pipeline.control` calls ``gate_actions`` instead of ``gate`` on a gate that has it (e.g.
    `formctl.safety.safeguard.ClearanceShieldGate`, which predicts where both would lead). A gate
    whose ``takes_guidance_state`` is true is also handed the guidance's next state, as
    ``guidance_state=`` (the shield rolls a stateful guidance law out from it).
    """

    def gate_actions(self, poses: np.ndarray, world: World, u_guide: np.ndarray, u_res: np.ndarray) -> np.ndarray:
        """``lambda`` per robot, ``(B, N)``, given ``u_guide`` and ``u_res`` ``(B, N, 2)`` (m/s, rad/s)."""
        ...


@runtime_checkable
class ControlTerm(Protocol):
    """A term that adjusts the proposed controls before the filter (e.g. formation keeping)."""

    def apply(self, poses: np.ndarray, controls: np.ndarray, world: World) -> np.ndarray:
        """Adjusted controls ``(B, N, 2)``."""
        ...


@dataclass(frozen=True)
class FilterResult:
    """What a safety filter did in one control step.

    Attributes
    ----------
    controls : ndarray, shape (B, N, 2)
        Certified controls to apply.
    solved : ndarray of bool, shape (B,)
        The hard-constrained problem was solved (and re-checked) in that environment.
    fallback : ndarray of bool, shape (B,)
        A fallback (slack-relaxed solve or braking) was used.
    slack : ndarray, shape (B,)
        Total slack used by the relaxed problem (0 when ``solved``).
    active : ndarray of int, shape (B,)
        Number of barrier rows active at the solution.
    solve_time : float
        Wall time of the whole call, seconds.
    """

    controls: np.ndarray
    solved: np.ndarray
    fallback: np.ndarray
    slack: np.ndarray
    active: np.ndarray
    solve_time: float


@runtime_checkable
class SafetyFilter(Protocol):
    """Certifies proposed controls against barrier constraints."""

    name: str

    def filter(self, poses: np.ndarray, controls: np.ndarray, world: World) -> FilterResult:
        """Return the certified controls and how they were obtained."""
        ...


@runtime_checkable
class Plant(Protocol):
    """The true system: applies (already clipped) controls for one step."""

    def step(self, poses: np.ndarray, controls: np.ndarray, world: World, rng: Any) -> np.ndarray:
        """Next poses ``(B, N, 3)``."""
        ...


@dataclass(frozen=True)
class UnicyclePlant:
    """The unicycle of Eq. (1), with the additive Gaussian disturbance of Eq. (2) when given."""

    disturbance: GaussianDisturbance | None = None

    def step(self, poses: np.ndarray, controls: np.ndarray, world: World, rng: Any) -> np.ndarray:
        """Next poses ``(B, N, 3)``; draws the disturbance from ``rng`` (a Generator or one per env)."""
        nxt = unicycle_step(poses, controls, world.dt)
        if self.disturbance is not None:
            nxt += self.disturbance.sample(rng, poses.shape)
            nxt[..., 2] = wrap_angle(nxt[..., 2])
        return nxt


@runtime_checkable
class Projection(Protocol):
    """A state projection applied after the plant step (the paper's Kabsch projection)."""

    name: str

    def project(self, poses: np.ndarray, world: World) -> np.ndarray:
        """Projected poses ``(B, N, 3)``."""
        ...


@dataclass
class StageRecord:
    """What every stage of one control step did, for a batch of B environments.

    Attributes
    ----------
    u_guide : ndarray, shape (B, N, 2)
        The guidance law's command (m/s, rad/s).
    u_res : ndarray, shape (B, N, 2), or None
        The residual before the gate (physical units); ``None`` without a corrector.
    lam : ndarray, shape (B, N), or None
        The gate ``lambda`` applied to the residual; ``None`` without a corrector.
    u_proposed : ndarray, shape (B, N, 2)
        ``u_guide + lam * u_res`` after the control terms: what the safety filter is given.
    u_filtered : ndarray, shape (B, N, 2), or None
        The safety filter's output, before the clip; ``None`` without a filter.
    controls : ndarray, shape (B, N, 2)
        The controls as applied: filtered and clipped to ``(v_max, omega_max)``.
    filter : FilterResult or None
        The filter's full result (solved, fallback, slack, active rows, solve time).
    timings : dict of str to float
        Wall time of each stage that ran (``guidance``, ``corrector``, ``gate``, ``terms``,
        ``filter``, ``plant``, ``projection``), seconds.
    """

    u_guide: np.ndarray
    u_res: np.ndarray | None
    lam: np.ndarray | None
    u_proposed: np.ndarray
    u_filtered: np.ndarray | None
    controls: np.ndarray
    filter: FilterResult | None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def fallback(self) -> np.ndarray:
        """Environments where the filter used a fallback, ``(B,)`` bool (all ``False`` without a filter)."""
        if self.filter is None:
            return np.zeros(self.controls.shape[0], dtype=bool)
        return self.filter.fallback

    @property
    def active(self) -> np.ndarray:
        """Active barrier rows per environment, ``(B,)`` int (0 without a filter)."""
        if self.filter is None:
            return np.zeros(self.controls.shape[0], dtype=np.int64)
        return self.filter.active


@dataclass
class StepResult:
    """The outcome of `Pipeline.step`: next poses ``(B, N, 3)``, the guidance state and the stage record
    (and, from the fused path when reward weights were passed, the step's `formctl.metrics.StepMetrics`)."""

    poses: np.ndarray
    guidance_state: Any
    record: StageRecord
    metrics: Any = None


@dataclass
class Pipeline:
    """One object per stage; ``None`` switches a stage off.

    Attributes
    ----------
    guidance : Guidance
    corrector : Corrector or None
    gate : Gate or None
        Used only with a corrector; ``None`` means ``lambda = 1``.
    control_terms : tuple of ControlTerm
    safety_filter : SafetyFilter or None
    plant : Plant
    projection : Projection or None
    fused : bool
        Let `step` take the compiled fast path (`formctl.fused`) when every stage is of a fused
        kind; ``False`` always runs the staged numpy reference.
    alpha : float
        The projection's fraction recorded in episode files (0 when off).
    """

    guidance: Guidance
    corrector: Corrector | None = None
    gate: Gate | None = None
    control_terms: tuple[ControlTerm, ...] = ()
    safety_filter: SafetyFilter | None = None
    plant: Plant = field(default_factory=UnicyclePlant)
    projection: Projection | None = None
    fused: bool = True

    @property
    def alpha(self) -> float:
        """Projection fraction (0 when there is no state projection)."""
        return float(getattr(self.projection, "alpha", 0.0)) if self.projection is not None else 0.0

    def describe(self) -> dict[str, Any]:
        """Names of the configured stages (for result files)."""

        def nm(obj: Any) -> str | None:
            return None if obj is None else getattr(obj, "name", type(obj).__name__)

        return {
            "guidance": nm(self.guidance),
            "corrector": nm(self.corrector),
            "gate": nm(self.gate),
            "control_terms": [nm(t) for t in self.control_terms],
            "safety_filter": nm(self.safety_filter),
            "plant": type(self.plant).__name__,
            "disturbance": getattr(self.plant, "disturbance", None) is not None,
            "projection": nm(self.projection),
            "alpha": self.alpha,
        }

    def reset(self, world: World, poses: np.ndarray) -> Any:
        """Start an episode: reset the stages that keep state (filter warm start, a monitoring gate,
        a stateful corrector) and return the guidance state.

        Parameters
        ----------
        world : World
        poses : ndarray, shape (B, N, 3)
            Start poses (m, rad).
        """
        for stage in (self.safety_filter, self.gate, self.corrector):  # stages that keep state between calls
            reset_stage = getattr(stage, "reset", None)
            if callable(reset_stage):
                reset_stage()
        return self.guidance.reset(world, poses)

    def control(
        self, poses: np.ndarray, world: World, state: Any, *, residual: np.ndarray | None = None
    ) -> tuple[np.ndarray, Any, StageRecord]:
        """The controller half of a step: guidance, gated residual, control terms, filter, clip.

        Parameters
        ----------
        poses : ndarray, shape (B, N, 3)
            Current poses (m, rad).
        world : World
        state : any
            The guidance state (from `reset` or the previous call).
        residual : ndarray, shape (B, N, 2), optional
            A residual in physical units that takes the corrector's place (the training
            environments' scaled actions, the linearisation's input). It is gated like the
            corrector's; without a gate ``lambda = 1``.

        Returns
        -------
        (controls, state, record) : ndarray (B, N, 2), any, StageRecord
            Controls within the bounds, the next guidance state, what each stage did.
        """
        clock = time.perf_counter
        timings: dict[str, float] = {}
        t = clock()
        u_g, state = self.guidance.command(poses, world, state)
        t1 = clock()
        timings["guidance"] = t1 - t
        u, u_res, lam = u_g, None, None
        if residual is not None or self.corrector is not None:
            if residual is None:
                u_res = self.corrector.residual(poses, world, u_g)
                t2 = clock()
                timings["corrector"] = t2 - t1
                t1 = t2
            else:
                u_res = residual
            if self.gate is None:
                lam = np.ones(poses.shape[:2])
            elif isinstance(self.gate, ActionGate):
                if getattr(self.gate, "takes_guidance_state", False):
                    lam = self.gate.gate_actions(poses, world, u_g, u_res, guidance_state=state)
                else:
                    lam = self.gate.gate_actions(poses, world, u_g, u_res)
            else:
                lam = self.gate.gate(poses, world)
            u = u_g + lam[..., None] * u_res
            t2 = clock()
            timings["gate"] = t2 - t1
            t1 = t2
        for term in self.control_terms:
            u = term.apply(poses, u, world)
        if self.control_terms:
            t2 = clock()
            timings["terms"] = t2 - t1
            t1 = t2
        proposed = u
        fr = None
        if self.safety_filter is not None:
            fr = self.safety_filter.filter(poses, u, world)
            u = fr.controls
            timings["filter"] = clock() - t1
        check_finite(u, "control")
        applied = clip_controls(u, world.v_max, world.omega_max)
        record = StageRecord(u_g, u_res, lam, proposed, None if fr is None else u, applied, fr, timings)
        return applied, state, record

    def advance(
        self, poses: np.ndarray, controls: np.ndarray, world: World, rng: Any, *, plant: Plant | None = None,
        timings: dict[str, float] | None = None,
    ) -> np.ndarray:
        """The world half of a step: plant (with its disturbance) then the state projection.

        Parameters
        ----------
        poses : ndarray, shape (B, N, 3)
        controls : ndarray, shape (B, N, 2)
            Applied controls (already within the bounds).
        world : World
        rng : Generator or sequence of Generators
            The disturbance source (one for the batch or one per environment).
        plant : Plant, optional
            Replaces the pipeline's plant for this call (e.g. a noise-free one).
        timings : dict, optional
            Receives ``plant`` and ``projection`` wall times, seconds.

        Returns
        -------
        ndarray, shape (B, N, 3)
            Next poses.
        """
        t = time.perf_counter()
        nxt = (self.plant if plant is None else plant).step(poses, controls, world, rng)
        t1 = time.perf_counter()
        if self.projection is not None:
            nxt = self.projection.project(nxt, world)
        if timings is not None:
            timings["plant"] = t1 - t
            if self.projection is not None:
                timings["projection"] = time.perf_counter() - t1
        check_finite(nxt, "pose")
        return nxt

    def step(
        self, poses: np.ndarray, world: World, state: Any, rng: Any = None, *,
        residual: np.ndarray | None = None, plant: Plant | None = None, weights: Any = None,
    ) -> StepResult:
        """One closed-loop control step for a batch: `control` then `advance`.

        This is the only place formctl composes the stages; `formctl.simulator.simulate`, the
        training environments and `formctl.analysis.linear.pipeline_step_jacobians` all call it.

        Parameters
        ----------
        poses, world, state, residual
            As in `control`.
        rng, plant
            As in `advance` (``rng`` is needed only when the plant draws a disturbance).
        weights : RewardWeights, optional
            On the fused path (`formctl.fused`: paper law, noise-free unicycle, Kabsch, safe-state or
            no projection, no filter or a formctl CBF filter, nothing else, and ``fused``), the step's
            metrics are computed in the same compiled pass and returned in ``StepResult.metrics``;
            elsewhere ignored.

        Returns
        -------
        StepResult
        """
        if self.fused and residual is None and plant is None:
            from formctl.fused import fusable, fused_step

            if fusable(self, world):
                return fused_step(self, poses, world, state, weights)
        u, state, record = self.control(poses, world, state, residual=residual)
        nxt = self.advance(poses, u, world, rng, plant=plant, timings=record.timings)
        return StepResult(nxt, state, record)
