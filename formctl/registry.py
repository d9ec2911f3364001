"""Name -> factory registries for every swappable stage, resolved lazily.

Entries are ``"module:attribute"`` strings so that naming a stage imports only what it
needs (torch for the learned correctors, casadi for NMPC). A factory is called with keyword
options and returns the stage object. Add an entry with `register`.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from formctl.errors import ConfigError

__all__ = ["GUIDANCE", "FILTERS", "PROJECTIONS", "CONTROLLERS", "register", "resolve", "names"]

GUIDANCE: dict[str, str] = {
    "paper": "formctl.guidance.potential_field:PotentialFieldGuidance",
    "virtual": "formctl.guidance.virtual_structure:VirtualStructureGuidance",
    "nmpc": "formctl.guidance.nmpc:NmpcGuidance",
}
FILTERS: dict[str, str] = {
    "central": "formctl.safety.cbf_qp:make_central_filter",
    "decentral": "formctl.safety.cbf_qp:make_decentral_filter",
}
PROJECTIONS: dict[str, str] = {
    "state": "formctl.kabsch:KabschProjection",
    "safe-state": "formctl.safety.projection:SafeKabschProjection",
    "control": "formctl.safety.projection:make_control_projection",
}
CONTROLLERS: dict[str, str] = {
    "residual-td3": "formctl.rl.residual:load_shipped_td3",
    "residual-ddpg": "formctl.rl.residual:load_shipped_ddpg",
    "residual-td3-virtual": "formctl.rl.residual:load_shipped_td3_virtual",
    "random": "formctl.correctors:RandomResidual",
    "zero": "formctl.correctors:ZeroResidual",
}

#: Loads a corrector from a policy file (``--controller PATH``): ``.npz`` and ``.onnx`` exports
#: without torch, anything else (``.pt``) through `formctl.rl.residual.load_corrector`.
CHECKPOINT_LOADER = "formctl.rl.exported:load_policy_file"

_KINDS = {"guidance": GUIDANCE, "filter": FILTERS, "projection": PROJECTIONS, "controller": CONTROLLERS}


def register(kind: str, name: str, target: str) -> None:
    """Add or replace ``name`` in the registry ``kind`` (guidance, filter, projection, controller)."""
    _KINDS[kind][name] = target


def names(kind: str) -> list[str]:
    """Registered names of ``kind``."""
    return sorted(_KINDS[kind])


def resolve(kind: str, name: str, **options: Any) -> Any:
    """Build the stage registered as ``name``.

    Raises
    ------
    ConfigError
        For an unknown name, or one whose module is not available (e.g. the ``rl`` extra is
        not installed); the message says which.
    """
    table = _KINDS[kind]
    if name not in table:
        raise ConfigError(f"--{kind}: unknown {kind} {name!r}; choose from {', '.join(sorted(table))}")
    return load_target(table[name], f"--{kind} {name}", **options)


def load_target(target: str, label: str, **options: Any) -> Any:
    """Import ``"module:attribute"`` and call it with ``options``; ``label`` names it in errors.

    Raises
    ------
    ConfigError
        When the module is missing, the attribute does not exist, or an option is not accepted.
    """
    module, _, attr = target.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"{label}: needs {exc.name!r}, which is not installed or not built yet") from None
    except AttributeError:
        raise ConfigError(f"{label}: {target} does not exist") from None
    try:  # refuse an option the factory does not take, naming it, before calling
        inspect.signature(factory).bind(**options)
    except TypeError as exc:
        raise ConfigError(f"{label}: {exc}") from None
    except ValueError:  # no introspectable signature: let the call decide
        pass
    return factory(**options)
