import json
import subprocess
import sys

import numpy as np
import pytest

from formctl.cli import main
from formctl.io import EPISODE_KEYS, OPTIONAL_EPISODE_KEYS, atomic_write_text, load_episode


def test_run_writes_design_schema(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "random", "--episodes", "3", "--seed", "5", "--out", str(out), "--noise"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert [e["file"] for e in doc["episodes"]] == ["episode_000.npz", "episode_001.npz", "episode_002.npz"]
    assert [e["seed"] for e in doc["episodes"]] == [5, 6, 7]
    for key in ("success", "time_to_goal", "steps", "formation_error", "collisions", "safety_violations", "reward"):
        assert key in doc["episodes"][0]
        assert set(doc["summary"][key]) >= {"mean", "std"}
    data = load_episode(out / "episode_000.npz")
    assert set(data) == set(EPISODE_KEYS) | set(OPTIONAL_EPISODE_KEYS)
    assert list(data["names"]) == ["triangle", "square", "x"] and str(data["scenario"]) == "random-5"
    k = doc["episodes"][0]["steps"]
    n = 12
    assert data["poses"].shape == (k + 1, n, 3) and data["controls"].shape == (k, n, 2)
    assert data["group"].shape == (n,) and data["offsets"].shape == (n, 2)
    assert data["goals"].shape == (3, 2) and data["obstacles"].shape == (3, 3) and data["workspace"].shape == (4,)
    assert float(data["alpha"]) == 0.8 and int(data["seed"]) == 5
    assert "success %" in capsys.readouterr().out


def test_run_projection_off_records_alpha_zero(tmp_path):
    out = tmp_path / "r"
    assert main(["run", "paper", "--episodes", "1", "--out", str(out), "--projection", "off"]) == 0
    assert float(load_episode(out / "episode_000.npz")["alpha"]) == 0.0


def test_same_seed_same_files(tmp_path):
    for name in ("a", "b"):
        assert main(["run", "random", "--episodes", "2", "--seed", "3", "--noise", "--out", str(tmp_path / name)]) == 0
    a, b = load_episode(tmp_path / "a/episode_001.npz"), load_episode(tmp_path / "b/episode_001.npz")
    np.testing.assert_array_equal(a["poses"], b["poses"])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "nowhere.toml", "--out", "{out}"], "no such file"),
        (["run", "paper", "--out", "{out}", "--guidance", "magic"], "--guidance: unknown guidance 'magic'"),
        (["run", "paper", "--out", "{out}", "--episodes", "0"], "--episodes: must be >= 1"),
        (["run", "paper", "--out", "{out}", "--alpha", "1.5"], "--alpha: must be in"),
        (["run", "paper", "--out", "{out}", "--controller", "nope.pt"], "--controller: 'nope.pt'"),
        (["run", "paper", "--out", "{out}", "--projection", "sideways"], "invalid choice"),
    ],
)
def test_bad_input_exit_2_one_line(tmp_path, argv, message):
    argv = [a.replace("{out}", str(tmp_path / "o")) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "formctl.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_bad_scenario_field_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\nname = "x"\ncolour = "red"\n[[formations]]\nshape="square"\nstart=[0.0,0.0]\ngoal=[5.0,5.0]\n')
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "scenario.colour: unknown key" in capsys.readouterr().err


def test_existing_results_are_not_overwritten(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "paper", "--episodes", "1", "--out", str(out)]) == 0
    before = (out / "metrics.json").read_bytes()
    assert main(["run", "paper", "--episodes", "1", "--out", str(out), "--noise"]) == 2
    assert "already holds results" in capsys.readouterr().err
    assert (out / "metrics.json").read_bytes() == before


def test_resume_keeps_finished_episodes(tmp_path):
    out = tmp_path / "r"
    argv = ["run", "random", "--episodes", "4", "--seed", "1", "--batch", "2", "--out", str(out)]
    assert main(argv) == 0
    full = json.loads((out / "metrics.json").read_text())
    # simulate a run killed after its first chunk: drop the last two episodes
    partial = dict(full, complete=False, episodes=full["episodes"][:2])
    atomic_write_text(out / "metrics.json", json.dumps(partial))
    (out / "episode_002.npz").unlink()
    stamp = (out / "episode_000.npz").stat().st_mtime_ns
    assert main(argv) == 0
    again = json.loads((out / "metrics.json").read_text())
    assert again["complete"] and again["episodes"] == full["episodes"]
    assert (out / "episode_000.npz").stat().st_mtime_ns == stamp


def test_demo_writes_png(tmp_path):
    assert main(["demo", "--out", str(tmp_path / "d")]) == 0
    png = (tmp_path / "d" / "trajectories.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_load_episode_refuses_foreign_file(tmp_path):
    f = tmp_path / "x.npz"
    np.savez(f, poses=np.zeros((2, 1, 3)))
    from formctl.errors import ConfigError

    with pytest.raises(ConfigError, match="missing controls"):
        load_episode(f)


def test_readme_python_example_runs():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    success, _, collisions = proc.stdout.split()
    assert float(success) == 1.0 and int(collisions) == 0
