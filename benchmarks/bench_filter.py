"""Safety-filter time per control step, 12 robots, every installed QP backend, with baselines.

Instances are real closed-loop states: the paper preset and ``--random`` random scenarios run
with guidance + central filter + safe projection; every ``--stride``-th step gives one
``(poses, proposal)`` pair of one environment (B = 1). Two sets are timed:

* ``all``: every sampled step (most are certified by the pass-through check, no QP);
* ``active``: the steps where the clipped proposal breaks a row, so a QP is solved.

For each backend it prints the median and 99th percentile over instances (each the fastest of ``--repeat``
calls, so that other load on the machine does not inflate it) of the whole filter call (row
building, checks, solve, re-check, steering included) and of the backend call alone, plus
the largest row violation of the backend's raw answer (the filter re-checks to 1e-6). In the
same run, on the same active instances, it times two baselines and prints our ratio to them:

* ``cvxpy``: the same QP (rows built by the numpy reference) stated in cvxpy and solved cold;
* ``robotarium``: Robotarium-style, rows built in Python loops over robot pairs and
  obstacles, then ``cvxopt.solvers.qp`` on dense matrices, cold.

Run it alone on one core::

    OMP_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_filter.py [--random 15] [--stride 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from formctl.builder import PipelineSpec, build_pipeline
from formctl.generators import paper_scenario, random_scenario
from formctl.safety.barriers import BarrierParams, central_pattern, central_rows
from formctl.safety.cbf_qp import TOL, make_central_filter, make_decentral_filter, row_violation
from formctl.safety.solvers import DEFAULT_SOLVER, PERSISTENT, PersistentOsqp, installed_solvers, solve_qp
from formctl.simulator import simulate
from formctl.world import build_world


def collect(n_random: int, stride: int) -> list[tuple]:
    """Closed-loop ``(world_b, poses (1, N, 3), proposal (1, N, 2))`` instances."""
    cfgs = [paper_scenario()] + [random_scenario(s) for s in range(n_random)]
    world = build_world(cfgs)
    pipe = build_pipeline(PipelineSpec(filter="central", projection="safe-state"))
    roll = simulate(world, pipe, record=True, record_stages=True)
    out = []
    for b in range(world.batch):
        wb = world.take([b])
        for k in range(0, int(roll.steps[b]), stride):
            out.append((wb, roll.poses[b : b + 1, k].copy(), roll.stages["u_proposed"][b : b + 1, k].copy()))
    return out


def time_filter(filt, instances, repeat: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per-instance wall time of the whole call and of the backend alone (s), each the fastest of
    ``repeat`` calls (robust to other load on the machine)."""
    times = np.full(len(instances), np.inf)
    backend = np.full(len(instances), np.inf)
    for _ in range(repeat):
        for k, (wb, p, u) in enumerate(instances):
            q0 = filt.qp_seconds
            t = time.perf_counter()
            filt.filter(p, u, wb)
            times[k] = min(times[k], time.perf_counter() - t)
            backend[k] = min(backend[k], filt.qp_seconds - q0)
    return times, backend


def best_of(fn, instances, repeat: int) -> np.ndarray:
    """Fastest of ``repeat`` runs of a baseline, per instance (s)."""
    return np.min([fn(instances) for _ in range(repeat)], axis=0)


def raw_violation(solver: str, instances, params: BarrierParams, options: dict | None = None) -> float:
    """Largest row violation of the backend's unchecked answer to the hard QP, metres."""
    worst = 0.0
    pers = None
    for wb, p, u in instances:
        rows = central_rows(p, wb, params)
        v = np.clip(u[0, :, 0], -wb.v_max, wb.v_max)
        n = len(v)
        lb, ub = np.full(n, -wb.v_max), np.full(n, wb.v_max)
        if solver in PERSISTENT:
            pers = pers or PersistentOsqp(central_pattern(wb, params), wb.v_max)
            res = pers.solve(0, rows.A[0], rows.b[0], np.ones(len(rows.b[0]), dtype=bool), v)
            x = res.x if res.found else None
        elif options is None:
            res = solve_qp(solver, np.eye(n), -v, -rows.A[0], -rows.b[0], lb, ub)
            x = res.x if res.found else None
        else:
            import scipy.sparse as sp
            from qpsolvers import Problem, solve_problem

            sol = solve_problem(Problem(sp.csc_matrix(np.eye(n)), -v, sp.csc_matrix(-rows.A[0]), -rows.b[0], lb=lb, ub=ub),
                                solver=solver, **options)
            x = sol.x if sol.found else None
        if x is not None:
            worst = max(worst, float(row_violation(rows.A[0], rows.b[0], np.clip(x, lb, ub)).max()))
    return worst


