"""Library code never imports the CLI: only `formctl.cli` and `formctl.commands` may."""

import ast
from pathlib import Path

import formctl

ROOT = Path(formctl.__file__).resolve().parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Every module an import statement of ``tree`` names (relative imports resolved)."""
    out: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            name = ".".join([*base, node.module] if node.module else base)
            out.add(name)
            out.update(f"{name}.{alias.name}" for alias in node.names)
    return out


def _is_cli(module: str) -> bool:
    return module == "formctl.cli" or module == "formctl.commands" or module.startswith("formctl.commands.")


def test_resolves_relative_and_from_imports():
    tree = ast.parse("from .. import commands\nfrom ..commands.common import x\nimport formctl.commands.run\n")
    got = _imported(tree, "formctl.analysis.report", is_package=False)
    assert {"formctl.commands", "formctl.commands.common", "formctl.commands.run"} <= got


def test_library_modules_do_not_import_the_cli():
    offenders = []
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_name(path)
        if _is_cli(module):
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        bad = sorted(m for m in _imported(tree, module, path.name == "__init__.py") if _is_cli(m))
        offenders += [f"{module} imports {m}" for m in bad]
    assert not offenders, "library code must not import the CLI:\n" + "\n".join(offenders)


def test_correctors_and_the_controller_import_no_environment_or_torch():
    """The torch policy needs no gymnasium; the controller and exported policies need neither torch nor gymnasium."""
    import subprocess
    import sys

    code = ("import sys; import formctl.rl.residual; bad = [m for m in ('gymnasium', 'pettingzoo') if m in sys.modules]; "
            "import formctl.rl.exported, formctl.controller; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
    code = ("import sys; import formctl, formctl.rl.exported, formctl.controller; "
            "print([m for m in ('torch', 'gymnasium', 'casadi') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
