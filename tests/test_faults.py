"""Fault injection (issue 10): run folders formctl owns, resume that verifies, bad input exits 2.

Each test reproduces one fault of docs/reliability.md and checks what formctl does about it.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_scenario import BASE

import formctl.evaluation as evaluation
from formctl.cli import main
from formctl.io import load_episode
from formctl.runfolder import JOURNAL, MANIFEST

ROOT = Path(__file__).resolve().parents[1]
PY = [sys.executable, "-m", "formctl.cli"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}

#: Two formations crossing an empty workspace (test_scenario's BASE without its obstacle).
TWO = BASE.split("[[obstacles]]")[0].replace('name = "t"', 'name = "two"').lstrip()


def cli(argv, capsys):
    """Exit code and stderr of ``formctl argv`` in-process (argparse's SystemExit included)."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def one_line_exit_2(rc, err, *needles):
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, err


@pytest.fixture
def count_sims(monkeypatch):
    """Count the environments `evaluate` simulates."""
    calls = []
    real = evaluation.simulate

    def spy(world, *a, **k):
        calls.append(world.batch)
        return real(world, *a, **k)

    monkeypatch.setattr(evaluation, "simulate", spy)
    return calls


# ---------------------------------------------------------------------------- run folders


@pytest.mark.parametrize("extra", [[], ["--overwrite"]])
def test_foreign_file_is_never_replaced(tmp_path, capsys, extra):
    out = tmp_path / "D"
    out.mkdir()
    (out / "episode_000.npz").write_text("precious\n")
    rc, err = cli(["run", "paper", "--episodes", "1", "--out", out, *extra], capsys)
    one_line_exit_2(rc, err, "formctl did not write", "episode_000.npz")
    assert (out / "episode_000.npz").read_text() == "precious\n"
    assert sorted(p.name for p in out.iterdir()) == ["episode_000.npz"]


def test_unlisted_file_beside_a_run_is_refused_and_kept(tmp_path, capsys):
    out = tmp_path / "D"
    assert cli(["run", "random", "--episodes", "2", "--out", out], capsys)[0] == 0
    (out / "notes.txt").write_text("mine")
    rc, err = cli(["run", "random", "--episodes", "2", "--out", out, "--overwrite", "--noise"], capsys)
    one_line_exit_2(rc, err, "does not list", "notes.txt")
    assert (out / "notes.txt").read_text() == "mine" and (out / "episode_001.npz").exists()


def test_overwrite_removes_stale_episodes_only(tmp_path, capsys):
    out = tmp_path / "D"
    assert cli(["run", "random", "--episodes", "5", "--out", out], capsys)[0] == 0
    rc, err = cli(["run", "random", "--episodes", "2", "--out", out], capsys)
    one_line_exit_2(rc, err, "already holds results of other settings", "seeds")
    assert cli(["run", "random", "--episodes", "2", "--out", out, "--overwrite"], capsys)[0] == 0
    assert sorted(p.name for p in out.glob("*.npz")) == ["episode_000.npz", "episode_001.npz"]
    assert len(json.loads((out / "metrics.json").read_text())["episodes"]) == 2


def test_finished_run_given_again_prints_results_without_simulating(tmp_path, capsys, count_sims):
    out = tmp_path / "D"
    argv = ["run", "random", "--episodes", "3", "--out", out]
    assert cli(argv, capsys)[0] == 0
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}
    count_sims.clear()
    assert main([str(a) for a in argv]) == 0
    assert "success %" in capsys.readouterr().out
    assert count_sims == [] and stamps == {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}


