"""Centroid path planning of the virtual structure: visibility graphs around inflated obstacles.

Every formation's centroid follows a shortest path on the visibility graph of the obstacles
inflated by the formation's radius and a margin (polygons of ``sides`` vertices), found with
scipy's Dijkstra; `follow_paths` advances a carrot along it. Segment-obstacle tests are compiled
(`formctl.guidance._vs_kernels`) and culled; ``dense=True`` keeps the all-pairs reference.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy.sparse.csgraph import shortest_path

from formctl.guidance._vs_kernels import segment_clear_kernel
from formctl.world import World

__all__ = ["inflated_radii", "segment_clear", "plan_paths", "follow_paths", "points_along", "replan_one"]

def inflated_radii(world: World, margin: float) -> np.ndarray:
    """Obstacle radius plus formation radius, d_safe and ``margin``, ``(B, M, L)`` metres."""
    rho = world.formations.radius()
    return world.obstacles[:, None, :, 2] + rho[None, :, None] + world.d_safe + margin


def _segment_clear(a: np.ndarray, b: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """``(P, P)`` bool: segment ``a_i -> b_j`` keeps every circle's centre at least its radius away.

    The dense numpy reference (``(P, P, L, 2)`` temporaries); the planner uses `segment_clear`,
    which computes the same booleans compiled, with culling."""
    d = b[None, :, :] - a[:, None, :]
    ll = (d**2).sum(-1)
    rel = centres[None, None, :, :] - a[:, None, None, :]
    t = np.clip((rel * d[:, :, None, :]).sum(-1) / np.maximum(ll, 1e-12)[..., None], 0.0, 1.0)
    closest = a[:, None, None, :] + t[..., None] * d[:, :, None, :]
    dist = np.linalg.norm(closest - centres[None, None], axis=-1)
    return (dist >= radii).all(-1)


def segment_clear(a: np.ndarray, b: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """`_segment_clear` compiled: the same ``(len(a), len(b))`` booleans, the same arithmetic, but a
    circle is only tested against a segment whose bounding box it reaches (others are clear of
    it by more than 1e-6 m), so no ``(P, P, L, 2)`` temporaries."""
    out = np.empty((len(a), len(b)), dtype=np.bool_)
    segment_clear_kernel(np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float),
                         np.ascontiguousarray(centres, dtype=float), np.ascontiguousarray(radii, dtype=float), out)
    return out


def _plan_one(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray, box: np.ndarray,
              sides: int, cache: dict | None = None, clear_fn=None) -> np.ndarray | None:
    """Shortest visibility-graph path ``(W, 2)`` from ``start`` to ``goal`` around circles (None: no path).

    The obstacle vertices and their mutual visibility depend only on the (possibly shrunk) radii
    and the box, so formations of the same size in one environment share them through
    ``cache``; only the start's and the goal's edges are tested per formation. ``clear_fn`` is
    `segment_clear` (default) or the dense reference `_segment_clear` (same booleans).
    """
    clear_fn = segment_clear if clear_fn is None else clear_fn
    # A start or goal inside an inflated circle shrinks that circle so the search still runs.
    radii = np.minimum(radii, np.linalg.norm(centres - start, axis=1) - 1e-3)
    radii = np.minimum(radii, np.linalg.norm(centres - goal, axis=1) - 1e-3)
    radii = np.maximum(radii, 0.0)
    key = (radii.tobytes(), box.tobytes())
    if cache is not None and key in cache:
        verts, vv_clear, vv_len = cache[key]
    else:
        ang = 2 * np.pi * np.arange(sides) / sides
        ring = np.stack([np.cos(ang), np.sin(ang)], -1)
        # Vertices of a circumscribed polygon: edges between neighbours stay outside the circle.
        verts = (centres[:, None, :] + (radii / np.cos(np.pi / sides) * 1.001)[:, None, None] * ring[None]).reshape(-1, 2)
        inside = (np.linalg.norm(verts[:, None] - centres[None], axis=-1) < radii[None]).any(-1)
        out = (verts[:, 0] < box[0]) | (verts[:, 0] > box[1]) | (verts[:, 1] < box[2]) | (verts[:, 1] > box[3])
        verts = verts[~(inside | out)]
        vv_clear = clear_fn(verts, verts, centres, radii * (1 - 1e-6))
        vv_len = np.linalg.norm(verts[:, None] - verts[None], axis=-1)
        if cache is not None:
            cache[key] = (verts, vv_clear, vv_len)
    ends = np.stack([start, goal])
    pts = np.concatenate([ends, verts])
    p = len(pts)
    clear = np.empty((p, p), dtype=bool)
    length = np.empty((p, p))
    clear[:2] = clear_fn(ends, pts, centres, radii * (1 - 1e-6))
    clear[2:, :2] = clear_fn(verts, ends, centres, radii * (1 - 1e-6))
    clear[2:, 2:] = vv_clear
    length[:2] = np.linalg.norm(ends[:, None] - pts[None], axis=-1)
    length[2:, :2] = np.linalg.norm(verts[:, None] - ends[None], axis=-1)
    length[2:, 2:] = vv_len
    graph = np.where(clear, length, 0.0)
    dist, pred = shortest_path(graph, method="D", directed=False, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        return None
    node, order = 1, [1]
    while node != 0:
        node = pred[node]
        order.append(node)
    return pts[order[::-1]]


def _plan_or_straight(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, discs: Iterable[np.ndarray],
                      box: np.ndarray, sides: int, cache: dict | None = None, clear_fn=None) -> np.ndarray:
    """The first `_plan_one` path around ``discs`` (obstacle radii, tried in order), else the straight segment."""
    for radii in discs:
        path = _plan_one(start, goal, centres, radii, box, sides, cache, clear_fn)
        if path is not None:
            return path
    return np.stack([start, goal])


#: Fractions of the inflation (formation radius + d_safe + margin) kept around each obstacle when
#: the planner finds no path with the full one: clutter can close every passage to a formation's
#: bounding disc that its robots, tracking their slots, still pass (the filter certifies them).
SHRINK = (1.0, 0.6, 0.3, 0.0)


def plan_paths(world: World, start: np.ndarray, margin: float = 0.35, sides: int = 16, dense: bool = False) -> np.ndarray:
    """Plan every formation's centroid path around the inflated obstacles.

    Where no path clears the full inflation, the inflation shrinks (`SHRINK`) until one does; with
    none even around the bare obstacles, the path is the straight segment to the goal.

    Parameters
    ----------
    world : World
    start : ndarray, shape (B, M, 2)
        Start centroids, m.
    margin : float
        Clearance beyond formation radius + d_safe, m.
    sides : int
        Vertices of the polygon around each obstacle.
    dense : bool
        Use the dense reference visibility test (`_segment_clear`) and no sharing between
        formations (the planner before culling; the same paths, for benchmarks and tests).

    Returns
    -------
    ndarray, shape (B, M, W, 2)
        Waypoints from the start to the goal, padded with the goal.
    """
    radii = inflated_radii(world, margin)
    rho = world.formations.radius()
    xmin, xmax, ymin, ymax = world.workspace
    paths = []
    for b in range(world.batch):  # one small graph search per environment and formation
        row = []
        cache: dict | None = None if dense else {}
        for m in range(world.formations.n_formations):
            pad = rho[m] + 0.2
            box = np.array([xmin + pad, xmax - pad, ymin + pad, ymax - pad])
            edge = world.obstacles[b, :, 2]
            discs = (edge + keep * (radii[b, m] - edge) for keep in SHRINK)
            row.append(_plan_or_straight(start[b, m], world.goals[b, m], world.obstacles[b, :, :2], discs, box, sides,
                                         cache, _segment_clear if dense else segment_clear))
        paths.append(row)
    w = max(len(p) for row in paths for p in row)
    out = np.empty((world.batch, world.formations.n_formations, w, 2))
    for b, row in enumerate(paths):
        for m, p in enumerate(row):
            out[b, m, : len(p)] = p
            out[b, m, len(p) :] = p[-1]
    return out


def follow_paths(
    centroid: np.ndarray, paths: np.ndarray, arclength: np.ndarray, progress: np.ndarray, carrot: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pure pursuit along the planned paths.

    Parameters
    ----------
    centroid : ndarray, shape (B, M, 2)
    paths : ndarray, shape (B, M, W, 2)
    arclength : ndarray, shape (B, M, W)
    progress : ndarray, shape (B, M)
        Arc length reached so far, m.
    carrot : float
        Look-ahead along the path, m.

    Returns
    -------
    target : ndarray, shape (B, M, 2)
        The carrot point, m.
    progress : ndarray, shape (B, M)
        Updated arc length (non-decreasing), m.
    remaining : ndarray, shape (B, M)
        Path length left from the progress point plus the distance back to it, m.
    """
    a, b = paths[..., :-1, :], paths[..., 1:, :]
    seg = b - a
    ll = np.maximum((seg**2).sum(-1), 1e-12)
    t = np.clip(((centroid[..., None, :] - a) * seg).sum(-1) / ll, 0.0, 1.0)
    foot = a + t[..., None] * seg
    dist = np.linalg.norm(centroid[..., None, :] - foot, axis=-1)
    k = np.argmin(dist, axis=-1)
    s_here = np.take_along_axis(arclength[..., :-1] + t * np.sqrt(ll), k[..., None], -1)[..., 0]
    progress = np.maximum(progress, s_here)
    total = arclength[..., -1]
    pts = points_along(paths, arclength, np.stack([progress, progress + carrot], -1))
    here, target = pts[..., 0, :], pts[..., 1, :]
    # Remaining = the path left from the progress point plus the way back to it (not to the
    # nearest segment: a body pushed back along its path must not count as arrived).
    gap = np.linalg.norm(centroid - here, axis=-1)
    return target, progress, total - progress + gap


