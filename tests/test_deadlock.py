"""Deadlock resolution of the virtual structure (`resolve_deadlocks`): a stalled formation yields by
priority or re-plans, and the episode reaches every goal with the filter certifying each step."""

import dataclasses

import numpy as np
import pytest

from formctl import layouts
from formctl.builder import PipelineSpec, build_pipeline
from formctl.scenario import FormationSpec, ScenarioConfig
from formctl.simulator import simulate
from formctl.world import build_world


def _pipe(**gains):
    pipe = build_pipeline(PipelineSpec(guidance="virtual", filter="central", projection="safe-state"))
    g = dataclasses.replace(pipe.guidance.gains, **gains)
    return dataclasses.replace(pipe, guidance=dataclasses.replace(pipe.guidance, gains=g))


def _head_on() -> ScenarioConfig:
    """Two equal squares exchanging the ends of one lane, mirror images of each other."""
    base = ScenarioConfig()
    specs = (FormationSpec(start=(-6.0, 0.0), goal=(6.0, 0.0), shape="square"),
             FormationSpec(start=(6.0, 0.0), goal=(-6.0, 0.0), shape="square"))
    return dataclasses.replace(base, scenario=dataclasses.replace(base.scenario, workspace=(-9.0, 9.0, -6.0, 6.0)),
                               formations=specs, obstacles=())


@pytest.mark.parametrize("resolve", [False, True])
def test_symmetric_head_on_deadlock_resolves_by_priority(resolve):
    # Without the swirl nothing breaks the mirror symmetry: the guard stops both bodies face to face.
    world = build_world([_head_on()])
    roll = simulate(world, _pipe(swirl=0.0, deadlock_window=150 if resolve else 0), horizon=700)
    assert roll.collisions[0] == 0 and roll.safety_violations[0] == 0
    assert bool(roll.success[0]) is resolve


def test_planner_blocked_gap_resolves_by_replanning(monkeypatch):
    # gap seed 0: the largest formation has no path at plan_margin; a planner keeping the full
    # inflation (no shrinking) sends it straight at the wall, where it stalls until re-planned.
    from formctl.guidance import paths

    world = build_world([layouts.gap(0, 3)])
    planned = simulate(world, _pipe(deadlock_window=0), horizon=400, record=False)
    assert planned.success[0] and planned.collisions[0] == 0  # the shrinking planner threads the gap
    monkeypatch.setattr(paths, "SHRINK", (1.0,))
    off = simulate(world, _pipe(deadlock_window=0), horizon=400, record=False)
    on = simulate(world, _pipe(), horizon=400, record=False)
    assert not off.success[0]
    assert on.success[0] and on.collisions[0] == 0 and on.safety_violations[0] == 0


def test_counters_do_not_act_before_the_window():
    # The paper-sized episodes never stall for 150 steps: the law with and without resolution agrees.
    world = build_world([layouts.swap(0, 2)])
    a = simulate(world, _pipe(deadlock_window=0), horizon=120)
    b = simulate(world, _pipe(), horizon=120)
    np.testing.assert_array_equal(a.poses, b.poses)
