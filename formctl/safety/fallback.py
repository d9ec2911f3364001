"""The never-worse fallback chain of the CBF filters, and the row checks they share.

When the hard QP of `formctl.safety.cbf_qp` fails (a disturbance or an unsafe start left some
barrier negative), `relaxed_speeds` (central: one environment or one interaction block) and
`_relaxed_1d` (decentral: one robot) relax only the violated rows, by priority, keep every
other row hard, and blend the answer with braking until every "no new contact" row holds
exactly. See the module docstring of `formctl.safety.cbf_qp` for the order of attempts.
"""

from __future__ import annotations

import numpy as np

from formctl.safety.barriers import BarrierParams
from formctl.safety.solvers import PERSISTENT, solve_qp
from formctl.world import World

__all__ = ["TOL", "PRIORITY", "row_violation", "relaxed_speeds", "central_kinds"]

#: Row check tolerance, metres (rows are in metres of next-step barrier).
TOL = 1e-6


def row_violation(A: np.ndarray, b: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortfall ``max(0, b - A v)`` of every row, metres.

    ``A (..., R, N)``, ``b (..., R)``, ``v (..., N)``; masked rows (``b = -inf``) give 0.
    """
    return np.maximum(b - np.einsum("...rn,...n->...r", A, v), 0.0)


def _box_needed(A: np.ndarray, b: np.ndarray, v_max: float) -> np.ndarray:
    """Rows not implied by the box ``|v| <= v_max`` (``min_box A v = -v_max sum |A| < b``)."""
    return -v_max * np.abs(A).sum(-1) < b


def _box(n: int, vmax: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Identity cost and speed bounds of an n-robot QP (fresh arrays: some backends need writable ones)."""
    return np.eye(n), np.full(n, -vmax), np.full(n, vmax)


def _violated(rows_h: np.ndarray) -> np.ndarray:
    """Rows already violated at the current state (they may take slack)."""
    return rows_h < 0.0


#: Relaxation order of the violated margin rows, by barrier kind (0 robot pair, 1 obstacle,
#: 2 formation pair, 3 workspace): the first class gets the least slack.
PRIORITY: tuple[tuple[int, ...], ...] = ((1, 3), (0,), (2,))


def central_kinds(world: World, params: BarrierParams) -> np.ndarray:
    """Barrier kind ``(R,)`` of every row of `central_rows` (and of the kernel, same order)."""
    n, m, nl = world.n_robots, world.formations.n_formations, world.obstacles.shape[1]
    parts = [np.zeros(n * (n - 1) // 2), np.ones(n * nl), np.full(m * (m - 1) // 2, 2)]
    if params.workspace:
        parts.append(np.full(4 * n, 3))
    return np.concatenate(parts).astype(np.int64)


def _contact_rows(h: np.ndarray, kind: np.ndarray, world: World, params: BarrierParams,
                  share: np.ndarray | float = 1.0) -> np.ndarray:
    """Right-hand sides ``b_c`` of the "no new physical contact" rows ``A v >= b_c`` (same ``A``).

    A contact clearance is the barrier plus a constant (``h + buffer`` for a robot pair, centres
    ``>= d_min``; ``h + d_safe + buffer - robot_radius`` for a body and an obstacle; ``h`` itself for
    the workspace, whose margin is the body), so its tangent row has the barrier's ``A`` and
    ``b_c = -share * max(clearance, 0)`` (an existing contact may not deepen). Formation pairs have
    no contact (``-inf``). The hard rows of the fallback imply these whenever the offsets are
    >= 0; they are checked, and enforced exactly, on every fallback answer.
    """
    off = np.array([params.buffer, world.d_safe + params.buffer - world.robot_radius, np.nan, 0.0])[kind]
    clear = h + off
    return np.where(kind == 2, -np.inf, -share * np.maximum(clear, 0.0))


def _contact_blend(lhs: np.ndarray, bc: np.ndarray) -> np.ndarray:
    """Largest ``t`` in [0, 1] per leading index with ``t lhs_r >= bc_r`` for every row ``r``.

    ``lhs (..., R)`` is ``A v`` of a candidate, ``bc (..., R) <= 0`` (braking, ``t = 0``, meets every
    row); the rows are linear, so ``t v`` is the certified blend of ``v`` and braking."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(lhs < bc, bc / np.where(lhs < 0.0, lhs, -1.0), 1.0)
    t = np.clip(t, 0.0, 1.0).min(-1, initial=1.0)
    t = np.where(t < 1.0, t * (1.0 - 1e-15), 1.0)  # bc / lhs may round a hair above the exact root
    return np.where((t[..., None] * lhs < bc).any(-1), 0.0, t)


def relaxed_speeds(A: np.ndarray, b: np.ndarray, h: np.ndarray, v: np.ndarray, kind: np.ndarray, world: World,
                   params: BarrierParams, solver: str, slack_penalty: float) -> tuple[np.ndarray, float]:
    """The fallback for one environment whose hard QP failed; returns ``v (N,)``, never worse than braking.

    Hard rows: ``A v >= min(b, 0)``, i.e. the CBF row of every barrier that holds now and
    ``A v >= 0`` (not lower than braking leaves it) for every violated one; braking meets them,
    and they imply every contact row (`_contact_rows`). The violated rows ``A v >= b`` are
    relaxed class by class in `PRIORITY` order with one shared slack each (penalty
    ``slack_penalty``); a class's measured worst shortfall is then fixed for the classes after
    it. Each backend answer is re-checked against the hard rows (1e-6) and finally blended
    with braking until every contact row holds exactly; a failed first stage brakes, a failed
    later stage keeps the last certified stage.

    ``A (R, N)``, ``b, h, kind (R,)`` are the rows of one environment (or of one block of it, with
    the kinds of its rows), ``v (N,)`` the clipped proposal; returns the speeds and the seconds
    spent in the backend.
    """
    n, vmax = len(v), world.v_max
    seconds = 0.0
    soft = _violated(h)
    hard_b = np.minimum(b, 0.0)
    hard = _box_needed(A, hard_b, vmax)
    backend = "osqp" if solver in PERSISTENT else solver
    G_fix, h_fix = [-A[hard]], [-hard_b[hard]]
    best = np.zeros(n)
    for cls in PRIORITY:
        rows = soft & np.isin(kind, cls)
        if not rows.any():
            continue
        k_hard = sum(len(g) for g in G_fix)
        G = np.vstack([np.hstack([np.vstack(G_fix), np.zeros((k_hard, 1))]),
                       np.hstack([-A[rows], -np.ones((int(rows.sum()), 1))])])
        hv = np.concatenate(h_fix + [-b[rows]])
        P = np.diag(np.r_[np.ones(n), slack_penalty])
        smax = float(b[rows].max()) + 1.0
        res = solve_qp(backend, P, np.r_[-v, 0.0], G, hv, np.r_[np.full(n, -vmax), 0.0],
                       np.r_[np.full(n, vmax), smax])
        seconds += res.seconds
        if not res.found:
            break
        x = np.clip(res.x[:n], -vmax, vmax)
        if row_violation(A, hard_b, x).max(initial=0.0) > TOL:
            break  # re-checked here: the hard rows (not worse than braking) must hold
        best = x
        short = row_violation(A[rows], b[rows], x).max()
        G_fix.append(-A[rows])
        h_fix.append(-(b[rows] - short - 1e-9))
    bc = _contact_rows(h, kind, world, params)
    return _contact_blend(A @ best, bc) * best, seconds


def _interval(A: np.ndarray, b: np.ndarray, vmax: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feasible interval ``[lo, hi]`` of ``a_k v >= b_k`` within ``|v| <= vmax`` per robot.

    Also returns whether a row with ``a_k = 0`` and ``b_k > 0`` makes the robot infeasible.
    ``A, b`` are ``(..., R)``; outputs are ``(...)``.
    """
    pos, neg = A > 0.0, A < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = b / A
    lo = np.maximum(np.where(pos, ratio, -np.inf).max(-1), -vmax)
    hi = np.minimum(np.where(neg, ratio, np.inf).min(-1), vmax)
    zero_bad = (~pos & ~neg & (b > TOL)).any(-1)
    return lo, hi, zero_bad


def _relaxed_1d(A: np.ndarray, b: np.ndarray, h: np.ndarray, kind: np.ndarray, v: np.ndarray,
                vmax: float) -> np.ndarray:
    """Exact fallback for single robots ``(K, R)`` (`CentralCbfFilter._relaxed` in one variable).

    Hard: rows satisfied now, and ``a v >= 0`` for every violated row (not worse than braking);
    then, class by class in `PRIORITY` order, the worst shortfall of the violated rows of the class
    is minimised (the limit of an infinite slack penalty), ties broken toward the proposal
    ``v (K,)``. The optimum lies among the interval ends, 0, ``v``, each violated row's zero
    crossing and each pair's crossing, so those candidates are compared exactly.
    """
    soft = (h < 0.0) & np.isfinite(b)
    lo, hi, _ = _interval(A, np.where(soft, 0.0, b), vmax)  # braking (0) lies in [lo, hi]
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = np.where(soft & (A != 0), b / A, 0.0)
        da = A[:, :, None] - A[:, None, :]
        pair = np.where(soft[:, :, None] & soft[:, None, :] & (da != 0), (b[:, :, None] - b[:, None, :]) / da, 0.0)
    cand = np.concatenate([lo[:, None], hi[:, None], np.zeros((len(v), 1)), v[:, None], cross,
                           pair.reshape(len(v), -1)], axis=1)
    cand = np.clip(cand, lo[:, None], hi[:, None])
    short = np.where(soft[:, None, :], b[:, None, :] - A[:, None, :] * cand[:, :, None], 0.0).clip(min=0.0)
    ok = np.ones(cand.shape, dtype=bool)
    for cls in PRIORITY:
        s = np.where(ok, np.where(np.isin(kind, cls), short, 0.0).max(-1), np.inf)
        ok &= s <= s.min(-1, keepdims=True) + 1e-12
    score = np.where(ok, np.abs(cand - v[:, None]), np.inf)
    return cand[np.arange(len(v)), score.argmin(-1)]
