"""Tables, CIs and verdicts (formctl.analysis.tables, formctl.analysis.ablation)."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from formctl.analysis.ablation import ablation_configs, ablation_verdicts
from formctl.analysis.tables import Row, episode_stats, table_csv, table_markdown, write_table
from formctl.builder import PipelineSpec
from formctl.errors import ConfigError


def _eps(success, ferr, coll=None):
    coll = coll if coll is not None else [0] * len(success)
    return [{"success": bool(s), "formation_error": f, "collisions": c, "steps": 100 + i, "reward": -f * 100,
             "time_to_goal": 20.0 if s else None, "safety_violations": c, "filter_fallbacks": 0}
            for i, (s, f, c) in enumerate(zip(success, ferr, coll))]


def test_stats_closed_form():
    eps = _eps([1, 1, 0, 1], [0.1, 0.2, 0.3, 0.4])
    s = episode_stats(eps)
    fe = s["formation_error"]
    assert fe.mean == pytest.approx(0.25) and fe.std == pytest.approx(np.std([0.1, 0.2, 0.3, 0.4], ddof=1))
    half = stats.t.ppf(0.975, 3) * fe.std / 2
    assert (fe.lo, fe.hi) == pytest.approx((0.25 - half, 0.25 + half))
    assert s["time_to_goal"].n == 3 and s["steps_success"].n == 3
    assert s["steps_success"].mean == pytest.approx((100 + 101 + 103) / 3)
    su = s["success"]
    assert su.mean == 0.75 and 0 <= su.lo < 0.75 < su.hi <= 1


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 80), st.data())
def test_wilson_interval_inside_unit_and_covers_mean(n, data):
    k = data.draw(st.integers(0, n))
    s = episode_stats(_eps([1] * k + [0] * (n - k), [0.0] * n))["success"]
    assert -1e-12 <= s.lo <= s.mean + 1e-12 and s.mean - 1e-12 <= s.hi <= 1 + 1e-12
    assert s.hi - s.lo > 0  # not degenerate at 0 % or 100 %


def test_csv_json_markdown_round_trip(tmp_path):
    rows = [Row("full", "nominal", {}, _eps([1, 1, 1, 0], [0.02, 0.03, 0.02, 0.03])),
            Row("no-gate", "nominal", {}, skipped="--controller x: not built yet")]
    doc = write_table(tmp_path, "t", rows)
    back = list(csv.DictReader(io.StringIO((tmp_path / "t.csv").read_text())))
    assert back[0]["configuration"] == "full" and float(back[0]["success_mean"]) == 0.75
    assert back[1]["skipped"].startswith("--controller") and back[1]["success_mean"] == ""
    j = json.loads((tmp_path / "t.json").read_text())
    assert j == json.loads(json.dumps(doc))
    assert j["rows"][0]["stats"]["formation_error"]["mean"] == pytest.approx(0.025)
    md = (tmp_path / "t.md").read_text()
    assert "skipped: --controller x" in md and "75.0 ± 50.0" in md
    assert table_csv(rows).count("\n") == 3
    assert "success %" in table_markdown(rows, keys=("success",))


def test_configs_need_a_controller_and_name_the_paper_rows():
    with pytest.raises(ConfigError, match="--controller"):
        ablation_configs(PipelineSpec())
    names = [n for n, _ in ablation_configs(PipelineSpec(controller="random"), versus="residual-ddpg")]
    assert names[:4] == ["full", "no-projection", "no-gate", "guidance-only"]
    assert {"filter-central", "filter-decentral", "full-residual-ddpg"} <= set(names)
    specs = dict(ablation_configs(PipelineSpec(controller="random")))
    assert specs["no-gate"].gate == "none" and specs["no-projection"].projection == "off"
    assert specs["guidance-only"].controller is None
    # a filter is paired with the safe projection, since the paper's state projection voids its certificate
    assert specs["filter-central"].projection == "safe-state" and specs["filter-decentral"].projection == "safe-state"
    assert dict(ablation_configs(PipelineSpec(controller="random", projection="off")))["filter-central"].projection == "off"


def _row(name, success, ferr, controller="random", coll=None):
    return Row(name, "nominal", {"controller": controller, "filter": "none"}, _eps(success, ferr, coll))


def test_verdicts_follow_the_numbers():
    n = 30
    rows = [
        _row("full", [1] * 28 + [0] * 2, [0.02] * n),
        _row("no-projection", [1] * 28 + [0] * 2, list(np.linspace(1.0, 2.0, n))),
        _row("no-gate", [0] * n, [0.02] * n),
        _row("guidance-only", [1] * 27 + [0] * 3, [0.03] * n),
    ]
    v = {x.claim.split(" (")[0]: x for x in ablation_verdicts(rows)}
    assert v["Kabsch projection is critical for the geometry"].verdict == "supported"
    # n = 30 cannot detect a medium effect: a claim the numbers do not back is underpowered, not refuted
    assert v["Kabsch projection is critical for safety"].verdict == "underpowered"  # equal collisions
    assert v["Adaptive gate is essential"].verdict == "supported"
    assert v["Guidance alone is insufficient"].verdict == "underpowered"
    assert v["TD3 outperforms DDPG"].verdict == "skipped"
    rows += [_row("full-residual-td3", [1] * 29 + [0], [0.02] * n, "residual-td3"),
             _row("full-residual-ddpg", [1] * 10 + [0] * 20, [0.02] * n, "residual-ddpg")]
    v = {x.claim.split(" (")[0]: x for x in ablation_verdicts(rows)}
    assert v["TD3 outperforms DDPG"].verdict == "supported"
    assert v["TD3 outperforms DDPG"].p_value < 1e-4


def test_power_rule_marks_small_samples_underpowered():
    from formctl.analysis.tables import judge, required_episodes

    assert required_episodes() == 63  # medium effect (0.5), 80 % power, alpha 0.05
    assert required_episodes(alpha=0.01) > 63 and required_episodes(effect=0.8) < 63
    small_a, small_b = _row("a", [1] * 7 + [0], [0.02] * 8), _row("b", [1] * 4 + [0] * 4, [0.02] * 8)
    big_a, big_b = _row("a", [1] * 90 + [0] * 10, [0.02] * 100), _row("b", [1] * 89 + [0] * 11, [0.02] * 100)
    assert judge(False, small_a, small_b, "success", p=0.28) == "underpowered"  # n = 8: the case
    assert judge(True, small_a, small_b, "success", p=0.01) == "supported"
    assert judge(False, small_a, small_b, "success", p=0.01) == "not supported"  # significant the other way
    assert judge(False, big_a, big_b, "success", p=1.0) == "not supported"  # n = 100 could have seen it
    n = 100
    rows = [_row("full", [1] * 95 + [0] * 5, [0.02] * n), _row("guidance-only", [1] * 94 + [0] * 6, [0.03] * n)]
    v = {x.claim.split(" (")[0]: x for x in ablation_verdicts(rows)}
    assert v["Guidance alone is insufficient"].verdict == "not supported"
