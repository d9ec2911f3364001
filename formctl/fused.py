"""The fused fast path of `formctl.pipeline.Pipeline.step`: one compiled pass per control step.

When a pipeline is the paper's law and nothing else (`PotentialFieldGuidance`, a noise-free
`UnicyclePlant`, the `KabschProjection` or no projection; no corrector, residual, control term or
filter) and the formations are stored contiguously, `Pipeline.step` runs `fused_step`: per
environment, the guidance, the clip, the Euler step, the projection and, when the caller passes
reward weights (`formctl.simulator.simulate` does), every per-step metric of
`formctl.metrics.step_metrics`, in one compiled loop with no ``(B, N)`` temporaries between the
stages. The staged numpy path stays the reference (``Pipeline(fused=False)``); they agree to 1e-9
(tests/test_fused.py: numba's transcendentals round differently from numpy's SIMD ones, and sums
of eight or more formations are sequential here, pairwise in numpy, so the last bits differ).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numba import njit

from formctl.dynamics import check_finite
from formctl.guidance.potential_field import PotentialFieldGuidance
from formctl.kabsch import KabschProjection
from formctl.metrics import RewardWeights, StepMetrics
from formctl.pipeline import StageRecord, StepResult, UnicyclePlant
from formctl.world import World

__all__ = ["fusable", "fused_step"]

_TWO_PI = 2.0 * np.pi


def fusable(pipeline: Any, world: World) -> bool:
    """Whether ``pipeline`` (without a residual or a replaced plant) has only stages of the fused kinds."""
    proj = pipeline.projection
    plant = pipeline.plant
    return (
        type(pipeline.guidance) is PotentialFieldGuidance
        and pipeline.corrector is None
        and not pipeline.control_terms
        and pipeline.safety_filter is None
        and type(plant) is UnicyclePlant
        and plant.disturbance is None
        and (proj is None or type(proj) is KabschProjection)
        and world.formations.starts is not None
    )


@njit(cache=True, inline="always")
def _wrap(a):  # pragma: no cover - compiled
    w = a - _TWO_PI * np.ceil((a - np.pi) / _TWO_PI)
    return w + _TWO_PI if w <= -np.pi else w


@njit(cache=True)
def _fit(px, py, rx, ry, starts, counts, cx, cy, sx, sy):  # pragma: no cover - compiled
    """Kabsch fit of one environment: centroids ``cx, cy (M,)`` and slots ``sx, sy (N,)``."""
    for m in range(starts.shape[0]):
        s0, s1 = starts[m], starts[m] + counts[m]
        mx = 0.0
        my = 0.0
        for i in range(s0, s1):
            mx += px[i]
            my += py[i]
        mx /= counts[m]
        my /= counts[m]
        cr = 0.0
        dt = 0.0
        for i in range(s0, s1):
            qx = px[i] - mx
            qy = py[i] - my
            cr += rx[i] * qy - ry[i] * qx
            dt += rx[i] * qx + ry[i] * qy
        # cos and sin of atan2(cr, dt), without the three transcendentals
        nrm = np.sqrt(cr * cr + dt * dt)
        ca, sa = (dt / nrm, cr / nrm) if nrm > 0.0 else (1.0, 0.0)
        cx[m], cy[m] = mx, my
        for i in range(s0, s1):
            sx[i] = ca * rx[i] - sa * ry[i] + mx
            sy[i] = sa * rx[i] + ca * ry[i] + my


@njit(cache=True)
def _fused(P, group, starts, counts, rx, ry, goals, obs, gains, lim, alpha, project, geo, wts, metrics,
           out, ug, ints, rms, gd, reward, at_goal):  # pragma: no cover - compiled
    """One step of every environment. ``gains``: cruise, 1/slow, k_obs, h0, k_sep, d_sep, k_group,
    reach, k_heading, d_safe; ``lim``: dt, v_max, omega_max; ``geo``: d_min, robot radius, d_safe,
    d_group, goal radius; ``wts``: the reward weights (formation, goal, pair, obstacle, control)."""
    nb, n = P.shape[0], P.shape[1]
    nm = starts.shape[0]
    nl = obs.shape[1]
    cruise, inv_slow, k_obs, h0, k_sep, d_sep, k_group, reach, k_head, d_safe_g = (
        gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7], gains[8], gains[9])
    dt, vmax, wmax = lim[0], lim[1], lim[2]
    d_sep2 = d_sep * d_sep * (1.0 + 1e-9)
    r_far = max(geo[1], geo[2])
    cx, cy = np.empty(nm), np.empty(nm)
    ax, ay = np.empty(nm), np.empty(nm)
    gx, gy = np.empty(nm), np.empty(nm)
    vx, vy = np.empty(n), np.empty(n)
    sx, sy = np.empty(n), np.empty(n)
    px, py = np.empty(n), np.empty(n)
    for b in range(nb):
        # guidance: attraction per formation, obstacle repulsion, separation, formation repulsion
        for m in range(nm):
            mx = 0.0
            my = 0.0
            for i in range(starts[m], starts[m] + counts[m]):
                mx += P[b, i, 0]
                my += P[b, i, 1]
            cx[m], cy[m] = mx / counts[m], my / counts[m]
            tx, ty = goals[b, m, 0] - cx[m], goals[b, m, 1] - cy[m]
            f = cruise * min(1.0 / max(np.sqrt(tx * tx + ty * ty), 1e-9), inv_slow)
            ax[m], ay[m] = tx * f, ty * f
        for i in range(n):
            ox = 0.0
            oy = 0.0
            for k in range(nl):
                ex, ey = P[b, i, 0] - obs[b, k, 0], P[b, i, 1] - obs[b, k, 1]
                d2 = ex * ex + ey * ey
                reach_o = obs[b, k, 2] + d_safe_g + h0
                if d2 > reach_o * reach_o * (1.0 + 1e-9):
                    continue  # beyond the influence distance (the term is 0 there)
                d = np.sqrt(d2)
                hh = max(d - obs[b, k, 2] - d_safe_g, 0.05)
                if hh < h0 and d > 1e-9:
                    mag = k_obs * (1.0 / hh - 1.0 / h0) / (hh * hh * d)
                    ox += mag * ex
                    oy += mag * ey
            vx[i] = ax[group[i]] + ox
            vy[i] = ay[group[i]] + oy
            sx[i] = 0.0
            sy[i] = 0.0
        for i in range(n):
            for j in range(i + 1, n):
                ex, ey = P[b, i, 0] - P[b, j, 0], P[b, i, 1] - P[b, j, 1]
                d2 = ex * ex + ey * ey
                if d2 > d_sep2:
                    continue
                d = np.sqrt(d2)
                if d < d_sep:
                    dc = max(d, 0.05)
                    mag = k_sep * (1.0 / dc - 1.0 / d_sep) / (dc * dc * dc)
                    sx[i] += mag * ex
                    sy[i] += mag * ey
                    sx[j] -= mag * ex
                    sy[j] -= mag * ey
        for m in range(nm):
            tx = 0.0
            ty = 0.0
            if nm > 1:
                for k in range(nm):
                    ex, ey = cx[m] - cx[k], cy[m] - cy[k]
                    dd = np.sqrt(ex * ex + ey * ey)
                    mag = 0.0 if k == m else k_group * max(reach - dd, 0.0) / max(dd, 1e-9)
                    tx = tx + mag * ex
                    ty = ty + mag * ey
            gx[m], gy[m] = tx, ty
        # unicycle command, clip, Euler step; with e = e(theta), |w| cos(err) = w.e and err =
        # atan2(e x w, w.e) (the same values as |w| cos(wrap(atan2(w) - theta)), one atan2 fewer)
        for i in range(n):
            wx = vx[i] + sx[i] + gx[group[i]]
            wy = vy[i] + sy[i] + gy[group[i]]
            ci, si = np.cos(P[b, i, 2]), np.sin(P[b, i, 2])
            if wx * wx + wy * wy > 1e-18:
                along = wx * ci + wy * si
                err = np.arctan2(wy * ci - wx * si, along)
            else:
                along, err = 0.0, 0.0
            v = min(max(along, -vmax), vmax)
            w = min(max(k_head * err, -wmax), wmax)
            ug[b, i, 0], ug[b, i, 1] = v, w
            px[i] = P[b, i, 0] + v * ci * dt
            py[i] = P[b, i, 1] + v * si * dt
            out[b, i, 2] = _wrap(P[b, i, 2] + w * dt)
        # the projection moves every robot a fraction alpha toward its slot, which leaves the fit
        # (centroids, rotation, slots) unchanged: the metrics below reuse it
        _fit(px, py, rx, ry, starts, counts, cx, cy, sx, sy)
        if project:
            for i in range(n):
                px[i] += alpha * (sx[i] - px[i])
                py[i] += alpha * (sy[i] - py[i])
        for i in range(n):
            out[b, i, 0], out[b, i, 1] = px[i], py[i]
        if not metrics:
            continue
        # every per-step metric at the new poses (formctl.metrics.step_metrics)
        pairs, contacts, margin, groups = 0, 0, 0, 0
        dmin2 = geo[0] * geo[0]
        effort = 0.0
        for i in range(n):
            effort += ug[b, i, 0] * ug[b, i, 0] + ug[b, i, 1] * ug[b, i, 1]
            for j in range(i + 1, n):
                ex, ey = px[i] - px[j], py[i] - py[j]
                if ex * ex + ey * ey < dmin2:
                    pairs += 1
            for k in range(nl):
                ex, ey = px[i] - obs[b, k, 0], py[i] - obs[b, k, 1]
                d2 = ex * ex + ey * ey
                far = obs[b, k, 2] + r_far
                if d2 > far * far * (1.0 + 1e-9):
                    continue
                d = np.sqrt(d2)
                if d < obs[b, k, 2] + geo[1]:
                    contacts += 1
                if d < obs[b, k, 2] + geo[2]:
                    margin += 1
        err_sq, goal_sum, home = 0.0, 0.0, True
        for m in range(nm):
            acc = 0.0
            for i in range(starts[m], starts[m] + counts[m]):
                ex, ey = px[i] - sx[i], py[i] - sy[i]
                acc += ex * ex + ey * ey
            rms[b, m] = np.sqrt(acc / counts[m])
            err_sq += rms[b, m] * rms[b, m]
            tx, ty = cx[m] - goals[b, m, 0], cy[m] - goals[b, m, 1]
            gd[b, m] = np.sqrt(tx * tx + ty * ty)
            goal_sum += gd[b, m]
            home = home and gd[b, m] <= geo[4]
            for k in range(m + 1, nm):
                ex, ey = cx[m] - cx[k], cy[m] - cy[k]
                if np.sqrt(ex * ex + ey * ey) < geo[3]:
                    groups += 1
        ints[b, 0], ints[b, 1], ints[b, 2], ints[b, 3] = pairs, contacts, margin, groups
        reward[b] = -(wts[0] * err_sq + wts[1] * goal_sum + wts[2] * pairs + wts[3] * margin + wts[4] * effort)
        at_goal[b] = home


def fused_step(pipeline: Any, poses: np.ndarray, world: World, state: Any,
               weights: RewardWeights | None = None) -> StepResult:
    """`Pipeline.step` of a `fusable` pipeline in one compiled pass; with ``weights`` the result
    carries the step's `formctl.metrics.StepMetrics` too (``StepResult.metrics``)."""
    t0 = time.perf_counter()
    if poses.shape != (world.batch, world.n_robots, 3):
        pipeline.guidance.command(poses, world, state)  # raises the guidance's own StateError
    g = pipeline.guidance.gains
    fs = world.formations
    proj = pipeline.projection
    bsz, n, m = world.batch, world.n_robots, fs.n_formations
    out, ug = np.empty((bsz, n, 3)), np.empty((bsz, n, 2))
    ints = np.zeros((bsz, 4), dtype=np.int64)
    rms, gd = np.empty((bsz, m)), np.empty((bsz, m))
    reward, home = np.empty(bsz), np.empty(bsz, dtype=np.bool_)
    w = weights or RewardWeights()
    _fused(
        np.ascontiguousarray(poses, dtype=float), fs.group.astype(np.int64), fs.starts.astype(np.int64), fs.counts.astype(np.int64),
        np.ascontiguousarray(fs.offsets[:, 0], dtype=float), np.ascontiguousarray(fs.offsets[:, 1], dtype=float),
        np.ascontiguousarray(world.goals, dtype=float), np.ascontiguousarray(world.obstacles, dtype=float),
        np.array([g.cruise_speed, 1.0 / g.slow_radius, g.k_obstacle, g.obstacle_influence, g.k_separation,
                  g.separation_distance, g.k_group, world.d_group + g.group_influence, g.k_heading, world.d_safe]),
        np.array([world.dt, world.v_max, world.omega_max], dtype=float),
        float(getattr(proj, "alpha", 0.0)), proj is not None,
        np.array([world.d_min, world.robot_radius, world.d_safe, world.d_group, world.goal_radius], dtype=float),
        np.array([w.formation, w.goal, w.robot_collision, w.obstacle, w.control], dtype=float),
        weights is not None, out, ug, ints, rms, gd, reward, home,
    )
    check_finite(out, "pose")
    metrics = None
    if weights is not None:
        metrics = StepMetrics(ints[:, 0], ints[:, 1], ints[:, 2], ints[:, 3], rms, gd, reward, home)
    record = StageRecord(ug, None, None, ug, None, ug.copy(), None, {"fused": time.perf_counter() - t0})
    return StepResult(out, state, record, metrics)
