"""Wall time of one sweep of >= 32 small cells: serial, the local pool, and Ray on a local 2-CPU cluster.

Each is ``formctl sweep`` timed end to end in a fresh process (imports, the pool's or Ray's start-up
included), on the same spec in fresh output folders (nothing reused), one after the other in one
run of this script; the metrics of every backend are checked identical. The machine load (1-minute load average)
is printed before and after, since these are ratios of wall times on shared cores. Usage::

    python benchmarks/bench_sweep.py [--horizon 400] [--episodes 40] [--workers 2] [--rounds 3] [--no-ray]

Ray runs twice: ``ray`` starts (and stops) its own local Ray with ``--workers`` CPUs inside the
sweep, as ``formctl sweep --backend ray`` does on a laptop (about 4 s of start-up and shut-down on
this VM); ``ray-cluster`` connects with ``--address`` to a local cluster (``ray start --head --num-cpus W``,
started before and stopped after the timed run, neither timed), as on an existing cluster. With several rounds, the backends run interleaved (serial, local, ray, serial, ...) and the ratios
are those of the median wall times, so a burst of load on the shared cores skews one round only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from formctl.sweep.spec import parse_sweep


def spec_for(horizon: int, episodes: int):
    """2 guidance laws x 2 filters x 2 scenarios x 2 conditions x 2 seed blocks = 32 cells."""
    return parse_sweep({
        "sweep": {"scenarios": ["paper", "random"], "episodes": episodes, "seeds": [0, 100],
                  "conditions": ["nominal", "disturbed"], "horizon": horizon},
        "grid": {"guidance": ["paper", "virtual"], "filter": ["none", "central"], "projection": ["safe-state"]},
    })


SPEC = """[sweep]
scenarios = ["paper", "random"]
episodes = {episodes}
seeds = [0, 100]
conditions = ["nominal", "disturbed"]
horizon = {horizon}

[grid]
guidance = ["paper", "virtual"]
filter = ["none", "central"]
projection = ["safe-state"]
"""


def timed(spec: Path, out: Path, *flags: str) -> float:
    """End-to-end wall time of ``formctl sweep`` in a fresh process (imports, pool or Ray start-up included)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "formctl.cli", "sweep", str(spec), "--out", str(out), "--no-progress",
                    *flags], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def metrics(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "cells").rglob("metrics.json"))}


def cell_seconds(out: Path) -> str:
    """Sum of the cells' wall and CPU seconds (CPU / wall < 1: the cells waited for a core)."""
    cells = json.loads((out / "cells.json").read_text())["cells"]
    wall, cpu = sum(c["wall_s"] for c in cells), sum(c["cpu_s"] for c in cells)
    return f"cells {wall:.1f} s wall, {cpu:.1f} s CPU"


def _cpu(out: Path) -> float:
    return sum(c["cpu_s"] for c in json.loads((out / "cells.json").read_text())["cells"])


def _start_cluster(temp: Path, cpus: int) -> str:
    """``ray start --head`` with ``cpus`` CPUs; returns its address."""
    temp.mkdir(parents=True, exist_ok=True)
    port = "6388"
    subprocess.run([sys.executable, "-m", "ray.scripts.scripts", "start", "--head", f"--num-cpus={cpus}",
                    f"--port={port}", "--include-dashboard=false", "--disable-usage-stats"],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return f"127.0.0.1:{port}"


def _stop_cluster() -> None:
    subprocess.run([sys.executable, "-m", "ray.scripts.scripts", "stop", "--force"], check=False,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=400)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    print(f"CPUs: {os.cpu_count()}; load average before: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "warm.toml").write_text(SPEC.format(episodes=1, horizon=5))
        timed(tmp / "warm.toml", tmp / "warm", "--workers", "1")  # numba's on-disk cache, for every backend alike
        spec = tmp / "sweep.toml"
        spec.write_text(SPEC.format(episodes=args.episodes, horizon=args.horizon))
        n = spec_for(args.horizon, args.episodes).cell_count()
        print(f"cells: {n} ({args.episodes} episodes x {args.horizon} steps each)")
        backends = {"serial": ["--workers", "1"], "local": ["--workers", str(args.workers)]}
        if not args.no_ray:
            backends["ray"] = ["--backend", "ray", "--workers", str(args.workers)]
            cluster = "127.0.0.1:6388"
            backends["ray-cluster"] = ["--backend", "ray", "--address", cluster]
        walls: dict[str, list[float]] = {b: [] for b in backends}
        same = True
        for r in range(args.rounds):
            for b, flags in backends.items():
                out = tmp / f"{b}{r}"
                if b == "ray-cluster":  # started before, stopped after the timed run (not counted)
                    _start_cluster(tmp / "ray", args.workers)
                try:
                    walls[b].append(timed(spec, out, *flags))
                finally:
                    if b == "ray-cluster":
                        _stop_cluster()
                print(f"round {r}: {b:7s} {walls[b][-1]:6.1f} s   ({cell_seconds(out)}; "
                      f"{_cpu(out) / walls[b][-1]:.2f} CPU s per wall s)")
                same = same and metrics(out) == metrics(tmp / "serial0")
        med = {b: statistics.median(w) for b, w in walls.items()}
        print(f"median of {args.rounds}: serial {med['serial']:.1f} s, local ({args.workers} workers) "
              f"{med['local']:.1f} s   speed-up vs serial x{med['serial'] / med['local']:.2f}")
        if "ray" in med:
            print(f"median of {args.rounds}: ray, its own local {args.workers}-CPU Ray (start-up included) "
                  f"{med['ray']:.1f} s   ray / local = {med['ray'] / med['local']:.2f}")
            print(f"median of {args.rounds}: ray, existing local {args.workers}-CPU cluster (--address) "
                  f"{med['ray-cluster']:.1f} s   ray / local = {med['ray-cluster'] / med['local']:.2f}")
        print(f"identical metrics.json across backends and rounds: {same}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
