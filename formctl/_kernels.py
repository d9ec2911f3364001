"""Compiled pairwise kernels (numba) for the hot loops of the batched rollout.

Pairwise robot terms are O(B N^2); numpy would materialise ``(B, N, N)`` temporaries several
times per step, which dominated the rollout time. These kernels visit each pair once.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["field_velocity", "separation_velocity", "count_pairs_below", "obstacle_repulsion", "obstacle_counts", "kabsch_contiguous",
           "accumulate_smallest_margins"]


@njit(cache=True)
def _separation(x, y, k, d_sep, d_floor, vx, vy):  # pragma: no cover - compiled
    nb, n = x.shape
    for b in range(nb):
        for i in range(n):
            for j in range(i + 1, n):
                ex = x[b, i] - x[b, j]
                ey = y[b, i] - y[b, j]
                d = np.sqrt(ex * ex + ey * ey)
                if d < d_sep:
                    dc = max(d, d_floor)
                    mag = k * (1.0 / dc - 1.0 / d_sep) / (dc * dc * dc)
                    vx[b, i] += mag * ex
                    vy[b, i] += mag * ey
                    vx[b, j] -= mag * ex
                    vy[b, j] -= mag * ey


def separation_velocity(
    x: np.ndarray, y: np.ndarray, k: float, d_sep: float, d_floor: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Khatib repulsion between robots closer than ``d_sep``: ``k (1/d - 1/d_sep) / d^2`` along the offset.

    Parameters
    ----------
    x, y : ndarray, shape (B, N)
        Positions, metres.
    k : float
        Gain, m^3/s.
    d_sep : float
        Influence distance, metres.
    d_floor : float
        Distances are floored here to keep the term bounded, metres.

    Returns
    -------
    (vx, vy) : ndarrays, shape (B, N)
        Velocity contributions, m/s.
    """
    vx = np.zeros(x.shape)
    vy = np.zeros(x.shape)
    _separation(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                float(k), float(d_sep), float(d_floor), vx, vy)
    return vx, vy


@njit(cache=True)
def _count_below(x, y, thr, out):  # pragma: no cover - compiled
    nb, n = x.shape
    t2 = thr * thr
    for b in range(nb):
        c = 0
        for i in range(n):
            for j in range(i + 1, n):
                ex = x[b, i] - x[b, j]
                ey = y[b, i] - y[b, j]
                if ex * ex + ey * ey < t2:
                    c += 1
        out[b] = c


def count_pairs_below(x: np.ndarray, y: np.ndarray, threshold: float) -> np.ndarray:
    """Number of pairs i < j of positions ``x``, ``y`` ``(B, N)`` closer than ``threshold`` metres, ``(B,)`` int."""
    out = np.zeros(x.shape[0], dtype=np.int64)
    _count_below(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                 float(threshold), out)
    return out


@njit(cache=True)
def _obstacle_repulsion(x, y, obs, d_safe, k, h0, h_floor, vx, vy):  # pragma: no cover - compiled
    nb, n = x.shape
    nl = obs.shape[1]
    for b in range(nb):
        for i in range(n):
            for m in range(nl):
                ex = x[b, i] - obs[b, m, 0]
                ey = y[b, i] - obs[b, m, 1]
                d = np.sqrt(ex * ex + ey * ey)
                h = max(d - obs[b, m, 2] - d_safe, h_floor)
                if h < h0 and d > 1e-9:
                    mag = k * (1.0 / h - 1.0 / h0) / (h * h * d)
                    vx[b, i] += mag * ex
                    vy[b, i] += mag * ey


