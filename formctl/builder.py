"""Build a `Pipeline` from names (what the CLI and config files use).

`PipelineSpec` is the typed, validated description of a pipeline: which guidance law,
corrector, safety filter, QP solver and projection, and whether the disturbance is on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from formctl.dynamics import GaussianDisturbance
from formctl.errors import ConfigError
from formctl.pipeline import Gate, Guidance, Pipeline, Projection, UnicyclePlant
from formctl.registry import CHECKPOINT_LOADER, CONTROLLERS, FILTERS, GUIDANCE, PROJECTIONS, load_target, resolve

__all__ = ["PipelineSpec", "build_pipeline", "make_gate", "PROJECTION_MODES", "FILTER_MODES", "GATE_MODES"]

PROJECTION_MODES = ("state", "safe-state", "control", "off")
GATE_MODES = ("min-rule", "none", "goal-fade", "fade", "shield", "no-regret")
FILTER_MODES = ("none", "central", "decentral")
#: Seconds the clearance shield runs a stateless guidance law as its backup (2 s left contacts near walls).
BACKUP_HORIZON = 4.0


@dataclass(frozen=True)
class PipelineSpec:
    """Names and options of every stage.

    Attributes
    ----------
    guidance : str
        A registered guidance law (``paper``, ``virtual``, ``nmpc``).
    controller : str or None
        ``None`` for guidance only; a registered corrector name (``residual-td3``, ``random``)
        or the path of a checkpoint.
    filter : str
        ``none``, ``central`` or ``decentral``.
    solver : str or None
        QP backend for the filter (default: the filter's own default).
    projection : str
        ``state`` (the paper's Kabsch projection), ``safe-state``, ``control`` or ``off``.
    alpha : float
        Projection fraction in [0, 1].
    noise : bool
        The paper's Gaussian disturbance.
    gate : str
        ``min-rule`` (the paper's adaptive gate), ``none`` (lambda = 1), or formctl's no-regret
        safeguards over the min rule: ``goal-fade`` (the residual fades out near the goal),
        ``fade`` (the proximity fade, stateless: usable in training) and ``no-regret`` (the
        clearance shield over the re-arming progress monitor; `formctl.safety.safeguard`).
    gate_scale, lambda_min : float
        Gate parameters (m, dimensionless).
    """

    guidance: str = "paper"
    controller: str | None = None
    filter: str = "none"
    solver: str | None = None
    projection: str = "state"
    alpha: float = 0.8
    noise: bool = False
    gate: str = "min-rule"
    gate_scale: float = 2.5
    lambda_min: float = 0.2

    def __post_init__(self) -> None:
        if self.guidance not in GUIDANCE:
            raise ConfigError(f"--guidance: unknown guidance {self.guidance!r}; choose from {', '.join(sorted(GUIDANCE))}")
        if self.filter not in FILTER_MODES:
            raise ConfigError(f"--filter: unknown filter {self.filter!r}; choose from {', '.join(FILTER_MODES)}")
        if self.projection not in PROJECTION_MODES:
            raise ConfigError(
                f"--projection: unknown projection {self.projection!r}; choose from {', '.join(PROJECTION_MODES)}"
            )
        if not 0.0 <= self.alpha <= 1.0:
            raise ConfigError(f"--alpha: must be in [0, 1], got {self.alpha}")
        if self.solver is not None and self.filter == "none":
            raise ConfigError(f"--solver: {self.solver!r} is only used by a safety filter; add --filter central or "
                              "--filter decentral")
        if self.gate not in GATE_MODES:
            raise ConfigError(f"--gate: unknown gate {self.gate!r}; choose from {', '.join(GATE_MODES)}")
        if self.controller is not None and self.controller not in CONTROLLERS and not Path(self.controller).exists():
            raise ConfigError(
                f"--controller: {self.controller!r} is neither a registered controller "
                f"({', '.join(sorted(CONTROLLERS))}) nor an existing checkpoint file"
            )

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for result files)."""
        return asdict(self)


def make_gate(name: str, scale: float = 2.5, lambda_min: float = 0.2, projection: Projection | None = None,
              filtered: bool = False, guidance: Guidance | None = None) -> Gate:
    """The gate named ``name`` (one of `GATE_MODES`), over the min rule with ``scale`` (m) and ``lambda_min``.

    ``projection`` is the loop's state projection, which the ``no-regret`` gate's clearance
    shield runs in its prediction (None: robots are predicted on their own). With ``filtered``
    (a safety filter follows the gate) ``no-regret`` has no shield: the filter keeps the
    clearance itself, and a shield that predicts without it cuts residuals that the filter
    would make safe (docs/rl.md); ``shield`` (the clearance shield over the min rule alone, which
    keeps no state and so can be trained under) is then the min rule. A ``guidance`` whose class
    sets ``stateless = True`` (the paper law) or ``pure_command = True`` (the virtual structure:
    its state can be copied and rolled out) becomes the shield's backup: besides holding each
    candidate control for 1 s, it predicts one step of it and then 4 s of that law in closed loop
    (`formctl.safety.safeguard.ClearanceShieldGate`).
    """
    from formctl.safety.gate import ConstantGate, ResidualGate
    from formctl.safety.safeguard import ClearanceShieldGate, GoalFadeGate, ProximityFadeGate, no_regret_gate

    if name == "none":
        return ConstantGate(1.0)
    base = ResidualGate(scale, lambda_min)
    if name == "goal-fade":
        return GoalFadeGate(base)
    if name == "fade":
        return ProximityFadeGate(base, 1.0)
    backup = guidance if getattr(guidance, "stateless", False) or getattr(guidance, "pure_command", False) else None
    if name == "shield":  # stateless, so training environments take it (no-regret's monitor is not)
        return base if filtered else ClearanceShieldGate(base, projection=projection, backup=backup,
                                                         backup_horizon=BACKUP_HORIZON)
    if name == "no-regret":
        return no_regret_gate(base, projection=projection, shield=None if filtered else 1.0, backup=backup,
                              backup_horizon=BACKUP_HORIZON)
    if name != "min-rule":
        raise ConfigError(f"--gate: unknown gate {name!r}; choose from {', '.join(GATE_MODES)}")
    return base


def build_pipeline(spec: PipelineSpec) -> Pipeline:
    """Instantiate the stages named by ``spec``.

    Raises
    ------
    ConfigError
        If a named stage is unknown or its optional dependency is missing.
    """
    guidance = resolve("guidance", spec.guidance)
    corrector = gate = None
    if spec.controller is not None:
        if spec.controller in CONTROLLERS:
            corrector = resolve("controller", spec.controller)
        else:
            corrector = load_target(CHECKPOINT_LOADER, "--controller", path=spec.controller)
    safety_filter = None
    if spec.filter != "none":
        opts = {} if spec.solver is None else {"solver": spec.solver}
        safety_filter = resolve("filter", spec.filter, **opts)
    projection = None
    terms: tuple = ()
    if spec.projection in ("state", "safe-state"):
        projection = resolve("projection", spec.projection, alpha=spec.alpha)
    elif spec.projection == "control":
        terms = (resolve("projection", "control", alpha=spec.alpha),)
    if corrector is not None:
        gate = make_gate(spec.gate, spec.gate_scale, spec.lambda_min, projection, filtered=safety_filter is not None,
                         guidance=guidance)
    plant = UnicyclePlant(GaussianDisturbance() if spec.noise else None)
    return Pipeline(
        guidance=guidance,
        corrector=corrector,
        gate=gate,
        control_terms=terms,
        safety_filter=safety_filter,
        plant=plant,
        projection=projection,
    )


_ = (FILTERS, PROJECTIONS)  # registries consulted through `resolve`
