import gzip
import json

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
    logs = find_training_logs()
    assert {"TD3", "DDPG"} <= set(logs)
    rows = read_jsonl(logs["TD3"] / "log.jsonl")
    assert rows[-1]["episode"] == 18000 and {"env_steps", "reward", "success", "goal_radius"} <= set(rows[0])
