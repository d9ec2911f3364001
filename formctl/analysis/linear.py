"""Closed-loop linear analysis of the guidance + tracking loop with casadi and python-control.

`closed_loop_map` writes one control step of a single formation in free space symbolically
(the paper's guidance law of `formctl.guidance.potential_field`, the unicycle tracking with
its clip, the Euler step and the Kabsch projection), with a residual input ``w`` in units of
the input bounds (``u = u_guide + w * (v_max, omega_max)``). `linearize` differentiates it
about a reference (``moving``: the formation cruising toward a far goal; ``goal``: on the
final approach, inside the slow-down radius) and returns a discrete `control.StateSpace`
from ``w`` to the tracking error: the centroid error in the path frame (along, cross) and
every robot's offset from its Kabsch-aligned slot (the formation-shape error).

Exactly at the goal the law is not differentiable (the desired velocity vanishes and its
direction is undefined; a unicycle at rest has no smooth stabilising feedback), so the
"goal" model is taken at a small distance ``d_goal`` before it.

Gains: `peak_gain` (finite-horizon l_inf -> l_inf, the sum of the impulse response's absolute
row sums) bounds the deviation for any residual bounded by beta; `rms_gain` predicts it
for i.i.d. uniform residuals; `hinf_gain` is the l2 gain (python-control's system norm).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import control
import numpy as np

from formctl.errors import ConfigError
from formctl.guidance.potential_field import PotentialFieldGains
from formctl.world import World

__all__ = [
    "LinearModel",
    "closed_loop_map",
    "linearize",
    "peak_gain",
    "worst_case_input",
    "rms_gain",
    "hinf_gain",
    "linear_report",
    "minimal",
    "compare_nonlinear",
    "pipeline_step_jacobians",
    "pipeline_model",
    "model_summary",
]


def _kabsch_slots(px: Any, py: Any, offsets: np.ndarray) -> tuple[Any, Any]:
    """Aligned slots of one formation (casadi column vectors ``(n,)``), closed form as in `kabsch_align`."""
    n = offsets.shape[0]
    cx, cy = ca.sum1(px) / n, ca.sum1(py) / n
    qx, qy = px - cx, py - cy
    rx, ry = ca.DM(offsets[:, 0]), ca.DM(offsets[:, 1])
    ang = ca.atan2(ca.sum1(rx * qy - ry * qx), ca.sum1(rx * qx + ry * qy))
    c, s = ca.cos(ang), ca.sin(ang)
    return c * rx - s * ry + cx, s * rx + c * ry + cy


def closed_loop_map(
    offsets: np.ndarray,
    goal: np.ndarray,
    *,
    dt: float = 0.2,
    v_max: float = 1.4,
    omega_max: float = 2.2,
    alpha: float = 0.8,
    gains: PotentialFieldGains | None = None,
) -> ca.Function:
    """One closed-loop step ``F(x, w) -> x_next`` of one formation in free space (casadi).

    Parameters
    ----------
    offsets : ndarray, shape (n, 2)
        Centred template, metres.
    goal : ndarray, shape (2,)
        Goal of the centroid, metres.
    dt, v_max, omega_max : float
        Step (s) and input bounds (m/s, rad/s).
    alpha : float
        Kabsch projection fraction (0: no projection).
    gains : PotentialFieldGains, optional

    Returns
    -------
    casadi.Function
        ``x`` is ``(3n,)`` stacked ``[x_i, y_i, theta_i]``; ``w`` is ``(2n,)`` stacked
        ``[v_i, omega_i]`` residuals in units of ``(v_max, omega_max)``.

    Notes
    -----
    Obstacle, separation and inter-formation terms are omitted: they vanish in free space
    with robots farther apart than the separation distance (checked by `linearize`).
    """
    g = gains or PotentialFieldGains()
    offsets = np.asarray(offsets, float)
    n = offsets.shape[0]
    x = ca.SX.sym("x", 3 * n)
    w = ca.SX.sym("w", 2 * n)
    px, py, th = x[0::3], x[1::3], x[2::3]
    cx, cy = ca.sum1(px) / n, ca.sum1(py) / n
    tx, ty = float(goal[0]) - cx, float(goal[1]) - cy
    dist = ca.sqrt(tx**2 + ty**2)
    scale = g.cruise_speed * ca.fmin(1.0, dist / g.slow_radius) / ca.fmax(dist, 1e-9)
    vdx, vdy = tx * scale, ty * scale
    speed = ca.sqrt(vdx**2 + vdy**2)
    raw = ca.atan2(vdy, vdx) - th
    err = ca.atan2(ca.sin(raw), ca.cos(raw))  # wrap, smooth away from +-pi
    v = ca.fmin(ca.fmax(speed * ca.cos(err), -v_max), v_max) + w[0::2] * v_max
    om = ca.fmin(ca.fmax(g.k_heading * err, -omega_max), omega_max) + w[1::2] * omega_max
    v = ca.fmin(ca.fmax(v, -v_max), v_max)
    om = ca.fmin(ca.fmax(om, -omega_max), omega_max)
    nx, ny = px + v * ca.cos(th) * dt, py + v * ca.sin(th) * dt
    nth = th + om * dt
    if alpha > 0:
        sx, sy = _kabsch_slots(nx, ny, offsets)
        nx, ny = nx + alpha * (sx - nx), ny + alpha * (sy - ny)
    out = ca.SX.zeros(3 * n)
    out[0::3], out[1::3], out[2::3] = nx, ny, nth
    return ca.Function("closed_loop", [x, w], [out], ["x", "w"], ["x_next"])


@dataclass(frozen=True)
class LinearModel:
    """A linearised closed loop and its reference.

    Attributes
    ----------
    sys : control.StateSpace
        Discrete (``dt``) model from ``w`` (2n, bound units) to ``y`` = (along, cross, shape (2n)).
    x_ref : ndarray, shape (3n,)
        Linearisation point.
    point : str
        ``moving`` or ``goal``.
    distance : float
        Centroid-to-goal distance at the point, metres.
    map : casadi.Function
        The nonlinear step ``F(x, w)``.
    outputs : casadi.Function
        The nonlinear output ``y(x)`` relative to the reference (for comparisons).
    """

    sys: control.StateSpace
    x_ref: np.ndarray
    point: str
    distance: float
    map: ca.Function
    outputs: ca.Function

    @property
    def n_robots(self) -> int:
        """Robots n."""
        return self.x_ref.size // 3


def linearize(
    offsets: np.ndarray,
    *,
    point: str = "moving",
    distance: float | None = None,
    heading: float = 0.0,
    dt: float = 0.2,
    v_max: float = 1.4,
    omega_max: float = 2.2,
    alpha: float = 0.8,
    gains: PotentialFieldGains | None = None,
) -> LinearModel:
    """Linearise one formation's closed loop about a moving reference or the final approach.

    Parameters
    ----------
    offsets : ndarray, shape (n, 2)
    point : str
        ``moving`` (centroid ``distance`` from the goal, default 10 m, attraction saturated) or
        ``goal`` (``distance`` default 0.5 m, inside the slow-down radius).
    distance : float, optional
        Centroid-to-goal distance of the reference, metres (> 0).
    heading : float
        Direction of travel and of every robot, radians.
    dt, v_max, omega_max, alpha, gains
        As in `closed_loop_map`.

    Returns
    -------
    LinearModel

    Raises
    ------
    ConfigError
        For an unknown point, a non-positive distance, or a template whose robots are close
        enough for the separation term (omitted from the model) to act.
    """
    g = gains or PotentialFieldGains()
    if point not in ("moving", "goal"):
        raise ConfigError(f"point: choose moving or goal, got {point!r}")
    dist = float(distance if distance is not None else (10.0 if point == "moving" else 0.5))
    if not dist > 0:
        raise ConfigError(f"distance: must be > 0, got {dist}")
    offsets = np.asarray(offsets, float)
    n = offsets.shape[0]
    dd = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1) + np.eye(n) * 1e9
    if dd.min() < g.separation_distance:
        raise ConfigError(f"offsets: robots {dd.min():.2f} m apart, below the separation distance; the model omits that term")
    rot = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
    xy = offsets @ rot.T
    goal = dist * np.array([np.cos(heading), np.sin(heading)])
    x_ref = np.column_stack([xy, np.full(n, heading)]).ravel()
    fmap = closed_loop_map(offsets @ rot.T, goal, dt=dt, v_max=v_max, omega_max=omega_max, alpha=alpha, gains=g)
    x = ca.SX.sym("x", 3 * n)
    w = ca.SX.sym("w", 2 * n)
    xn = fmap(x, w)
    a = np.array(ca.Function("A", [x, w], [ca.jacobian(xn, x)])(x_ref, np.zeros(2 * n)))
    b = np.array(ca.Function("B", [x, w], [ca.jacobian(xn, w)])(x_ref, np.zeros(2 * n)))
    # Outputs: centroid error in the path frame, and offsets from the Kabsch-aligned slots.
    px, py = x[0::3], x[1::3]
    ex, ey = ca.sum1(px) / n - ca.sum1(ca.DM(x_ref[0::3])) / n, ca.sum1(py) / n - ca.sum1(ca.DM(x_ref[1::3])) / n
    along = np.cos(heading) * ex + np.sin(heading) * ey
    cross = -np.sin(heading) * ex + np.cos(heading) * ey
    sx, sy = _kabsch_slots(px, py, offsets @ rot.T)
    shape = ca.SX.zeros(2 * n)
    shape[0::2], shape[1::2] = px - sx, py - sy
    y = ca.vertcat(along, cross, shape)
    yfun = ca.Function("y", [x], [y])
    c = np.array(ca.Function("C", [x], [ca.jacobian(y, x)])(x_ref))
    labels_in = [f"{q}{i}" for i in range(n) for q in ("v", "w")]
    labels_out = ["along", "cross"] + [f"{q}{i}" for i in range(n) for q in ("sx", "sy")]
    sys = control.ss(a, b, c, np.zeros((c.shape[0], b.shape[1])), dt, inputs=labels_in, outputs=labels_out)
    return LinearModel(sys=sys, x_ref=x_ref, point=point, distance=dist, map=fmap, outputs=yfun)


def _markov(sys: control.StateSpace, steps: int) -> np.ndarray:
    """Impulse response ``C A^j B`` for ``j = 0..steps-1`` (the input acts one step later), ``(steps, p, m)``."""
    resp = control.impulse_response(sys, T=np.arange(steps + 1) * sys.dt)
    # python-control's discrete impulse has area 1 (height 1/dt); rescale to a unit pulse.
    y = np.asarray(resp.outputs).reshape(sys.noutputs, sys.ninputs, -1) * sys.dt
    return np.moveaxis(y[..., 1:], -1, 0)


def peak_gain(sys: control.StateSpace, steps: int, outputs: slice | list[int] | None = None) -> np.ndarray:
    """Finite-horizon l_inf -> l_inf gain of every output: ``sum_j sum_m |h_j[p, m]|``.

    For any input with ``|w_k[m]| <= 1`` and ``x_0 = 0``, ``|y_k[p]| <= gain[p]`` for all
    ``k <= steps``; the bound is attained by `worst_case_input`.

    Parameters
    ----------
    sys : control.StateSpace
        Discrete, ``D = 0``.
    steps : int
        Horizon (> 0).
    outputs : slice or list of int, optional

    Returns
    -------
    ndarray, shape (p,)
    """
    if not sys.isdtime(strict=True):
        raise ConfigError("sys: need a discrete-time model")
    if steps < 1:
        raise ConfigError(f"steps: must be >= 1, got {steps}")
    h = _markov(sys, steps)
    g = np.abs(h).sum(axis=(0, 2))
    return g if outputs is None else g[outputs]


def worst_case_input(sys: control.StateSpace, steps: int, output: int) -> np.ndarray:
    """The unit-bounded input ``(m, steps)`` that drives ``y[output]`` of ``sys`` to its peak at step ``steps``."""
    h = _markov(sys, steps)[:, output, :]  # (j, m)
    w = np.sign(h[::-1]).T  # w_k = sign(h_{steps-1-k})
    return w


def rms_gain(sys: control.StateSpace, steps: int, variance: float = 1.0 / 3.0) -> np.ndarray:
    """RMS of every output of ``sys`` at step ``steps`` for i.i.d. inputs of the given variance, ``(p,)``.

    ``variance = 1/3`` is a residual uniform on ``[-1, 1]`` (multiply by beta for ``[-beta, beta]``).
    """
    h = _markov(sys, steps)
    return np.sqrt(variance * (h**2).sum(axis=(0, 2)))


def hinf_gain(sys: control.StateSpace, grid: int = 2048) -> float:
    """The H-infinity norm (l2 gain) of a stable discrete model; ``inf`` with a pole on or outside the unit circle.

    The largest singular value of ``G(e^{j w dt})`` on a dense frequency grid, refined by a
    bounded scalar search around the best grid point (python-control's own ``system_norm``
    needs slycot, or fails on these models without it).
    """
    from scipy.optimize import minimize_scalar

    a, b, c, d = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    if a.shape[0] and np.max(np.abs(np.linalg.eigvals(a))) >= 1 - 1e-9:
        return float("inf")
    eye = np.eye(a.shape[0])

    def sigma(theta: float) -> float:
        g = c @ np.linalg.solve(np.exp(1j * theta) * eye - a, b) + d if a.shape[0] else d
        return float(np.linalg.svd(g, compute_uv=False)[0])

    thetas = np.linspace(0.0, np.pi, grid)
    vals = np.array([sigma(t) for t in thetas])
    i = int(vals.argmax())
    lo, hi = thetas[max(i - 1, 0)], thetas[min(i + 1, grid - 1)]
    res = minimize_scalar(lambda t: -sigma(t), bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
    return float(max(vals[i], -res.fun))


def minimal(sys: control.StateSpace, tol: float = 1e-8) -> control.StateSpace:
    """Remove uncontrollable, then unobservable modes of ``sys`` (orthogonal Krylov bases; no slycot needed).

    ``tol`` is the relative singular-value threshold of the rank decisions.

    Both subspaces are ``A``-invariant, so restricting to an orthonormal basis of the
    controllable subspace, then to the observable part of that, keeps the transfer function.
    """
    a, b, c = np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C)
    n = a.shape[0]

    def basis(m: np.ndarray) -> np.ndarray:
        u, s, _ = np.linalg.svd(m, full_matrices=False)
        return u[:, s > tol * max(s.max(initial=0.0), 1.0)]

    blocks, blk = [], b
    for _ in range(n):
        blocks.append(blk)
        blk = a @ blk
    u = basis(np.hstack(blocks))
    a1, b1, c1 = u.T @ a @ u, u.T @ b, c @ u
    rows, blk = [], c1
    for _ in range(a1.shape[0]):
        rows.append(blk)
        blk = blk @ a1
    v = basis(np.vstack(rows).T)
    return control.ss(v.T @ a1 @ v, v.T @ b1, c1 @ v, np.asarray(sys.D), sys.dt)


def _sub(sys: control.StateSpace, rows: list[int]) -> control.StateSpace:
    """The model with only the given outputs, modes that do not reach them removed."""
    return minimal(control.ss(sys.A, sys.B, sys.C[rows], sys.D[rows], sys.dt))


def _num(x: float) -> float | None:
    """JSON-safe float (None for NaN, e.g. the damping of a pole at z = 1)."""
    return None if not np.isfinite(x) else float(x)


def compare_nonlinear(
    lm: LinearModel, beta: float, steps: int, *, draws: int = 64, seed: int = 0
) -> dict[str, float]:
    """Drive the nonlinear step and the linear model with the same random residuals.

    Residuals are i.i.d. uniform on ``[-beta, beta]`` (bound units). Returns, for the
    cross-track and the shape error at step ``steps``, the measured RMS and worst case over
    draws next to the linear RMS prediction and the linear peak bound, and the relative
    difference between nonlinear and linear trajectories.

    Parameters
    ----------
    lm : LinearModel
    beta : float
        Residual bound in (0, 1].
    steps : int
    draws : int
    seed : int

    Returns
    -------
    dict
    """
    rng = np.random.default_rng(seed)
    n = lm.n_robots
    w = rng.uniform(-beta, beta, (steps, 2 * n, draws))
    fm = lm.map.map(draws)
    x = np.repeat(lm.x_ref[:, None], draws, axis=1)
    x0 = lm.x_ref[:, None].copy()
    e = np.zeros((lm.sys.nstates, draws))
    a, b, c = np.asarray(lm.sys.A), np.asarray(lm.sys.B), np.asarray(lm.sys.C)
    for k in range(steps):
        x = np.array(fm(x, w[k]))
        x0 = np.array(lm.map(x0, np.zeros(2 * n)))
        e = a @ e + b @ w[k]
    y = np.array(lm.outputs.map(draws)(x)) - np.array(lm.outputs(x0))
    y_lin = c @ e
    shape = slice(2, 2 + 2 * n)
    nl_cross, lin_cross = np.abs(y[1]), np.abs(y_lin[1])
    nl_shape, lin_shape = np.linalg.norm(y[shape], axis=0), np.linalg.norm(y_lin[shape], axis=0)
    peak = peak_gain(lm.sys, steps) * beta
    rms = rms_gain(lm.sys, steps) * beta
    return {
        "beta": float(beta), "steps": int(steps), "draws": int(draws),
        "cross_rms": float(np.sqrt((nl_cross**2).mean())), "cross_rms_linear": float(rms[1]),
        "cross_worst": float(nl_cross.max()), "cross_peak_bound": float(peak[1]),
        "shape_rms": float(np.sqrt((nl_shape**2).mean())), "shape_rms_linear": float(np.sqrt((rms[shape] ** 2).sum())),
        "shape_worst": float(nl_shape.max()),
        "rel_diff": float(np.linalg.norm(y - y_lin) / max(np.linalg.norm(y), 1e-15)),
        "lin_rms_check": float(np.sqrt((lin_cross**2).mean())),
        "lin_shape_check": float(np.sqrt((lin_shape**2).mean())),
    }


def linear_report(
    offsets: np.ndarray, world: World | None = None, *, alpha: float = 0.8, steps: int = 100
) -> dict[str, Any]:
    """Eigenvalues, damping and gains of both linearisations of one formation.

    Parameters
    ----------
    offsets : ndarray, shape (n, 2)
    world : World, optional
        Supplies dt and bounds (defaults: the paper's).
    alpha : float
        Projection fraction.
    steps : int
        Horizon of the finite-horizon gains.

    Returns
    -------
    dict
        Per point: ``eigenvalues`` (|z| sorted), ``damping`` (wn rad/s, zeta of the slowest
        modes), ``marginal`` (modes with |z| >= 1 - 1e-9), and gains from the residual (bound
        units) to the cross-track error and to the shape error: ``peak``, ``rms``, ``hinf``.
    """
    kw = {} if world is None else {"dt": world.dt, "v_max": world.v_max, "omega_max": world.omega_max}
    out: dict[str, Any] = {}
    n = np.asarray(offsets).shape[0]
    for point in ("moving", "goal"):
        lm = linearize(offsets, point=point, alpha=alpha, **kw)
        poles = lm.sys.poles()
        with np.errstate(invalid="ignore", divide="ignore"):  # poles at z = 1 have no damping ratio
            wn, zeta, _ = control.damp(lm.sys, doprint=False)
        order = np.argsort(-np.abs(poles))
        entry: dict[str, Any] = {
            "distance": lm.distance,
            "eigenvalues_abs": np.sort(np.abs(poles))[::-1].round(6).tolist(),
            "marginal": int((np.abs(poles) >= 1 - 1e-9).sum()),
            "slowest": [{"z": [float(poles[i].real), float(poles[i].imag)], "wn": _num(wn[i]), "zeta": _num(zeta[i])}
                        for i in order[:6]],
        }
        shape_rows = list(range(2, 2 + 2 * n))
        for name, rows in (("along", [0]), ("cross", [1]), ("shape", shape_rows)):
            sub = _sub(lm.sys, rows)
            peak = peak_gain(lm.sys, steps)[rows]
            rms = rms_gain(lm.sys, steps)[rows]
            entry[name] = {
                "peak": float(peak.max()),
                "rms": float(np.sqrt((rms**2).sum())) if name == "shape" else float(rms[0]),
                "hinf": hinf_gain(sub),
            }
        out[point] = entry
    return out


# --------------------------------------------------------------------------- any pipeline, by finite differences


def pipeline_step_jacobians(
    world: World, pipeline: Any, *, warmup: int = 0, eps: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of one closed-loop step of any `Pipeline` (central differences of the real code).

    The step is guidance (its internal state held at the reference's), control terms, safety
    filter, clip, the plant without disturbance and the projection, with a residual ``w`` in
    units of ``(v_max, omega_max)`` added to the guidance command. The reference is
    environment 0 of ``world`` after ``warmup`` unperturbed steps.

    Parameters
    ----------
    world : World
        Environment 0 is used.
    pipeline : Pipeline
        Its corrector and gate are ignored (``w`` takes their place).
    warmup : int
        Unperturbed steps before the linearisation point (steady cruise for laws that ramp up).
    eps : float
        Difference step (m, rad and bound units).

    Returns
    -------
    (A, B, x_ref) : ndarray (3N, 3N), ndarray (3N, 2N), ndarray (3N,)
        With ``x`` stacked ``[x_i, y_i, theta_i]`` and ``w`` stacked ``[v_i, omega_i]``.
    """
    from formctl.pipeline import UnicyclePlant

    n = world.n_robots
    nx, nw = 3 * n, 2 * n
    batch = 1 + 2 * (nx + nw)
    wb = world.take(np.zeros(batch, dtype=int))
    poses = np.array(wb.start, dtype=float)
    pipe = replace(pipeline, corrector=None, gate=None)  # ``w`` takes the residual's place, ungated
    gstate = pipe.reset(wb, poses)
    plant = UnicyclePlant()  # the nominal plant, whatever the pipeline's disturbance or mismatch

    def step(p: np.ndarray, w: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        res = pipe.step(p, wb, state, residual=w.reshape(batch, n, 2) * wb.bounds, plant=plant)
        return res.poses, res.guidance_state

    zeros = np.zeros((batch, nw))
    for _ in range(int(warmup)):
        poses, gstate = step(poses, zeros, gstate)
    x_ref = poses[0].ravel().copy()
    dx = np.zeros((batch, nx))
    dw = np.zeros((batch, nw))
    idx = np.arange(nx)
    dx[1 + idx, idx], dx[1 + nx + idx, idx] = eps, -eps
    jdx = np.arange(nw)
    dw[1 + 2 * nx + jdx, jdx], dw[1 + 2 * nx + nw + jdx, jdx] = eps, -eps
    nxt, _ = step(poses + dx.reshape(batch, n, 3), dw, gstate)
    flat = nxt.reshape(batch, nx)

    def diff(plus: np.ndarray, minus: np.ndarray) -> np.ndarray:
        d = plus - minus
        d[:, 2::3] = (d[:, 2::3] + np.pi) % (2 * np.pi) - np.pi  # headings wrap
        return (d / (2 * eps)).T

    a = diff(flat[1 : 1 + nx], flat[1 + nx : 1 + 2 * nx])
    b = diff(flat[1 + 2 * nx : 1 + 2 * nx + nw], flat[1 + 2 * nx + nw :])
    return a, b, x_ref


def _outputs_np(x: np.ndarray, world: World) -> np.ndarray:
    """Centroids ``(2M)`` then offsets from the Kabsch slots ``(2N)`` of stacked poses ``(3N,)``."""
    from formctl.kabsch import kabsch_align

    p = x.reshape(1, -1, 3)
    fit = kabsch_align(p, world.formations)
    return np.concatenate([fit.centroid[0].ravel(), (p[0, :, :2] - fit.slots[0]).ravel()])


def pipeline_model(world: World, pipeline: Any, *, warmup: int = 0, eps: float = 1e-6) -> control.StateSpace:
    """A discrete `control.StateSpace` of any pipeline about environment 0 of ``world``.

    ``A, B`` from `pipeline_step_jacobians`; outputs are every formation centroid (x, y) then
    every robot's offset from its Kabsch slot (the shape error), linearised numerically.

    Parameters
    ----------
    world : World
    pipeline : Pipeline
    warmup : int
        Unperturbed steps before the linearisation point.
    eps : float
        Difference step.

    Returns
    -------
    control.StateSpace
        Inputs ``2N`` (residual, bound units), outputs ``2M + 2N``.
    """
    a, b, x_ref = pipeline_step_jacobians(world, pipeline, warmup=warmup, eps=eps)
    nx = x_ref.size
    c = np.empty((_outputs_np(x_ref, world).size, nx))
    for j in range(nx):
        d = np.zeros(nx)
        d[j] = eps
        c[:, j] = (_outputs_np(x_ref + d, world) - _outputs_np(x_ref - d, world)) / (2 * eps)
    return control.ss(a, b, c, np.zeros((c.shape[0], b.shape[1])), world.dt)


def model_summary(sys: control.StateSpace, n_formations: int, steps: int = 40) -> dict[str, Any]:
    """Spectral facts and gains of a `pipeline_model` ``sys``: marginal poles, slowest stable |z|, shape and centroid gains.

    ``n_formations`` says how many centroid outputs come first (2 each); ``steps`` is the horizon of the
    finite-horizon gains.
    """
    poles = sys.poles()
    mag = np.abs(poles)
    stable = mag[mag < 1 - 1e-6]
    rows_c = list(range(2 * n_formations))
    rows_s = list(range(2 * n_formations, sys.noutputs))
    peak = peak_gain(sys, steps)
    rms = rms_gain(sys, steps)
    return {
        "marginal": int((mag >= 1 - 1e-6).sum()),
        "unstable": int((mag > 1 + 1e-6).sum()),
        "slowest_stable": float(stable.max()) if stable.size else None,
        "centroid_peak": float(peak[rows_c].max()),
        "shape_peak": float(peak[rows_s].max()),
        "shape_rms": float(np.sqrt((rms[rows_s] ** 2).sum())),
        "shape_hinf": hinf_gain(_sub(sys, rows_s)),
        "centroid_hinf": hinf_gain(_sub(sys, rows_c)),
    }
