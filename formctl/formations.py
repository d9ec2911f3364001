"""Rigid formation templates and formation sets.

A template is an ``(n, 2)`` array of slot offsets in the formation frame (metres), centred
on its centroid. A `FormationSet` concatenates several templates and gives every robot a
``group`` index, so that all per-formation operations are vectorised over robots.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from formctl.errors import ConfigError

__all__ = ["SHAPES", "template", "min_pairwise_distance", "validate_template", "FormationSet"]

#: Built-in shapes at scale 1: triangle and square of side 1.2 m; X is a centre robot plus a
#: square of side 1.6 m (DESIGN.md defaults).
SHAPES: tuple[str, ...] = ("triangle", "square", "x")


def _centre(points: np.ndarray) -> np.ndarray:
    return points - points.mean(axis=0)


def template(shape: str | Sequence[Sequence[float]], scale: float = 1.0) -> np.ndarray:
    """Return a centred template, ``(n, 2)`` in metres.

    Parameters
    ----------
    shape : str or sequence of (x, y)
        ``"triangle"``, ``"square"``, ``"x"``, or explicit offsets (then centred).
    scale : float
        Multiplies every offset (dimensionless).
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ConfigError(f"scale must be a positive number, got {scale!r}")
    if isinstance(shape, str):
        key = shape.lower()
        if key == "triangle":
            s = 1.2
            pts = np.array([[0.0, s / np.sqrt(3.0)], [-s / 2, -s / (2 * np.sqrt(3.0))], [s / 2, -s / (2 * np.sqrt(3.0))]])
        elif key == "square":
            h = 0.6
            pts = np.array([[h, h], [-h, h], [-h, -h], [h, -h]])
        elif key == "x":
            h = 0.8
            pts = np.array([[0.0, 0.0], [h, h], [-h, h], [-h, -h], [h, -h]])
        else:
            raise ConfigError(f"unknown shape {shape!r}; expected one of {', '.join(SHAPES)} or explicit offsets")
    else:
        pts = np.asarray(shape, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
            raise ConfigError(f"offsets must be a list of [x, y] pairs, got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise ConfigError("offsets contain a non-finite value")
    return _centre(pts) * scale


def min_pairwise_distance(points: np.ndarray) -> float:
    """Smallest distance between two rows of ``points`` ``(n, 2)`` (inf for n < 2), metres."""
    if len(points) < 2:
        return float("inf")
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    d[np.diag_indices(len(points))] = np.inf
    return float(d.min())


def validate_template(offsets: np.ndarray, d_min: float, name: str = "template") -> None:
    """Refuse a template (``offsets`` ``(n, 2)``, m) whose robots are closer than ``d_min`` metres.

    ``name`` labels the template in the error message.

    Raises
    ------
    ConfigError
        Naming the formation and the two offending slots.
    """
    n = len(offsets)
    if n < 2:
        return
    d = np.linalg.norm(offsets[:, None, :] - offsets[None, :, :], axis=-1)
    d[np.diag_indices(n)] = np.inf
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if d[i, j] < 1e-6:
        raise ConfigError(f"{name}: slots {min(i, j)} and {max(i, j)} coincide (two robots on one spot)")
    if d[i, j] < d_min:
        raise ConfigError(
            f"{name}: slots {min(i, j)} and {max(i, j)} are {d[i, j]:.3f} m apart, closer than d_min = {d_min} m"
        )


@dataclass(frozen=True)
class FormationSet:
    """Several rigid templates stacked into one robot index.

    Attributes
    ----------
    offsets : ndarray, shape (N, 2)
        Slot offset of every robot in its formation frame, metres (each formation centred).
    group : ndarray of int, shape (N,)
        Formation index of every robot, 0..M-1, robots of one formation contiguous.
    names : tuple of str
        One name per formation.
    """

    offsets: np.ndarray
    group: np.ndarray
    names: tuple[str, ...]
    onehot: np.ndarray = field(init=False, repr=False)
    counts: np.ndarray = field(init=False, repr=False)
    starts: np.ndarray | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = len(self.names)
        onehot = np.zeros((len(self.group), m))
        onehot[np.arange(len(self.group)), self.group] = 1.0
        object.__setattr__(self, "onehot", onehot)
        object.__setattr__(self, "counts", onehot.sum(axis=0))
        # first robot of each formation when every formation's robots are contiguous and ordered
        ordered = bool(np.all(np.diff(self.group) >= 0)) and set(self.group.tolist()) == set(range(m))
        starts = np.searchsorted(self.group, np.arange(m)) if ordered else None
        object.__setattr__(self, "starts", starts)

    @classmethod
    def from_templates(cls, templates: Sequence[np.ndarray], names: Sequence[str] | None = None) -> FormationSet:
        """Stack templates (each ``(n_m, 2)``, centred) into one set."""
        names = tuple(names) if names is not None else tuple(f"formation{m}" for m in range(len(templates)))
        offsets = np.concatenate([np.asarray(t, float) for t in templates], axis=0)
        group = np.concatenate([np.full(len(t), m, dtype=np.int64) for m, t in enumerate(templates)])
        return cls(offsets=offsets, group=group, names=names)

    @property
    def n_robots(self) -> int:
        """Number of robots N."""
        return len(self.group)

    @property
    def n_formations(self) -> int:
        """Number of formations M."""
        return len(self.names)

    def radius(self) -> np.ndarray:
        """Largest slot distance from the centroid per formation, ``(M,)`` metres."""
        r = np.linalg.norm(self.offsets, axis=1)
        out = np.zeros(self.n_formations)
        np.maximum.at(out, self.group, r)
        return out
