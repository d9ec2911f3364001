"""A compiled dual active-set QP for the filter's tiny projections, and the batched central filter.

`project_box_rows` solves ``min 1/2 ||x - v||^2  s.t.  C x >= d, lo <= x <= hi`` (identity cost,
strictly convex) with the dual method of Goldfarb and Idnani: start at the unconstrained optimum
``v``, add the most violated constraint, step along the null space of the active normals while
the multipliers stay >= 0 (dropping a constraint whose multiplier reaches 0), until no constraint
is violated. The active normals are kept as an orthonormal basis with its triangular factor
(modified Gram-Schmidt, twice); a constraint is never worse-conditioned than its rows, and every
answer is re-checked by the caller (1e-6), so a failure costs a fallback, never safety.

`central_qp_kernel` runs the whole small-world central filter for every environment in one pass:
the rows of `formctl.safety._kernels.central_rows_kernel` (same order and arithmetic), the
pass-through test, the QP over the needed rows, the clip and the re-check of every row. Rows that
the speed box already implies (a barrier too large for any admissible speed to bring it to its
decay bound within one step, decided on squared distances before any square root) are never
formed: they are neither needed nor violated, so the answers are those of the dense kernel
(`formctl.safety._qp_reference`) bit for bit, at about half its cost in the benchmark worlds.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from formctl.safety._kernels import row_status

__all__ = ["project_box_rows", "central_qp_kernel"]


@njit(cache=True)
def _normal(k, C, nc, n, out):  # pragma: no cover - compiled
    """Normal of constraint ``k``: a row of C, then ``x_i >= lo_i`` (e_i), then ``-x_i >= -hi_i``."""
    if k < nc:
        for i in range(n):
            out[i] = C[k, i]
    else:
        for i in range(n):
            out[i] = 0.0
        if k < nc + n:
            out[k - nc] = 1.0
        else:
            out[k - nc - n] = -1.0


@njit(cache=True)
def _rhs(k, d, lo, hi, nc, n):  # pragma: no cover - compiled
    if k < nc:
        return d[k]
    if k < nc + n:
        return lo[k - nc]
    return -hi[k - nc - n]


@njit(cache=True)
def _orthogonalise(Q, R, j, w, n):  # pragma: no cover - compiled
    """Put ``w`` against the first ``j`` columns of ``Q`` (twice); column ``j`` of ``R``; returns ``|w|``."""
    for i in range(j + 1):
        R[i, j] = 0.0
    for _ in range(2):
        for c in range(j):
            dot = 0.0
            for i in range(n):
                dot += Q[i, c] * w[i]
            R[c, j] += dot
            for i in range(n):
                w[i] -= dot * Q[i, c]
    nrm = 0.0
    for i in range(n):
        nrm += w[i] * w[i]
    return np.sqrt(nrm)


@njit(cache=True)
def _append(Q, R, j, w, n):  # pragma: no cover - compiled
    """Make ``w`` column ``j`` of the basis (``Q``, ``R``); False if it depends on the first ``j``."""
    nrm = _orthogonalise(Q, R, j, w, n)
    if nrm <= 1e-14:
        return False
    R[j, j] = nrm
    for i in range(n):
        Q[i, j] = w[i] / nrm
    return True


@njit(cache=True)
def _rebuild(act, q, C, nc, n, Q, R, w):  # pragma: no cover - compiled
    """Basis of the active normals after a drop; returns False if one became dependent."""
    for j in range(q):
        _normal(act[j], C, nc, n, w)
        if not _append(Q, R, j, w, n):
            return False
    return True


@njit(cache=True)
def project_box_rows(v, C, d, nc, lo, hi, x):  # pragma: no cover - compiled
    """Solve ``min 1/2 |x - v|^2  s.t.  C[:nc] x >= d[:nc], lo <= x <= hi`` into ``x (n,)``.

    Returns True when the method ended with no constraint violated by more than ~1e-12 relative to
    its normal (the caller re-checks), False when it proved the problem infeasible or gave up."""
    n = v.shape[0]
    return _project_box_rows(v, C, d, nc, lo, hi, x, np.empty((n, n)), np.empty((n, n)), np.empty(n + 1),
                             np.empty(5 * n), np.empty(n, dtype=np.int64), np.empty(nc + 2 * n, dtype=np.bool_))


@njit(cache=True)
def _project_box_rows(v, C, d, nc, lo, hi, x, Q, R, u, work, act, in_act):  # pragma: no cover - compiled
    """`project_box_rows` in caller-owned scratch: ``Q, R (n, n)``, ``u (n + 1,)``, ``work (5 n,)``,
    ``act (n,)`` int and ``in_act (>= nc + 2 n,)`` bool, all (re)initialised here."""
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
            if k < nc:
                s = -d[k]
                nrm = 0.0
                for i in range(n):
                    s += C[k, i] * x[i]
                    nrm += C[k, i] * C[k, i]
                if nrm <= 1e-24:  # |normal| <= 1e-12: rounding noise of a zero row (a gradient that cancels)
                    if s < -1e-12:
                        return False  # 0 >= d with d > 0: infeasible
                    continue
                s /= np.sqrt(nrm)
            elif k < nc + n:  # x_i >= lo_i: unit normal, the same value as the general sum (it adds zeros)
                s = -lo[k - nc] + x[k - nc]
            else:  # -x_i >= -hi_i
                s = hi[k - nc - n] + -x[k - nc - n]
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
def _row_score(lhs, tot, hk, gamma, vmax, tol):  # pragma: no cover - compiled
    """(violated, active) of one row from ``A v`` and ``sum |A|`` (as `env_rows` would judge it)."""
    bk = -gamma * hk
    mg = lhs - bk
    return mg < 0.0, (-vmax * tot < bk) and abs(mg) <= tol


@njit(cache=True)
def _reaches(dt, gamma, vmax, d_pair, d_group):  # pragma: no cover - compiled
    """Culling bounds: a row whose barrier exceeds the bound is implied by the speed box ``|v| <= vmax``.

    ``sum |A|`` of a row is at most ``2 dt`` for a robot or formation pair (``dt`` for an obstacle or
    a workspace side), so ``gamma h >= vmax sum |A|`` (the row is not *needed*, and ``A v >= -gamma h``
    for every ``|v| <= vmax``) once ``h`` exceeds ``2 dt vmax / gamma`` (``dt vmax / gamma``). Returns
    the one-term bound on ``h`` (m) and the squared centre distances beyond which a robot pair or a
    formation pair is culled (m^2); all with a relative margin of 1e-9 against rounding."""
    move = dt * vmax / gamma
    r1 = move * (1.0 + 1e-9) + 1e-12
    r2 = 2.0 * move * (1.0 + 1e-9) + 1e-12
    return r1, (d_pair + r2) ** 2 * (1.0 + 1e-9), (d_group + r2) ** 2 * (1.0 + 1e-9)


@njit(cache=True)
def _centroids_into(b, x, y, group, counts, cx, cy):  # pragma: no cover - compiled
    """Formation centroids of environment ``b`` into ``cx, cy (M,)`` (the sums of `_centroids`)."""
    for k in range(cx.shape[0]):
        cx[k] = 0.0
        cy[k] = 0.0
    for i in range(x.shape[1]):
        cx[group[i]] += x[b, i]
        cy[group[i]] += y[b, i]
    for k in range(cx.shape[0]):
        cx[k] /= counts[k]
        cy[k] /= counts[k]


@njit(cache=True)
def _passes(b, x, y, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax, tol,
            c, s, cx, cy):  # pragma: no cover - compiled
    """Active needed rows of environment ``b`` at its proposal ``v`` (``|v| <= vmax``), or -1 if a row
    is violated: the rows of `env_rows` from their non-zeros only (the same sums: the dense ones only
    add zeros), skipping the rows `_reaches` proves implied by the box (neither violated nor needed,
    hence never active), decided on squared distances before any square root; ``c, s (N,)``: the
    cosines and sines of the headings, ``cx, cy (M,)``: the formation centroids."""
    n = x.shape[1]
    r1, far_pair, far_group = _reaches(dt, gamma, vmax, d_pair, d_group)
    act = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = x[b, i] - x[b, j], y[b, i] - y[b, j]
            d2 = dx * dx + dy * dy
            if d2 > far_pair:
                continue
            d = np.sqrt(d2)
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
            d2 = dx * dx + dy * dy
            far = obs[b, k, 2] + d_obs + r1
            if far > 0.0 and d2 > far * far * (1.0 + 1e-9):
                continue
            d = np.sqrt(d2)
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
            d2 = dx * dx + dy * dy
            if d2 > far_group:
                continue
            d = np.sqrt(d2)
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
            hs = (x[b, i] - ws[0] - r_ws, ws[1] - r_ws - x[b, i], y[b, i] - ws[2] - r_ws, ws[3] - r_ws - y[b, i])
            if hs[0] > r1 and hs[1] > r1 and hs[2] > r1 and hs[3] > r1:
                continue  # the common case: far from every side
            for q in range(4):
                hk = hs[q]
                if hk > r1:
                    continue
                ai = (dt * c[i], -dt * c[i], dt * s[i], -dt * s[i])[q]
                bad, a = _row_score(0.0 + ai * v[b, i], 0.0 + abs(ai), hk, gamma, vmax, tol)
                if bad:
                    return -1
                act += a
    return act


@njit(cache=True)
def _culled_rows(b, x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax,
                 A, h, needed, margin, c, s, cx, cy):  # pragma: no cover - compiled
    """The rows of `env_rows` that `_passes` does not cull, in the same order and arithmetic, into
    ``A (R, N)`` (each written row zeroed first), ``h, needed, margin (R,)``; ``c, s (N,)``: every
    robot's heading cosine and sine. Returns the number of rows written."""
    n = x.shape[1]
    nl = obs.shape[1]
    m = counts.shape[0]
    r1, far_pair, far_group = _reaches(dt, gamma, vmax, d_pair, d_group)
    r = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = x[b, i] - x[b, j]
            dy = y[b, i] - y[b, j]
            d2 = dx * dx + dy * dy
            if d2 > far_pair:
                continue
            d = np.sqrt(d2)
            inv = 1.0 / max(d, 1e-12)
            gx, gy = dx * inv, dy * inv
            A[r, :] = 0.0
            A[r, i] = dt * (gx * c[i] + gy * s[i])
            A[r, j] = -dt * (gx * c[j] + gy * s[j])
            h[r] = d - d_pair
            r += 1
    for i in range(n):
        for k in range(nl):
            dx = x[b, i] - obs[b, k, 0]
            dy = y[b, i] - obs[b, k, 1]
            d2 = dx * dx + dy * dy
            far = obs[b, k, 2] + d_obs + r1
            if far > 0.0 and d2 > far * far * (1.0 + 1e-9):
                continue
            d = np.sqrt(d2)
            inv = 1.0 / max(d, 1e-12)
            A[r, :] = 0.0
            A[r, i] = dt * (dx * inv * c[i] + dy * inv * s[i])
            h[r] = d - obs[b, k, 2] - d_obs
            r += 1
    for ga in range(m):
        for gb in range(ga + 1, m):
            dx = cx[ga] - cx[gb]
            dy = cy[ga] - cy[gb]
            d2 = dx * dx + dy * dy
            if d2 > far_group:
                continue
            d = np.sqrt(d2)
            inv = 1.0 / max(d, 1e-12)
            gx, gy = dx * inv, dy * inv
            A[r, :] = 0.0
            for i in range(n):
                if group[i] == ga:
                    A[r, i] = dt * (gx * c[i] + gy * s[i]) / counts[ga]
                elif group[i] == gb:
                    A[r, i] = -dt * (gx * c[i] + gy * s[i]) / counts[gb]
            h[r] = d - d_group
            r += 1
    if use_ws:
        for i in range(n):
            hs = (x[b, i] - ws[0] - r_ws, ws[1] - r_ws - x[b, i], y[b, i] - ws[2] - r_ws, ws[3] - r_ws - y[b, i])
            As = (dt * c[i], -dt * c[i], dt * s[i], -dt * s[i])
            for q in range(4):
                if hs[q] > r1:
                    continue
                A[r, :] = 0.0
                A[r, i] = As[q]
                h[r] = hs[q]
                r += 1
    return row_status(b, v, gamma, vmax, A, h, r, needed, margin)


