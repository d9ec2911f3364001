"""Meta-tests in the python-control style: the public API is exported and documented."""

import importlib
import importlib.util
import inspect
import pkgutil

import pytest

import formctl

MODULES = sorted(m.name for m in pkgutil.walk_packages(formctl.__path__, "formctl."))
#: Modules whose public functions must document every parameter by name.
STRICT = ("formctl.dynamics", "formctl.kabsch", "formctl.formations", "formctl.metrics", "formctl.io",
          "formctl.simulator", "formctl._kernels", "formctl.safety.barriers", "formctl.safety.cbf_qp",
          "formctl.safety.projection", "formctl.safety.solvers", "formctl.safety.gate", "formctl.world",
          "formctl.evaluation", "formctl.pipeline", "formctl.controller")
#: Modules whose public classes' public methods must document every parameter too.
STRICT_METHODS = tuple(f"formctl.analysis.{m}" for m in ("perturbation", "linear", "tables", "ablation", "plots", "report",
                                                       "family_table"))


@pytest.mark.parametrize("name", MODULES)
def test_all_exports_exist_and_are_documented(name):
    module = importlib.import_module(name)
    exported = getattr(module, "__all__", None)
    if exported is None:
        assert name.startswith("formctl.commands") or name == "formctl.cli" or not [
            n for n, o in vars(module).items()
            if not n.startswith("_") and (inspect.isfunction(o) or inspect.isclass(o)) and o.__module__ == name
        ], f"{name} defines public names but no __all__"
        return
    for item in exported:
        if importlib.util.find_spec(f"{name}.{item}") if hasattr(module, "__path__") else False:
            continue  # a submodule listed in a package's __all__
        assert hasattr(module, item), f"{name}.__all__ lists missing {item}"
        obj = getattr(module, item)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert inspect.getdoc(obj), f"{name}.{item} has no docstring"


def _public_functions(obj, methods):
    if inspect.isfunction(obj):
        return [obj]
    if methods and inspect.isclass(obj):
        return [v for k, v in vars(obj).items() if inspect.isfunction(v) and not k.startswith("_")]
    return []


@pytest.mark.parametrize("name", STRICT + STRICT_METHODS)
def test_parameters_documented(name):
    module = importlib.import_module(name)
    for item in module.__all__:
        if item == "plot_trajectories":  # its parameters are described in prose
            continue
        for f in _public_functions(getattr(module, item), name in STRICT_METHODS):
            doc = inspect.getdoc(f) or ""
            assert doc, f"{name}.{f.__qualname__} has no docstring"
            for param in inspect.signature(f).parameters:
                assert param == "self" or param in doc, f"{name}.{f.__qualname__}: parameter {param!r} not documented"


def test_unknown_stage_option_is_refused():
    from formctl.errors import ConfigError
    from formctl.registry import resolve

    with pytest.raises(ConfigError, match="--guidance paper"):
        resolve("guidance", "paper", colour="red")


def test_core_imports_without_torch(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import formctl, formctl.simulator, formctl.builder, formctl.cli, formctl.guidance, formctl.safety\n"
        "from formctl.builder import PipelineSpec, build_pipeline\n"
        "build_pipeline(PipelineSpec())\n"
        "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
