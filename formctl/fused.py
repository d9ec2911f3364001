"""The fused fast path of `formctl.pipeline.Pipeline.step`: compiled passes per control step.

When a pipeline is the paper's law with the stages formctl can compile (`PotentialFieldGuidance`, a
noise-free `UnicyclePlant`, the `KabschProjection`, the safe-state `SafeKabschProjection` or no
projection; no corrector, residual or control term; no filter, or one of formctl's CBF filters) and
the formations are stored contiguously, `Pipeline.step` runs `fused_step`: two compiled passes over
the environments (`formctl._fused_kernels`), guidance and clip, then the Euler step, the projection
and, when the caller passes reward weights (`formctl.simulator.simulate` does), every per-step metric
of `formctl.metrics.step_metrics`, with no ``(B, N)`` temporaries between those stages. A filter runs
between the two passes through its own object (`SafetyFilter.filter`: its kernels, warm start,
fallback chain and steering, as on the staged path), followed by the clip of its output.

The staged numpy path stays the reference (``Pipeline(fused=False)``); they agree to 1e-9
(tests/test_fused.py: numba's transcendentals round differently from numpy's SIMD ones, and sums
of eight or more formations are sequential here, pairwise in numpy, so the last bits differ).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from formctl._fused_kernels import PROJ_KABSCH, PROJ_NONE, PROJ_SAFE, advance_kernel, guide_kernel
from formctl.dynamics import check_finite, clip_controls
from formctl.guidance.potential_field import PotentialFieldGuidance
from formctl.kabsch import KabschProjection
from formctl.metrics import RewardWeights, StepMetrics
from formctl.pipeline import StageRecord, StepResult, UnicyclePlant
from formctl.world import World

__all__ = ["fusable", "fused_step"]


def _filter_types() -> tuple[type, ...]:
    from formctl.safety.cbf_qp import CentralCbfFilter, DecentralCbfFilter

    return CentralCbfFilter, DecentralCbfFilter


def _projection_mode(proj: Any) -> int | None:
    """`PROJ_NONE`, `PROJ_KABSCH` or `PROJ_SAFE` for a projection the kernels run, else ``None``."""
    from formctl.safety.projection import SafeKabschProjection

    if proj is None:
        return PROJ_NONE
    if type(proj) is KabschProjection:
        return PROJ_KABSCH
    if type(proj) is SafeKabschProjection:
        return PROJ_SAFE
    return None


def fusable(pipeline: Any, world: World) -> bool:
    """Whether ``pipeline`` (without a residual or a replaced plant) has only stages of the fused kinds."""
    plant = pipeline.plant
    filt = pipeline.safety_filter
    return (
        type(pipeline.guidance) is PotentialFieldGuidance
        and pipeline.corrector is None
        and not pipeline.control_terms
        and (filt is None or type(filt) in _filter_types())
        and type(plant) is UnicyclePlant
        and plant.disturbance is None
        and _projection_mode(pipeline.projection) is not None
        and world.formations.starts is not None
    )


def fused_step(pipeline: Any, poses: np.ndarray, world: World, state: Any,
               weights: RewardWeights | None = None) -> StepResult:
    """`Pipeline.step` of a `fusable` pipeline in compiled passes; with ``weights`` the result
    carries the step's `formctl.metrics.StepMetrics` too (``StepResult.metrics``).

    Parameters
    ----------
    pipeline : Pipeline
        A pipeline for which `fusable` holds.
    poses : ndarray, shape (B, N, 3)
        Current poses (m, rad).
    world : World
    state : any
        The guidance state (``None``: the paper's law is stateless).
    weights : RewardWeights, optional
        Reward weights of the metrics; ``None`` computes no metrics.

    Returns
    -------
    StepResult
        Next poses, the state, the `StageRecord` (``u_guide`` is ``u_proposed``; with a filter
        ``u_filtered`` and its `FilterResult`; ``timings`` holds ``fused``, the whole step, and with a
        filter ``filter``, seconds) and the metrics.
    """
    t0 = time.perf_counter()
    if poses.shape != (world.batch, world.n_robots, 3):
        pipeline.guidance.command(poses, world, state)  # raises the guidance's own StateError
    g = pipeline.guidance.gains
    fs = world.formations
    proj = pipeline.projection
    mode = _projection_mode(proj)
    bsz, n, m = world.batch, world.n_robots, fs.n_formations
    P = np.ascontiguousarray(poses, dtype=float)
    out, ug = np.empty((bsz, n, 3)), np.empty((bsz, n, 2))
    cth, sth = np.empty((bsz, n)), np.empty((bsz, n))
    ints = np.zeros((bsz, 4), dtype=np.int64)
    rms, gd = np.empty((bsz, m)), np.empty((bsz, m))
    reward, home = np.empty(bsz), np.empty(bsz, dtype=np.bool_)
    w = weights or RewardWeights()
    group, starts, counts = fs.group.astype(np.int64), fs.starts.astype(np.int64), fs.counts.astype(np.int64)
    rx, ry = np.ascontiguousarray(fs.offsets[:, 0], dtype=float), np.ascontiguousarray(fs.offsets[:, 1], dtype=float)
    goals, obs = np.ascontiguousarray(world.goals, dtype=float), np.ascontiguousarray(world.obstacles, dtype=float)
    gains = np.array([g.cruise_speed, 1.0 / g.slow_radius, g.k_obstacle, g.obstacle_influence, g.k_separation,
                      g.separation_distance, g.k_group, world.d_group + g.group_influence, g.k_heading, world.d_safe])
    lim = np.array([world.dt, world.v_max, world.omega_max], dtype=float)
    alpha = float(getattr(proj, "alpha", 0.0))
    bp = getattr(proj, "params", None)
    safe = np.zeros(5) if bp is None else np.array(
        [world.d_min + bp.buffer, world.d_safe + bp.buffer, world.robot_radius, float(bp.workspace),
         world.d_group + bp.buffer], dtype=float)
    ws = np.ascontiguousarray(world.workspace, dtype=float)
    geo = np.array([world.d_min, world.robot_radius, world.d_safe, world.d_group, world.goal_radius], dtype=float)
    wts = np.array([w.formation, w.goal, w.robot_collision, w.obstacle, w.control], dtype=float)
    metrics = weights is not None
    filt = pipeline.safety_filter
    timings: dict[str, float] = {}
    guide_kernel(P, group, starts, counts, goals, obs, gains, lim, ug, cth, sth)
    fr, u_filtered, applied = None, None, ug
    if filt is not None:
        t1 = time.perf_counter()
        fr = filt.filter(poses, ug, world)
        timings["filter"] = time.perf_counter() - t1
        u_filtered = fr.controls
        check_finite(u_filtered, "control")
        applied = clip_controls(u_filtered, world.v_max, world.omega_max)
    advance_kernel(P, applied, cth, sth, starts, counts, rx, ry, goals, obs, float(world.dt), mode, alpha, safe, ws,
                   geo, wts, metrics, out, ints, rms, gd, reward, home)
    if filt is None:
        applied = ug.copy()  # the caller may zero the applied controls of finished environments in place
    check_finite(out, "pose")
    sm = None
    if metrics:
        sm = StepMetrics(ints[:, 0], ints[:, 1], ints[:, 2], ints[:, 3], rms, gd, reward, home)
    timings["fused"] = time.perf_counter() - t0
    record = StageRecord(ug, None, None, ug, u_filtered, applied, fr, timings)
    return StepResult(out, state, record, sm)
