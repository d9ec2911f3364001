"""Barrier functions and their linear discrete-time CBF rows for the unicycle.

Every barrier ``h`` is a *convex* function of the robot positions (a distance minus a
margin, or an affine workspace bound), in metres, with ``h >= 0`` on the safe set:

* robot-robot ``h_ij = ||p_i - p_j|| - (d_min + buffer)``,
* robot-obstacle ``h_il = ||p_i - o_l|| - (r_l + d_safe + buffer)``,
* formation-formation ``h_ab = ||c_a - c_b|| - (d_group + buffer)`` (centroids),
* workspace ``x_i - (x_min + robot_radius)``, ``(x_max - robot_radius) - x_i`` and the same in y.

Why these give rows that are *linear* in the controls, exactly, at dt = 0.2 s: under the
forward-Euler unicycle of Eq. (1) the next position is ``p_i + dt v_i e(theta_i)`` with
``e(theta) = (cos theta, sin theta)``: affine in ``v`` and independent of ``omega``. A convex
``h`` lies above its tangent, so ``h(p_{k+1}) >= h(p_k) + grad h . (p_{k+1} - p_k)``; requiring
the right-hand side to be ``>= (1 - gamma) h(p_k)`` gives the row

    sum_i dt (grad_i h . e(theta_i)) v_i  >=  -gamma h(p_k)

and *guarantees* the discrete-time CBF condition ``h_{k+1} >= (1 - gamma) h_k`` of the true
sampled plant (no continuous-time approximation, no look-ahead point). ``v = 0`` satisfies every
row whenever every ``h_k >= 0``, so the hard problem is always feasible from a safe state; it
can only be infeasible after a disturbance (or an unsafe projection) has pushed a state out.

All functions are pure and batched: positions ``(B, N, 2|3)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from formctl.dynamics import THETA, X, Y
from formctl.errors import ConfigError
from formctl.formations import FormationSet
from formctl.kabsch import centroids
from formctl.world import World

__all__ = [
    "BarrierParams",
    "pair_barrier",
    "obstacle_barrier",
    "group_barrier",
    "workspace_barrier",
    "BarrierRows",
    "central_rows",
    "decentral_rows",
    "barrier_values",
    "central_pattern",
]

_EPS = 1e-12


@dataclass(frozen=True)
class BarrierParams:
    """Margins and decay rate shared by the filters and the safe projection.

    Parameters
    ----------
    gamma : float
        Discrete-time CBF decay, in (0, 1]: rows enforce ``h_{k+1} >= (1 - gamma) h_k``.
    buffer : float
        Extra margin added to ``d_min``, ``r_l + d_safe`` and ``d_group``, metres. It absorbs the
        paper's disturbance (sigma_p = 5 mm per step, so about 4 sigma of a pair's relative noise).
    workspace : bool
        Include the workspace-boundary rows (keeping the robot body inside the workspace).
    """

    gamma: float = 0.5
    buffer: float = 0.03
    workspace: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"gamma: must be in (0, 1], got {self.gamma}")
        if not (np.isfinite(self.buffer) and self.buffer >= 0.0):
            raise ConfigError(f"buffer: must be a finite number >= 0 (metres), got {self.buffer}")


def _unit(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Norm ``(...)`` and unit vector ``(..., 2)`` of ``d`` (zero vector for a zero ``d``)."""
    n = np.sqrt((d**2).sum(-1))
    return n, d / np.maximum(n, _EPS)[..., None]


