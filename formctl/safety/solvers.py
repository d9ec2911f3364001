"""QP backends of the safety filter, chosen by name: qpsolvers backends and formctl's own ``batched``.

The table below records, per backend, whether it wants sparse matrices and which options
make its answers meet the filter's 1e-6 row check (OSQP's and proxsuite's defaults do not).
Every answer is re-checked by the filter itself, so a loose backend costs fallbacks, never
safety.

``batched`` (`BATCHED`) is formctl's compiled dual active-set method for the filter's identity-cost
projections (`formctl.safety._qp_kernels`): the central filter of a small world then runs every
environment's rows, QP and re-check in one compiled pass; a QP with another cost (the relaxed
fallback) goes to DAQP.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from formctl.errors import SolverNotFoundError

__all__ = [
    "BACKENDS",
    "DEFAULT_SOLVER",
    "PREFERENCE",
    "PERSISTENT",
    "BATCHED",
    "installed_solvers",
    "check_solver",
    "QpResult",
    "solve_qp",
    "PersistentOsqp",
]


@dataclass(frozen=True)
class Backend:
    """How to call one qpsolvers backend: sparse input, options, warm start."""

    sparse: bool = False
    options: tuple[tuple[str, Any], ...] = ()
    warm_start: bool = False


#: Tightened options where a backend's defaults miss the 1e-6 check (measured, docs/safety.md).
BACKENDS: dict[str, Backend] = {
    "daqp": Backend(),
    "quadprog": Backend(),
    "proxqp": Backend(options=(("eps_abs", 1e-9), ("eps_rel", 0.0)), warm_start=True),
    "osqp": Backend(sparse=True, options=(("eps_abs", 1e-9), ("eps_rel", 1e-9), ("polishing", True), ("raise_error", False),
                                          ("max_iter", 20000)), warm_start=True),
    "clarabel": Backend(sparse=True),
    "highs": Backend(sparse=True, options=(("output_flag", False),)),
    "cvxopt": Backend(options=(("abstol", 1e-10), ("reltol", 1e-10), ("feastol", 1e-10))),
    "scs": Backend(sparse=True, options=(("eps_abs", 1e-9), ("eps_rel", 1e-9)), warm_start=True),
    "piqp": Backend(),
    "qpalm": Backend(sparse=True, warm_start=True),
    "hpipm": Backend(),
    "ecos": Backend(sparse=True),
    "gurobi": Backend(sparse=True),
    "mosek": Backend(sparse=True),
}

#: Fastest first among those meeting the 1e-6 check in ``benchmarks/bench_filter.py``.
PREFERENCE = ("daqp", "quadprog", "proxqp", "piqp", "clarabel", "osqp", "highs", "cvxopt", "scs")


#: Backends kept alive between steps (set up once, then updated and warm-started), outside qpsolvers.
PERSISTENT = ("osqp-persistent",)


#: formctl's compiled projection QP (always installed; identity cost only, other costs go to DAQP).
BATCHED = "batched"


def installed_solvers() -> list[str]:
    """Names of the qpsolvers backends installed here (plus ``osqp-persistent`` when OSQP is, and
    ``batched`` when DAQP is, for its fallback QPs)."""
    import qpsolvers

    have = list(qpsolvers.available_solvers)
    return have + (["osqp-persistent"] if "osqp" in have else []) + ([BATCHED] if "daqp" in have else [])


def _default() -> str:
    have = set(installed_solvers())
    for name in PREFERENCE:
        if name in have:
            return name
    return "daqp"


DEFAULT_SOLVER: str = _default()


def check_solver(name: str | None) -> str:
    """The backend to use for ``name`` (``None``: the default), verified to be installed.

    Raises
    ------
    SolverNotFoundError
        For an unknown or uninstalled backend; the message lists the installed ones.
    """
    if name is None:
        name = DEFAULT_SOLVER
    name = str(name).lower()
    have = installed_solvers()
    if name not in have:
        if name in BACKENDS:
            raise SolverNotFoundError(
                f"--solver: QP solver {name!r} is not installed (pip install {name}); installed: {', '.join(have)}"
            )
        raise SolverNotFoundError(f"--solver: unknown QP solver {name!r}; installed: {', '.join(have)}")
    return name


@dataclass(frozen=True)
class QpResult:
    """One QP answer, before the filter's own re-check.

    Attributes
    ----------
    x : ndarray, shape (n,) or None
        The primal solution (``None`` if the backend found none).
    found : bool
        The backend claims success.
    seconds : float
        Wall time of the backend call.
    """

    x: np.ndarray | None
    found: bool
    seconds: float


def solve_qp(
    solver: str,
    P: np.ndarray,
    q: np.ndarray,
    G: np.ndarray | None,
    h: np.ndarray | None,
    lb: np.ndarray,
    ub: np.ndarray,
    initvals: np.ndarray | None = None,
) -> QpResult:
    """Solve ``min 1/2 x'Px + q'x  s.t.  G x <= h, lb <= x <= ub`` with backend ``solver``.

    Parameters
    ----------
    solver : str
        An installed qpsolvers backend name (see `check_solver`).
    P : ndarray, shape (n, n)
    q : ndarray, shape (n,)
    G : ndarray, shape (r, n), or None
    h : ndarray, shape (r,), or None
    lb, ub : ndarray, shape (n,)
    initvals : ndarray, shape (n,), optional
        Warm start, passed only to backends that use one.

    Returns
    -------
    QpResult
    """
    if solver == BATCHED:
        if P.shape == (q.size, q.size) and np.array_equal(P, np.eye(q.size)):
            res = _solve_projection(q, G, h, lb, ub)
            if res.found:
                return res
            # the projection method gave up (degenerate rows): DAQP on the same QP
            again = _solve_daqp(P, q, G, h, lb, ub)
            return QpResult(x=again.x, found=again.found, seconds=res.seconds + again.seconds)
        solver = "daqp"
    if solver == "daqp":
        return _solve_daqp(P, q, G, h, lb, ub)
    from qpsolvers import Problem, solve_problem

    be = BACKENDS.get(solver, Backend())
    if be.sparse:
        P = sp.csc_matrix(P)
        G = None if G is None else sp.csc_matrix(G)
    if G is not None and G.shape[0] == 0:
        G = h = None
    t0 = time.perf_counter()
    try:
        sol = solve_problem(
            Problem(P, q, G, h, lb=lb, ub=ub),
            solver=solver,
            initvals=initvals if be.warm_start else None,
            **dict(be.options),
        )
        x = sol.x if sol.found and sol.x is not None and np.all(np.isfinite(sol.x)) else None
        found = x is not None
    except Exception:  # noqa: BLE001 - any backend failure becomes "not found"; the filter falls back
        x, found = None, False
    return QpResult(x=None if x is None else np.asarray(x, float), found=found, seconds=time.perf_counter() - t0)


def _solve_daqp(
    P: np.ndarray, q: np.ndarray, G: np.ndarray | None, h: np.ndarray | None, lb: np.ndarray, ub: np.ndarray
) -> QpResult:
    """DAQP called directly with the arrays qpsolvers' DAQP wrapper would build (the same answer).

    The filter's QPs are tiny (a dozen variables), so the wrapper's problem and solution objects
    cost more than the solve; this skips them. Box bounds are DAQP's simple bounds (the first
    ``n`` entries of ``bupper``/``blower``), then one row per inequality.
    """
    import daqp

    n = q.size
    m = 0 if G is None else G.shape[0]
    bupper = np.empty(n + m)
    blower = np.full(n + m, -1e30)
    bupper[:n] = ub
    blower[:n] = lb
    if m:
        bupper[n:] = h
    t0 = time.perf_counter()
    try:
        x, _, exitflag, _ = daqp.solve(P, q, G if m else np.zeros((0, n)), bupper, blower,
                                       np.zeros(n + m, dtype=np.intc))
        found = exitflag > 0 and np.all(np.isfinite(x))
    except Exception:  # noqa: BLE001 - any backend failure becomes "not found"; the filter falls back
        x, found = None, False
    return QpResult(x=np.asarray(x, float) if found else None, found=bool(found), seconds=time.perf_counter() - t0)


def _solve_projection(q: np.ndarray, G: np.ndarray | None, h: np.ndarray | None, lb: np.ndarray,
                      ub: np.ndarray) -> QpResult:
    """``min 1/2 |x|^2 + q'x  s.t.  G x <= h, lb <= x <= ub`` by `formctl.safety._qp_kernels.project_box_rows`."""
    from formctl.safety._qp_kernels import project_box_rows

    n = q.size
    C = np.zeros((0, n)) if G is None else -np.ascontiguousarray(G, dtype=float)
    d = np.zeros(0) if h is None else -np.asarray(h, dtype=float)
    x = np.empty(n)
    t0 = time.perf_counter()
    found = bool(np.all(lb <= ub)) and project_box_rows(-np.asarray(q, float), C, d, C.shape[0],
                                                        np.asarray(lb, float), np.asarray(ub, float), x)
    found = found and bool(np.all(np.isfinite(x)))
    return QpResult(x=x if found else None, found=found, seconds=time.perf_counter() - t0)