def cvxpy_baseline(instances, params: BarrierParams, solver: str) -> np.ndarray:
    """The same QP through cvxpy, built and solved cold every step."""
    import cvxpy as cp

    times = []
    for wb, p, u in instances:
        t = time.perf_counter()
        rows = central_rows(p, wb, params)
        v0 = np.clip(u[0, :, 0], -wb.v_max, wb.v_max)
        x = cp.Variable(len(v0))
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(x - v0)),
                          [rows.A[0] @ x >= rows.b[0], cp.abs(x) <= wb.v_max])
        prob.solve(solver=solver)
        times.append(time.perf_counter() - t)
    return np.asarray(times)


def robotarium_baseline(instances, params: BarrierParams) -> np.ndarray:
    """Rows in Python loops (pairs, obstacles, formations, workspace), then cvxopt, cold."""
    from cvxopt import matrix, solvers

    solvers.options["show_progress"] = False
    times = []
    for wb, p, u in instances:
        t = time.perf_counter()
        n = wb.n_robots
        x, y, th = p[0, :, 0], p[0, :, 1], p[0, :, 2]
        dt, g = wb.dt, params.gamma
        rows_a, rows_b = [], []
        for i in range(n):
            for j in range(i + 1, n):
                dx, dy = x[i] - x[j], y[i] - y[j]
                d = np.hypot(dx, dy)
                a = np.zeros(n)
                a[i] = dt * (dx * np.cos(th[i]) + dy * np.sin(th[i])) / d
                a[j] = -dt * (dx * np.cos(th[j]) + dy * np.sin(th[j])) / d
                rows_a.append(a)
                rows_b.append(-g * (d - wb.d_min - params.buffer))
        for i in range(n):
            for ox, oy, r in wb.obstacles[0]:
                dx, dy = x[i] - ox, y[i] - oy
                d = np.hypot(dx, dy)
                a = np.zeros(n)
                a[i] = dt * (dx * np.cos(th[i]) + dy * np.sin(th[i])) / d
                rows_a.append(a)
                rows_b.append(-g * (d - r - wb.d_safe - params.buffer))
        fs = wb.formations
        cen = [(x[fs.group == m].mean(), y[fs.group == m].mean()) for m in range(fs.n_formations)]
        for ma in range(fs.n_formations):
            for mb in range(ma + 1, fs.n_formations):
                dx, dy = cen[ma][0] - cen[mb][0], cen[ma][1] - cen[mb][1]
                d = np.hypot(dx, dy)
                a = np.zeros(n)
                for i in range(n):
                    proj = dt * (dx * np.cos(th[i]) + dy * np.sin(th[i])) / d
                    if fs.group[i] == ma:
                        a[i] = proj / fs.counts[ma]
                    elif fs.group[i] == mb:
                        a[i] = -proj / fs.counts[mb]
                rows_a.append(a)
                rows_b.append(-g * (d - wb.d_group - params.buffer))
        xmin, xmax, ymin, ymax = wb.workspace
        rr = wb.robot_radius
        for i in range(n):
            for sgn, val, c in ((1, x[i] - xmin - rr, np.cos(th[i])), (-1, xmax - rr - x[i], np.cos(th[i])),
                                (1, y[i] - ymin - rr, np.sin(th[i])), (-1, ymax - rr - y[i], np.sin(th[i]))):
                a = np.zeros(n)
                a[i] = sgn * dt * c
                rows_a.append(a)
                rows_b.append(-g * val)
        v0 = np.clip(u[0, :, 0], -wb.v_max, wb.v_max)
        G = np.vstack([-np.array(rows_a), np.eye(n), -np.eye(n)])
        h = np.concatenate([-np.array(rows_b), np.full(2 * n, wb.v_max)])
        solvers.qp(matrix(np.eye(n)), matrix(-v0), matrix(G), matrix(h))
        times.append(time.perf_counter() - t)
    return np.asarray(times)


