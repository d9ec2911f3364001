"""The central filter's QP split into the independent blocks of its interaction graph.

The central QP ``min 1/2 ||v - v_prop||^2  s.t.  A v >= b, |v| <= v_max`` has an identity cost and a
box, so it separates *exactly* over the connected components of the graph whose edges are the
rows that can bind (rows implied by the box never change the optimum and are dropped by the dense
filter too). `culled_rows` builds only those rows, through a cell list (a row can be needed only
within ``2 dt v_max / gamma`` of its margin, `formctl.safety._block_kernels`), in a flat sparse
form, and labels the blocks; `solve_blocks` then leaves every block whose rows the clipped
proposal meets untouched (its optimum) and solves the others one small dense QP each, batched
over all environments, with the dense filter's re-check (1e-6) and, per block, its never-worse
fallback (`formctl.safety.fallback.relaxed_speeds` on the block's rows).

Cost per step is linear in the robots at constant density (rows, cell list and union-find are
compiled, one pass per environment); the QPs are as small as the crowds that interact.
Differences from the dense filter: none for the hard QP (same optimum, to the backend's
rounding); a fallback is confined to the block that needs it (the dense one relaxes the whole
environment, sharing each priority class's slack across it), with the same guarantees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formctl.safety._block_kernels import culled_rows_kernel
from formctl.safety.barriers import BarrierParams
from formctl.safety.fallback import TOL, relaxed_speeds
from formctl.safety.solvers import PERSISTENT, solve_qp
from formctl.world import World

__all__ = ["CulledRows", "culled_rows", "solve_blocks", "BlockAnswer"]


@dataclass(frozen=True)
class CulledRows:
    """The needed rows of `formctl.safety.barriers.central_rows`, sparse, for B environments.

    Attributes
    ----------
    env, kind : ndarray of int, shape (R,)
        Environment and barrier kind (0 pair, 1 obstacle, 2 formation pair, 3 workspace) of each row.
    h, margin : ndarray, shape (R,)
        Barrier value (m) and ``A v - b`` at the speeds the rows were built with.
    ptr : ndarray of int, shape (R + 1,)
        Row ``r`` has entries ``ptr[r]:ptr[r + 1]`` of ``col`` (robot) and ``val`` (coefficient).
    col, val : ndarray
    comp : ndarray of int, shape (B, N)
        Block of every robot: the smallest robot index of its connected component.
    """

    env: np.ndarray
    kind: np.ndarray
    h: np.ndarray
    margin: np.ndarray
    ptr: np.ndarray
    col: np.ndarray
    val: np.ndarray
    comp: np.ndarray

    def dense(self, rows: np.ndarray, loc: np.ndarray, n_vars: int) -> np.ndarray:
        """``A (len(rows), n_vars)`` of ``rows``, with robot ``i`` in column ``loc[i]``."""
        start, stop = self.ptr[rows], self.ptr[rows + 1]
        cnt = stop - start
        idx = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(start, cnt)
        A = np.zeros((len(rows), n_vars))
        A[np.repeat(np.arange(len(rows)), cnt), loc[self.col[idx]]] = self.val[idx]
        return A


def _first_robots(world: World) -> np.ndarray:
    group = np.asarray(world.formations.group, dtype=np.int64)
    if np.any(np.diff(group) < 0):
        raise ValueError("block filter: robots must be ordered formation by formation")
    return np.searchsorted(group, np.arange(world.formations.n_formations)).astype(np.int64)


def culled_rows(poses: np.ndarray, v: np.ndarray, world: World, params: BarrierParams) -> CulledRows:
    """The needed rows at ``poses (B, N, 3)`` for the clipped speeds ``v (B, N)``, and the blocks."""
    bsz, n = v.shape
    fs = world.formations
    obs = np.ascontiguousarray(world.obstacles, dtype=float)
    cap_pairs = 16 * n + 64
    cap_rows = bsz * (cap_pairs + 4 * n + 2 * n + 8 * fs.n_formations) + 16
    while True:
        cap_nnz = 4 * cap_rows + 64
        env = np.empty(cap_rows, dtype=np.int64)
        kind = np.empty(cap_rows, dtype=np.int64)
        h, margin = np.empty(cap_rows), np.empty(cap_rows)
        ptr = np.empty(cap_rows + 1, dtype=np.int64)
        col, val = np.empty(cap_nnz, dtype=np.int64), np.empty(cap_nnz)
        comp = np.empty((bsz, n), dtype=np.int64)
        pi, pj = np.empty(cap_pairs, dtype=np.int64), np.empty(cap_pairs, dtype=np.int64)
        r = culled_rows_kernel(
            np.ascontiguousarray(poses[..., 0]), np.ascontiguousarray(poses[..., 1]),
            np.ascontiguousarray(poses[..., 2]), np.ascontiguousarray(v), obs,
            np.ascontiguousarray(fs.group, dtype=np.int64), np.ascontiguousarray(fs.counts, dtype=float),
            _first_robots(world), np.ascontiguousarray(world.workspace, dtype=float), float(world.dt), params.gamma,
            world.d_min + params.buffer, world.d_safe + params.buffer, world.d_group + params.buffer,
            float(world.robot_radius), params.workspace, float(world.v_max), env, kind, h, margin, ptr, col, val,
            comp, pi, pj,
        )
        if r >= 0:
            z = ptr[r]
            return CulledRows(env[:r], kind[:r], h[:r], margin[:r], ptr[: r + 1], col[:z], val[:z], comp)
        cap_pairs, cap_rows = 4 * cap_pairs, 4 * cap_rows  # a crowd denser than the guess: retry larger


@dataclass
class BlockAnswer:
    """Certified speeds ``out (B, N)``; per environment ``solved``, ``slack``, ``active`` ``(B,)``;
    the number of blocks solved by a QP and by the fallback; backend seconds."""

    out: np.ndarray
    solved: np.ndarray
    slack: np.ndarray
    active: np.ndarray
    qp_blocks: int
    fallback_blocks: int
    seconds: float


def solve_blocks(poses: np.ndarray, v: np.ndarray, world: World, params: BarrierParams, solver: str,
                 slack_penalty: float, warm: np.ndarray | None = None) -> BlockAnswer:
    """Certify the clipped speeds ``v (B, N)`` block by block (see the module docstring)."""
    bsz, n = v.shape
    vmax = world.v_max
    rows = culled_rows(poses, v, world, params)
    margin = rows.margin.copy()
    out = v.copy()
    solved = np.ones(bsz, dtype=bool)
    slack = np.zeros(bsz)
    seconds, n_qp, n_fb = 0.0, 0, 0
    viol = margin < 0.0
    if viol.any():
        backend = "osqp" if solver in PERSISTENT else solver
        robot_key = (np.arange(bsz)[:, None] * n + rows.comp).ravel()
        row_key = robot_key[rows.env * n + rows.col[rows.ptr[:-1]]]
        order_r = np.argsort(row_key, kind="stable")
        order_v = np.argsort(robot_key, kind="stable")
        keys_r, keys_v = row_key[order_r], robot_key[order_v]
        loc = np.empty(n, dtype=np.int64)
        for key in np.unique(row_key[viol]):
            e = int(key // n)
            mine = order_r[np.searchsorted(keys_r, key):np.searchsorted(keys_r, key, side="right")]
            robots = order_v[np.searchsorted(keys_v, key):np.searchsorted(keys_v, key, side="right")] - e * n
            k = len(robots)
            loc[robots] = np.arange(k)
            Ab = rows.dense(mine, loc, k)
            bb = -params.gamma * rows.h[mine]
            vb = v[e, robots]
            res = solve_qp(backend, np.eye(k), -vb, -Ab, -bb, np.full(k, -vmax), np.full(k, vmax),
                           initvals=None if warm is None else warm[e, robots])
            seconds += res.seconds
            n_qp += 1
            if res.found:
                x = np.clip(res.x, -vmax, vmax)
                m_b = Ab @ x - bb  # re-check here, independently of the backend
                if m_b.min() >= -TOL:
                    out[e, robots], margin[mine] = x, m_b
                    continue
            x, sec = relaxed_speeds(Ab, bb, rows.h[mine], vb, rows.kind[mine], world, params, solver, slack_penalty)
            seconds += sec
            n_fb += 1
            out[e, robots] = x
            margin[mine] = Ab @ x - bb
            solved[e] = False
            slack[e] += np.maximum(-margin[mine], 0.0).sum()
    active = np.bincount(rows.env[np.abs(margin) <= TOL], minlength=bsz)
    return BlockAnswer(out, solved, slack, active, n_qp, n_fb, seconds)
