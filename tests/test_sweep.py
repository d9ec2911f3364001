"""``formctl sweep`` and the executor: spec validation, cells, resume after a kill, failures, backends, train --seeds."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from formctl.cli import main
from formctl.errors import ConfigError
from formctl.sweep.executor import Cell, raise_failures, run_cells
from formctl.sweep.spec import load_sweep

ROOT = Path(__file__).resolve().parents[1]

SPEC = """
[sweep]
scenarios = ["paper", "random"]
episodes = {episodes}
seeds = {seeds}
conditions = {conditions}
horizon = {horizon}
batch = {batch}

[grid]
{grid}
"""


def write_spec(path: Path, *, episodes=2, seeds="[0]", conditions='["nominal"]', horizon=20, batch=50,
               grid='filter = ["none", "central"]\nprojection = ["safe-state"]') -> Path:
    path.write_text(SPEC.format(episodes=episodes, seeds=seeds, conditions=conditions, horizon=horizon, batch=batch,
                                grid=grid))
    return path


def metrics_files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "cells").rglob("metrics.json"))}


def square(x):  # a cell for the executor tests (module level: it pickles by reference)
    if x == 3:
        raise ValueError("three is not allowed")
    return x * x


def test_executor_reports_a_failed_cell_and_runs_the_others():
    cells = [Cell(f"c{i}", square, {"x": i}) for i in range(6)]
    for workers in (1, 2):
        res = run_cells(cells, workers=workers, progress=False)
        assert list(res) == [c.key for c in cells]
        assert [r.value for k, r in res.items() if k != "c3"] == [0, 1, 4, 16, 25]
        assert not res["c3"].ok and res["c3"].error == "ValueError: three is not allowed"
        with pytest.raises(Exception, match="1 of 6 cell"):
            raise_failures(res, "test")


def test_executor_refuses_bad_settings(monkeypatch):
    with pytest.raises(ConfigError, match="--backend: unknown backend 'dask'"):
        run_cells([Cell("a", square, {"x": 1})], backend="dask")
    with pytest.raises(ConfigError, match="--workers"):
        run_cells([Cell("a", square, {"x": 1})], workers=0)
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(ConfigError, match=r"formctl\[ray\]"):
        run_cells([Cell("a", square, {"x": 1})], backend="ray")


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('[sweep]\nepisodes = 2\ncolour = "red"\n', "sweep.colour: unknown key"),
        ('[sweep]\nepisodes = 2\n[grid]\nflavour = ["a"]\n', "grid.flavour: unknown key"),
        ('[sweep]\nepisodes = 2\n[grdi]\nfilter = ["none"]\n', "grdi: unknown section"),
        ('[sweep]\nepisodes = 2\n[grid]\nfilter = ["none", "sideways"]\n', "grid.filter: --filter: unknown filter"),
        ('[sweep]\nepisodes = 2\nconditions = ["windy"]\n', "unknown condition 'windy'"),
        ('[sweep]\nepisodes = 2\nscenarios = ["nowhere.toml"]\n', "sweep.scenarios"),
    ],
)
def test_bad_spec_exit_2_one_line(tmp_path, body, message):
    spec = tmp_path / "bad.toml"
    spec.write_text(body)
    proc = subprocess.run([sys.executable, "-m", "formctl.cli", "sweep", str(spec), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_spec_grid_is_the_product(tmp_path):
    spec = load_sweep(write_spec(tmp_path / "s.toml", seeds="[0, 5]", conditions='["nominal", "disturbed"]',
                                 grid='guidance = ["paper", "virtual"]\nfilter = ["none", "central"]\nalpha = [0.5]'))
    assert [p.name for p in spec.points()] == ["guidance=paper,filter=none", "guidance=paper,filter=central",
                                               "guidance=virtual,filter=none", "guidance=virtual,filter=central"]
    assert all(p.spec.alpha == 0.5 for p in spec.points())
    assert spec.cell_count() == 4 * 2 * 2 * 2


def test_sweep_writes_cells_table_figure_and_reuses_finished_cells(tmp_path, capsys):
    from PIL import Image

    spec = write_spec(tmp_path / "s.toml")
    out = tmp_path / "out"
    argv = ["sweep", str(spec), "--out", str(out), "--workers", "2", "--no-progress"]
    assert main(argv) == 0
    files = metrics_files(out)
    assert len(files) == 4  # 2 grid points x 2 scenarios x 1 condition x 1 seed block
    for doc in map(json.loads, files.values()):
        assert doc["complete"] and len(doc["episodes"]) == 2 and doc["config"]["horizon"] == 20
    table = json.loads((out / "sweep.json").read_text())
    assert [r["configuration"] for r in table["rows"]] == ["filter=none @ paper", "filter=none @ random",
                                                           "filter=central @ paper", "filter=central @ random"]
    assert all(r["episodes"] == 2 and r["stats"]["success"]["ci95"][0] is not None for r in table["rows"])
    assert "success_ci_lo" in (out / "sweep.csv").read_text().splitlines()[0]
    assert "[" in (out / "sweep.md").read_text()
    with Image.open(out / "sweep.png") as im:
        assert im.format == "PNG"
    stamps = {p: p.stat().st_mtime_ns for p in (out / "cells").rglob("*") if p.is_file()}
    assert main(argv) == 0  # everything finished: nothing is re-run, no cell file is touched
    assert {p: p.stat().st_mtime_ns for p in (out / "cells").rglob("*") if p.is_file()} == stamps
    assert {c["status"] for c in json.loads((out / "cells.json").read_text())["cells"]} == {"reused"}


def test_failed_cell_is_reported_and_the_others_complete(tmp_path, capsys):
    spec = write_spec(tmp_path / "s.toml", grid='filter = ["central"]\nsolver = ["no-such-qp", "osqp"]')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "2", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "2 of 4 cell(s) failed" in err and "unknown QP solver 'no-such-qp'" in err
    cells = {c["key"]: c for c in json.loads((out / "cells.json").read_text())["cells"]}
    assert sorted(c["status"] for c in cells.values()) == ["done", "done", "failed", "failed"]
    assert all(json.loads((out / "cells" / k / "metrics.json").read_text())["complete"]
               for k, c in cells.items() if c["status"] == "done")
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [r["skipped"] is not None for r in rows] == [True, True, False, False]
    assert "no-such-qp" in rows[0]["skipped"]


def _file_state(folder: Path) -> dict[str, tuple[int, str]]:
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _complete_cells(out: Path) -> list[Path]:
    done = []
    for m in (out / "cells").rglob("metrics.json") if (out / "cells").exists() else []:
        try:
            if json.loads(m.read_text()).get("complete"):
                done.append(m.parent)
        except ValueError:
            pass
    return done


@pytest.mark.slow
def test_kill_mid_sweep_then_rerun_redoes_only_unfinished_cells(tmp_path):
    spec = write_spec(tmp_path / "s.toml", episodes=4, seeds="[0, 10, 20]", horizon=60, batch=1,
                      grid='filter = ["none", "central"]')
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "formctl.cli", "sweep", str(spec), "--out", str(out), "--workers", "2", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    try:
        deadline = time.monotonic() + 240
        while len(_complete_cells(out)) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its workers, mid-way
        proc.wait()
    finished = _complete_cells(out)
    assert 3 <= len(finished) < 12, "the sweep must be killed after some cells and before the last"
    before = {str(c): _file_state(c) for c in finished}
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    for c in finished:  # finished cells untouched: same files, same bytes, same mtimes
        assert _file_state(c) == before[str(c)]
    status = {c["key"]: c["status"] for c in json.loads((out / "cells.json").read_text())["cells"]}
    assert len(status) == 12 and all(v in ("reused", "done") for v in status.values())
    reused = {k for k, v in status.items() if v == "reused"}
    assert reused >= {str(c.relative_to(out / "cells")) for c in finished}
    assert len(_complete_cells(out)) == 12


@pytest.mark.slow
def test_local_and_ray_backends_give_identical_metrics(tmp_path):
    ray = pytest.importorskip("ray")
    spec = write_spec(tmp_path / "s.toml", conditions='["nominal", "disturbed"]')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "serial"), "--workers", "1", "--no-progress"]) == 0
    assert main(["sweep", str(spec), "--out", str(tmp_path / "local"), "--workers", "2", "--no-progress"]) == 0
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    try:
        assert main(["sweep", str(spec), "--out", str(tmp_path / "ray"), "--backend", "ray", "--no-progress"]) == 0
    finally:
        ray.shutdown()
    serial, local, on_ray = (metrics_files(tmp_path / n) for n in ("serial", "local", "ray"))
    assert len(serial) == 8 and serial == local == on_ray


def _tiny_train(out, *extra):
    return ["train", "--out", str(out), "--episodes", "4", "--batch", "2", "--horizon", "25", "--warmup", "100",
            "--hidden", "16,16", "--buffer-size", "20000", "--eval-every", "2", "--eval-episodes", "2",
            "--checkpoint-every", "2", "--no-progress", *extra]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_train_seeds_in_parallel_match_separate_runs(tmp_path, backend):
    torch = pytest.importorskip("torch")
    from formctl.rl.residual import load_checkpoint_file

    extra = ["--backend", backend]
    if backend == "ray":
        ray = pytest.importorskip("ray")
        ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    else:
        extra += ["--workers", "2"]
    try:
        assert main(_tiny_train(tmp_path / "par", "--seeds", "0", "1", "--test-episodes", "2", *extra)) == 0
    finally:
        if backend == "ray":
            ray.shutdown()
    for s in (0, 1):
        assert main(_tiny_train(tmp_path / f"one{s}", "--seed", str(s))) == 0
        a = load_checkpoint_file(tmp_path / "par" / f"seed_{s}" / "checkpoint.pt")
        b = load_checkpoint_file(tmp_path / f"one{s}" / "checkpoint.pt")
        strip = lambda c: {k: v for k, v in c.items() if k != "wall"}  # noqa: E731
        assert strip(a["counters"]) == strip(b["counters"])
        for key in ("actor", "critics", "actor_target", "critics_target"):
            for name, t in a["agent"][key].items():
                assert torch.equal(t, b["agent"][key][name]), (s, key, name)
    doc = json.loads((tmp_path / "par" / "train_seeds.json").read_text())
    assert [r["configuration"] for r in doc["rows"]] == ["seed 0", "seed 1", "all seeds"]
    assert doc["rows"][2]["episodes"] == 4
    stamp = (tmp_path / "par" / "seed_0" / "checkpoint.pt").stat().st_mtime_ns
    assert main(_tiny_train(tmp_path / "par", "--seeds", "0", "1", "--test-episodes", "2", "--workers", "2")) == 0
    assert (tmp_path / "par" / "seed_0" / "checkpoint.pt").stat().st_mtime_ns == stamp  # finished seeds are reused
