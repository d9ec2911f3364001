"""docs/scenario.md's key tables are what `key_reference` renders from the dataclasses (so they cannot drift)."""

from dataclasses import fields
from pathlib import Path

from formctl.scenario import CHECKS
from formctl.scenario_reference import KEY_SECTIONS, key_reference

DOC = Path(__file__).resolve().parents[1] / "docs" / "scenario.md"
BEGIN, END = "<!-- key-reference:begin -->\n", "<!-- key-reference:end -->"


def test_committed_reference_equals_the_rendered_one():
    text = DOC.read_text()
    committed = text[text.index(BEGIN) + len(BEGIN) : text.index(END)]
    assert committed == key_reference(), (
        "docs/scenario.md is stale; paste the output of "
        "python -c 'from formctl.scenario_reference import key_reference; print(key_reference())'")


def test_every_key_has_a_meaning_and_a_checker():
    for section, cls, _ in KEY_SECTIONS:
        for f in fields(cls):
            assert f.metadata.get("doc"), f"{section}.{f.name} has no meaning in its metadata"
            assert "unit" in f.metadata, f"{section}.{f.name} has no unit entry"
            assert f.name in CHECKS[section], f"{section}.{f.name} has no checker"
            assert getattr(CHECKS[section][f.name], "describe", ""), f"{section}.{f.name}: checker has no range"
    rendered = key_reference()
    assert "| `goal_radius` | `0.18` | m | (0, 100] |" in rendered
    assert "| `start` | required | m |" in rendered


def test_the_example_scenario_of_the_page_loads(tmp_path):
    from formctl.scenario import load_scenario

    text = DOC.read_text()
    toml = text[text.index("```toml\n") + 8 : text.index("```", text.index("```toml\n") + 8)]
    (tmp_path / "ex.toml").write_text(toml)
    cfg = load_scenario(tmp_path / "ex.toml")
    assert cfg.scenario.name == "two lines" and [f.label(m) for m, f in enumerate(cfg.formations)] == ["left",
                                                                                                       "formation1"]
