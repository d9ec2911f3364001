"""The dense reference of `formctl.safety._qp_kernels.central_qp_kernel`: every row of `env_rows` formed.

`central_qp_kernel` culls the rows that the speed box implies before forming them, and its QP
(`project_box_rows`) treats the box constraints apart; this module keeps both as they were before
that (every row formed, every normal a dense vector), so that tests/test_safety_filter.py can show
that they answer alike, bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from formctl.safety._kernels import _centroids, env_rows
from formctl.safety._qp_kernels import _append, _normal, _rebuild, _rhs, _row_score

__all__ = ["central_qp_dense_kernel", "project_box_rows_dense"]


@njit(cache=True)
def project_box_rows_dense(v, C, d, nc, lo, hi, x):  # pragma: no cover - compiled
    """`formctl.safety._qp_kernels.project_box_rows` as it was before its box constraints got their own
    branch in the search for the most violated constraint: every normal formed as a dense vector."""
    n = v.shape[0]
    return _project_box_rows_dense(v, C, d, nc, lo, hi, x, np.empty((n, n)), np.empty((n, n)), np.empty(n + 1),
                             np.empty(5 * n), np.empty(n, dtype=np.int64), np.empty(nc + 2 * n, dtype=np.bool_))


@njit(cache=True)
def _project_box_rows_dense(v, C, d, nc, lo, hi, x, Q, R, u, work, act, in_act):  # pragma: no cover - compiled
    """`project_box_rows_dense` in caller-owned scratch (as `_project_box_rows`)."""
    n = v.shape[0]
    total = nc + 2 * n
    Q[:, :] = 0.0
    R[:, :] = 0.0
    u[:] = 0.0
    w = work[:n]
    npv = work[n:2 * n]
    z = work[2 * n:3 * n]
    r = work[3 * n:4 * n]
    d1 = work[4 * n:5 * n]
    in_act[:total] = False
    for i in range(n):
        x[i] = v[i]
    q = 0
    for _ in range(8 * total + 16):
        # step 1: the most violated constraint (scaled by its normal) not yet active
        p = -1
        worst = 0.0
        for k in range(total):
            if in_act[k]:
                continue
            _normal(k, C, nc, n, npv)
            s = -_rhs(k, d, lo, hi, nc, n)
            nrm = 0.0
            for i in range(n):
                s += npv[i] * x[i]
                nrm += npv[i] * npv[i]
            if nrm <= 1e-24:  # |normal| <= 1e-12: rounding noise of a zero row (a gradient that cancels)
                if s < -1e-12:
                    return False  # 0 >= d with d > 0: infeasible
                continue
            s /= np.sqrt(nrm)
            if s < worst - 1e-13:
                worst, p = s, k
        if p < 0:
            return True
        _normal(p, C, nc, n, npv)
        up = 0.0
        for _inner in range(8 * total + 16):
            # step 2: primal direction z (null space of the active normals) and dual direction r
            for c in range(q):
                dot = 0.0
                for i in range(n):
                    dot += Q[i, c] * npv[i]
                d1[c] = dot
            for i in range(n):
                z[i] = npv[i]
            for c in range(q):
                for i in range(n):
                    z[i] -= d1[c] * Q[i, c]
            for c in range(q - 1, -1, -1):
                acc = d1[c]
                for j in range(c + 1, q):
                    acc -= R[c, j] * r[j]
                r[c] = acc / R[c, c]
            zz, nn = 0.0, 0.0
            for i in range(n):
                zz += z[i] * npv[i]
                nn += npv[i] * npv[i]
            full = zz > 1e-14 * nn
            t1, kdrop = np.inf, -1
            for c in range(q):
                if r[c] > 0.0 and u[c] / r[c] < t1:
                    t1, kdrop = u[c] / r[c], c
            s = -_rhs(p, d, lo, hi, nc, n)
            for i in range(n):
                s += npv[i] * x[i]
            if not full and kdrop < 0:
                return False  # the new normal is a non-negative combination of active ones: infeasible
            t2 = -s / zz if full else np.inf
            t = min(t1, t2)
            if full:
                for i in range(n):
                    x[i] += t * z[i]
            for c in range(q):
                u[c] -= t * r[c]
            up += t
            if full and t2 <= t1:
                if q >= n:
                    return False
                for i in range(n):
                    w[i] = npv[i]
                if not _append(Q, R, q, w, n):
                    return False
                act[q] = p
                u[q] = up
                in_act[p] = True
                q += 1
                break
            # partial step: drop the constraint whose multiplier reached 0, keep adding p
            in_act[act[kdrop]] = False
            for c in range(kdrop, q - 1):
                act[c] = act[c + 1]
                u[c] = u[c + 1]
            q -= 1
            if not _rebuild(act, q, C, nc, n, Q, R, w):
                return False
        else:
            return False
    return False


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
            if project_box_rows_dense(v[b], C, dd, nc, lo, hi, xs):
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
