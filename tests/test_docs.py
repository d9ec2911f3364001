"""Examples in docs/ and examples/ run as written."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks(path: Path) -> list[str]:
    """Fenced ``python`` blocks that are whole programs (they import formctl)."""
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)
    return [b for b in blocks if "import formctl" in b]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600, cwd=cwd)


def test_api_doc_example_runs(tmp_path):
    blocks = _python_blocks(ROOT / "docs" / "api.md")
    assert blocks, "docs/api.md lost its runnable example"
    for code in blocks:
        proc = _run(["-c", code], tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert "both formations home" in proc.stdout


@pytest.mark.parametrize("example", sorted(p.name for p in (ROOT / "examples").glob("*.py")))
def test_examples_run(example, tmp_path):
    proc = _run([str(ROOT / "examples" / example)], tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
