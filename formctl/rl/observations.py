"""The 18-value local observation of Section IV, as a pure batched numpy function.

Per robot ``i`` (in this order, see `FIELDS`):

====================  =====  =========================================================
field                 size   meaning
====================  =====  =========================================================
own pose              3      ``x, y`` (m) and ``theta`` (rad) in the world frame
teammates             4      two nearest robots of the same formation, relative
                             position in the robot's body frame (m), nearest first
centroid to goal      2      formation centroid -> goal vector, body frame (m)
obstacles             9      three nearest obstacles: relative centre in the body
                             frame (m) and radius (m), nearest (by clearance) first
====================  =====  =========================================================

Relative vectors are expressed in the robot's body frame because the action ``(v, omega)``
is a body-frame quantity; the paper does not say which frame it uses. Missing entries
(a formation of two robots, fewer than three obstacles) are filled with `FAR` metres straight
ahead and radius 0, i.e. "nothing nearby". Every value is clipped to `observation_bounds`,
so an observation always lies in its declared space.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numba import njit

from formctl.dynamics import THETA, X, Y
from formctl.kabsch import centroids

__all__ = [
    "OBS_DIM", "FIELDS", "FAR", "N_TEAMMATES", "N_OBSTACLES", "local_observations", "local_observations_reference",
    "observation_bounds", "OBS_SCALE",
]

N_TEAMMATES = 2
N_OBSTACLES = 3
OBS_DIM = 3 + 2 * N_TEAMMATES + 2 + 3 * N_OBSTACLES
#: Name -> slice of the last axis.
FIELDS = {
    "pose": slice(0, 3),
    "teammates": slice(3, 3 + 2 * N_TEAMMATES),
    "goal": slice(3 + 2 * N_TEAMMATES, 5 + 2 * N_TEAMMATES),
    "obstacles": slice(5 + 2 * N_TEAMMATES, OBS_DIM),
}
#: Distance used for absent teammates/obstacles and as the clip range of relative vectors, m.
FAR = 30.0
#: Fixed input scaling used by the networks (metres / 10, radians / pi): keeps inputs O(1).
OBS_SCALE = np.concatenate(
    [[0.1, 0.1, 1.0 / np.pi], np.full(2 * N_TEAMMATES + 2, 0.1), np.tile([0.1, 0.1, 1.0], N_OBSTACLES)]
).astype(np.float32)


def observation_bounds(workspace: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds ``(18,)`` float32 of the observation for a workspace ``(4,)`` m.

    Own position is bounded by the workspace grown by `FAR` on every side (robots may leave the
    workspace); relative vectors by ``+-FAR``; radii by ``[0, FAR]``; the heading by ``[-pi, pi]``.
    """
    xmin, xmax, ymin, ymax = np.asarray(workspace, float)
    lo = np.full(OBS_DIM, -FAR)
    hi = np.full(OBS_DIM, FAR)
    lo[:3] = [xmin - FAR, ymin - FAR, -np.pi]
    hi[:3] = [xmax + FAR, ymax + FAR, np.pi]
    radius = np.arange(FIELDS["obstacles"].start + 2, OBS_DIM, 3)
    lo[radius] = 0.0
    return lo.astype(np.float32), hi.astype(np.float32)