def test_truncated_episode_is_caught_and_simulated_again(tmp_path, capsys, count_sims):
    out = tmp_path / "D"
    argv = ["run", "random", "--episodes", "3", "--out", out]
    assert cli(argv, capsys)[0] == 0
    good = load_episode(out / "episode_001.npz")["poses"]
    raw = (out / "episode_001.npz").read_bytes()
    (out / "episode_001.npz").write_bytes(raw[: len(raw) // 2])
    count_sims.clear()
    rc, err = cli(argv, capsys)
    assert rc == 0 and "episode_001.npz failed verification" in err
    assert count_sims == [1]
    np.testing.assert_array_equal(load_episode(out / "episode_001.npz")["poses"], good)


def test_edited_episode_with_same_size_is_caught(tmp_path, capsys, count_sims):
    out = tmp_path / "D"
    argv = ["run", "random", "--episodes", "2", "--out", out]
    assert cli(argv, capsys)[0] == 0
    raw = bytearray((out / "episode_000.npz").read_bytes())
    raw[100] ^= 0xFF
    (out / "episode_000.npz").write_bytes(bytes(raw))
    count_sims.clear()
    rc, err = cli(argv, capsys)
    assert rc == 0 and "SHA-256" in err and count_sims == [1]


def test_truncated_metrics_json_is_rebuilt(tmp_path, capsys, count_sims):
    out = tmp_path / "D"
    argv = ["run", "random", "--episodes", "2", "--out", out]
    assert cli(argv, capsys)[0] == 0
    full = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").write_text('{"episodes": [')
    count_sims.clear()
    assert cli(argv, capsys)[0] == 0 and count_sims == []
    assert json.loads((out / "metrics.json").read_text())["episodes"] == full["episodes"]
    (out / "metrics.json").write_text('{"episodes": [')
    assert cli([*argv, "--overwrite"], capsys)[0] == 0


def test_leftover_tmp_files_are_removed(tmp_path, capsys):
    out = tmp_path / "D"
    argv = ["run", "random", "--episodes", "1", "--out", out]
    assert cli(argv, capsys)[0] == 0
    (out / ".episode_000.npz.k2j3h4.tmp").write_bytes(b"half")
    (out / ".metrics.json.zz9.tmp").write_bytes(b"half")
    assert cli(argv, capsys)[0] == 0
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))


def test_scenario_change_between_runs_is_detected(tmp_path, capsys):
    toml = tmp_path / "two.toml"
    toml.write_text(TWO)
    out = tmp_path / "D"
    argv = ["run", toml, "--episodes", "1", "--out", out, "--batch", "1"]
    assert cli(argv, capsys)[0] == 0
    toml.write_text(TWO.replace("goal = [6.0, 6.0]", "goal = [5.0, 6.0]"))
    rc, err = cli(argv, capsys)
    one_line_exit_2(rc, err, "scenario changed")


def test_unwritable_folder_is_reported_before_simulating(tmp_path, capsys, monkeypatch, count_sims):
    out = tmp_path / "ro"
    out.mkdir()
    if os.geteuid() == 0:  # root writes anywhere: make the folder's writes fail as a read-only one does
        import formctl.io

        def denied(*a, **k):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(formctl.io.tempfile, "mkstemp", denied)
    else:
        out.chmod(0o500)
    try:
        rc, err = cli(["run", "random", "--episodes", "2", "--out", out], capsys)
    finally:
        out.chmod(0o700)
    one_line_exit_2(rc, err, "not writable")
    assert count_sims == []


