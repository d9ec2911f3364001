"""formctl: rigid multi-formation control of wheeled mobile robots.

Classical guidance plus an optimisation-based safety filter first; learned residual
policies plug in as correctors. See DESIGN notes in ``docs/`` and the README.
"""

from formctl.builder import PipelineSpec, build_pipeline
from formctl.controller import Controller
from formctl.errors import CheckpointError, ConfigError, FormctlError, SolverError, StateError
from formctl.generators import paper_scenario, random_scenario
from formctl.scenario import ScenarioConfig, load_scenario
from formctl.simulator import simulate
from formctl.world import World, build_world, load_world

__version__ = "0.1.0"

__all__ = [
    "CheckpointError",
    "Controller",
    "PipelineSpec",
    "build_pipeline",
    "simulate",
    "ConfigError",
    "FormctlError",
    "ScenarioConfig",
    "SolverError",
    "StateError",
    "World",
    "build_world",
    "load_scenario",
    "load_world",
    "paper_scenario",
    "random_scenario",
    "__version__",
]
