"""Compiled (numba) kernels of the safety filter's hot path, one pass over rows per environment.

They compute exactly what the numpy reference functions of `formctl.safety.barriers`
compute (tests compare them); numpy materialises ``(B, R, N)`` temporaries with dozens of
small calls per step, which dominated the per-step time of a 12-robot filter.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["central_rows_kernel", "env_rows", "decentral_interval_kernel", "steer_kernel"]

_EPS = 1e-12


@njit(cache=True)
def _centroids(x, y, group, counts, m):  # pragma: no cover - compiled
    cx = np.zeros(m)
    cy = np.zeros(m)
    for i in range(x.shape[0]):
        cx[group[i]] += x[i]
        cy[group[i]] += y[i]
    for k in range(m):
        cx[k] /= counts[k]
        cy[k] /= counts[k]
    return cx, cy


@njit(cache=True)
def env_rows(b, x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax,
             A, h, needed, margin, c, s):  # pragma: no cover - compiled
    """Rows of environment ``b`` into ``A (R, N)`` (zeroed), ``h, needed, margin (R,)`` (as
    `central_rows_kernel`), with ``c, s (N,)`` as scratch; returns the number of rows."""
    n = x.shape[1]
    nl = obs.shape[1]
    m = counts.shape[0]
    for i in range(n):
        c[i] = np.cos(th[b, i])
        s[i] = np.sin(th[b, i])
    r = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = x[b, i] - x[b, j]
            dy = y[b, i] - y[b, j]
            d = np.sqrt(dx * dx + dy * dy)
            inv = 1.0 / max(d, _EPS)
            gx, gy = dx * inv, dy * inv
            A[r, i] = dt * (gx * c[i] + gy * s[i])
            A[r, j] = -dt * (gx * c[j] + gy * s[j])
            h[r] = d - d_pair
            r += 1
    for i in range(n):
        for k in range(nl):
            dx = x[b, i] - obs[b, k, 0]
            dy = y[b, i] - obs[b, k, 1]
            d = np.sqrt(dx * dx + dy * dy)
            inv = 1.0 / max(d, _EPS)
            A[r, i] = dt * (dx * inv * c[i] + dy * inv * s[i])
            h[r] = d - obs[b, k, 2] - d_obs
            r += 1
    cx, cy = _centroids(x[b], y[b], group, counts, m)
    for ga in range(m):
        for gb in range(ga + 1, m):
            dx = cx[ga] - cx[gb]
            dy = cy[ga] - cy[gb]
            d = np.sqrt(dx * dx + dy * dy)
            inv = 1.0 / max(d, _EPS)
            gx, gy = dx * inv, dy * inv
            for i in range(n):
                if group[i] == ga:
                    A[r, i] = dt * (gx * c[i] + gy * s[i]) / counts[ga]
                elif group[i] == gb:
                    A[r, i] = -dt * (gx * c[i] + gy * s[i]) / counts[gb]
            h[r] = d - d_group
            r += 1
    if use_ws:
        for i in range(n):
            A[r, i] = dt * c[i]
            h[r] = x[b, i] - ws[0] - r_ws
            A[r + 1, i] = -dt * c[i]
            h[r + 1] = ws[1] - r_ws - x[b, i]
            A[r + 2, i] = dt * s[i]
            h[r + 2] = y[b, i] - ws[2] - r_ws
            A[r + 3, i] = -dt * s[i]
            h[r + 3] = ws[3] - r_ws - y[b, i]
            r += 4
    return row_status(b, v, gamma, vmax, A, h, r, needed, margin)


@njit(cache=True)
def row_status(b, v, gamma, vmax, A, h, r, needed, margin):  # pragma: no cover - compiled
    """For the first ``r`` rows of ``A, h``: ``needed`` (not implied by the box ``|v| <= vmax``) and
    ``margin`` (``A v - b`` at environment ``b``'s speeds ``v (B, N)``); returns ``r``."""
    n = A.shape[1]
    for k in range(r):
        tot = 0.0
        lhs = 0.0
        for i in range(n):
            tot += abs(A[k, i])
            lhs += A[k, i] * v[b, i]
        bk = -gamma * h[k]
        needed[k] = -vmax * tot < bk
        margin[k] = lhs - bk
    return r


@njit(cache=True)
def central_rows_kernel(x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax,
                        A, h, needed, margin):  # pragma: no cover - compiled
    """Fill ``A (B, R, N)`` (zeroed), ``h (B, R)``, ``needed (B, R)`` (row not implied by the box)
    and ``margin (B, R)`` (``A v - b`` at the speeds ``v (B, N)``) in the order of `central_rows`."""
    nb, n = x.shape
    c = np.empty(n)
    s = np.empty(n)
    for b in range(nb):
        env_rows(b, x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax,
                 A[b], h[b], needed[b], margin[b], c, s)


@njit(cache=True)
def _update(a, bk, lo, hi, bad, tol):  # pragma: no cover - compiled
    if a > 0.0:
        lo = max(lo, bk / a)
    elif a < 0.0:
        hi = min(hi, bk / a)
    elif bk > tol:
        bad = True
    return lo, hi, bad


@njit(cache=True)
def _score(a, bk, v, tol, act, short):  # pragma: no cover - compiled
    if a != 0.0 and abs(a * v - bk) <= tol:
        act += 1
    short += max(bk - a * v, 0.0)
    return act, short


@njit(cache=True)
def decentral_interval_kernel(x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws,
                              vmax, sensing, tol, out, feasible, active, shortfall):  # pragma: no cover - compiled
    """Per robot: project ``v (B, N)`` on the interval its own rows allow (`decentral_rows`);
    write the speed ``out``, ``feasible``, and at ``out`` the number of active rows and the total
    shortfall (all ``(B, N)``)."""
    nb, n = x.shape
    nl = obs.shape[1]
    m = counts.shape[0]
    for b in range(nb):
        cx, cy = _centroids(x[b], y[b], group, counts, m)
        for i in range(n):
            ci, si = np.cos(th[b, i]), np.sin(th[b, i])
            ga = group[i]
            lo, hi, bad = -vmax, vmax, False
            for sweep in range(2):
                act, short = 0, 0.0
                vi = out[b, i]
                for j in range(n):
                    if j == i:
                        continue
                    dx = x[b, i] - x[b, j]
                    dy = y[b, i] - y[b, j]
                    d = np.sqrt(dx * dx + dy * dy)
                    if d > sensing:
                        continue
                    inv = 1.0 / max(d, _EPS)
                    a = dt * (dx * inv * ci + dy * inv * si)
                    bk = -gamma * (d - d_pair) / 2.0
                    if sweep == 0:
                        lo, hi, bad = _update(a, bk, lo, hi, bad, tol)
                    else:
                        act, short = _score(a, bk, vi, tol, act, short)
                for k in range(nl):
                    dx = x[b, i] - obs[b, k, 0]
                    dy = y[b, i] - obs[b, k, 1]
                    d = np.sqrt(dx * dx + dy * dy)
                    if d - obs[b, k, 2] > sensing:
                        continue
                    inv = 1.0 / max(d, _EPS)
                    a = dt * (dx * inv * ci + dy * inv * si)
                    bk = -gamma * (d - obs[b, k, 2] - d_obs)
                    if sweep == 0:
                        lo, hi, bad = _update(a, bk, lo, hi, bad, tol)
                    else:
                        act, short = _score(a, bk, vi, tol, act, short)
                for gb in range(m):
                    if gb == ga:
                        continue
                    dx = cx[ga] - cx[gb]
                    dy = cy[ga] - cy[gb]
                    d = np.sqrt(dx * dx + dy * dy)
                    inv = 1.0 / max(d, _EPS)
                    a = dt * (dx * inv * ci + dy * inv * si) / counts[ga]
                    bk = -gamma * (d - d_group) / (counts[ga] + counts[gb])
                    if sweep == 0:
                        lo, hi, bad = _update(a, bk, lo, hi, bad, tol)
                    else:
                        act, short = _score(a, bk, vi, tol, act, short)
                if use_ws:
                    hs = (x[b, i] - ws[0] - r_ws, ws[1] - r_ws - x[b, i], y[b, i] - ws[2] - r_ws, ws[3] - r_ws - y[b, i])
                    As = (dt * ci, -dt * ci, dt * si, -dt * si)
                    for k in range(4):
                        if sweep == 0:
                            lo, hi, bad = _update(As[k], -gamma * hs[k], lo, hi, bad, tol)
                        else:
                            act, short = _score(As[k], -gamma * hs[k], vi, tol, act, short)
                if sweep == 0:
                    feasible[b, i] = (lo <= hi + tol) and not bad
                    out[b, i] = min(max(v[b, i], lo), max(lo, hi))
                else:
                    active[b, i] = act
                    shortfall[b, i] = short


@njit(cache=True)
def steer_kernel(P, v_prop, v_out, slowed, obs, group, counts, ws, d_pair, d_obs, d_group, r_ws, use_ws,
                 dt, omega_max, omega):  # pragma: no cover - compiled
    """For each robot the filter slowed by more than ``slowed`` (``|v_out| < |v_prop| - slowed``, m/s;
    speeds ``(B, N)``) take the barrier with the smallest value among those whose normal opposes its
    motion direction ``sign(v_prop) e(theta)`` (poses ``P (B, N, 3)``) and overwrite ``omega (B, N)``
    with the rate that turns it, in one step within ``omega_max``, to that barrier's tangent (the one
    closer to its motion, its right-hand one unless that is more than ~100 degrees off). Returns the
    number of robots turned."""
    nb, n = v_prop.shape
    nl = obs.shape[1]
    m = counts.shape[0]
    turned = 0
    for b in range(nb):
        some = False
        for i in range(n):
            some = some or abs(v_out[b, i]) < abs(v_prop[b, i]) - slowed
        if not some:
            continue  # nothing to turn here: skip the centroids
        cx = np.zeros(m)
        cy = np.zeros(m)
        for i in range(n):
            cx[group[i]] += P[b, i, 0]
            cy[group[i]] += P[b, i, 1]
        for k in range(m):
            cx[k] /= counts[k]
            cy[k] /= counts[k]
        for i in range(n):
            if not abs(v_out[b, i]) < abs(v_prop[b, i]) - slowed:
                continue
            turned += 1
            sgn = -1.0 if v_prop[b, i] < 0.0 else 1.0
            xi, yi, th = P[b, i, 0], P[b, i, 1], P[b, i, 2]
            ex, ey = sgn * np.cos(th), sgn * np.sin(th)
            best = np.inf
            bx, by = 0.0, 0.0
            for j in range(n + nl + m + 4):
                if j < n:
                    if j == i:
                        continue
                    dx, dy = xi - P[b, j, 0], yi - P[b, j, 1]
                    off = d_pair
                elif j < n + nl:
                    k = j - n
                    dx, dy = xi - obs[b, k, 0], yi - obs[b, k, 1]
                    off = obs[b, k, 2] + d_obs
                elif j < n + nl + m:
                    k = j - n - nl
                    if k == group[i]:
                        continue
                    dx, dy = cx[group[i]] - cx[k], cy[group[i]] - cy[k]
                    off = d_group
                else:
                    if not use_ws:
                        continue
                    k = j - n - nl - m
                    if k == 0:
                        hh, gx, gy = xi - ws[0] - r_ws, 1.0, 0.0
                    elif k == 1:
                        hh, gx, gy = ws[1] - r_ws - xi, -1.0, 0.0
                    elif k == 2:
                        hh, gx, gy = yi - ws[2] - r_ws, 0.0, 1.0
                    else:
                        hh, gx, gy = ws[3] - r_ws - yi, 0.0, -1.0
                    if gx * ex + gy * ey < 0.0 and hh < best:
                        best, bx, by = hh, gx, gy
                    continue
                d = np.sqrt(dx * dx + dy * dy)
                inv = 1.0 / max(d, _EPS)
                gx, gy = dx * inv, dy * inv
                hh = d - off
                if gx * ex + gy * ey < 0.0 and hh < best:
                    best, bx, by = hh, gx, gy
            if best < np.inf:
                tx, ty = -by, bx  # clockwise of the inward normal: the right-hand tangent
                if tx * ex + ty * ey < -0.2:
                    tx, ty = -tx, -ty
                phi = np.arctan2(sgn * ty, sgn * tx)
                err = np.pi - np.mod(np.pi - (phi - th), 2.0 * np.pi)
                omega[b, i] = min(max(err / dt, -omega_max), omega_max)
    return turned
