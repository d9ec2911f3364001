"""Compiled (numba) kernels of the virtual-structure planner and its per-step neighbour terms."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["segment_clear_kernel"]


@njit(cache=True)
def segment_clear_kernel(a, b, centres, radii, out):  # pragma: no cover - compiled
    """``out[i, j]``: segment ``a_i -> b_j`` keeps every circle's centre at least its radius away.

    Per circle the arithmetic of the numpy reference (`_segment_clear`), in the same order; a
    circle more than 1e-6 m beyond the segment's bounding box is clear of it and skipped."""
    na, nb = a.shape[0], b.shape[0]
    nl = centres.shape[0]
    for i in range(na):
        ax, ay = a[i, 0], a[i, 1]
        for j in range(nb):
            dx = b[j, 0] - ax
            dy = b[j, 1] - ay
            den = max(dx * dx + dy * dy, 1e-12)
            x0, x1 = min(ax, b[j, 0]) - 1e-6, max(ax, b[j, 0]) + 1e-6
            y0, y1 = min(ay, b[j, 1]) - 1e-6, max(ay, b[j, 1]) + 1e-6
            ok = True
            for k in range(nl):
                cx, cy, r = centres[k, 0], centres[k, 1], radii[k]
                if cx + r < x0 or cx - r > x1 or cy + r < y0 or cy - r > y1:
                    continue
                rx = cx - ax
                ry = cy - ay
                t = (rx * dx + ry * dy) / den
                t = min(max(t, 0.0), 1.0)
                ex = (ax + t * dx) - cx
                ey = (ay + t * dy) - cy
                if not (np.sqrt(ex * ex + ey * ey) >= r):
                    ok = False
                    break
            out[i, j] = ok
