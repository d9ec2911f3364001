import gzip
import json

import pytest

from formctl.analysis.plots import read_jsonl
from formctl.analysis.report import find_training_logs


def test_compressed_logs_read_like_plain(tmp_path):
    rows = [{"episode": i, "env_steps": 10 * i, "reward": -float(i), "success": i % 2 == 0} for i in range(5)]
    text = "\n".join(json.dumps(r) for r in rows) + "\n"
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "log.jsonl").write_text(text)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "log.jsonl.gz").write_bytes(gzip.compress(text.encode()))
    assert read_jsonl(tmp_path / "a" / "log.jsonl") == read_jsonl(tmp_path / "b" / "log.jsonl") == rows
    assert set(find_training_logs((tmp_path,))) == {"a", "b"}


def test_shipped_training_logs_are_found():
    """The logs found are the shipped (v2) policies' runs, not the v1 ones kept beside them."""
    torch = pytest.importorskip("torch")
    from formctl.rl.residual import shipped_path

    logs = find_training_logs()
    assert {"TD3", "DDPG", "TD3-virtual"} <= set(logs) and all("v1" not in p.parts for p in logs.values())
    for name, algo in (("TD3", "td3"), ("DDPG", "ddpg"), ("TD3-virtual", "td3_virtual")):
        rows = read_jsonl(logs[name] / "log.jsonl")
        meta = torch.load(shipped_path(algo), weights_only=True)["meta"]
        assert rows[-1]["episode"] == meta["run_episodes"] and meta["episode"] <= rows[-1]["episode"]
        assert {"env_steps", "reward", "success", "goal_radius", "source"} <= set(rows[0])
