"""Compiled kernels of the block-sparse central filter: cell lists, culled rows, interaction blocks.

`culled_rows_kernel` writes, for every environment, only the rows of `central_rows` that are
*needed* (not implied by the speed box ``|v| <= v_max``), in a flat sparse form, and labels the
connected components of the graph those rows induce on the robots. A row can be needed only if
its barrier is below ``vmax * sum|A| / gamma``, and ``sum|A| <= 2 dt`` for a robot pair or a
formation pair (``dt`` for an obstacle or a workspace side), so candidates come from a cell list
with that reach; the kept rows are then tested exactly as the dense kernel tests them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["neighbour_pairs", "culled_rows_kernel"]

_EPS = 1e-12


@njit(cache=True)
def neighbour_pairs(px, py, cutoff, out_i, out_j):  # pragma: no cover - compiled
    """Pairs ``i < j`` of points closer than ``cutoff`` through a cell list; writes ``out_i``,
    ``out_j`` and returns their count, or ``-1`` when they do not fit (then retry larger)."""
    n = px.shape[0]
    if n < 2:
        return 0
    xmin, xmax, ymin, ymax = px.min(), px.max(), py.min(), py.max()
    cs = max(cutoff, 1e-9)
    nx = int((xmax - xmin) / cs) + 1
    ny = int((ymax - ymin) / cs) + 1
    while nx * ny > 4 * n + 16:  # at most O(n) cells: coarser cells for very sparse points
        cs *= 2.0
        nx = int((xmax - xmin) / cs) + 1
        ny = int((ymax - ymin) / cs) + 1
    cell = np.empty(n, dtype=np.int64)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for i in range(n):
        c = min(int((px[i] - xmin) / cs), nx - 1) + nx * min(int((py[i] - ymin) / cs), ny - 1)
        cell[i] = c
        start[c + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    c2 = cutoff * cutoff
    k = 0
    cap = out_i.shape[0]
    for i in range(n):
        cx, cy = cell[i] % nx, cell[i] // nx
        for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
            for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
                c = gx + nx * gy
                for t in range(start[c], start[c + 1]):
                    j = order[t]
                    if j <= i:
                        continue
                    dx, dy = px[i] - px[j], py[i] - py[j]
                    if dx * dx + dy * dy < c2:
                        if k >= cap:
                            return -1
                        out_i[k] = i
                        out_j[k] = j
                        k += 1
    return k


@njit(cache=True)
def _find(parent, i):  # pragma: no cover - compiled
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True)
def _union(parent, i, j):  # pragma: no cover - compiled
    a, b = _find(parent, i), _find(parent, j)
    if a != b:
        if a < b:
            parent[b] = a
        else:
            parent[a] = b


@njit(cache=True)
def _push(k, kind, hk, gamma, vmax, cols, vals, nv, v_env, e, row_env, row_kind, row_h, row_margin,
          row_ptr, col, val):  # pragma: no cover - compiled
    """Append one row when it is needed; returns ``(rows, nnz)`` after it, or ``(-1, -1)`` when full."""
    r, z = k
    tot = 0.0
    lhs = 0.0
    for t in range(nv):
        tot += abs(vals[t])
        lhs += vals[t] * v_env[cols[t]]
    bk = -gamma * hk
    if not (-vmax * tot < bk):
        return r, z
    if r >= row_env.shape[0] or z + nv > col.shape[0]:
        return -1, -1
    row_env[r] = e
    row_kind[r] = kind
    row_h[r] = hk
    row_margin[r] = lhs - bk
    row_ptr[r] = z
    for t in range(nv):
        col[z + t] = cols[t]
        val[z + t] = vals[t]
    return r + 1, z + nv


@njit(cache=True)
def culled_rows_kernel(x, y, th, v, obs, group, counts, first, ws, dt, gamma, d_pair, d_obs, d_group, r_ws, use_ws,
                       vmax, row_env, row_kind, row_h, row_margin, row_ptr, col, val, comp, pair_i, pair_j):
    # pragma: no cover - compiled
    """Needed rows of every environment of ``x, y, th, v (B, N)`` in sparse form, and blocks.

    Writes per row its environment, kind (0 pair, 1 obstacle, 2 formation pair, 3 workspace),
    barrier ``h``, margin ``A v - b`` and the start of its entries in ``col``/``val`` (robot index,
    coefficient; ``row_ptr`` closes with the total), and per robot ``comp (B, N)`` the smallest
    robot index of its block. Returns the row count, or ``-1`` when a buffer is too small."""
    nb, n = x.shape
    nl = obs.shape[1]
    m = counts.shape[0]
    move = dt * vmax / gamma
    reach2 = d_pair + 2.0 * move * (1.0 + 1e-9) + 1e-9
    reach1 = move * (1.0 + 1e-9) + 1e-9
    reach_g = d_group + 2.0 * move * (1.0 + 1e-9) + 1e-9
    c = np.empty(n)
    s = np.empty(n)
    cols = np.empty(n, dtype=np.int64)
    vals = np.empty(n)
    parent = np.empty(n, dtype=np.int64)
    link = np.zeros(m, dtype=np.bool_)
    k = (0, 0)
    for b in range(nb):
        for i in range(n):
            c[i] = np.cos(th[b, i])
            s[i] = np.sin(th[b, i])
            parent[i] = i
        link[:] = False
        vb = v[b]
        npairs = neighbour_pairs(x[b], y[b], reach2, pair_i, pair_j)
        if npairs < 0:
            return -1
        for p in range(npairs):
            i, j = pair_i[p], pair_j[p]
            dx = x[b, i] - x[b, j]
            dy = y[b, i] - y[b, j]
            d = np.sqrt(dx * dx + dy * dy)
            inv = 1.0 / max(d, _EPS)
            gx, gy = dx * inv, dy * inv
            cols[0], vals[0] = i, dt * (gx * c[i] + gy * s[i])
            cols[1], vals[1] = j, -dt * (gx * c[j] + gy * s[j])
            r0 = k[0]
            k = _push(k, 0, d - d_pair, gamma, vmax, cols, vals, 2, vb, b, row_env, row_kind, row_h, row_margin,
                      row_ptr, col, val)
            if k[0] < 0:
                return -1
            if k[0] > r0:
                _union(parent, i, j)
        for i in range(n):
            for q in range(nl):
                dx = x[b, i] - obs[b, q, 0]
                dy = y[b, i] - obs[b, q, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d - obs[b, q, 2] - d_obs >= reach1:
                    continue
                inv = 1.0 / max(d, _EPS)
                cols[0], vals[0] = i, dt * (dx * inv * c[i] + dy * inv * s[i])
                k = _push(k, 1, d - obs[b, q, 2] - d_obs, gamma, vmax, cols, vals, 1, vb, b, row_env, row_kind,
                          row_h, row_margin, row_ptr, col, val)
                if k[0] < 0:
                    return -1
        if m > 1:
            cx = np.zeros(m)
            cy = np.zeros(m)
            for i in range(n):
                cx[group[i]] += x[b, i]
                cy[group[i]] += y[b, i]
            for g in range(m):
                cx[g] /= counts[g]
                cy[g] /= counts[g]
            gi = np.empty(m * (m - 1) // 2 if m < 64 else 64 * m, dtype=np.int64)
            gj = np.empty(gi.shape[0], dtype=np.int64)
            ng = neighbour_pairs(cx, cy, reach_g, gi, gj)
            if ng < 0:
                return -1
            for p in range(ng):
                ga, gb = gi[p], gj[p]
                dx = cx[ga] - cx[gb]
                dy = cy[ga] - cy[gb]
                d = np.sqrt(dx * dx + dy * dy)
                inv = 1.0 / max(d, _EPS)
                gx, gy = dx * inv, dy * inv
                nv = 0
                lo, hi = min(ga, gb), max(ga, gb)
                for gg, sg in ((lo, 1.0 if lo == ga else -1.0), (hi, 1.0 if hi == ga else -1.0)):
                    for i in range(first[gg], first[gg] + int(counts[gg])):
                        cols[nv] = i
                        vals[nv] = sg * dt * (gx * c[i] + gy * s[i]) / counts[gg]
                        nv += 1
                r0 = k[0]
                k = _push(k, 2, d - d_group, gamma, vmax, cols, vals, nv, vb, b, row_env, row_kind, row_h,
                          row_margin, row_ptr, col, val)
                if k[0] < 0:
                    return -1
                if k[0] > r0:
                    link[ga] = True
                    link[gb] = True
                    _union(parent, first[ga], first[gb])
            for i in range(n):
                if link[group[i]]:
                    _union(parent, i, first[group[i]])
        if use_ws:
            for i in range(n):
                hs = (x[b, i] - ws[0] - r_ws, ws[1] - r_ws - x[b, i], y[b, i] - ws[2] - r_ws, ws[3] - r_ws - y[b, i])
                As = (dt * c[i], -dt * c[i], dt * s[i], -dt * s[i])
                for q in range(4):
                    if hs[q] >= reach1:
                        continue
                    cols[0], vals[0] = i, As[q]
                    k = _push(k, 3, hs[q], gamma, vmax, cols, vals, 1, vb, b, row_env, row_kind, row_h,
                              row_margin, row_ptr, col, val)
                    if k[0] < 0:
                        return -1
        for i in range(n):
            comp[b, i] = _find(parent, i)
    row_ptr[k[0]] = k[1]
    return k[0]


@njit(cache=True)
def _limit1(h, slope, share):  # pragma: no cover - compiled
    """`formctl.safety.projection._limit` of one barrier, the same arithmetic."""
    room = share * max(h, 0.0)
    if slope < 0.0:
        t = room / -slope
        if np.isnan(t):
            return 0.0
        return min(max(t, 0.0), 1.0)
    return 1.0


@njit(cache=True)
def safe_fraction_kernel(x, y, sx, sy, obs, ws, d_pair, d_obs, r_ws, use_ws, beta):  # pragma: no cover - compiled
    """`formctl.safety.projection.safe_step_fraction` compiled: ``beta (B, N)`` for the planar steps
    ``sx, sy (B, N)``. A pair is skipped when half its barrier exceeds the step (its limit is 1)."""
    nb, n = x.shape
    nl = obs.shape[1]
    for b in range(nb):
        for i in range(n):
            reach = np.sqrt(sx[b, i] * sx[b, i] + sy[b, i] * sy[b, i]) * (1.0 + 1e-9) + 1e-12
            bt = 1.0
            for j in range(n):
                if j == i:
                    continue
                dx = x[b, i] - x[b, j]
                dy = y[b, i] - y[b, j]
                d = np.sqrt(dx * dx + dy * dy)
                hh = d - d_pair
                if 0.5 * hh > reach:
                    continue
                inv = max(d, _EPS)
                bt = min(bt, _limit1(hh, dx / inv * sx[b, i] + dy / inv * sy[b, i], 0.5))
            for q in range(nl):
                dx = x[b, i] - obs[b, q, 0]
                dy = y[b, i] - obs[b, q, 1]
                d = np.sqrt(dx * dx + dy * dy)
                hh = d - obs[b, q, 2] - d_obs
                if hh > reach:
                    continue
                inv = max(d, _EPS)
                bt = min(bt, _limit1(hh, dx / inv * sx[b, i] + dy / inv * sy[b, i], 1.0))
            if use_ws:
                bt = min(bt, _limit1(x[b, i] - ws[0] - r_ws, sx[b, i], 1.0))
                bt = min(bt, _limit1(ws[1] - r_ws - x[b, i], -sx[b, i], 1.0))
                bt = min(bt, _limit1(y[b, i] - ws[2] - r_ws, sy[b, i], 1.0))
                bt = min(bt, _limit1(ws[3] - r_ws - y[b, i], -sy[b, i], 1.0))
            beta[b, i] = bt


@njit(cache=True)
def uniform_group_kernel(x, y, sx, sy, starts, counts, d_group, beta):  # pragma: no cover - compiled
    """The formation rule of `SafeKabschProjection.fractions`, in place on ``beta (B, N)``: a formation
    whose centroid, moved by the shortened steps ``beta * (sx, sy)``, spends more than half of a
    centroid barrier's margin toward another formation (``g . dc < -max(h0, 0) / 2``, ``g`` the unit
    vector from the other centroid, ``dc`` its own centroid's move) takes its members' smallest
    ``beta`` for all of them (a uniform step keeps its centroid). Both halves together keep the
    barrier: the distance is convex, so ``d1 >= d0 + g . (dc_m - dc_k) >= d0 - max(h0, 0)``."""
    nb = x.shape[0]
    nm = starts.shape[0]
    c0x, c0y, c1x, c1y = np.empty(nm), np.empty(nm), np.empty(nm), np.empty(nm)
    for b in range(nb):
        for m in range(nm):
            ax, ay, bx, by = 0.0, 0.0, 0.0, 0.0
            for i in range(starts[m], starts[m] + counts[m]):
                ax += x[b, i]
                ay += y[b, i]
                bx += x[b, i] + beta[b, i] * sx[b, i]
                by += y[b, i] + beta[b, i] * sy[b, i]
            c0x[m], c0y[m], c1x[m], c1y[m] = ax / counts[m], ay / counts[m], bx / counts[m], by / counts[m]
        for m in range(nm):
            worse = False
            for k in range(nm):
                if k == m:
                    continue
                ex, ey = c0x[m] - c0x[k], c0y[m] - c0y[k]
                d0 = np.sqrt(ex * ex + ey * ey)
                if d0 <= 0.0:  # coincident centroids: no direction (the numpy reference's zero gradient)
                    continue
                slope = (ex * (c1x[m] - c0x[m]) + ey * (c1y[m] - c0y[m])) / d0
                if slope < -0.5 * max(d0 - d_group, 0.0):
                    worse = True
                    break
            if worse:
                low = np.inf
                for i in range(starts[m], starts[m] + counts[m]):
                    low = min(low, beta[b, i])
                for i in range(starts[m], starts[m] + counts[m]):
                    beta[b, i] = low
