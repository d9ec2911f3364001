"""Ship an actor of a training run as one of the package's policies (maintainers' tool).

    python tools/ship_policy.py RUN/best.pt td3|ddpg|td3_virtual --command "formctl train ..." \
        --selected-by "..." [--based-on V1_WALL_S]

The file is a run's ``best.pt`` or its ``checkpoint.pt`` (then its current actor). Writes
``formctl/policies/residual_<algo>.pt`` (the actor, with the run's figures and wall times under
``meta``) and the run's ``config.json``, ``log.jsonl`` and ``eval.jsonl`` (gzipped, floats rounded to 5 decimals) to
``formctl/policies/logs/<NAME>/`` for the learning-curve figure. Every file is written atomically.
"""

from __future__ import annotations

import argparse
import gzip
import json
from pathlib import Path
from typing import Any

from formctl.io import atomic_write, atomic_write_text
from formctl.rl.curves import read_jsonl
from formctl.rl.residual import load_checkpoint_file, load_corrector, save_policy, shipped_path

LOG_NAMES = {"td3": "TD3", "ddpg": "DDPG", "td3_virtual": "TD3-virtual"}
REGISTRY = {"td3": "residual-td3", "ddpg": "residual-ddpg", "td3_virtual": "residual-td3-virtual"}


def _rounded(value: Any) -> Any:
    """``value`` with every float rounded to 5 decimals (the shipped logs stay small; the run keeps all)."""
    if isinstance(value, float):
        return round(value, 5)
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value


def main() -> None:
    """Parse the arguments and ship the actor."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("file", type=Path, help="a run's best.pt or checkpoint.pt")
    p.add_argument("algo", choices=sorted(LOG_NAMES))
    p.add_argument("--command", required=True, help="the command that made the run")
    p.add_argument("--selected-by", required=True, help="how this actor was chosen")
    p.add_argument("--based-on", type=float, default=0.0, help="wall time of the run it was fine-tuned from, s")
    p.add_argument("--fine-tuned-from", default=None,
                   help="the file it started from, where the run's --init-from names what is now another file")
    args = p.parse_args()
    run = args.file.parent
    config = json.loads((run / "config.json").read_text())
    data = load_checkpoint_file(args.file)
    episode = int(data["meta"]["episode"] if "meta" in data else data["counters"]["episodes_done"])
    log, evals = read_jsonl(run / "log.jsonl"), read_jsonl(run / "eval.jsonl")
    upto = [r for r in log if r["episode"] <= episode]
    policy = load_corrector(args.file, name=REGISTRY[args.algo])
    run_wall = float(log[-1]["wall_time"]) if log else 0.0
    policy.meta.clear()
    policy.meta.update({
        "algo": config["algo"]["algo"], "guidance": config["env"]["guidance"], "seed": config["seed"],
        "episode": episode, "env_steps": int(upto[-1]["env_steps"]) if upto else 0,
        "eval": next((e for e in evals if e["episode"] == episode), None),
        "command": args.command, "selected_by": args.selected_by,
        "fine_tuned_from": args.fine_tuned_from or config.get("init_actor"),
        "wall_time_at_selection_s": float(upto[-1]["wall_time"]) if upto else 0.0,
        "run_wall_time_s": run_wall, "run_episodes": int(log[-1]["episode"]) if log else 0,
        "fine_tuned_from_wall_time_s": args.based_on, "total_wall_time_s": args.based_on + run_wall,
        "machine": "2 shared CPU cores, torch 1 thread",
    })
    save_policy(policy, shipped_path(args.algo))
    logs = shipped_path(args.algo).parent / "logs" / LOG_NAMES[args.algo]
    logs.mkdir(parents=True, exist_ok=True)
    atomic_write_text(logs / "config.json", (run / "config.json").read_text())
    for name, rows in (("log.jsonl", log), ("eval.jsonl", evals)):
        text = "".join(json.dumps(_rounded(r)) + "\n" for r in rows)
        with atomic_write(logs / f"{name}.gz") as fh, gzip.GzipFile(fileobj=fh, mode="wb", mtime=0) as gz:
            gz.write(text.encode())
    print(json.dumps({k: v for k, v in policy.meta.items() if k != "eval"}, indent=1))


if __name__ == "__main__":
    main()
