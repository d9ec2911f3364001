"""The command line a researcher expects (issue 14): defaults in --help, one scenario flag, names, progress."""

import argparse
import json

import pytest
from test_faults import TWO as BASE_TWO

import formctl.evaluation as evaluation
from formctl.cli import build_parser, main

TWO = BASE_TWO.replace('name = "two"', 'name = "two formations"')


def _subparsers():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


@pytest.mark.parametrize("name", sorted(_subparsers()))
def test_help_shows_every_default(name):
    p = _subparsers()[name]
    text = p.format_help()
    for action in p._actions:
        if isinstance(action, argparse._HelpAction) or not action.option_strings:
            continue
        assert action.help, f"{name} {action.option_strings[0]} has no help text"
    assert text.count("(default:") >= sum(1 for a in p._actions if a.option_strings and a.help) - 1


def test_seed_flag_means_the_same_everywhere():
    for name, p in _subparsers().items():
        for action in p._actions:
            if "--seed" in action.option_strings and action.help:
                assert name == "demo" or "episode 0" in action.help, name


def test_scenario_flag_and_deprecated_positional_agree(tmp_path, capsys):
    assert main(["run", "--scenario", "paper", "--out", str(tmp_path / "a")]) == 0
    assert main(["run", "paper", "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert a["episodes"] == b["episodes"]
    assert main(["run", "paper", "--scenario", "random", "--out", str(tmp_path / "c")]) == 2
    assert "given twice" in capsys.readouterr().err


def test_table_and_metrics_carry_the_scenario_name(tmp_path, capsys):
    toml = tmp_path / "two.toml"
    toml.write_text(TWO)
    assert main(["run", "--scenario", str(toml), "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "two formations nominal" in out and "two.toml" not in out.splitlines()[1]
    doc = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert doc["scenario_name"] == "two formations"
    assert {e["scenario"] for e in doc["episodes"]} == {"two formations"}


def test_progress_moves_within_one_batch(tmp_path, monkeypatch):
    """The bar ticks once per finished episode while the batch is still being simulated."""
    ticks = []
    state = {"inside": False}

    class Bar:
        def __init__(self, *a, **k):
            self.n = k.get("initial", 0)

        def update(self, n=1):
            self.n += n
            ticks.append((self.n, state["inside"]))

        def close(self):
            pass

    real = evaluation.simulate

    def spy(*a, **k):
        state["inside"] = True
        try:
            return real(*a, **k)
        finally:
            state["inside"] = False

    monkeypatch.setattr(evaluation, "tqdm", Bar)
    monkeypatch.setattr(evaluation, "simulate", spy)
    assert main(["run", "--scenario", "random", "--episodes", "6", "--out", str(tmp_path / "r")]) == 0
    assert [n for n, _ in ticks] == [1, 2, 3, 4, 5, 6]
    assert sum(inside for _, inside in ticks) >= 3  # not one jump at the end of the batch


def test_compare_without_flags_compares_every_guidance_law():
    from formctl.commands.compare import DEFAULT_LAWS
    from formctl.registry import GUIDANCE

    args = build_parser().parse_args(["compare"])
    assert args.guidance.split(",") == ["paper", "virtual", "nmpc"] == list(DEFAULT_LAWS)
    assert set(DEFAULT_LAWS) <= set(GUIDANCE)
    assert 3 <= args.episodes <= 10 and args.scenario == "random"
    help_text = _subparsers()["compare"].format_help()
    assert "paper,virtual,nmpc" in help_text and "(default: 5)" in help_text