@njit(cache=True)
def central_qp_kernel(x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax,
                      tol, n_rows, out, status, active):  # pragma: no cover - compiled
    """The central filter of every environment: certified speeds ``out (B, N)``, ``status (B,)``
    (0 pass-through, 1 QP solved and re-checked to ``tol``, 2 failed: the caller falls back) and
    the active needed rows ``active (B,)`` at ``out``, for proposals ``|v (B, N)| <= vmax``.

    Rows that `_reaches` proves implied by the speed box (neither needed nor, for any speed in the
    box, violated) are never formed; the others are exactly those of `env_rows`, in its order, so
    the answers equal those of `formctl.safety._qp_reference.central_qp_dense_kernel` (every row formed)
    bit for bit (tests/test_safety_filter.py)."""
    nb, n = x.shape
    m = counts.shape[0]
    A = np.zeros((n_rows, n))
    h = np.empty(n_rows)
    needed = np.empty(n_rows, dtype=np.bool_)
    margin = np.empty(n_rows)
    C = np.empty((n_rows, n))
    dd = np.empty(n_rows)
    c = np.empty(n)
    s = np.empty(n)
    cx = np.empty(m)
    cy = np.empty(m)
    lo = np.full(n, -vmax)
    hi = np.full(n, vmax)
    xs = np.empty(n)
    Q, R, u, work = np.empty((n, n)), np.empty((n, n)), np.empty(n + 1), np.empty(5 * n)
    act_set, in_act = np.empty(n, dtype=np.int64), np.empty(n_rows + 2 * n, dtype=np.bool_)
    for b in range(nb):
        # the common case first: the proposal meets every row (no dense rows needed)
        for i in range(n):
            c[i] = np.cos(th[b, i])
            s[i] = np.sin(th[b, i])
        _centroids_into(b, x, y, group, counts, cx, cy)
        act = _passes(b, x, y, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws, vmax, tol,
                      c, s, cx, cy)
        if act >= 0:
            for i in range(n):
                out[b, i] = v[b, i]
            status[b] = 0
            active[b] = act
            continue
        nr = _culled_rows(b, x, y, th, v, obs, group, counts, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws,
                          vmax, A, h, needed, margin, c, s, cx, cy)
        # a row is violated (the pass test failed): solve over the needed rows
        nc = 0
        for k in range(nr):
            if needed[k]:
                for i in range(n):
                    C[nc, i] = A[k, i]
                dd[nc] = -gamma * h[k]
                nc += 1
        status[b] = 2
        if _project_box_rows(v[b], C, dd, nc, lo, hi, xs, Q, R, u, work, act_set, in_act):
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