def obstacle_repulsion(
    x: np.ndarray, y: np.ndarray, obstacles: np.ndarray, d_safe: float, k: float, h0: float, h_floor: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Khatib repulsion from circular obstacles: ``k (1/h - 1/h0) / h^2`` for clearance ``h < h0``.

    Parameters
    ----------
    x, y : ndarray, shape (B, N)
        Positions, metres.
    obstacles : ndarray, shape (B, L, 3)
        ``[x, y, r]``, metres.
    d_safe : float
        Margin added to every radius, metres; clearance ``h = ||p - o|| - r - d_safe``.
    k, h0, h_floor : float
        Gain (m^3/s), influence clearance (m) and clearance floor (m).

    Returns
    -------
    (vx, vy) : ndarrays, shape (B, N), m/s
    """
    vx = np.zeros(x.shape)
    vy = np.zeros(x.shape)
    _obstacle_repulsion(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                        np.ascontiguousarray(obstacles, dtype=np.float64), float(d_safe), float(k), float(h0),
                        float(h_floor), vx, vy)
    return vx, vy


@njit(cache=True)
def _field(x, y, group, cx, cy, gx, gy, cruise, inv_slow, obs, d_safe, k_obs, h0, h_floor,
           k_sep, d_sep, d_floor, k_group, reach, group_x, group_y, vx, vy):  # pragma: no cover - compiled
    # attraction per formation, then (attraction + obstacle repulsion) + separation, in the order
    # and with the arithmetic of the numpy expression it replaces (bit-identical results)
    nb, n = x.shape
    nm = cx.shape[1]
    ax = np.empty((nb, nm))
    ay = np.empty((nb, nm))
    for b in range(nb):
        for m in range(nm):
            tx = gx[b, m] - cx[b, m]
            ty = gy[b, m] - cy[b, m]
            dist = np.sqrt(tx * tx + ty * ty)
            f = cruise * min(1.0 / max(dist, 1e-9), inv_slow)
            ax[b, m] = tx * f
            ay[b, m] = ty * f
    ox = np.zeros((nb, n))
    oy = np.zeros((nb, n))
    if obs.shape[1]:
        _obstacle_repulsion(x, y, obs, d_safe, k_obs, h0, h_floor, ox, oy)
    sx = np.zeros((nb, n))
    sy = np.zeros((nb, n))
    _separation(x, y, k_sep, d_sep, d_floor, sx, sy)
    for b in range(nb):
        for i in range(n):
            px = ax[b, group[i]]
            py = ay[b, group[i]]
            if obs.shape[1]:
                px = px + ox[b, i]
                py = py + oy[b, i]
            vx[b, i] = px + sx[b, i]
            vy[b, i] = py + sy[b, i]
    if nm < 2:
        return
    if group_x.shape[1] == 0:  # formation repulsion here; numpy's sum is sequential below 8 terms
        group_x = np.zeros((nb, nm))
        group_y = np.zeros((nb, nm))
        for b in range(nb):
            for m in range(nm):
                tx = 0.0
                ty = 0.0
                for k in range(nm):
                    ex = cx[b, m] - cx[b, k]
                    ey = cy[b, m] - cy[b, k]
                    dd = np.sqrt(ex * ex + ey * ey)
                    mag = 0.0 if k == m else k_group * max(reach - dd, 0.0) / max(dd, 1e-9)
                    tx = tx + mag * ex
                    ty = ty + mag * ey
                group_x[b, m] = tx
                group_y[b, m] = ty
    for b in range(nb):
        for i in range(n):
            vx[b, i] = vx[b, i] + group_x[b, group[i]]
            vy[b, i] = vy[b, i] + group_y[b, group[i]]


def field_velocity(
    x: np.ndarray, y: np.ndarray, group: np.ndarray, centroids: np.ndarray, goals: np.ndarray, cruise: float,
    slow_radius: float, obstacles: np.ndarray, d_safe: float, k_obstacle: float, h0: float, k_sep: float,
    d_sep: float, k_group: float = 0.0, reach: float = 0.0, h_floor: float = 0.05, d_floor: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Goal attraction + obstacle repulsion + robot separation + formation repulsion of the paper's law.

    Parameters
    ----------
    x, y : ndarray, shape (B, N)
        Positions, metres.
    group : ndarray of int, shape (N,)
        Formation of every robot.
    centroids, goals : ndarray, shape (B, M, 2)
        Formation centroids and their goals, metres.
    cruise, slow_radius : float
        Attraction speed (m/s) and the distance within which it falls linearly to zero (m).
    obstacles : ndarray, shape (B, L, 3)
        ``[x, y, r]``, metres.
    d_safe, k_obstacle, h0 : float
        As in `obstacle_repulsion` (m, m^3/s, m).
    k_sep, d_sep : float
        As in `separation_velocity` (m^3/s, m).
    k_group, reach : float
        Formation repulsion ``k_group max(reach - d, 0) / d`` along the centroid offset ``d``
        (m/s per m, m); 0 switches it off.
    h_floor, d_floor : float
        Clearance and distance floors, metres.

    Returns
    -------
    (vx, vy) : ndarrays, shape (B, N), m/s
    """
    f64 = np.float64
    vx = np.empty(x.shape)
    vy = np.empty(x.shape)
    m = centroids.shape[1]
    gxy = np.zeros((x.shape[0], 0))
    if m >= 8 and k_group:  # numpy sums 8 or more terms pairwise: keep its expression, and its rounding
        ex = centroids[..., 0][:, :, None] - centroids[..., 0][:, None, :]
        ey = centroids[..., 1][:, :, None] - centroids[..., 1][:, None, :]
        dd = np.sqrt(ex * ex + ey * ey)
        mag = k_group * np.maximum(reach - dd, 0.0) / np.maximum(dd, 1e-9)
        mag[:, np.arange(m), np.arange(m)] = 0.0
        gx_, gy_ = (mag * ex).sum(-1), (mag * ey).sum(-1)
    else:
        gx_ = gy_ = gxy
    _field(np.ascontiguousarray(x, dtype=f64), np.ascontiguousarray(y, dtype=f64), group.astype(np.int64),
           np.ascontiguousarray(centroids[..., 0]), np.ascontiguousarray(centroids[..., 1]),
           np.ascontiguousarray(goals[..., 0], dtype=f64), np.ascontiguousarray(goals[..., 1], dtype=f64),
           float(cruise), 1.0 / float(slow_radius), np.ascontiguousarray(obstacles, dtype=f64), float(d_safe),
           float(k_obstacle), float(h0), float(h_floor), float(k_sep), float(d_sep), float(d_floor), float(k_group),
           float(reach), gx_, gy_, vx, vy)
    return vx, vy


@njit(cache=True)
def _obstacle_counts(x, y, obs, r_contact, r_margin, contacts, margin):  # pragma: no cover - compiled
    nb, n = x.shape
    nl = obs.shape[1]
    for b in range(nb):
        c = 0
        v = 0
        for i in range(n):
            for m in range(nl):
                ex = x[b, i] - obs[b, m, 0]
                ey = y[b, i] - obs[b, m, 1]
                d = np.sqrt(ex * ex + ey * ey)
                if d < obs[b, m, 2] + r_contact:
                    c += 1
                if d < obs[b, m, 2] + r_margin:
                    v += 1
        contacts[b] = c
        margin[b] = v


def obstacle_counts(
    x: np.ndarray, y: np.ndarray, obstacles: np.ndarray, r_contact: float, r_margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of positions ``x``, ``y`` ``(B, N)`` and ``obstacles`` ``(B, L, 3)`` closer than ``r_l + r_contact``
    and than ``r_l + r_margin`` (m), each ``(B,)`` int."""
    contacts = np.zeros(x.shape[0], dtype=np.int64)
    margin = np.zeros(x.shape[0], dtype=np.int64)
    _obstacle_counts(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                     np.ascontiguousarray(obstacles, dtype=np.float64), float(r_contact), float(r_margin),
                     contacts, margin)
    return contacts, margin


@njit(cache=True)
def _kabsch(x, y, rx, ry, starts, counts, angle, cx, cy, sx, sy):  # pragma: no cover - compiled
    nb, n = x.shape
    nm = starts.shape[0]
    for b in range(nb):
        for m in range(nm):
            s0 = starts[m]
            s1 = s0 + counts[m]
            mx = 0.0
            my = 0.0
            for i in range(s0, s1):
                mx += x[b, i]
                my += y[b, i]
            mx /= counts[m]
            my /= counts[m]
            cr = 0.0
            dt = 0.0
            for i in range(s0, s1):
                qx = x[b, i] - mx
                qy = y[b, i] - my
                cr += rx[i] * qy - ry[i] * qx
                dt += rx[i] * qx + ry[i] * qy
            a = np.arctan2(cr, dt)
            ca = np.cos(a)
            sa = np.sin(a)
            angle[b, m] = a
            cx[b, m] = mx
            cy[b, m] = my
            for i in range(s0, s1):
                sx[b, i] = ca * rx[i] - sa * ry[i] + mx
                sy[b, i] = sa * rx[i] + ca * ry[i] + my


def kabsch_contiguous(
    x: np.ndarray, y: np.ndarray, offsets: np.ndarray, starts: np.ndarray, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form 2D Kabsch for formations stored contiguously (compiled twin of `formctl.kabsch.kabsch_align`).

    Parameters
    ----------
    x, y : ndarray, shape (B, N)
        Positions, metres.
    offsets : ndarray, shape (N, 2)
        Centred template offsets, metres.
    starts, counts : ndarray of int, shape (M,)
        First robot and number of robots of each formation.

    Returns
    -------
    angle : ndarray, shape (B, M)
        Optimal rotation, radians.
    centroid : ndarray, shape (B, M, 2)
        Metres.
    slots : ndarray, shape (B, N, 2)
        Aligned slots, metres.
    """
    nb, n = x.shape
    nm = len(starts)
    angle = np.empty((nb, nm))
    cx = np.empty((nb, nm))
    cy = np.empty((nb, nm))
    sx = np.empty((nb, n))
    sy = np.empty((nb, n))
    _kabsch(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
            np.ascontiguousarray(offsets[:, 0]), np.ascontiguousarray(offsets[:, 1]),
            np.asarray(starts, dtype=np.int64), np.asarray(counts, dtype=np.int64), angle, cx, cy, sx, sy)
    return angle, np.stack([cx, cy], axis=-1), np.stack([sx, sy], axis=-1)


_NO_COUNT = np.zeros((0, 0), dtype=np.int64)


@njit(cache=True)
def _min_margins(x, y, group, others, obs, d_min, d_safe, robots, obstacles, contacts, touch):  # pragma: no cover - compiled
    nb, n = x.shape
    count = contacts.shape[0] > 0
    nl = obs.shape[1]
    for b in range(nb):
        for i in range(n):
            if others:
                m2 = np.inf
                for j in range(n):
                    ex = x[b, i] - x[b, j]
                    ey = y[b, i] - y[b, j]
                    # own formation: + inf, as the numpy formula does (so a NaN pose spreads alike)
                    e = ex * ex + ey * ey + (np.inf if group[j] == group[i] else 0.0)
                    if e < m2 or e != e:  # NaN propagates, as in np.minimum
                        m2 = e
                        if e != e:
                            break
                r = np.sqrt(m2) - d_min
                if r < robots[b, i] or r != r:
                    robots[b, i] = r
                if count and r < 0.0:
                    contacts[b, i] += 1
            o = np.inf
            for m in range(nl):
                ex = x[b, i] - obs[b, m, 0]
                ey = y[b, i] - obs[b, m, 1]
                v = np.sqrt(ex * ex + ey * ey) - obs[b, m, 2] - d_safe
                if v < o or v != v:
                    o = v
                    if v != v:
                        break
            if o < obstacles[b, i] or o != o:
                obstacles[b, i] = o
            if count and o < touch:
                contacts[b, i] += 1


def accumulate_smallest_margins(
    x: np.ndarray, y: np.ndarray, group: np.ndarray, obstacles: np.ndarray, d_min: float, d_safe: float,
    robots_min: np.ndarray, obstacles_min: np.ndarray, contacts: np.ndarray | None = None, touch: float = 0.0,
) -> None:
    """Lower ``robots_min`` and ``obstacles_min`` ``(B, N)`` in place to every robot's margins at positions ``x``, ``y``.

    A robot's margin to other formations' robots is ``min_j ||p_i - p_j|| - d_min`` over the
    robots ``j`` of another formation (``group[j] != group[i]``; ``inf`` where there is one formation); to obstacles
    ``min_l ||p_i - o_l|| - r_l - d_safe`` (``inf`` with none), metres. The arithmetic is the
    numpy formula's, in its order, so the result is bit for bit the same; a NaN propagates as
    through ``np.minimum``. ``robots_min`` and ``obstacles_min`` must be C-contiguous float64.

    With ``contacts`` (C-contiguous int64 ``(B, N)``), also add to every robot's count one for
    touching another formation's robot (margin below 0) and one for touching an obstacle
    (obstacle margin below ``touch``, m: ``robot_radius - d_safe`` is an obstacle's edge within
    the robot's radius): summed over the predicted steps, the contact-steps a prediction makes.
    """
    if not (robots_min.flags.c_contiguous and obstacles_min.flags.c_contiguous
            and robots_min.dtype == np.float64 and obstacles_min.dtype == np.float64):
        raise ValueError("robots_min and obstacles_min must be C-contiguous float64 arrays")
    if contacts is not None and not (contacts.flags.c_contiguous and contacts.dtype == np.int64
                                     and contacts.shape == robots_min.shape):
        raise ValueError(f"contacts must be a C-contiguous int64 array of shape {robots_min.shape}")
    group = np.ascontiguousarray(group, dtype=np.int64)
    others = bool(group.size) and bool((group != group[0]).any())  # any pair of two formations
    _min_margins(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
                 group, others, np.ascontiguousarray(obstacles, dtype=np.float64),
                 float(d_min), float(d_safe), robots_min, obstacles_min,
                 _NO_COUNT if contacts is None else contacts, float(touch))