def us(a: np.ndarray) -> str:
    """``median / p99`` in microseconds."""
    return f"{np.median(a) * 1e6:8.1f} / {np.percentile(a, 99) * 1e6:8.1f}"


def main() -> None:
    """Run the benchmark and print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--random", type=int, default=15, help="random scenarios besides the paper preset")
    ap.add_argument("--stride", type=int, default=2, help="sample every stride-th closed-loop step")
    ap.add_argument("--repeat", type=int, default=3, help="timing passes over the instances")
    args = ap.parse_args()

    params = BarrierParams()
    inst = collect(args.random, args.stride)
    probe = make_central_filter(DEFAULT_SOLVER)
    active = []
    for wb, p, u in inst:
        rows = central_rows(p, wb, params)
        v = np.clip(u[0, :, 0], -wb.v_max, wb.v_max)
        active.append(row_violation(rows.A[0], rows.b[0], v).max() > 0)
    act = [x for x, a in zip(inst, active) if a]
    rows0 = central_rows(act[0][1], act[0][0], params) if act else None
    print(f"instances: {len(inst)} closed-loop steps, {len(act)} with a QP to solve "
          f"({rows0.A.shape[2] if rows0 else 0} variables, {rows0.A.shape[1] if rows0 else 0} barrier rows before "
          f"dropping the box-implied ones); default solver {DEFAULT_SOLVER}")
    for wb, p, u in inst[:50]:  # compile and warm caches
        probe.filter(p, u, wb)
        make_decentral_filter().filter(p, u, wb)

    print("\ncentralised filter, per step (us, median / p99)")
    print(f"{'solver':15s} {'all steps':>19s} {'active steps':>19s} {'backend median':>14s} {'raw max viol':>13s}")
    table = {}
    for solver in installed_solvers():
        filt = make_central_filter(solver)
        t_all, _ = time_filter(filt, inst, args.repeat)
        t_act, qp = time_filter(filt, act, args.repeat)
        viol = raw_violation(solver, act, params)
        table[solver] = (t_all, t_act)
        flag = "" if viol <= TOL else "  > 1e-6"
        print(f"{solver:15s} {us(t_all)} {us(t_act)} {np.median(qp) * 1e6:14.1f} {viol:13.2e}{flag}")
    if "osqp" in installed_solvers():
        loose = raw_violation("osqp", act, params, options={})
        print(f"(osqp with its default tolerances: raw max violation {loose:.2e} m; the filter re-checks and falls back)")

    print("\ndecentralised filter, per step (us, median / p99)")
    t_all, _ = time_filter(make_decentral_filter(), inst, args.repeat)
    t_act, _ = time_filter(make_decentral_filter(), act, args.repeat)
    print(f"{'exact':15s} {us(t_all)} {us(t_act)}")
    for solver in installed_solvers():
        filt = make_decentral_filter(solver)
        t_act2, qp = time_filter(filt, act, args.repeat)
        print(f"{solver:15s} {'':19s} {us(t_act2)} {np.median(qp) * 1e6:14.1f}")

    print("\nbaselines on the active steps, cold (us, median / p99) and ratio of medians to "
          f"the default central filter ({DEFAULT_SOLVER})")
    ours = np.median(table[DEFAULT_SOLVER][1])
    for name, fn in (("cvxpy+OSQP", lambda x: cvxpy_baseline(x, params, "OSQP")),
                     ("cvxpy+CLARABEL", lambda x: cvxpy_baseline(x, params, "CLARABEL")),
                     ("robotarium", lambda x: robotarium_baseline(x, params))):
        try:
            t = best_of(fn, act, args.repeat)
        except Exception as exc:  # noqa: BLE001 - a missing optional backend skips its row
            print(f"{name:15s} skipped: {exc}")
            continue
        print(f"{name:15s} {us(t)}   ours x{np.median(t) / ours:7.1f} faster")


if __name__ == "__main__":
    main()
