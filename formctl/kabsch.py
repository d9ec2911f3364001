"""Closed-form 2D Kabsch alignment, formation error (Eq. 4) and the rigid projection.

In 2D the optimal rotation aligning centred template offsets ``r_i`` to centred positions
``q_i`` is the angle ``atan2(sum r_i x q_i, sum r_i . q_i)``; no SVD is needed. All
functions are vectorised over a leading batch axis and over formations (a robot-to-formation
``group`` index), with no Python loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formctl._kernels import kabsch_contiguous
from formctl.errors import ConfigError
from formctl.formations import FormationSet

__all__ = [
    "KabschFit",
    "centroids",
    "kabsch_align",
    "kabsch_align_numpy",
    "formation_error",
    "kabsch_project",
    "validate_alpha",
    "KabschProjection",
]


def centroids(positions: np.ndarray, formations: FormationSet) -> np.ndarray:
    """Per-formation centroids.

    Parameters
    ----------
    positions : ndarray, shape (B, N, 2) or (B, N, 3)
        Robot positions (only x, y are used), metres.
    formations : FormationSet

    Returns
    -------
    ndarray, shape (B, M, 2)
    """
    if formations.starts is not None:  # contiguous groups: a segmented sum is much cheaper than einsum
        return np.add.reduceat(positions[..., :2], formations.starts, axis=-2) / formations.counts[:, None]
    return np.einsum("...nk,nm->...mk", positions[..., :2], formations.onehot) / formations.counts[:, None]


@dataclass(frozen=True)
class KabschFit:
    """Optimal rigid alignment of every formation's template to the robots.

    Attributes
    ----------
    angle : ndarray, shape (B, M)
        Rotation of each template, radians.
    centroid : ndarray, shape (B, M, 2)
        Translation (the robots' centroid), metres.
    slots : ndarray, shape (B, N, 2)
        Aligned slot of every robot, ``R_m r_i + t_m``, metres.
    """

    angle: np.ndarray
    centroid: np.ndarray
    slots: np.ndarray


def _group_sum(values: np.ndarray, formations: FormationSet) -> np.ndarray:
    """Sum ``(B, N)`` per-robot values over each formation, ``(B, M)``."""
    if formations.starts is not None:
        return np.add.reduceat(values, formations.starts, axis=-1)
    return values @ formations.onehot


def kabsch_align(positions: np.ndarray, formations: FormationSet) -> KabschFit:
    """Fit each formation's template to ``positions`` ``(B, N, 2|3)`` (m) in closed form.

    ``formations`` gives the templates and the robot-to-formation ``group``. Formations stored
    contiguously (the usual case) use the compiled twin `formctl._kernels.kabsch_contiguous`;
    `kabsch_align_numpy` is the vectorised reference, and a test keeps the two equal.
    """
    if formations.starts is not None and positions.ndim == 3:
        angle, c, slots = kabsch_contiguous(positions[..., 0], positions[..., 1], formations.offsets,
                                            formations.starts, formations.counts.astype(np.int64))
        return KabschFit(angle=angle, centroid=c, slots=slots)
    return kabsch_align_numpy(positions, formations)


def kabsch_align_numpy(positions: np.ndarray, formations: FormationSet) -> KabschFit:
    """The numpy reference of `kabsch_align` for ``positions`` ``(..., N, 2|3)`` and any ``formations``."""
    g = formations.group
    c = centroids(positions, formations)
    qx = positions[..., 0] - c[..., g, 0]
    qy = positions[..., 1] - c[..., g, 1]
    rx, ry = formations.offsets[:, 0], formations.offsets[:, 1]
    angle = np.arctan2(_group_sum(rx * qy - ry * qx, formations), _group_sum(rx * qx + ry * qy, formations))
    ca, sa = np.cos(angle)[..., g], np.sin(angle)[..., g]
    slots = np.empty(positions.shape[:-1] + (2,))
    slots[..., 0] = ca * rx - sa * ry + c[..., g, 0]
    slots[..., 1] = sa * rx + ca * ry + c[..., g, 1]
    return KabschFit(angle=angle, centroid=c, slots=slots)


def formation_error(positions: np.ndarray, formations: FormationSet, fit: KabschFit | None = None) -> np.ndarray:
    """RMS distance of each formation to its Kabsch-aligned template, ``sqrt(e_m)`` of Eq. (4).

    ``positions`` is ``(B, N, 2|3)`` in metres, ``formations`` the templates; ``fit``, when given,
    is the `KabschFit` of these positions (saves recomputing it).

    Returns
    -------
    ndarray, shape (B, M)
        Metres.
    """
    fit = kabsch_align(positions, formations) if fit is None else fit
    dx = positions[..., 0] - fit.slots[..., 0]
    dy = positions[..., 1] - fit.slots[..., 1]
    sq = dx * dx + dy * dy
    return np.sqrt(_group_sum(sq, formations) / formations.counts)


def kabsch_project(poses: np.ndarray, formations: FormationSet, alpha: float) -> np.ndarray:
    """Move each robot a fraction ``alpha`` toward its aligned slot (headings unchanged).

    The optimal alignment is invariant under this move, so the RMS formation error becomes
    exactly ``(1 - alpha)`` times what it was.

    Parameters
    ----------
    poses : ndarray, shape (B, N, 3)
    formations : FormationSet
    alpha : float
        In [0, 1].

    Returns
    -------
    ndarray, shape (B, N, 3)
    """
    fit = kabsch_align(poses, formations)
    out = poses.copy()
    out[..., :2] += alpha * (fit.slots - poses[..., :2])
    return out


def validate_alpha(alpha: float) -> float:
    """Return ``alpha`` as a float, refusing one outside [0, 1] with a `ConfigError` naming ``alpha``."""
    if not 0.0 <= float(alpha) <= 1.0:
        raise ConfigError(f"alpha: must be in [0, 1], got {alpha}")
    return float(alpha)


@dataclass(frozen=True)
class KabschProjection:
    """The paper's state projection stage (applied after the dynamics step).

    Parameters
    ----------
    alpha : float
        Fraction of the way to the aligned slot, in [0, 1] (paper: 0.8).
    """

    alpha: float = 0.8
    name: str = "state"

    def __post_init__(self) -> None:
        validate_alpha(self.alpha)

    def project(self, poses: np.ndarray, world) -> np.ndarray:  # noqa: ANN001 - World, avoid import cycle
        """Project ``(B, N, 3)`` poses of ``world``'s formations."""
        return kabsch_project(poses, world.formations, self.alpha)