def points_along(paths: np.ndarray, arclength: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s`` ``(B, M, H)`` along ``paths`` ``(B, M, W, 2)``, ``(B, M, H, 2)`` m.

    Arc lengths beyond the path's ends are clamped to them.
    """
    s = np.clip(s, 0.0, arclength[..., -1:])
    j = np.clip((arclength[..., None, 1:] <= s[..., None]).sum(-1), 0, paths.shape[-2] - 2)
    s0 = np.take_along_axis(arclength, j, -1)
    p0 = np.take_along_axis(paths, j[..., None], -2)
    p1 = np.take_along_axis(paths, (j + 1)[..., None], -2)
    seg = np.linalg.norm(p1 - p0, axis=-1)
    frac = np.clip((s - s0) / np.maximum(seg, 1e-12), 0.0, 1.0)
    return p0 + frac[..., None] * (p1 - p0)


def replan_one(world: World, b: int, m: int, start: np.ndarray, margin: float, sides: int = 16) -> np.ndarray:
    """Path ``(W, 2)`` of formation ``m`` of environment ``b`` from ``start`` to its goal (`plan_paths` for one).

    As in `plan_paths`, where no path goes around the inflated discs (``start`` inside one, say,
    after a disturbance) narrower passages are tried, and then the straight line to the goal:
    there is always a path.
    """
    rho = world.formations.radius()[m]
    xmin, xmax, ymin, ymax = world.workspace
    pad = rho + 0.2
    box = np.array([xmin + pad, xmax - pad, ymin + pad, ymax - pad])
    edge, radii = world.obstacles[b, :, 2], inflated_radii(world, margin)[b, m]
    discs = (radii if keep == 1.0 else edge + keep * (radii - edge) for keep in SHRINK)  # the full discs exactly first
    return _plan_or_straight(start, world.goals[b, m], world.obstacles[b, :, :2], discs, box, sides)
