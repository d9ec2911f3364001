"""The stage protocols of one control step and the `Pipeline` that composes them.

::

    observe -> guidance u_g -> (+ gate lambda * residual) -> control terms -> safety filter
            -> clip -> plant step (+ disturbance) -> projection -> metrics

Each stage is a small protocol; a pipeline holds one object per stage and any stage except
the guidance can be ``None`` (switched off). Stages are composed, never subclassed into each
other. All arrays are batched: poses ``(B, N, 3)``, controls ``(B, N, 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from formctl.dynamics import GaussianDisturbance, unicycle_step, wrap_angle
from formctl.world import World

__all__ = [
    "Guidance",
    "Corrector",
    "Gate",
    "ControlTerm",
    "SafetyFilter",
    "FilterResult",
    "Plant",
    "UnicyclePlant",
    "Projection",
    "Pipeline",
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
