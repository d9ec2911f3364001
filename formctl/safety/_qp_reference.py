"""The dense reference of `formctl.safety._qp_kernels.central_qp_kernel`: every row of `env_rows` formed.

`central_qp_kernel` culls the rows that the speed box implies before forming them; this module
keeps the kernel as it was before that (the same rows, pass-through test, QP and re-check, with
no culling), so that tests/test_safety_filter.py can show the two answer alike, bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from formctl.safety._kernels import _centroids, env_rows
from formctl.safety._qp_kernels import _row_score, project_box_rows

__all__ = ["central_qp_dense_kernel"]


@njit(cache=True)
def _passes_dense(b, x, y, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax, tol,
                  c, s, cx, cy):  # pragma: no cover - compiled
    """The pass-through test of `central_qp_dense_kernel` over every row of `env_rows` (no culling)."""
    n = x.shape[1]
    act = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = x[b, i] - x[b, j], y[b, i] - y[b, j]
            d = np.sqrt(dx * dx + dy * dy)
            inv = 1.0 / max(d, 1e-12)
            gx, gy = dx * inv, dy * inv
            ai, aj = dt * (gx * c[i] + gy * s[i]), -dt * (gx * c[j] + gy * s[j])
            bad, a = _row_score(0.0 + ai * v[b, i] + aj * v[b, j], 0.0 + abs(ai) + abs(aj), d - d_pair, gamma, vmax, tol)
            if bad:
                return -1
            act += a
    for i in range(n):
        for k in range(obs.shape[1]):
            dx, dy = x[b, i] - obs[b, k, 0], y[b, i] - obs[b, k, 1]
            d = np.sqrt(dx * dx + dy * dy)
            inv = 1.0 / max(d, 1e-12)
            ai = dt * (dx * inv * c[i] + dy * inv * s[i])
            bad, a = _row_score(0.0 + ai * v[b, i], 0.0 + abs(ai), d - obs[b, k, 2] - d_obs, gamma, vmax, tol)
            if bad:
                return -1
            act += a
    m = counts.shape[0]
    for ga in range(m):
        for gb in range(ga + 1, m):
            dx, dy = cx[ga] - cx[gb], cy[ga] - cy[gb]
            d = np.sqrt(dx * dx + dy * dy)
            inv = 1.0 / max(d, 1e-12)
            gx, gy = dx * inv, dy * inv
            lhs, tot = 0.0, 0.0
            for i in range(n):
                if group[i] == ga:
                    ai = dt * (gx * c[i] + gy * s[i]) / counts[ga]
                elif group[i] == gb:
                    ai = -dt * (gx * c[i] + gy * s[i]) / counts[gb]
                else:
                    continue
                lhs += ai * v[b, i]
                tot += abs(ai)
            bad, a = _row_score(lhs, tot, d - d_group, gamma, vmax, tol)
            if bad:
                return -1
            act += a
    if use_ws:
        for i in range(n):
            for q in range(4):
                ai = (dt * c[i], -dt * c[i], dt * s[i], -dt * s[i])[q]
                hk = (x[b, i] - ws[0] - r_ws, ws[1] - r_ws - x[b, i], y[b, i] - ws[2] - r_ws, ws[3] - r_ws - y[b, i])[q]
                bad, a = _row_score(0.0 + ai * v[b, i], 0.0 + abs(ai), hk, gamma, vmax, tol)
                if bad:
                    return -1
                act += a
    return act




@njit(cache=True)
def central_qp_dense_kernel(x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax,
                      tol, n_rows, out, status, active):  # pragma: no cover - compiled
    """`central_qp_kernel` forming every row of `env_rows` (no culling): the reference it is tested
    against, bit for bit."""
    nb, n = x.shape
    A = np.zeros((n_rows, n))
    h = np.empty(n_rows)
    needed = np.empty(n_rows, dtype=np.bool_)
    margin = np.empty(n_rows)
    C = np.empty((n_rows, n))
    dd = np.empty(n_rows)
    c = np.empty(n)
    s = np.empty(n)
    lo = np.full(n, -vmax)
    hi = np.full(n, vmax)
    xs = np.empty(n)
    m = counts.shape[0]
    for b in range(nb):
        # the common case first: the proposal meets every row (no dense rows needed)
        for i in range(n):
            c[i] = np.cos(th[b, i])
            s[i] = np.sin(th[b, i])
        cx, cy = _centroids(x[b], y[b], group, counts, m)
        act = _passes_dense(b, x, y, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws,
                            vmax, tol, c, s, cx, cy)
        if act >= 0:
            for i in range(n):
                out[b, i] = v[b, i]
            status[b] = 0
            active[b] = act
            continue
        A[:, :] = 0.0
        nr = env_rows(b, x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax,
                      A, h, needed, margin, c, s)
        ok = True
        for k in range(nr):
            if margin[k] < 0.0:
                ok = False
                break
        if ok:
            for i in range(n):
                out[b, i] = v[b, i]
            status[b] = 0
        else:
            nc = 0
            for k in range(nr):
                if needed[k]:
                    for i in range(n):
                        C[nc, i] = A[k, i]
                    dd[nc] = -gamma * h[k]
                    nc += 1
            status[b] = 2
            if project_box_rows(v[b], C, dd, nc, lo, hi, xs):
                for i in range(n):
                    xs[i] = min(max(xs[i], -vmax), vmax)
                good = True
                for k in range(nr):
                    lhs = 0.0
                    for i in range(n):
                        lhs += A[k, i] * xs[i]
                    margin[k] = lhs + gamma * h[k]
                    if margin[k] < -tol:
                        good = False
                if good:
                    for i in range(n):
                        out[b, i] = xs[i]
                    status[b] = 1
            if status[b] == 2:
                active[b] = 0
                continue
        cnt = 0
        for k in range(nr):
            if needed[k] and abs(margin[k]) <= tol:
                cnt += 1
        active[b] = cnt
