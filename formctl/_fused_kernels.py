"""Compiled kernels of the fused fast path (`formctl.fused`), the two halves of a control step.

* `guide_kernel`: the paper's guidance (`formctl.guidance.potential_field`) and its clip, into the
  proposed controls ``(B, N, 2)`` (m/s, rad/s), with the cosine and sine of every heading;
* `advance_kernel`: the Euler step under the applied controls, the state projection (none, the
  Kabsch projection, or the safe-state projection of `formctl.safety.projection.SafeKabschProjection`,
  `_safe_fractions_env`) and, when asked, every per-step metric of `formctl.metrics.step_metrics`.

Between them a safety filter can certify the proposals through its own object. Each is one loop over
the environments with no ``(B, N)`` temporaries inside. Arrays: poses ``P (B, N, 3)``, controls
``(B, N, 2)``, goals ``(B, M, 2)``, obstacles ``(B, L, 3)`` (x, y, radius); metres and radians.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from formctl.safety._block_kernels import _limit1

__all__ = ["guide_kernel", "advance_kernel", "PROJ_NONE", "PROJ_KABSCH", "PROJ_SAFE"]

PROJ_NONE, PROJ_KABSCH, PROJ_SAFE = 0, 1, 2
_TWO_PI = 2.0 * np.pi
_EPS = 1e-12


@njit(cache=True, inline="always")
def _wrap(a):  # pragma: no cover - compiled
    w = a - _TWO_PI * np.ceil((a - np.pi) / _TWO_PI)
    return w + _TWO_PI if w <= -np.pi else w


@njit(cache=True)
def _fit(px, py, rx, ry, starts, counts, cx, cy, sx, sy):  # pragma: no cover - compiled
    """Kabsch fit of one environment: centroids ``cx, cy (M,)`` and slots ``sx, sy (N,)``."""
    for m in range(starts.shape[0]):
        s0, s1 = starts[m], starts[m] + counts[m]
        mx = 0.0
        my = 0.0
        for i in range(s0, s1):
            mx += px[i]
            my += py[i]
        mx /= counts[m]
        my /= counts[m]
        cr = 0.0
        dt = 0.0
        for i in range(s0, s1):
            qx = px[i] - mx
            qy = py[i] - my
            cr += rx[i] * qy - ry[i] * qx
            dt += rx[i] * qx + ry[i] * qy
        # cos and sin of atan2(cr, dt), without the three transcendentals
        nrm = np.sqrt(cr * cr + dt * dt)
        ca, sa = (dt / nrm, cr / nrm) if nrm > 0.0 else (1.0, 0.0)
        cx[m], cy[m] = mx, my
        for i in range(s0, s1):
            sx[i] = ca * rx[i] - sa * ry[i] + mx
            sy[i] = sa * rx[i] + ca * ry[i] + my


@njit(cache=True)
def guide_kernel(P, group, starts, counts, goals, obs, gains, lim, ug, cth, sth):  # pragma: no cover - compiled
    """Guidance and clip of every environment into the proposals ``ug (B, N, 2)``, and the cosine and
    sine of every heading into ``cth, sth (B, N)``.

    ``gains``: cruise, 1/slow, k_obs, h0, k_sep, d_sep, k_group, reach, k_heading, d_safe; ``lim``:
    dt, v_max, omega_max."""
    n = P.shape[1]
    nm = starts.shape[0]
    nl = obs.shape[1]
    cruise, inv_slow, k_obs, h0, k_sep, d_sep, k_group, reach, k_head, d_safe_g = (
        gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7], gains[8], gains[9])
    vmax, wmax = lim[1], lim[2]
    d_sep2 = d_sep * d_sep * (1.0 + 1e-9)
    cx, cy, ax, ay, gx, gy = np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm)
    vx, vy, sx, sy = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for b in range(P.shape[0]):
        # attraction per formation, obstacle repulsion, separation, formation repulsion
        for m in range(nm):
            mx = 0.0
            my = 0.0
            for i in range(starts[m], starts[m] + counts[m]):
                mx += P[b, i, 0]
                my += P[b, i, 1]
            cx[m], cy[m] = mx / counts[m], my / counts[m]
            tx, ty = goals[b, m, 0] - cx[m], goals[b, m, 1] - cy[m]
            f = cruise * min(1.0 / max(np.sqrt(tx * tx + ty * ty), 1e-9), inv_slow)
            ax[m], ay[m] = tx * f, ty * f
        for i in range(n):
            ox = 0.0
            oy = 0.0
            for k in range(nl):
                ex, ey = P[b, i, 0] - obs[b, k, 0], P[b, i, 1] - obs[b, k, 1]
                d2 = ex * ex + ey * ey
                reach_o = obs[b, k, 2] + d_safe_g + h0
                if d2 > reach_o * reach_o * (1.0 + 1e-9):
                    continue  # beyond the influence distance (the term is 0 there)
                d = np.sqrt(d2)
                hh = max(d - obs[b, k, 2] - d_safe_g, 0.05)
                if hh < h0 and d > 1e-9:
                    mag = k_obs * (1.0 / hh - 1.0 / h0) / (hh * hh * d)
                    ox += mag * ex
                    oy += mag * ey
            vx[i] = ax[group[i]] + ox
            vy[i] = ay[group[i]] + oy
            sx[i] = 0.0
            sy[i] = 0.0
        for i in range(n):
            for j in range(i + 1, n):
                ex, ey = P[b, i, 0] - P[b, j, 0], P[b, i, 1] - P[b, j, 1]
                d2 = ex * ex + ey * ey
                if d2 > d_sep2:
                    continue
                d = np.sqrt(d2)
                if d < d_sep:
                    dc = max(d, 0.05)
                    mag = k_sep * (1.0 / dc - 1.0 / d_sep) / (dc * dc * dc)
                    sx[i] += mag * ex
                    sy[i] += mag * ey
                    sx[j] -= mag * ex
                    sy[j] -= mag * ey
        for m in range(nm):
            tx = 0.0
            ty = 0.0
            if nm > 1:
                for k in range(nm):
                    ex, ey = cx[m] - cx[k], cy[m] - cy[k]
                    dd = np.sqrt(ex * ex + ey * ey)
                    mag = 0.0 if k == m else k_group * max(reach - dd, 0.0) / max(dd, 1e-9)
                    tx = tx + mag * ex
                    ty = ty + mag * ey
            gx[m], gy[m] = tx, ty
        # unicycle command and clip; with e = e(theta), |w| cos(err) = w.e and err = atan2(e x w, w.e)
        # (the same values as |w| cos(wrap(atan2(w) - theta)), one atan2 fewer)
        for i in range(n):
            wx = vx[i] + sx[i] + gx[group[i]]
            wy = vy[i] + sy[i] + gy[group[i]]
            ci, si = np.cos(P[b, i, 2]), np.sin(P[b, i, 2])
            cth[b, i], sth[b, i] = ci, si
            if wx * wx + wy * wy > 1e-18:
                along = wx * ci + wy * si
                err = np.arctan2(wy * ci - wx * si, along)
            else:
                along, err = 0.0, 0.0
            ug[b, i, 0] = min(max(along, -vmax), vmax)
            ug[b, i, 1] = min(max(k_head * err, -wmax), wmax)


@njit(cache=True)
def _safe_fractions_env(px, py, stx, sty, obs_b, ws, safe, starts, counts, beta, reach, c0x, c0y, c1x, c1y):
    # pragma: no cover - compiled
    """`SafeKabschProjection.fractions` of one environment: ``beta (N,)`` for the planar steps
    ``stx, sty (N,)`` (m) from ``px, py (N,)`` (m), the values of `safe_fraction_kernel` then
    `uniform_group_kernel` (`formctl.safety._block_kernels`) bit for bit. Their skips (a pair farther
    than twice the robot's step, an obstacle farther than the step: limit 1) are decided here on
    squared distances first, and each robot pair is visited once for both robots (``x_j - x_i`` is
    ``-(x_i - x_j)`` exactly, and a minimum does not depend on the order). ``safe``: d_pair, d_obs,
    r_ws, use_ws (0/1), d_group (m, margins included); ``reach (N,)``, ``c0x ... c1y (M,)``: scratch."""
    n = px.shape[0]
    nl = obs_b.shape[0]
    d_pair, d_obs, r_ws, use_ws, d_group = safe[0], safe[1], safe[2], safe[3] > 0.0, safe[4]
    far_p2 = 0.0
    for i in range(n):
        reach[i] = np.sqrt(stx[i] * stx[i] + sty[i] * sty[i]) * (1.0 + 1e-9) + 1e-12
        far_p2 = max(far_p2, (d_pair + 2.0 * reach[i]) ** 2 * (1.0 + 1e-9))
        beta[i] = 1.0
    for i in range(n):
        for j in range(i + 1, n):
            dx = px[i] - px[j]
            dy = py[i] - py[j]
            d2 = dx * dx + dy * dy
            if d_pair > 0.0 and d2 > far_p2:
                continue  # half the barrier exceeds both robots' steps
            d = np.sqrt(d2)
            hh = d - d_pair
            inv = max(d, _EPS)
            gx, gy = dx / inv, dy / inv
            if not 0.5 * hh > reach[i]:
                beta[i] = min(beta[i], _limit1(hh, gx * stx[i] + gy * sty[i], 0.5))
            if not 0.5 * hh > reach[j]:
                beta[j] = min(beta[j], _limit1(hh, -gx * stx[j] + -gy * sty[j], 0.5))
    for i in range(n):
        bt = beta[i]
        for q in range(nl):
            dx = px[i] - obs_b[q, 0]
            dy = py[i] - obs_b[q, 1]
            d2 = dx * dx + dy * dy
            far_o = obs_b[q, 2] + d_obs + reach[i]
            if far_o > 0.0 and d2 > far_o * far_o * (1.0 + 1e-9):
                continue
            d = np.sqrt(d2)
            hh = d - obs_b[q, 2] - d_obs
            if hh > reach[i]:
                continue
            inv = max(d, _EPS)
            bt = min(bt, _limit1(hh, dx / inv * stx[i] + dy / inv * sty[i], 1.0))
        if use_ws:  # a side farther than the step allows the whole step (its limit is 1)
            h = px[i] - ws[0] - r_ws
            if not h > reach[i]:
                bt = min(bt, _limit1(h, stx[i], 1.0))
            h = ws[1] - r_ws - px[i]
            if not h > reach[i]:
                bt = min(bt, _limit1(h, -stx[i], 1.0))
            h = py[i] - ws[2] - r_ws
            if not h > reach[i]:
                bt = min(bt, _limit1(h, sty[i], 1.0))
            h = ws[3] - r_ws - py[i]
            if not h > reach[i]:
                bt = min(bt, _limit1(h, -sty[i], 1.0))
        beta[i] = bt
    nm = starts.shape[0]
    if nm < 2:
        return
    # the formation rule; a formation whose members all keep their whole step is left as it is (the
    # rule would give them their smallest fraction, 1)
    short = False
    for i in range(n):
        short = short or beta[i] < 1.0
    if not short:
        return
    for m in range(nm):
        ax, ay, bx, by = 0.0, 0.0, 0.0, 0.0
        for i in range(starts[m], starts[m] + counts[m]):
            ax += px[i]
            ay += py[i]
            bx += px[i] + beta[i] * stx[i]
            by += py[i] + beta[i] * sty[i]
        c0x[m], c0y[m], c1x[m], c1y[m] = ax / counts[m], ay / counts[m], bx / counts[m], by / counts[m]
    for m in range(nm):
        low = np.inf
        for i in range(starts[m], starts[m] + counts[m]):
            low = min(low, beta[i])
        if low == 1.0:
            continue
        worse = False
        for k in range(nm):
            if k == m:
                continue
            ex, ey = c0x[m] - c0x[k], c0y[m] - c0y[k]
            d0 = np.sqrt(ex * ex + ey * ey)
            if d0 <= 0.0:  # coincident centroids: no direction
                continue
            # its centroid's move may spend at most half of the margin toward the other (tangent bound)
            slope = (ex * (c1x[m] - c0x[m]) + ey * (c1y[m] - c0y[m])) / d0
            if slope < -0.5 * max(d0 - d_group, 0.0):
                worse = True
                break
        if worse:
            for i in range(starts[m], starts[m] + counts[m]):
                beta[i] = low


@njit(cache=True)
def advance_kernel(P, u, cth, sth, starts, counts, rx, ry, goals, obs, dt, mode, alpha, safe, ws, geo, wts, metrics,
                   out, ints, rms, gd, reward, at_goal):  # pragma: no cover - compiled
    """Euler step of every environment under the applied controls ``u (B, N, 2)`` (headings' cos and
    sin ``cth, sth (B, N)``), the projection ``mode`` (`PROJ_NONE`, `PROJ_KABSCH`, `PROJ_SAFE`, fraction
    ``alpha``) into ``out (B, N, 3)`` and, with ``metrics``, the step's metrics into ``ints (B, 4)`` (pair collisions,
    contacts, margin and group violations), ``rms, gd (B, M)`` (m), ``reward (B,)``, ``at_goal (B,)``.
    ``geo``: d_min, robot radius, d_safe, d_group, goal radius; ``wts``: the reward weights (formation,
    goal, pair, obstacle, control); ``safe``: as in `_safe_fractions_env`, ``ws``: the workspace."""
    n = P.shape[1]
    nm = starts.shape[0]
    nl = obs.shape[1]
    r_far = max(geo[1], geo[2])
    cx, cy, t0, t1, t2, t3 = np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm)
    sx, sy, px, py, stx, sty, beta, reach = (np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n),
                                             np.empty(n), np.empty(n), np.empty(n))
    for b in range(P.shape[0]):
        for i in range(n):
            v = u[b, i, 0]
            px[i] = P[b, i, 0] + v * cth[b, i] * dt
            py[i] = P[b, i, 1] + v * sth[b, i] * dt
            out[b, i, 2] = _wrap(P[b, i, 2] + u[b, i, 1] * dt)
        # the Kabsch projection moves every robot a fraction alpha toward its slot, which leaves the fit
        # (centroids, rotation, slots) unchanged: the metrics below reuse it; where the safe-state
        # projection shortened a step, the metrics refit after it (elsewhere it is the Kabsch one)
        _fit(px, py, rx, ry, starts, counts, cx, cy, sx, sy)
        short = False
        if mode == PROJ_KABSCH:
            for i in range(n):
                px[i] += alpha * (sx[i] - px[i])
                py[i] += alpha * (sy[i] - py[i])
        elif mode == PROJ_SAFE:
            for i in range(n):
                stx[i] = alpha * (sx[i] - px[i])
                sty[i] = alpha * (sy[i] - py[i])
            _safe_fractions_env(px, py, stx, sty, obs[b], ws, safe, starts, counts, beta, reach, t0, t1, t2, t3)
            for i in range(n):
                f = beta[i] * alpha
                px[i] += f * (sx[i] - px[i])
                py[i] += f * (sy[i] - py[i])
                short = short or beta[i] < 1.0
        for i in range(n):
            out[b, i, 0], out[b, i, 1] = px[i], py[i]
        if not metrics:
            continue
        if short:
            _fit(px, py, rx, ry, starts, counts, cx, cy, sx, sy)
        # every per-step metric at the new poses (formctl.metrics.step_metrics)
        pairs, contacts, margin, groups = 0, 0, 0, 0
        dmin2 = geo[0] * geo[0]
        effort = 0.0
        for i in range(n):
            effort += u[b, i, 0] * u[b, i, 0] + u[b, i, 1] * u[b, i, 1]
            for j in range(i + 1, n):
                ex, ey = px[i] - px[j], py[i] - py[j]
                if ex * ex + ey * ey < dmin2:
                    pairs += 1
            for k in range(nl):
                ex, ey = px[i] - obs[b, k, 0], py[i] - obs[b, k, 1]
                d2 = ex * ex + ey * ey
                far = obs[b, k, 2] + r_far
                if d2 > far * far * (1.0 + 1e-9):
                    continue
                d = np.sqrt(d2)
                if d < obs[b, k, 2] + geo[1]:
                    contacts += 1
                if d < obs[b, k, 2] + geo[2]:
                    margin += 1
        err_sq, goal_sum, home = 0.0, 0.0, True
        for m in range(nm):
            acc = 0.0
            for i in range(starts[m], starts[m] + counts[m]):
                ex, ey = px[i] - sx[i], py[i] - sy[i]
                acc += ex * ex + ey * ey
            rms[b, m] = np.sqrt(acc / counts[m])
            err_sq += rms[b, m] * rms[b, m]
            tx, ty = cx[m] - goals[b, m, 0], cy[m] - goals[b, m, 1]
            gd[b, m] = np.sqrt(tx * tx + ty * ty)
            goal_sum += gd[b, m]
            home = home and gd[b, m] <= geo[4]
            for k in range(m + 1, nm):
                ex, ey = cx[m] - cx[k], cy[m] - cy[k]
                if np.sqrt(ex * ex + ey * ey) < geo[3]:
                    groups += 1
        ints[b, 0], ints[b, 1], ints[b, 2], ints[b, 3] = pairs, contacts, margin, groups
        reward[b] = -(wts[0] * err_sq + wts[1] * goal_sum + wts[2] * pairs + wts[3] * margin + wts[4] * effort)
        at_goal[b] = home