class PersistentOsqp:
    """One OSQP workspace per environment for the filter's QP, set up once and then updated.

    The constraint matrix ``[A; I]`` has a fixed sparsity (``pattern`` plus the speed box), so
    each step only its values, the linear cost and the row bounds change; OSQP then reuses its
    setup and warm-starts from its previous primal-dual solution. Rows not needed this step get
    an infinite lower bound instead of being removed, which keeps the structure fixed.

    Parameters
    ----------
    pattern : ndarray of bool, shape (R, N)
        Structural non-zeros of the barrier rows (`formctl.safety.barriers.central_pattern`).
    v_max : float
        Speed bound, m/s.
    """

    SETTINGS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 20000, "verbose": False}

    def __init__(self, pattern: np.ndarray, v_max: float) -> None:
        r, n = pattern.shape
        self.shape = (r, n)
        full = np.vstack([pattern, np.eye(n, dtype=bool)])
        csc = sp.csc_matrix(full.astype(float))
        csc.sort_indices()
        self._indptr, self._indices = csc.indptr.copy(), csc.indices.copy()
        self._rows = csc.indices
        self._cols = np.repeat(np.arange(n), np.diff(csc.indptr))
        self._lbox, self._ubox = np.full(n, -v_max), np.full(n, v_max)
        self._P = sp.csc_matrix(np.triu(np.eye(n)))
        self._work: dict[int, Any] = {}

    def solve(self, key: int, A: np.ndarray, b: np.ndarray, needed: np.ndarray, v: np.ndarray) -> QpResult:
        """Solve ``min 1/2 ||x - v||^2  s.t.  A x >= b (needed rows), |x| <= v_max`` for environment ``key``.

        ``A (R, N)``, ``b (R,)``, ``needed (R,)`` bool, ``v (N,)``.
        """
        import osqp

        n = self.shape[1]
        data = np.vstack([A, np.eye(n)])[self._rows, self._cols]
        lo = np.concatenate([np.where(needed, b, -np.inf), self._lbox])
        hi = np.concatenate([np.full(len(b), np.inf), self._ubox])
        t0 = time.perf_counter()
        try:
            work = self._work.get(key)
            if work is None:
                work = osqp.OSQP()
                mat = sp.csc_matrix((data, self._indices, self._indptr), shape=(len(lo), n))
                work.setup(P=self._P, q=-v, A=mat, l=lo, u=hi, **self.SETTINGS)
                self._work[key] = work
            else:
                work.update(q=-v, l=lo, u=hi, Ax=data)
            res = work.solve(raise_error=False)
            ok = str(getattr(res.info, "status", "")).lower() == "solved" and res.x is not None
            x = np.asarray(res.x, float) if ok and np.all(np.isfinite(res.x)) else None
        except Exception:  # noqa: BLE001 - any backend failure becomes "not found"; the filter falls back
            x = None
        return QpResult(x=x, found=x is not None, seconds=time.perf_counter() - t0)
