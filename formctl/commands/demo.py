"""``formctl demo``: the built-in paper scenario, a trajectory PNG and a table."""

from __future__ import annotations

import argparse
from pathlib import Path

from formctl.builder import PipelineSpec, build_pipeline
from formctl.commands.common import format_table, seed_int
from formctl.evaluation import evaluate
from formctl.generators import paper_scenario
from formctl.io import load_episode

#: The demo's pipeline: the safe default of the library.
DEMO_DEFAULTS = {"guidance": "paper", "filter": "central", "projection": "safe-state"}


def _title(spec: PipelineSpec, ep: dict) -> str:
    stages = [f"{spec.guidance} guidance"] + ([spec.controller] if spec.controller else [])
    stages += [f"{spec.filter} filter", f"{spec.projection} projection"] + (["noise"] if spec.noise else [])
    outcome = f"goal in {ep['time_to_goal']:.1f} s" if ep["success"] else f"no goal in {ep['steps']} steps"
    return f"paper scenario: {', '.join(stages)}\n{outcome}, {ep['collisions']} collisions"


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``demo``."""
    p = sub.add_parser("demo", help="run the paper scenario and draw it")
    p.add_argument("--controller", default=None, help="residual corrector (residual-td3, residual-ddpg) or checkpoint")
    p.add_argument("--guidance", default=DEMO_DEFAULTS["guidance"], help="guidance law: paper, virtual, nmpc")
    p.add_argument("--filter", default=DEMO_DEFAULTS["filter"], help="CBF-QP safety filter: none, central, decentral")
    p.add_argument("--solver", default=None, help="QP backend of the filter (qpsolvers name; default: the filter's)")
    p.add_argument("--projection", default=DEMO_DEFAULTS["projection"], help="Kabsch projection mode")
    p.add_argument("--noise", action="store_true", help="the paper's Gaussian disturbance")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the disturbance stream")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run one episode of the paper preset, save it, draw it, print its metrics."""
    from formctl.analysis.plots import plot_trajectories  # matplotlib only when drawing

    spec = PipelineSpec(guidance=args.guidance, controller=args.controller, filter=args.filter, solver=args.solver,
                        projection=args.projection, noise=args.noise)
    pipeline = build_pipeline(spec)
    out = Path(args.out)
    meta = {"config": {"scenario": "paper", "pipeline": spec.as_dict(), "seed": args.seed}}
    doc = evaluate([paper_scenario()], pipeline, [args.seed], out, meta=meta, overwrite=True, progress=False,
                   command="demo", outputs=("trajectories.png",))
    ep = doc["episodes"][0]
    png = plot_trajectories(load_episode(out / ep["file"]), out / "trajectories.png",
                            title=_title(spec, ep))
    print(format_table({"paper": doc["summary"]}))
    ttg = f"{ep['time_to_goal']:.1f} s" if ep["success"] else "none"
    print(f"success={ep['success']} time_to_goal={ttg}; wrote {png} and {out / 'metrics.json'}")
    return 0
