"""``formctl plot``: a run folder, an episode file and a scenario give readable PNGs with a legend (issue 14)."""

import pytest
from PIL import Image

from formctl.cli import main
from formctl.commands.plot import plot_source

TOML = """
[scenario]
name = "two lines"
[[formations]]
name = "left"
start = [-6.0, -3.0]
goal = [6.0, -3.0]
shape = "triangle"
[[formations]]
name = "right"
start = [-6.0, 3.0]
goal = [6.0, 3.0]
shape = "square"
[[obstacles]]
center = [0.0, 0.0]
radius = 1.0
"""

MARKERS = ("start (formation centroid)", "goal, radius 0.18 m")


def _png(path):
    assert path.stat().st_size > 0
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 400


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plot") / "run"
    assert main(["run", "--scenario", "paper", "--episodes", "2", "--out", str(out), "--no-progress"]) == 0
    return out


def test_run_folder_gives_one_png_per_episode_with_a_legend(run_dir, tmp_path):
    drawn = plot_source(str(run_dir), tmp_path / "pics")
    assert [f.name for f in drawn.files] == ["episode_000.png", "episode_001.png"]
    for f, labels in zip(drawn.files, drawn.labels):
        _png(f)
        assert labels[:3] == ["1 triangle (3 robots)", "2 square (4 robots)", "3 x (5 robots)"]
        assert set(MARKERS) <= set(labels) and "margin d_safe = 0.3 m" in labels and "obstacle" in labels
    assert len(plot_source(str(run_dir), tmp_path / "one", episodes=1).files) == 1


def test_episode_file_png_and_gif(run_dir, tmp_path, capsys):
    assert main(["plot", str(run_dir / "episode_000.npz"), "--out", str(tmp_path / "ep.png")]) == 0
    assert "wrote" in capsys.readouterr().out
    _png(tmp_path / "ep.png")
    drawn = plot_source(str(run_dir / "episode_000.npz"), tmp_path / "ep", animate=True)
    assert drawn.files[0].suffix == ".gif" and set(MARKERS) <= set(drawn.labels[0])
    with Image.open(drawn.files[0]) as im:
        assert im.format == "GIF" and im.n_frames > 1


def test_scenario_toml_family_and_random_before_running(tmp_path):
    toml = tmp_path / "two.toml"
    toml.write_text(TOML)
    drawn = plot_source(str(toml), tmp_path / "two.png")
    _png(drawn.files[0])
    assert drawn.labels[0][:2] == ["1 left (3 robots)", "2 right (4 robots)"]
    assert "margin d_safe = 0.3 m" in drawn.labels[0]
    for source in ("family:swap", "family:ring:4", "random:3"):
        drawn = plot_source(source, tmp_path / f"{source.replace(':', '-')}.png")
        _png(drawn.files[0])
        assert set(MARKERS) <= set(drawn.labels[0])


@pytest.mark.parametrize("argv, message", [
    (["no-such-scenario"], "no such file, and not a preset"),
    (["missing.npz"], "no such episode file"),
    (["family:nope"], "unknown 'nope'"),
    (["paper", "--animate"], "no motion yet"),
    (["paper", "--out", "x.gif"], "should end in .png"),
])
def test_bad_inputs_exit_2_with_one_line(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["plot", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("formctl: error:") and message in err


def test_a_folder_without_episodes_and_a_file_that_is_no_episode(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert main(["plot", str(tmp_path / "empty")]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "junk.npz")]) == 2
    assert "not a readable episode file" in capsys.readouterr().err
