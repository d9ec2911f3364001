"""formctl: rigid multi-formation control of wheeled mobile robots.

Classical guidance plus an optimisation-based safety filter first; learned residual
policies plug in as correctors. See ``docs/`` and the README.

The names below load on first use (PEP 562), so ``import formctl`` (and the command line's
start) stays light. When Gymnasium is installed, importing formctl registers the environment
``formctl/MultiFormation-v0`` (`formctl.rl.env.MultiFormationEnv`) for ``gymnasium.make``.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
from typing import Any

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    "CheckpointError": "formctl.errors",
    "ConfigError": "formctl.errors",
    "FormctlError": "formctl.errors",
    "SolverError": "formctl.errors",
    "StateError": "formctl.errors",
    "Controller": "formctl.controller",
    "PipelineSpec": "formctl.builder",
    "build_pipeline": "formctl.builder",
    "simulate": "formctl.simulator",
    "ScenarioConfig": "formctl.scenario",
    "load_scenario": "formctl.scenario",
    "paper_scenario": "formctl.generators",
    "random_scenario": "formctl.generators",
    "World": "formctl.world",
    "build_world": "formctl.world",
    "load_world": "formctl.world",
}

__all__ = [*_EXPORTS, "__version__"]

#: Gymnasium id of the multi-formation environment.
GYM_ENV_ID = "formctl/MultiFormation-v0"


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'formctl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


def _register_gym(gymnasium: Any) -> None:
    """Register `GYM_ENV_ID` with ``gymnasium`` (the environment itself loads on ``make``)."""
    if gymnasium is None or not hasattr(gymnasium, "registry"):  # blocked (sys.modules entry None) or partial
        return
    if GYM_ENV_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ENV_ID, entry_point="formctl.rl.env:MultiFormationEnv")


class _RegisteringLoader(importlib.abc.Loader):
    """Gymnasium's own loader, registering formctl's environment once Gymnasium has loaded."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def create_module(self, spec: Any) -> Any:
        return self._inner.create_module(spec)

    def exec_module(self, module: Any) -> None:
        self._inner.exec_module(module)
        try:
            _register_gym(module)
        except Exception:  # noqa: BLE001 - never break ``import gymnasium``
            pass

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class _GymnasiumHook(importlib.abc.MetaPathFinder):
    """Registers the environment when Gymnasium is imported after formctl (no import cost before)."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        if spec is not None and spec.loader is not None:
            spec.loader = _RegisteringLoader(spec.loader)
        return spec


if "gymnasium" in sys.modules:
    _register_gym(sys.modules["gymnasium"])
elif not any(isinstance(f, _GymnasiumHook) for f in sys.meta_path):
    sys.meta_path.insert(0, _GymnasiumHook())
