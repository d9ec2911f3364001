"""Compiled closed form of the NMPC body problem (`formctl.guidance.nmpc_body.BodyNmpc.solve_free`)."""

from __future__ import annotations

from numba import njit

__all__ = ["free_plan"]


@njit(cache=True)
def free_plan(p, gmat, s, c, w, h, n_obs, n_oth, dt, v_body, r_v, r_d, w_obs_slack, w_oth_slack, stride,
              gap_rows, obs_slack_rows, oth_slack_rows, v, x, lam):  # pragma: no cover - compiled
    """Minimiser of the body problem's cost with every constraint dropped, if it is feasible.

    Fills the plan ``v (H, 2)``, the decision vector ``x`` and the multipliers ``lam`` and returns
    its cost; returns -1.0 (and leaves them partly written) when a speed, box, obstacle or
    separation constraint would be violated or touched (1e-6 margins). Layouts as in `BodyNmpc`.
    """
    margin = 1e-6
    z0x, z0y, lvx, lvy = p[0], p[1], p[2], p[3]
    ref = p[4 : 4 + 2 * h]
    at = 4 + 2 * h
    obs = p[at : at + 3 * n_obs]
    at += 3 * n_obs
    oth = p[at : at + 2 * h * n_oth]
    nb = p.shape[0]
    bx0, bx1, by0, by1, d_sep = p[nb - 5], p[nb - 4], p[nb - 3], p[nb - 2], p[nb - 1]
    vmax2 = v_body * v_body - margin
    px, py = z0x, z0y
    cost = 0.0
    px_prev_v, py_prev_v = lvx, lvy
    for k in range(h):
        ax = -s[k] * z0x + c[k] * lvx
        ay = -s[k] * z0y + c[k] * lvy
        for j in range(h):
            ax += gmat[k, j] * ref[2 * j]
            ay += gmat[k, j] * ref[2 * j + 1]
        if ax * ax + ay * ay > vmax2:
            return -1.0
        v[k, 0], v[k, 1] = ax, ay
        px += dt * ax
        py += dt * ay
        if px < bx0 + margin or px > bx1 - margin or py < by0 + margin or py > by1 - margin:
            return -1.0
        for j in range(n_obs):
            ex, ey, rr = px - obs[3 * j], py - obs[3 * j + 1], obs[3 * j + 2] + margin
            if ex * ex + ey * ey < rr * rr:
                return -1.0
        for n in range(n_oth):
            q = 2 * (n * h + k)
            ex, ey, rr = px - oth[q], py - oth[q + 1], d_sep + margin
            if ex * ex + ey * ey < rr * rr:
                return -1.0
        # decision vector: stage k holds x_k = [p_k, v_{k-1}] and u_k = [v_k, slacks (0)]
        base = k * stride
        x[base], x[base + 1] = px - dt * ax, py - dt * ay
        x[base + 2], x[base + 3] = px_prev_v, py_prev_v
        x[base + 4], x[base + 5] = ax, ay
        ex, ey = px - ref[2 * k], py - ref[2 * k + 1]
        dx, dy = ax - px_prev_v, ay - py_prev_v
        cost += w[k] * (ex * ex + ey * ey) + r_v * (ax * ax + ay * ay) + r_d * (dx * dx + dy * dy)
        px_prev_v, py_prev_v = ax, ay
    base = h * stride
    x[base], x[base + 1], x[base + 2], x[base + 3] = px, py, px_prev_v, py_prev_v
    # multipliers (casadi's sign, grad f + J' lam = 0): dynamics backward from mu_H = 0
    for i in range(lam.shape[0]):
        lam[i] = 0.0
    mpx, mpy = 0.0, 0.0
    for k in range(h - 1, -1, -1):  # mu_k = [mu_p, mu_w]: mu_0 on the initial-state rows, mu_k on stage k-1's gaps
        pkx, pky = x[(k + 1) * stride], x[(k + 1) * stride + 1]  # p_{k+1}
        mpx -= 2.0 * w[k] * (pkx - ref[2 * k])
        mpy -= 2.0 * w[k] * (pky - ref[2 * k + 1])
        last_x = lvx if k == 0 else v[k - 1, 0]
        last_y = lvy if k == 0 else v[k - 1, 1]
        mwx, mwy = 2.0 * r_d * (v[k, 0] - last_x), 2.0 * r_d * (v[k, 1] - last_y)
        if k == 0:
            lam[0], lam[1], lam[2], lam[3] = mpx, mpy, mwx, mwy
        else:
            r = 4 * (k - 1)
            lam[gap_rows[r]], lam[gap_rows[r + 1]], lam[gap_rows[r + 2]], lam[gap_rows[r + 3]] = mpx, mpy, mwx, mwy
    for i in range(obs_slack_rows.shape[0]):
        lam[obs_slack_rows[i]] = -w_obs_slack
    for i in range(oth_slack_rows.shape[0]):
        lam[oth_slack_rows[i]] = -w_oth_slack
    return cost