def _to_body(vec: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Rotate world-frame vectors ``(B, N, K, 2)`` into each robot's body frame."""
    out = np.empty_like(vec)
    out[..., 0] = cos[..., None] * vec[..., 0] + sin[..., None] * vec[..., 1]
    out[..., 1] = -sin[..., None] * vec[..., 0] + cos[..., None] * vec[..., 1]
    return out


def local_observations_reference(poses: np.ndarray, world) -> np.ndarray:  # noqa: ANN001 - World (duck-typed)
    """`local_observations` in plain numpy: the reference the compiled one equals bit for bit.

    ``poses`` ``(B, N, 3)`` and ``world`` as there; returns ``(B, N, 18)`` float32.
    """
    poses = np.asarray(poses, dtype=float)
    b, n = poses.shape[:2]
    fs = world.formations
    p = poses[..., [X, Y]]
    th = poses[..., THETA]
    cos, sin = np.cos(th), np.sin(th)
    out = np.empty((b, n, OBS_DIM))
    out[..., FIELDS["pose"]] = poses

    # Teammates: nearest robots of the same formation (self and other formations masked out).
    rel = p[:, None, :, :] - p[:, :, None, :]  # (B, N, N, 2): j relative to i
    d = np.sqrt((rel**2).sum(-1))
    d = np.where(fs.group[:, None] == fs.group[None, :], d, np.inf)
    d[:, np.arange(n), np.arange(n)] = np.inf
    k = min(N_TEAMMATES, n)
    idx = np.argsort(d, axis=-1, kind="stable")[..., :k]
    mates = np.take_along_axis(rel, idx[..., None], axis=2)
    present = np.isfinite(np.take_along_axis(d, idx, axis=-1))
    team = np.zeros((b, n, N_TEAMMATES, 2))
    team[..., 0] = FAR
    team[:, :, :k] = np.where(present[..., None], _to_body(mates, cos, sin), team[:, :, :k])
    out[..., FIELDS["teammates"]] = team.reshape(b, n, -1)

    to_goal = (world.goals - centroids(p, fs))[:, fs.group]  # (B, N, 2)
    out[..., FIELDS["goal"]] = _to_body(to_goal[:, :, None, :], cos, sin)[:, :, 0]

    obs = np.zeros((b, n, N_OBSTACLES, 3))
    obs[..., 0] = FAR
    n_obst = world.obstacles.shape[1]
    if n_obst:
        orel = world.obstacles[:, None, :, :2] - p[:, :, None, :]  # (B, N, L, 2)
        radius = np.broadcast_to(world.obstacles[:, None, :, 2], orel.shape[:-1])
        clearance = np.sqrt((orel**2).sum(-1)) - radius
        k = min(N_OBSTACLES, n_obst)
        idx = np.argsort(clearance, axis=-1, kind="stable")[..., :k]
        obs[:, :, :k, :2] = _to_body(np.take_along_axis(orel, idx[..., None], axis=2), cos, sin)
        obs[:, :, :k, 2] = np.take_along_axis(radius, idx, axis=-1)
    out[..., FIELDS["obstacles"]] = obs.reshape(b, n, -1)
    lo, hi = observation_bounds(world.workspace)
    return np.clip(out, lo, hi).astype(np.float32)


@njit(cache=True)
def _observe(x, y, th, cos, sin, group, to_goal, obst, lo, hi, far, out):  # pragma: no cover - compiled
    # The same arithmetic, in the same order, as `local_observations_reference` (so the result is
    # bit-identical); selections keep the reference's stable order: ties go to the lower index.
    nb, n = x.shape
    nl = obst.shape[1]
    k_obs = min(3, nl)
    for b in range(nb):
        for i in range(n):
            c, s_ = cos[b, i], sin[b, i]
            row = out[b, i]
            row[0] = x[b, i]
            row[1] = y[b, i]
            row[2] = th[b, i]
            j1, j2 = -1, -1
            d1, d2 = np.inf, np.inf
            for j in range(n):
                if j == i or group[j] != group[i]:
                    continue
                rx = x[b, j] - x[b, i]
                ry = y[b, j] - y[b, i]
                d = np.sqrt(rx * rx + ry * ry)
                if d < d1:
                    j2, d2 = j1, d1
                    j1, d1 = j, d
                elif d < d2:
                    j2, d2 = j, d
            for slot in range(2):
                j = j1 if slot == 0 else j2
                if j >= 0:
                    rx = x[b, j] - x[b, i]
                    ry = y[b, j] - y[b, i]
                    row[3 + 2 * slot] = c * rx + s_ * ry
                    row[4 + 2 * slot] = -s_ * rx + c * ry
                else:
                    row[3 + 2 * slot] = far
                    row[4 + 2 * slot] = 0.0
            gx = to_goal[b, i, 0]
            gy = to_goal[b, i, 1]
            row[7] = c * gx + s_ * gy
            row[8] = -s_ * gx + c * gy
            best = np.full(3, -1)
            bestc = np.full(3, np.inf)
            for m in range(nl):
                ox = obst[b, m, 0] - x[b, i]
                oy = obst[b, m, 1] - y[b, i]
                cl = np.sqrt(ox * ox + oy * oy) - obst[b, m, 2]
                for q in range(k_obs):
                    if cl < bestc[q]:
                        for r in range(k_obs - 1, q, -1):
                            bestc[r] = bestc[r - 1]
                            best[r] = best[r - 1]
                        bestc[q] = cl
                        best[q] = m
                        break
            for q in range(3):
                base = 9 + 3 * q
                m = best[q]
                if m >= 0:
                    ox = obst[b, m, 0] - x[b, i]
                    oy = obst[b, m, 1] - y[b, i]
                    row[base] = c * ox + s_ * oy
                    row[base + 1] = -s_ * ox + c * oy
                    row[base + 2] = obst[b, m, 2]
                else:
                    row[base] = far
                    row[base + 1] = 0.0
                    row[base + 2] = 0.0
            for f in range(row.shape[0]):
                row[f] = min(max(row[f], lo[f]), hi[f])


@lru_cache(maxsize=32)
def _bounds64(workspace: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """`observation_bounds` as float64, once per workspace (the compiled kernel clips to them)."""
    lo, hi = observation_bounds(np.array(workspace))
    lo, hi = lo.astype(np.float64), hi.astype(np.float64)
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def local_observations(poses: np.ndarray, world) -> np.ndarray:  # noqa: ANN001 - World (duck-typed)
    """The local observation of every robot (compiled; equal bit for bit to `local_observations_reference`).

    Parameters
    ----------
    poses : ndarray, shape (B, N, 3)
        ``[x, y, theta]`` (m, rad).
    world : World
        Supplies formations, goals ``(B, M, 2)``, obstacles ``(B, L, 3)`` and the workspace.

    Returns
    -------
    ndarray, shape (B, N, 18), float32
        See the module docstring for the layout.
    """
    poses = np.asarray(poses, dtype=float)
    b, n = poses.shape[:2]
    fs = world.formations
    p = poses[..., [X, Y]]
    th = np.ascontiguousarray(poses[..., THETA])
    # cos, sin and the centroids stay in numpy: its SIMD cos/sin may round differently from the
    # compiled ones, and the reference uses numpy's.
    to_goal = np.ascontiguousarray((world.goals - centroids(p, fs))[:, fs.group])
    lo, hi = _bounds64(tuple(float(v) for v in world.workspace))
    out = np.empty((b, n, OBS_DIM))
    _observe(np.ascontiguousarray(p[..., 0]), np.ascontiguousarray(p[..., 1]), th, np.cos(th), np.sin(th),
             fs.group.astype(np.int64), to_goal, np.ascontiguousarray(world.obstacles, dtype=np.float64),
             lo, hi, FAR, out)
    return out.astype(np.float32)
