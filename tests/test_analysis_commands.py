"""``formctl ablate`` and ``formctl reproduce`` end to end, and the figures from saved files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from formctl.analysis.plots import animate_episode, plot_learning_curves, read_jsonl
from formctl.cli import main
from formctl.errors import ConfigError
from formctl.io import load_episode


def test_ablate_writes_tables_resumes_and_skips_unbuilt(tmp_path, capsys):
    out = tmp_path / "abl"
    argv = ["ablate", "--controller", "random", "--episodes", "3", "--horizon", "120", "--out", str(out),
            "--conditions", "nominal", "--versus", "no-such-controller-xyz"]
    # an unknown --versus is refused up front (ConfigError -> exit 2)
    assert main(argv) == 2
    argv[-1] = "zero"
    assert main(argv) == 0
    doc = json.loads((out / "ablation.json").read_text())
    names = {r["configuration"]: r for r in doc["rows"]}
    assert names["full"]["episodes"] == 3 and names["full-zero"]["episodes"] == 3
    for r in doc["rows"]:  # a stage not built yet is a skipped row, anything else ran
        assert (r["skipped"] is None) == (r["episodes"] == 3)
    assert (out / "ablation.csv").exists() and (out / "ablation.md").exists()
    Image.open(out / "ablation.png").verify()
    first = (out / "full" / "nominal" / "seed_0" / "metrics.json").stat().st_mtime_ns
    assert main(argv) == 0  # finished folders are reused, not re-run
    assert (out / "full" / "nominal" / "seed_0" / "metrics.json").stat().st_mtime_ns == first
    assert json.loads((out / "ablation.json").read_text())["rows"][0]["stats"] == doc["rows"][0]["stats"]


def test_ablate_refuses_too_few_episodes(tmp_path):
    assert main(["ablate", "--controller", "random", "--episodes", "1", "--out", str(tmp_path)]) == 2


def _write_logs(folder, n=30, seed=0):
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    with open(folder / "log.jsonl", "w") as fh:
        for i in range(n):
            fh.write(json.dumps({"episode": i, "env_steps": 640 * (i + 1), "reward": float(-1000 + 20 * i + rng.normal()),
                                 "success": bool(i > n // 2), "goal_radius": 0.5, "critic_loss": None,
                                 "actor_loss": None, "wall_time": float(i)}) + "\n")
    with open(folder / "eval.jsonl", "w") as fh:
        for i in range(0, n, 10):
            fh.write(json.dumps({"episode": i, "env_steps": 640 * (i + 1), "success_rate": i / n, "mean_reward": -500.0,
                                 "formation_error": 0.03, "collisions": 1.0}) + "\n")


def test_learning_curves_from_logs(tmp_path):
    _write_logs(tmp_path / "td3")
    _write_logs(tmp_path / "ddpg", seed=1)
    png = plot_learning_curves({"TD3": tmp_path / "td3", "DDPG": tmp_path / "ddpg"}, tmp_path / "fig1.png")
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 600
    (tmp_path / "bad.jsonl").write_text('{"a": 1}\nnot json\n')
    with pytest.raises(ConfigError, match="bad.jsonl:2"):
        read_jsonl(tmp_path / "bad.jsonl")


def test_animation_is_a_gif_with_one_frame_per_stride(tmp_path):
    assert main(["run", "random", "--episodes", "1", "--seed", "3", "--out", str(tmp_path / "run")]) == 0
    ep = load_episode(tmp_path / "run" / "episode_000.npz")
    gif = animate_episode(ep, tmp_path / "a.gif", stride=20)
    with Image.open(gif) as im:
        assert im.format == "GIF"
        assert im.n_frames == len(range(0, len(ep["poses"]), 20)) + (0 if (len(ep["poses"]) - 1) % 20 == 0 else 1)


def test_reproduce_quick_produces_the_report(tmp_path, capsys):
    out = tmp_path / "rep"
    logs = tmp_path / "logs" / "td3"
    _write_logs(logs)
    assert main(["reproduce", "--quick", "--out", str(out), "--logs", f"TD3={logs}"]) == 0
    md = (out / "report.md").read_text()
    for heading in ("Table III", "Table IV", "Table V", "Table VI", "Fig. 1", "Eq. (9)", "linear analysis"):
        assert heading in md
    pngs = sorted(out.glob("*.png"))
    assert {p.name for p in pngs} >= {"fig_ablation.png", "fig_deviation.png", "fig_poles.png",
                                      "fig_trajectories.png", "fig1_learning_curves.png"}
    for p in pngs:
        assert f"({p.name})" in md
        with Image.open(p) as im:
            im.verify()
            assert im.format == "PNG"
    assert "wall time" in md and "numpy" in md and "10000" in md


def test_single_threaded_restores_the_settings(monkeypatch):
    import os

    from formctl.analysis.report import single_threaded

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with single_threaded():
        assert os.environ["OMP_NUM_THREADS"] == "1"
    assert "OMP_NUM_THREADS" not in os.environ
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    with single_threaded():
        assert os.environ["OMP_NUM_THREADS"] == "2"  # the user's choice wins
