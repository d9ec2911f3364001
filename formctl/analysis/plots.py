"""Trajectory figures from saved episodes (never by re-running)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

__all__ = ["plot_trajectories", "formation_outline"]

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def formation_outline(points: np.ndarray) -> np.ndarray:
    """Outline of one formation's ``(n, 2)`` positions: the convex hull (or the points for n < 3)."""
    if len(points) < 3:
        return points
    try:
        return points[ConvexHull(points).vertices]
    except Exception:  # collinear robots
        return points


def plot_trajectories(
    episode: Mapping[str, np.ndarray], path: str | Path, *, every_s: float = 5.0, title: str | None = None
) -> Path:
    """Draw an episode (the `.npz` contents) to a PNG.

    Obstacles with their safety margin (dashed), goals with the goal radius, every robot's
    path coloured by formation, and each formation's outline every ``every_s`` seconds.

    Returns
    -------
    Path
        The PNG written.
    """
    poses, group = episode["poses"], episode["group"]
    dt = float(episode["dt"])
    xmin, xmax, ymin, ymax = episode["workspace"]
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    for x, y, r in episode["obstacles"]:
        ax.add_patch(Circle((x, y), r, color="0.35"))
        ax.add_patch(Circle((x, y), r + float(episode["d_safe"]), fill=False, ls="--", color="0.5"))
    stride = max(1, int(round(every_s / dt)))
    frames = list(range(0, len(poses), stride))
    if frames[-1] != len(poses) - 1:
        frames.append(len(poses) - 1)
    for m in range(int(group.max()) + 1):
        col = COLORS[m % len(COLORS)]
        idx = np.flatnonzero(group == m)
        gx, gy = episode["goals"][m]
        ax.add_patch(Circle((gx, gy), float(episode["goal_radius"]), fill=False, color=col, lw=2))
        ax.plot(gx, gy, marker="*", ms=14, color=col, mec="k")
        for i in idx:
            ax.plot(poses[:, i, 0], poses[:, i, 1], color=col, lw=0.8, alpha=0.7)
        for k in frames:
            pts = formation_outline(poses[k, idx, :2])
            ax.add_patch(Polygon(pts, closed=True, fill=False, color=col, lw=1.2, alpha=0.4 + 0.6 * k / max(frames[-1], 1)))
            ax.plot(poses[k, idx, 0], poses[k, idx, 1], "o", color=col, ms=3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    k_last = len(poses) - 1
    ax.set_title(title or f"{k_last} steps ({k_last * dt:.1f} s); outlines every {stride * dt:.0f} s")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
