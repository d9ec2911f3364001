"""``formctl eval TARGET --families``: the table files, numbers from the cells, resume after an interrupt, bad names."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import formctl.runfolder as runfolder
from formctl.analysis.family_table import (
    Column,
    FamilyRow,
    FamilyTable,
    RegretCheck,
    cell_text,
    paired_difference,
    paired_time_to_goal,
)
from formctl.analysis.tables import Row
from formctl.cli import main
from formctl.errors import ConfigError
from formctl.families import FAMILIES, parse_families

ARGV = ["eval", "residual-td3", "--families", "swap,gap", "--episodes", "2", "--horizon", "80", "--workers", "1",
        "--no-progress"]
FOLDERS = ["swap-2/nominal/paper", "swap-2/nominal/residual-td3", "gap-3/nominal/paper", "gap-3/nominal/residual-td3"]


def _state(folder: Path) -> dict[str, tuple[int, str]]:
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _check_against_cells(out: Path) -> dict:
    doc = json.loads((out / "families.json").read_text())
    assert [c["key"] for c in doc["columns"]] == ["paper", "residual-td3"]
    assert doc["columns"][0]["spec"]["controller"] is None and doc["columns"][1]["spec"]["controller"] == "residual-td3"
    assert [(r["family"], r["size"], r["condition"]) for r in doc["rows"]] == [("swap", 2, "nominal"), ("gap", 3, "nominal")]
    assert doc["episodes_per_family"] == 2 and doc["seed"] == 10000 and doc["horizon"] == 80
    folders = []
    for r in doc["rows"]:
        for cell in r["cells"].values():
            folders.append(cell["folder"])
            eps = json.loads((out / cell["folder"] / "metrics.json").read_text())["episodes"]
            assert len(eps) == cell["episodes"] == 2 and [e["seed"] for e in eps] == [10000, 10001]
            st = cell["stats"]
            success = np.array([e["success"] for e in eps], float)
            assert st["success"]["mean"] == pytest.approx(success.mean())
            lo, hi = st["success"]["ci95"]
            assert 0.0 <= lo <= success.mean() <= hi <= 1.0 and hi - lo > 0.3  # Wilson, 2 episodes: wide
            assert st["collisions"]["mean"] == pytest.approx(np.mean([e["collisions"] for e in eps]))
            ttg = [e["time_to_goal"] for e in eps if e["success"]]
            assert st["time_to_goal"]["n"] == len(ttg)
            if ttg:
                assert st["time_to_goal"]["mean"] == pytest.approx(np.mean(ttg))
            assert cell["text"].startswith(f"{100 * success.mean():.1f} [")
    assert folders == FOLDERS
    assert doc["baseline"] == "paper"
    for r in doc["rows"]:  # the paired time to goal, recomputed from the two cells' files
        base, res = (json.loads((out / r["cells"][k]["folder"] / "metrics.json").read_text())["episodes"]
                     for k in ("paper", "residual-td3"))
        both = [(a["time_to_goal"], b["time_to_goal"]) for a, b in zip(base, res) if a["success"] and b["success"]]
        paired = r["cells"]["residual-td3"]["paired_time_to_goal"]
        assert "paired_time_to_goal" not in r["cells"]["paper"] and paired["n"] == len(both)
        if both:
            assert (paired["baseline"], paired["other"]) == pytest.approx(tuple(np.mean(both, axis=0)))
        diff = [b["collisions"] - a["collisions"] for a, b in zip(base, res)]  # same seeds, in order
        dc = r["cells"]["residual-td3"]["paired_collisions"]
        assert dc["n"] == len(diff) and dc["mean"] == pytest.approx(np.mean(diff))
    assert "both finish" in (out / "families.md").read_text()
    assert "minus paper guidance alone over the same seeds" in (out / "families.md").read_text()
    checks = doc["regret_checks"]["residual-td3"]
    assert "paper" not in doc["regret_checks"] and checks["success"]["rows"] == len(doc["rows"])
    assert checks["contacts (mean)"]["ok"] == sum(
        r["cells"]["residual-td3"]["stats"]["collisions"]["mean"] <= r["cells"]["paper"]["stats"]["collisions"]["mean"]
        for r in doc["rows"])
    return doc


def test_families_table_matches_the_cells_and_a_rerun_reuses_them(tmp_path, capsys):
    out = tmp_path / "fam"
    assert main([*ARGV, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    doc = _check_against_cells(out)
    assert doc["cells"] == 4 and doc["reused"] == 0 and doc["failed"] == []
    md = (out / "families.md").read_text()
    assert "| family | condition | n | paper guidance alone | + residual-td3 |" in md
    assert "| swap (2) | nominal | 2 |" in md and "success % [95 % CI]" in md and md.strip() in printed
    lines = list(csv.DictReader((out / "families.csv").open()))
    assert [(x["family"], x["condition"]) for x in lines] == [("swap", "nominal"), ("gap", "nominal")]
    for line, row in zip(lines, doc["rows"]):
        for key in ("paper", "residual-td3"):
            assert float(line[f"{key}.success_mean"]) == row["cells"][key]["stats"]["success"]["mean"]
            assert float(line[f"{key}.collisions_ci_hi"]) == row["cells"][key]["stats"]["collisions"]["ci95"][1]
            assert "safety_violations_mean" not in " ".join(line)  # no filter: no violations column
    before = _state(out / "swap-2")
    assert main([*ARGV, "--out", str(out)]) == 0  # everything finished: reused, no cell file touched
    assert _state(out / "swap-2") == before
    assert json.loads((out / "families.json").read_text())["reused"] == 4
    assert "4 of 4 cells already finished" in capsys.readouterr().err


def test_an_interrupted_run_resumes_its_unfinished_cell(tmp_path, monkeypatch):
    out = tmp_path / "fam"
    real = runfolder.RunFolder.finished
    calls = []

    def finished(self, *a, **kw):  # Ctrl-C right after the first episode of the third cell is saved
        real(self, *a, **kw)
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt

    monkeypatch.setattr(runfolder.RunFolder, "finished", finished)
    assert main([*ARGV, "--out", str(out)]) == 130
    monkeypatch.setattr(runfolder.RunFolder, "finished", real)
    done = [f for f in FOLDERS if (out / f / "metrics.json").exists()]
    assert done == FOLDERS[:2] and not (out / "families.json").exists()
    partial = out / FOLDERS[2]
    assert (partial / "episode_000.npz").exists() and not (partial / "episode_001.npz").exists()
    kept = {f: _state(out / f) for f in done}
    first = _state(partial)["episode_000.npz"]
    assert main([*ARGV, "--out", str(out)]) == 0
    assert {f: _state(out / f) for f in done} == kept  # finished cells untouched
    assert _state(partial)["episode_000.npz"] == first  # the finished episode of the cut cell is kept
    doc = _check_against_cells(out)
    assert doc["reused"] == 2


def test_bad_family_names_and_flags_are_refused_with_the_valid_ones(tmp_path, capsys):
    out = str(tmp_path / "x")
    assert main(["eval", "residual-td3", "--families", "ring,nope", "--out", out]) == 2
    err = capsys.readouterr().err
    assert "--families: unknown family 'nope'" in err and "valid: all, " + ", ".join(FAMILIES) in err
    assert main(["eval", "residual-td3", "--families", "ring:zero", "--out", out]) == 2
    assert "the size must be a positive integer" in capsys.readouterr().err
    assert main(["eval", "residual-td3", "--families", "all", "--conditions", "windy", "--out", out]) == 2
    assert "--conditions: unknown condition 'windy'; choose from nominal, disturbed" in capsys.readouterr().err
    assert main(["eval", "residual-td3", "--families", "ring", "--mismatch", "gain_v=0.8", "--out", out]) == 2
    assert main(["eval", "residual-td3,residual-ddpg", "--out", out]) == 2
    assert "needs --families" in capsys.readouterr().err
    assert main(["eval", "residual-td3", "--families", "ring", "--noise", "--conditions", "nominal", "--out", out]) == 2
    assert not Path(out).exists()
    assert parse_families("all") == [(name, None) for name in FAMILIES]
    assert parse_families("ring:8, swap, ring:8") == [("ring", 8), ("swap", None)]
    with pytest.raises(ConfigError, match="give it alone"):
        parse_families("all,ring")


def test_cells_show_the_ci_and_the_violations_when_a_filter_is_on():
    eps = [{"success": True, "steps": 50, "time_to_goal": 10.0, "collisions": 0, "safety_violations": 1},
           {"success": False, "steps": 80, "time_to_goal": None, "collisions": 2, "safety_violations": 3}]
    row = Row("x", "nominal", {}, eps)
    assert cell_text(row) == "50.0 [9.5, 90.5] / 10.0 s / 1.00"
    assert cell_text(row, with_violations=True) == "50.0 [9.5, 90.5] / 10.0 s / 1.00 / 2.00 viol."
    assert cell_text(Row("x", "nominal", {}, skipped="ValueError: boom")) == "failed: ValueError: boom"
    table = FamilyTable([Column("x", "+ x", {})], [FamilyRow("ring", 6, "nominal", {"x": row}, {"x": "ring-6/nominal/x"})],
                        with_violations=True)
    assert "x.safety_violations_mean" in table.csv().splitlines()[0]
    assert "safety-margin violations per episode" in table.markdown()


def _episodes(outcomes):
    return [{"seed": seed, "success": t is not None, "time_to_goal": t} for seed, t in outcomes]


@given(st.dictionaries(st.integers(0, 30), st.one_of(st.none(), st.floats(1.0, 100.0)), max_size=20),
       st.dictionaries(st.integers(0, 30), st.one_of(st.none(), st.floats(1.0, 100.0)), max_size=20))
def test_paired_time_is_the_mean_over_the_seeds_both_finish(a, b):
    pa = paired_time_to_goal(Row("g", "nominal", {}, _episodes(a.items())), Row("r", "nominal", {}, _episodes(b.items())))
    both = sorted(k for k in a.keys() & b.keys() if a[k] is not None and b[k] is not None)
    assert pa.n == len(both)
    if both:
        assert pa.baseline == pytest.approx(np.mean([a[k] for k in both]))
        assert pa.other == pytest.approx(np.mean([b[k] for k in both]))
    else:
        assert np.isnan(pa.baseline) and pa.as_dict() == {"n": 0, "baseline": None, "other": None}


def test_paired_time_compares_the_same_scenarios():
    # The residual also finishes seed 3, a slow one: over its own successes it looks slower
    # (30 s against 20 s), over the seeds both finish it is faster (15 against 20 s).
    guid = Row("g", "nominal", {}, _episodes([(1, 20.0), (2, 20.0), (3, None)]))
    res = Row("r", "nominal", {}, _episodes([(1, 15.0), (2, 15.0), (3, 60.0)]))
    assert res.values("time_to_goal").mean() == pytest.approx(30.0)
    p = paired_time_to_goal(guid, res)
    assert (p.n, p.baseline, p.other) == (2, 20.0, 15.0)
    table = FamilyTable([Column("g", "paper guidance alone", {}), Column("r", "+ r", {})],
                        [FamilyRow("ring", 6, "nominal", {"g": guid, "r": res}, {})], baseline="g")
    assert "| ring (6) | nominal | 20.0 / 15.0 (2) |" in table.paired_markdown()
    assert FamilyTable(table.columns, table.rows).paired_markdown() == ""  # no baseline: no second table


def _contacts(values):
    return [{"seed": seed, "collisions": c} for seed, c in values]


@given(st.dictionaries(st.integers(0, 40), st.integers(0, 600), min_size=2, max_size=30), st.integers(-50, 50))
def test_paired_collisions_of_a_shifted_column_are_the_shift_with_no_spread(base, shift):
    a = Row("g", "nominal", {}, _contacts(base.items()))
    b = Row("r", "nominal", {}, _contacts((k, v + shift) for k, v in reversed(list(base.items()))))  # any order
    d = paired_difference(a, b)
    assert d.n == len(base) and d.mean == pytest.approx(shift) and d.std == pytest.approx(0.0, abs=1e-9)
    assert d.lo == pytest.approx(shift) and d.hi == pytest.approx(shift)


def test_paired_collisions_see_a_difference_that_the_cells_spread_hides():
    # Scenarios from 0 to 900 contacts; the column adds 2 to 4 to each: the unpaired intervals
    # overlap, the paired one is [1.9, 4.1]-ish and above 0. Seed 9 ran for the baseline only.
    rng = np.random.default_rng(3)
    base = {k: float(v) for k, v in enumerate(rng.integers(0, 900, 9))}
    extra = {k: 2.0 + 2.0 * (k % 2) for k in base}
    a = Row("g", "nominal", {}, _contacts([*base.items(), (9, 5.0)]))
    b = Row("r", "nominal", {}, _contacts((k, base[k] + extra[k]) for k in base))
    d = paired_difference(a, b)
    assert d.n == 9 and d.mean == pytest.approx(np.mean(list(extra.values())))
    assert 0.0 < d.lo < d.mean < d.hi < 4.0
    sa, sb = a.stats()["collisions"], b.stats()["collisions"]
    assert sa.hi > sb.lo  # the cells' own intervals overlap
    table = FamilyTable([Column("g", "paper guidance alone", {}), Column("r", "+ r", {})],
                        [FamilyRow("ring", 6, "nominal", {"g": a, "r": b}, {})], baseline="g")
    assert f"| ring (6) | nominal | {d.mean:+.2f} [{d.lo:+.2f}, {d.hi:+.2f}] (9) |" in table.paired_markdown()


def _cell(outcomes):
    """Episodes from ``(seed, time to goal or None, collisions, violations)``."""
    return [{"seed": s, "success": t is not None, "time_to_goal": t, "steps": 100, "collisions": c, "safety_violations": v}
            for s, t, c, v in outcomes]


def _table(base, other, with_violations=False):
    rows = [FamilyRow(f, 3, "nominal", {"g": Row("g", "nominal", {}, _cell(b)), "r": Row("r", "nominal", {}, _cell(o))}, {})
            for f, (b, o) in zip(("gap", "ring", "swap", "clutter"), zip(base, other))]
    return FamilyTable([Column("g", "paper guidance alone", {}), Column("r", "+ r", {})], rows,
                       with_violations=with_violations, baseline="g")


@given(st.lists(st.lists(st.tuples(st.one_of(st.none(), st.floats(1.0, 60.0)), st.integers(0, 50)),
                         min_size=2, max_size=8), min_size=1, max_size=4))
def test_a_column_equal_to_the_baseline_meets_every_no_regret_criterion_but_faster(rows):
    base = [[(s, t, c, 0) for s, (t, c) in enumerate(r)] for r in rows]
    checks = _table(base, base, with_violations=True).regret_checks()["r"]
    n = len(rows)
    for k in ("success", "contacts (mean)", "contacts (paired)", "no contact, no violation"):
        assert (checks[k].rows, checks[k].ok) == (n, n if k != "no contact, no violation" else
                                                    sum(all(c == 0 for _, c in r) for r in rows)), k
    finished = sum(any(t is not None for t, _ in r) for r in rows)
    assert (checks["faster"].ok, checks["faster"].rows) == (0, finished)  # equal is not faster


def test_no_regret_criteria_on_known_cells():
    ep = lambda n, t, c: [(s, t, c, 0) for s in range(n)]  # noqa: E731
    base = [ep(50, 20.0, 4) + ep(50, None, 4),  # gap: 50 % success
            ep(100, 30.0, 10),  # ring: 100 %
            ep(100, 30.0, 0),
            ep(100, 30.0, 5)]
    other = [ep(48, 15.0, 4) + ep(52, None, 4),  # 48 %: 2 points down is allowed; faster
             ep(99, 25.0, 10) + [(99, None, 10, 0)],  # 99 % where the guidance has 100: fails
             ep(100, 30.0, 0),  # same time: not faster
             [(s, 30.0, 5 + s % 3, 0) for s in range(100)]]  # 1 more contact on average, on most seeds
    t = _table(base, other)
    c = t.regret_checks()["r"]
    assert c["success"] == RegretCheck(3, 4, ("ring (3) nominal",))
    assert c["faster"] == RegretCheck(2, 4, ("swap (3) nominal", "clutter (3) nominal"))
    assert c["contacts (mean)"] == RegretCheck(3, 4, ("clutter (3) nominal",))
    assert c["contacts (paired)"] == RegretCheck(3, 4, ("clutter (3) nominal",))
    assert "no contact, no violation" not in c  # no filter
    assert "| success | 3 / 4 (ring (3) nominal) |" in t.regret_markdown()
    assert t.regret_checks(success_tolerance=0.0)["r"]["success"].ok == 2  # 48 % now fails too
    filtered = _table(base, other, with_violations=True)  # only swap has neither contacts nor violations
    assert filtered.regret_checks()["r"]["no contact, no violation"] == RegretCheck(
        1, 4, ("gap (3) nominal", "ring (3) nominal", "clutter (3) nominal"))
    one_violation = other[:2] + [ep(99, 30.0, 0) + [(99, 30.0, 0, 1)]] + other[3:]
    assert _table(base, one_violation, with_violations=True).regret_checks()["r"]["no contact, no violation"].ok == 0
    assert FamilyTable(t.columns, t.rows).regret_markdown() == ""  # no baseline: no checks