def pair_barrier(positions: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Robot-robot barrier ``h_ij = ||p_i - p_j|| - distance``.

    Parameters
    ----------
    positions : ndarray, shape (B, N, 2|3)
        Metres (a heading column is ignored).
    distance : float
        Required centre distance, metres.

    Returns
    -------
    h : ndarray, shape (B, N, N)
        Metres; the diagonal is ``+inf``.
    grad : ndarray, shape (B, N, N, 2)
        ``dh_ij / dp_i`` (unit vector from j to i); ``dh_ij / dp_j = -grad[..., i, j, :]``.
    """
    p = positions[..., :2]
    dist, grad = _unit(p[..., :, None, :] - p[..., None, :, :])
    h = dist - distance
    n = p.shape[-2]
    h[..., np.arange(n), np.arange(n)] = np.inf
    return h, grad


def obstacle_barrier(positions: np.ndarray, obstacles: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Robot-obstacle barrier ``h_il = ||p_i - o_l|| - (r_l + margin)``.

    Parameters
    ----------
    positions : ndarray, shape (B, N, 2|3)
    obstacles : ndarray, shape (B, L, 3)
        ``[x, y, r]``, metres.
    margin : float
        Added to each radius, metres.

    Returns
    -------
    h : ndarray, shape (B, N, L)
    grad : ndarray, shape (B, N, L, 2)
        ``dh_il / dp_i``.
    """
    dist, grad = _unit(positions[..., :, None, :2] - obstacles[..., None, :, :2])
    return dist - obstacles[..., None, :, 2] - margin, grad


def group_barrier(positions: np.ndarray, formations: FormationSet, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Formation-formation barrier ``h_ab = ||c_a - c_b|| - distance`` on the centroids.

    Parameters
    ----------
    positions : ndarray, shape (B, N, 2|3)
        Metres.
    formations : FormationSet
        Gives the centroids ``c_m``.
    distance : float
        Required centroid distance, metres.

    Returns
    -------
    h : ndarray, shape (B, M, M)
        Metres; the diagonal is ``+inf``.
    grad : ndarray, shape (B, M, M, 2)
        ``dh_ab / dc_a``; a robot ``i`` of formation ``a`` enters with ``grad / n_a``.
    """
    c = centroids(positions, formations)
    dist, grad = _unit(c[..., :, None, :] - c[..., None, :, :])
    h = dist - distance
    m = c.shape[-2]
    h[..., np.arange(m), np.arange(m)] = np.inf
    return h, grad


_WS_GRAD = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def workspace_barrier(positions: np.ndarray, workspace: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Workspace barrier: the four signed distances to ``[xmin, xmax, ymin, ymax]`` shrunk by ``margin``.

    Parameters
    ----------
    positions : ndarray, shape (B, N, 2|3)
        Metres.
    workspace : ndarray, shape (4,)
        ``[xmin, xmax, ymin, ymax]``, metres.
    margin : float
        Metres (the robot radius keeps the whole body inside).

    Returns
    -------
    h : ndarray, shape (B, N, 4)
        ``x - xmin - margin``, ``xmax - margin - x``, ``y - ymin - margin``, ``ymax - margin - y``.
    grad : ndarray, shape (B, N, 4, 2)
        Constant unit normals.
    """
    x, y = positions[..., X], positions[..., Y]
    xmin, xmax, ymin, ymax = np.asarray(workspace, float)
    h = np.stack([x - xmin - margin, xmax - margin - x, y - ymin - margin, ymax - margin - y], axis=-1)
    return h, np.broadcast_to(_WS_GRAD, h.shape + (2,))


@dataclass(frozen=True)
class BarrierRows:
    """Linear CBF rows ``A v >= b`` in the forward speeds.

    Attributes
    ----------
    A : ndarray, shape (B, R, N) for the centralised form, (B, N, R) for the decentralised one
        Metres per (m/s): ``dt * grad h . e(theta)``.
    b : ndarray, shape (B, R) or (B, N, R)
        ``-gamma * h`` (or its share), metres; masked rows hold ``-inf``.
    h : ndarray, same shape as ``b``
        Barrier values at the current poses, metres (``+inf`` for masked rows).
    kind : ndarray of int, shape (R,)
        0 robot-robot, 1 robot-obstacle, 2 formation-formation, 3 workspace.
    """

    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    kind: np.ndarray


@lru_cache(maxsize=32)
def _pair_index(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n, 1)


def barrier_values(poses: np.ndarray, world: World, params: BarrierParams) -> dict[str, np.ndarray]:
    """Every barrier at ``poses`` ``(B, N, 3)`` of ``world`` with the margins of ``params``, for checks:
    ``pair (B, P)``, ``obstacle (B, N, L)``, ``group (B, Q)``, ``workspace (B, N, 4)`` (if enabled),
    metres (``P`` robot pairs in ``triu`` order, ``Q`` formation pairs)."""
    n, m = world.n_robots, world.formations.n_formations
    iu = _pair_index(n)
    gu = _pair_index(m)
    hp, _ = pair_barrier(poses, world.d_min + params.buffer)
    ho, _ = obstacle_barrier(poses, world.obstacles, world.d_safe + params.buffer)
    hg, _ = group_barrier(poses, world.formations, world.d_group + params.buffer)
    out = {"pair": hp[:, iu[0], iu[1]], "obstacle": ho, "group": hg[:, gu[0], gu[1]]}
    if params.workspace:
        out["workspace"] = workspace_barrier(poses, world.workspace, world.robot_radius)[0]
    return out


def _headings(poses: np.ndarray) -> np.ndarray:
    th = poses[..., THETA]
    return np.stack([np.cos(th), np.sin(th)], axis=-1)


def central_rows(poses: np.ndarray, world: World, params: BarrierParams) -> BarrierRows:
    """All rows of one environment-wide QP per environment: ``A (B, R, N)``, ``b (B, R)``.

    ``poses (B, N, 3)`` of ``world``; margins and decay from ``params``.

    ``R = N(N-1)/2 + N L + M(M-1)/2 (+ 4 N)``: every robot pair, robot-obstacle pair,
    formation pair and (optionally) workspace side.
    """
    dt, gamma = world.dt, params.gamma
    b_, n = poses.shape[:2]
    fs = world.formations
    e = _headings(poses)
    eye = np.eye(n)

    iu = _pair_index(n)
    hp, gp = pair_barrier(poses, world.d_min + params.buffer)
    hp, gp = hp[:, iu[0], iu[1]], gp[:, iu[0], iu[1]]  # (B, P), (B, P, 2)
    ap = np.zeros((b_, len(iu[0]), n))
    rows = np.arange(len(iu[0]))
    ap[:, rows, iu[0]] = dt * (gp * e[:, iu[0]]).sum(-1)
    ap[:, rows, iu[1]] = -dt * (gp * e[:, iu[1]]).sum(-1)

    ho, go = obstacle_barrier(poses, world.obstacles, world.d_safe + params.buffer)  # (B, N, L)
    lo = ho.shape[-1]
    coef = dt * (go * e[:, :, None, :]).sum(-1)  # (B, N, L)
    ao = (coef[..., None] * eye[:, None, :]).reshape(b_, n * lo, n)
    ho = ho.reshape(b_, n * lo)

    m = fs.n_formations
    gu = _pair_index(m)
    hg, gg = group_barrier(poses, fs, world.d_group + params.buffer)
    hg, gg = hg[:, gu[0], gu[1]], gg[:, gu[0], gu[1]]  # (B, Q), (B, Q, 2)
    share = fs.onehot / fs.counts  # (N, M): d c_m / d p_i
    w = share[:, gu[0]].T - share[:, gu[1]].T  # (Q, N)
    ag = dt * (gg[:, :, None, :] * e[:, None, :, :]).sum(-1) * w  # (B, Q, N)

    parts_a, parts_h, kinds = [ap, ao, ag], [hp, ho, hg], [0, 1, 2]
    if params.workspace:
        hw, gw = workspace_barrier(poses, world.workspace, world.robot_radius)  # (B, N, 4)
        cw = dt * (gw * e[:, :, None, :]).sum(-1)
        parts_a.append((cw[..., None] * eye[:, None, :]).reshape(b_, n * 4, n))
        parts_h.append(hw.reshape(b_, n * 4))
        kinds.append(3)
    A = np.concatenate(parts_a, axis=1)
    h = np.concatenate(parts_h, axis=1)
    kind = np.concatenate([np.full(p.shape[1], k) for p, k in zip(parts_h, kinds)])
    return BarrierRows(A=A, b=-gamma * h, h=h, kind=kind)


def central_pattern(world: World, params: BarrierParams) -> np.ndarray:
    """Structural non-zeros of `central_rows`' ``A``, ``(R, N)`` bool, for ``world`` and ``params``.

    Fixed for a given robot/obstacle/formation count, so a sparse QP can be set up once and only its
    values updated (a coefficient can be zero by accident, e.g. a heading normal to a gradient).
    """
    n, lo = world.n_robots, world.obstacles.shape[1]
    fs = world.formations
    iu = _pair_index(n)
    parts = [np.zeros((len(iu[0]), n), dtype=bool)]
    parts[0][np.arange(len(iu[0])), iu[0]] = True
    parts[0][np.arange(len(iu[0])), iu[1]] = True
    parts.append(np.repeat(np.eye(n, dtype=bool), lo, axis=0))
    gu = _pair_index(fs.n_formations)
    member = fs.onehot.T > 0  # (M, N)
    parts.append(member[gu[0]] | member[gu[1]])
    if params.workspace:
        parts.append(np.repeat(np.eye(n, dtype=bool), 4, axis=0))
    return np.concatenate(parts, axis=0)


def decentral_rows(poses: np.ndarray, world: World, params: BarrierParams, sensing_radius: float) -> BarrierRows:
    """Each robot's own rows in its own speed: ``A (B, N, R)``, ``b (B, N, R)``, ``R = N + L + M (+4)``.

    ``poses (B, N, 3)`` of ``world``; margins and decay from ``params``; ``sensing_radius`` in metres.

    A pairwise row is shared half and half (``-gamma h / 2`` each), a formation-pair row in
    proportion to the robots involved (``-gamma h / (n_a + n_b)`` each), so that if every robot
    meets its own rows the joint row holds. Robot-robot and robot-obstacle rows exist only for
    neighbours within ``sensing_radius`` (centre-to-centre, obstacle surface); formation rows use
    both centroids (the one quantity a robot does not measure locally; see docs/safety.md).
    Masked rows have ``A = 0`` and ``b = -inf``.
    """
    dt, gamma = world.dt, params.gamma
    fs = world.formations
    e = _headings(poses)  # (B, N, 2)

    hp, gp = pair_barrier(poses, world.d_min + params.buffer)  # (B, N, N)
    seen = hp + world.d_min + params.buffer <= sensing_radius
    ap = np.where(seen, dt * (gp * e[:, :, None, :]).sum(-1), 0.0)
    bp = np.where(seen, -gamma * hp / 2.0, -np.inf)

    ho, go = obstacle_barrier(poses, world.obstacles, world.d_safe + params.buffer)  # (B, N, L)
    seen_o = ho + world.d_safe + params.buffer <= sensing_radius
    ao = np.where(seen_o, dt * (go * e[:, :, None, :]).sum(-1), 0.0)
    bo = np.where(seen_o, -gamma * ho, -np.inf)

    hg, gg = group_barrier(poses, fs, world.d_group + params.buffer)  # (B, M, M)
    own = fs.group
    n_a = fs.counts[own][:, None]  # (N, 1)
    n_ab = n_a + fs.counts[None, :]  # (N, M)
    hgi, ggi = hg[:, own], gg[:, own]  # (B, N, M), (B, N, M, 2)
    ag = dt * (ggi * e[:, :, None, :]).sum(-1) / n_a
    finite = np.isfinite(hgi)
    ag = np.where(finite, ag, 0.0)
    bg = np.where(finite, -gamma * hgi / n_ab, -np.inf)

    parts_a, parts_b, parts_h, kinds = [ap, ao, ag], [bp, bo, bg], [hp, ho, hgi], [0, 1, 2]
    if params.workspace:
        hw, gw = workspace_barrier(poses, world.workspace, world.robot_radius)
        parts_a.append(dt * (gw * e[:, :, None, :]).sum(-1))
        parts_b.append(-gamma * hw)
        parts_h.append(hw)
        kinds.append(3)
    A = np.concatenate(parts_a, axis=-1)
    b = np.concatenate(parts_b, axis=-1)
    h = np.concatenate(parts_h, axis=-1)
    h = np.where(np.isfinite(b), h, np.inf)
    kind = np.concatenate([np.full(p.shape[-1], k) for p, k in zip(parts_h, kinds)])
    return BarrierRows(A=A, b=b, h=h, kind=kind)
