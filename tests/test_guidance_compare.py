"""``formctl compare``: one row per (guidance, condition), files written, bad input refused."""

import csv
import json

from formctl.cli import main


def test_compare_writes_csv_json_png(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "random", "--guidance", "paper,virtual", "--conditions", "nominal,disturbed", "--episodes", "2",
            "--add-paper", "--projection", "off", "--out", str(out)]
    assert main(argv) == 0
    rows = list(csv.DictReader((out / "compare.csv").open()))
    assert [r["setting"] for r in rows] == ["paper/nominal", "paper/disturbed", "virtual/nominal", "virtual/disturbed"]
    assert all(int(r["episodes"]) == 3 for r in rows)
    doc = json.loads((out / "compare.json").read_text())
    for key, row in doc.items():
        per = json.loads((out / key.replace("/", "-") / "metrics.json").read_text())
        assert row["success_rate"] == 100.0 * per["summary"]["success"]["mean"]
        assert row["guidance_ms"] > 0
        assert row["filter_ms"] is None  # no filter in this pipeline
    assert doc["virtual/nominal"]["collisions_total"] == 0
    assert doc["virtual/nominal"]["formation_error"] < 0.01
    assert (out / "compare.png").stat().st_size > 1000
    assert "virtual/disturbed" in capsys.readouterr().out


def test_compare_refuses_unknown_names(tmp_path, capsys):
    assert main(["compare", "--guidance", "paper,bogus", "--out", str(tmp_path / "x")]) == 2
    assert "bogus" in capsys.readouterr().err
    assert main(["compare", "--conditions", "windy", "--out", str(tmp_path / "y")]) == 2
    assert "windy" in capsys.readouterr().err