def test_out_below_a_file_is_reported(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    rc, err = cli(["run", "paper", "--out", tmp_path / "f" / "sub"], capsys)
    one_line_exit_2(rc, err, "--out")


def test_episodes_reach_disk_as_they_finish_within_one_batch(tmp_path):
    """SIGKILL with the default --batch keeps the finished episodes; the rerun does not redo them."""
    out = tmp_path / "D"
    argv = ["run", "random", "--episodes", "8", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen([*PY, *argv], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    journal = out / JOURNAL
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if journal.exists() and len(journal.read_text().splitlines()) >= 3:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "metrics.json").exists()
    kept = {p.name: p.stat().st_mtime_ns for p in out.glob("episode_*.npz")}
    lines = [json.loads(x) for x in journal.read_text().splitlines() if x.strip()]
    assert len(kept) >= 3 and {r["file"] for r in lines} <= set(kept)

    calls = []
    real = evaluation.simulate

    def spy(world, *a, **k):
        calls.append(world.batch)
        return real(world, *a, **k)

    evaluation.simulate = spy
    try:
        assert main(argv) == 0
    finally:
        evaluation.simulate = real
    assert calls == [8 - len(lines)]
    for name in {r["file"] for r in lines}:
        assert (out / name).stat().st_mtime_ns == kept[name]
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["complete"] and len(doc["episodes"]) == 8
    assert json.loads((out / MANIFEST).read_text())["complete"]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_metrics_json_is_strict(tmp_path, capsys):
    from formctl.io import write_metrics

    doc = write_metrics(tmp_path / "m.json", [{"file": "e", "reward": float("nan"), "time_to_goal": float("inf")}])
    text = (tmp_path / "m.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert doc["episodes"][0]["reward"] is None


# ---------------------------------------------------------------------------- bad input

BIG = 1 << 20


def _toml(tmp_path, name, text):
    p = tmp_path / name
    (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
    return p


def _formations(n):
    return "".join(f'[[formations]]\nshape = "triangle"\nstart = [{3 * i}.0, 0.0]\ngoal = [{3 * i}.0, 8.0]\n'
                   for i in range(n))


BAD_TOML = {
    "not-utf8": (b'[scenario]\nname = "\xff\xfe"\n', "not UTF-8"),
    "deep": ("a = " + "[" * 100_000 + "]" * 100_000 + "\n", "nested too deeply"),
    "goal-in-obstacle": (TWO + "[[obstacles]]\ncenter = [6.0, 6.0]\nradius = 1.0\n", "formations[0].goal"),
    "start-outside": (TWO.replace("start = [-6.0, -6.0]", "start = [-9.9, -6.0]"), "outside the workspace"),
    "dt-1e300": (TWO.replace('name = "two"', 'name = "two"\ndt = 1e300'), "scenario.dt"),
    "vmax-1e308": (TWO + "[robots]\nv_max = 1e308\n", "robots.v_max"),
    "coincident": (TWO.replace('shape = "triangle"', "offsets = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]")
                   + "[safety]\nd_min = 0.0\n", "coincide"),
    "many-formations": (_formations(3660),
                        "formations: 3660 entries"),
    "many-obstacles": (TWO + "".join(f"[[obstacles]]\ncenter = [{i * 0.01}, 9.5]\nradius = 0.001\n"
                                     for i in range(300)), "obstacles: 300 entries"),
    "huge-file": ("# " + "x" * BIG + "\n" + TWO, "larger than the limit"),
}


@pytest.mark.parametrize("case", sorted(BAD_TOML))
def test_bad_scenario_exits_2_naming_it(tmp_path, capsys, count_sims, case):
    text, needle = BAD_TOML[case]
    path = _toml(tmp_path, f"{case}.toml", text)
    rc, err = cli(["run", path, "--out", tmp_path / "o"], capsys)
    one_line_exit_2(rc, err, needle)
    assert count_sims == [] and not (tmp_path / "o").exists()


BAD_FLAGS = {
    "run-seed": (["run", "paper", "--seed", "-5"], "--seed"),
    "eval-seed": (["eval", "paper", "--seed", "-5"], "--seed"),
    "train-seed": (["train", "--seed", "-5"], "--seed"),
    "batch-0": (["run", "paper", "--batch", "0"], "--batch"),
    "batch-neg": (["run", "paper", "--batch", "-1"], "--batch"),
    "episodes-huge": (["run", "paper", "--episodes", "1000000"], "--max-episodes"),
    "out-empty": (["run", "paper", "--out", ""], "--out"),
    "solver-no-filter": (["run", "paper", "--solver", "potato"], "--solver"),
    "resume-empty": (["train", "--resume", ""], "--resume"),
}


@pytest.mark.parametrize("case", sorted(BAD_FLAGS))
def test_bad_flag_exits_2_naming_it(tmp_path, capsys, count_sims, case):
    argv, needle = BAD_FLAGS[case]
    if "--out" not in argv and argv[0] != "train":
        argv = [*argv, "--out", str(tmp_path / "o")]
    rc, err = cli(argv, capsys)
    one_line_exit_2(rc, err, needle)
    assert count_sims == []


def test_episode_limit_can_be_raised(tmp_path, capsys):
    rc, _ = cli(["run", "random", "--episodes", "2", "--max-episodes", "2", "--out", tmp_path / "o"], capsys)
    assert rc == 0


@pytest.mark.parametrize("argv", [["run", "paper", "--seed", "-5", "--out", "X"],
                                  ["run", "paper", "--solver", "potato", "--out", "X"]])
def test_bad_input_subprocess_has_no_traceback(tmp_path, argv):
    proc = subprocess.run([*PY, *[a.replace("X", str(tmp_path / "o")) for a in argv]], env=ENV, capture_output=True,
                          text=True, timeout=120)
    one_line_exit_2(proc.returncode, proc.stderr)


def test_sigint_during_imports_is_quiet(tmp_path):
    """Ctrl-C while the subcommands are imported: exit 130, one line, no traceback."""
    code = ("import importlib, sys\n"
            "from formctl.cli import main\n"
            "def boom(name, *a, **k):\n"
            "    raise KeyboardInterrupt\n"
            "importlib.import_module = boom\n"
            "sys.exit(main(['run', 'paper', '--out', 'x']))\n")
    proc = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)
    assert proc.returncode == 130 and "Traceback" not in proc.stderr and len(proc.stderr.splitlines()) == 1


@pytest.mark.parametrize("delay", [0.1, 0.4, 0.8])
def test_sigint_real_signal_early_is_quiet(tmp_path, delay):
    """A real Ctrl-C early in start-up: exit 130 with at most one line, never a traceback.

    A signal that lands before the interpreter runs any Python code kills the process by
    SIGINT (return code -2 here; a shell reports that as 130 too) without a word. One that
    lands while the interpreter itself is still importing ``site`` (the virtual environment's
    ``.pth`` files, before any formctl code) ends in CPython's own "Fatal Python error:
    init_import_site" report, which no program can prevent: that case is recognised, not
    asserted on (seen once locally at 0.1 s).
    """
    # a run long enough to be still going at the latest delay, however fast the machine
    proc = subprocess.Popen([*PY, "run", "random", "--episodes", "40", "--filter", "central", "--projection",
                             "safe-state", "--out", str(tmp_path / "o")], env=ENV, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True, cwd=tmp_path)
    time.sleep(delay)  # inside the imports of numpy, numba, scipy, ... (or, at the latest, the first batch)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    if err.startswith("Fatal Python error: init_import_site"):
        # the interpreter's start-up: no frame of formctl's own modules
        assert proc.returncode != 0 and not re.search(r"formctl/[a-z_/]+\.py", err), err
        return
    assert proc.returncode in (130, -signal.SIGINT) and "Traceback" not in err and len(err.splitlines()) <= 1, err


# ---------------------------------------------------------------------------- training folders

needs_torch = pytest.mark.skipif(__import__("importlib").util.find_spec("torch") is None, reason="needs torch")

TINY = ["--episodes", "2", "--batch", "2", "--warmup", "10", "--hidden", "8,8", "--eval-every", "2",
        "--eval-episodes", "1", "--checkpoint-every", "2", "--no-progress", "--buffer-size", "1000"]


@needs_torch
def test_train_refuses_foreign_files_and_a_policy_given_to_resume(tmp_path, capsys):
    out = tmp_path / "T"
    out.mkdir()
    (out / "config.json").write_text("{}")
    rc, err = cli(["train", *TINY, "--out", out, "--overwrite"], capsys)
    one_line_exit_2(rc, err, "config.json")
    assert (out / "config.json").read_text() == "{}"
    policy = ROOT / "formctl" / "policies" / "residual_td3.pt"
    rc, err = cli(["train", "--resume", policy], capsys)
    one_line_exit_2(rc, err, "--resume", "is a file")
    fake = tmp_path / "F"
    fake.mkdir()
    (fake / "checkpoint.pt").write_bytes(policy.read_bytes())
    rc, err = cli(["train", "--resume", fake], capsys)
    one_line_exit_2(rc, err, "policy file")


@needs_torch
@pytest.mark.slow
def test_train_resume_refuses_changed_settings(tmp_path, capsys):
    out = tmp_path / "T"
    assert cli(["train", *TINY, "--out", out], capsys)[0] == 0
    for flag, value, name in (("--hidden", "16,16", "--hidden"), ("--algo", "ddpg", "--algo"),
                              ("--batch", "4", "--batch")):
        rc, err = cli(["train", "--resume", out, flag, value], capsys)
        one_line_exit_2(rc, err, "other settings", name)
    rc, err = cli(["train", *TINY, "--out", out], capsys)
    one_line_exit_2(rc, err, "--resume")
    # killed before its first checkpoint: the same command starts it again
    (out / "checkpoint.pt").unlink()
    assert cli(["train", *TINY, "--out", out], capsys)[0] == 0


def test_gymnasium_finds_the_environment_after_import_formctl_alone():
    pytest.importorskip("gymnasium")
    code = ("import sys, formctl\n"
            "assert 'gymnasium' not in sys.modules and 'numpy' not in sys.modules\n"
            "import gymnasium as gym\n"
            "env = gym.make('formctl/MultiFormation-v0')\n"
            "obs, _ = env.reset(seed=0)\n"
            "print(obs.shape)\n")
    proc = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("delay", [1.0, 2.0])
def test_sigint_during_the_first_compilation_is_quiet(tmp_path, delay):
    """With no compiled-kernel cache, Ctrl-C lands inside numba's compiler (a ctypes callback swallows
    the KeyboardInterrupt there): still exit 130, one line, no traceback, and promptly."""
    env = {**ENV, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    proc = subprocess.Popen([*PY, "run", "random", "--episodes", "40", "--filter", "central", "--projection",
                             "safe-state", "--out", str(tmp_path / "o")], env=env, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True, cwd=tmp_path)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (130, -signal.SIGINT) and "Traceback" not in err and len(err.splitlines()) <= 1, err


def test_an_error_after_a_swallowed_interrupt_is_reported_as_the_interrupt(tmp_path, monkeypatch, capsys):
    """Seen in CI: numba swallowed the KeyboardInterrupt inside its compiler, then failed saving its
    cache ("no compiled object yet"): the run still ends as interrupted, not with a traceback."""
    import formctl.commands.run as run_command

    def broken_by_the_interrupt(args):
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass  # what the library does
        raise RuntimeError("no compiled object yet for <Library '_obstacle_counts'>")

    monkeypatch.setattr(run_command, "main", broken_by_the_interrupt)
    assert main(["run", "random", "--out", str(tmp_path / "o")]) == 130
    assert capsys.readouterr().err.strip() == "formctl: interrupted; finished results are saved, run again to resume"

    def broken(args):
        raise RuntimeError("a real bug")

    monkeypatch.setattr(run_command, "main", broken)
    with pytest.raises(RuntimeError, match="a real bug"):  # without an interrupt: not hidden
        main(["run", "random", "--out", str(tmp_path / "o")])


def test_a_run_killed_while_writing_its_first_manifest_can_be_rerun(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / ".manifest.json.k1ll3d.tmp").write_text("{")  # what atomic_write leaves when killed mid-write
    rc, _ = cli(["run", "paper", "--episodes", "1", "--out", out], capsys)
    assert rc == 0 and (out / "manifest.json").exists() and not list(out.glob("*.tmp"))


def test_the_console_entry_skips_teardown_after_an_interrupt_only():
    """`formctl.cli.run` ends an interrupted process at once (exit 130, no interpreter teardown,
    which can crash after a Ctrl-C inside numba's compiler) and exits normally otherwise."""
    code = ("import atexit, sys; from formctl import cli; atexit.register(lambda: print('teardown'));"
            "cli.main = lambda: int(sys.argv[1]); print('out', flush=False); cli.run()")
    for rc, teardown in ((130, False), (0, True), (2, True)):
        proc = subprocess.run([sys.executable, "-c", code, str(rc)], env=ENV, capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == rc and proc.stdout.startswith("out"), (rc, proc.stdout, proc.stderr)
        assert ("teardown" in proc.stdout) == teardown
