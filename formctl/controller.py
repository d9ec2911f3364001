"""`Controller`: formctl's control step as one object for someone else's loop.

The caller owns the plant, the clock and the state estimate; formctl owns the decision::

    ctl = formctl.Controller(world, guidance="virtual", filter="central")
    ctl.reset(poses)              # (N, 3) or (B, N, 3), robots formation by formation
    while running:
        u = ctl(poses)            # (N, 2) or (B, N, 2) [v, omega], within (v_max, omega_max)
        poses = my_plant(poses, u)

A call runs `formctl.pipeline.Pipeline.control` (guidance, gated residual, control terms,
safety filter, clip), the same code `formctl.simulator.simulate` runs; the plant and any
state projection stay with the caller. The filter's discrete-time barriers assume that the
controls are held for ``world.dt`` seconds: call the controller once per ``world.dt``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from formctl.builder import FILTER_MODES, GATE_MODES, PipelineSpec, build_pipeline, make_gate
from formctl.dynamics import check_poses
from formctl.errors import ConfigError, StateError
from formctl.pipeline import Corrector, Gate, Guidance, Pipeline, SafetyFilter, StageRecord
from formctl.world import World

__all__ = ["Controller"]


def _stage_name(value: Any, kind: str, allowed: tuple[str, ...] | None = None) -> str | None:
    """``value`` when it names a stage (a string), ``None`` when it is an object; refuses other types."""
    if value is None or isinstance(value, str):
        if allowed is not None and value is not None and value not in allowed:
            raise ConfigError(f"{kind}: unknown {kind} {value!r}; choose from {', '.join(allowed)}")
        return value
    if isinstance(value, Path):
        return str(value)
    return None


class Controller:
    """A formctl controller: poses in, certified ``(v, omega)`` out, for the robots of ``world``.

    Parameters
    ----------
    world : World
        The robots (formations, robot order), goals, obstacles, bounds and ``dt`` (s). A world
        of one environment serves any batch of poses; a world of B environments needs B poses.
    guidance : str or Guidance
        A registered guidance law (``paper``, ``virtual``, ``nmpc``) or an object with the
        `formctl.pipeline.Guidance` protocol.
    corrector : str, path or Corrector, optional
        A residual added to the guidance command: a registered name (``residual-td3``, ...), a
        checkpoint or exported policy file (``.pt``, ``.npz``, ``.onnx``), or an object with
        the `formctl.pipeline.Corrector` protocol. ``None``: guidance only.
    gate : str or Gate
        ``min-rule`` (the paper's adaptive gate, Eq. 9), ``none`` (lambda = 1), the no-regret
        safeguards ``goal-fade``, ``fade`` and ``no-regret`` (`formctl.safety.safeguard`), or a `Gate`
        (an `formctl.pipeline.ActionGate` also sees the guidance controls and the residual);
        used only with a corrector.
    filter : str or SafetyFilter, optional
        ``central``, ``decentral``, ``none``/``None``, or an object with the `SafetyFilter`
        protocol. Its barriers assume a control period of ``world.dt``.
    solver : str, optional
        QP backend of a named filter (a qpsolvers name, e.g. ``daqp``, ``osqp``).
    projection : {None, "control"}
        ``control`` adds the realisable Kabsch control term (formation keeping through the
        controls). State projections move robots, which a controller cannot do, and are refused.
    alpha : float
        Fraction of the control projection, in [0, 1].

    Attributes
    ----------
    pipeline : Pipeline
        The composed stages (plant and state projection unused).
    last : StageRecord or None
        What every stage did in the last call (arrays batched, ``(B, N, ...)``; B = 1 for
        unbatched input).

    Raises
    ------
    ConfigError
        For an unknown stage name, a state projection, or an invalid option.
    """

    def __init__(
        self,
        world: World,
        *,
        guidance: str | Guidance = "paper",
        corrector: str | Path | Corrector | None = None,
        gate: str | Gate = "min-rule",
        filter: str | SafetyFilter | None = None,  # noqa: A002 - the pipeline's word for the stage
        solver: str | None = None,
        projection: str | None = None,
        alpha: float = 0.8,
    ) -> None:
        if not isinstance(world, World):
            raise ConfigError(f"world: expected a formctl World (World.from_arrays or load_world), got {type(world).__name__}")
        if projection not in (None, "control", "off"):
            raise ConfigError(
                f"projection: {projection!r} is a state projection, which moves robots and so is not part of a "
                "controller; use projection='control' (the realisable Kabsch control term) or None"
            )
        filter_name = _stage_name(filter, "filter", FILTER_MODES)
        spec = PipelineSpec(
            guidance=_stage_name(guidance, "guidance") or "paper",
            controller=_stage_name(corrector, "corrector"),
            filter=filter_name or "none",
            solver=solver,
            projection="control" if projection == "control" else "off",
            alpha=alpha,
            gate=_stage_name(gate, "gate", GATE_MODES) or "min-rule",
        )
        if solver is not None and spec.filter == "none":
            raise ConfigError(f"solver: {solver!r} given without a named filter")
        pipe = build_pipeline(spec)
        if not isinstance(guidance, str):
            pipe = replace(pipe, guidance=guidance)
        if corrector is not None and not isinstance(corrector, (str, Path)):
            if not callable(getattr(corrector, "residual", None)):
                raise ConfigError("corrector: needs a residual(poses, world, u_guide) method (the Corrector protocol)")
            pipe = replace(pipe, corrector=corrector)
        if filter is not None and filter_name is None:
            if not callable(getattr(filter, "filter", None)):
                raise ConfigError("filter: needs a filter(poses, controls, world) method (the SafetyFilter protocol)")
            pipe = replace(pipe, safety_filter=filter)
        if not isinstance(gate, str):
            pipe = replace(pipe, gate=gate)
        elif pipe.corrector is not None:  # named: for the stages now in place (a filter drops the shield)
            pipe = replace(pipe, gate=make_gate(gate, filtered=pipe.safety_filter is not None, guidance=pipe.guidance))
        self.pipeline: Pipeline = replace(pipe, projection=None)
        self.world = world
        self.last: StageRecord | None = None
        self._state: Any = None
        self._batch: int | None = None
        self._world_b = world

    @property
    def dt(self) -> float:
        """The control period the controller assumes, seconds (``world.dt``)."""
        return self.world.dt

    def _batched(self, poses: Any, what: str) -> tuple[np.ndarray, bool]:
        try:
            arr = np.asarray(poses, dtype=float)
        except (TypeError, ValueError):
            raise StateError(f"{what}: expected a numeric array of shape (N, 3) or (B, N, 3)") from None
        n = self.world.n_robots
        if arr.ndim == 2:
            if arr.shape != (n, 3):
                raise StateError(f"{what}: expected shape ({n}, 3) or (B, {n}, 3) for the {n} robots, got {arr.shape}")
            return arr[None], True
        if arr.ndim != 3 or arr.shape[1:] != (n, 3):
            raise StateError(f"{what}: expected shape ({n}, 3) or (B, {n}, 3) for the {n} robots, got {arr.shape}")
        return arr, False

    def reset(self, poses: np.ndarray) -> None:
        """Start controlling from ``poses`` ``(N, 3)`` or ``(B, N, 3)`` (m, rad).

        Plans what a stateful guidance law needs and clears the filter's warm start. The
        batch size fixed here is the one later calls must use.

        Raises
        ------
        StateError
            For a wrong shape or a non-finite pose (the message names the robot).
        """
        arr, _ = self._batched(poses, "poses")
        b = arr.shape[0]
        if self.world.batch == b:
            world_b = self.world
        elif self.world.batch == 1:
            world_b = self.world.take(np.zeros(b, dtype=int))
        else:
            raise StateError(f"poses: {b} environments, the world has {self.world.batch}")
        check_poses(arr, world_b)
        self._world_b = world_b
        self._state = self.pipeline.reset(world_b, arr)
        self._batch = b
        self.last = None

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        """Certified controls for ``poses`` ``(N, 3)`` -> ``(N, 2)``, or ``(B, N, 3)`` -> ``(B, N, 2)``.

        Returns ``[v, omega]`` in m/s and rad/s, within ``(v_max, omega_max)``, to be held for
        ``world.dt`` seconds.

        Raises
        ------
        StateError
            Before `reset`, for a wrong shape or batch, or a non-finite pose.
        """
        if self._batch is None:
            raise StateError("Controller: call reset(poses) before the first control")
        arr, single = self._batched(poses, "poses")
        if arr.shape[0] != self._batch:
            raise StateError(f"poses: {arr.shape[0]} environments, reset with {self._batch}")
        u, self._state, self.last = self.pipeline.control(arr, self._world_b, self._state)
        return u[0] if single else u
