"""Episode files (`.npz`), `metrics.json`, and atomic writes.

The episode schema (docs/formats.md): ``poses (K+1, N, 3)``, ``controls (K, N, 2)``,
``group (N,)``, ``offsets (N, 2)``, ``goals (M, 2)``, ``obstacles (L, 3)``,
``workspace (4,)`` and the scalars ``dt``, ``d_min``, ``d_safe``, ``d_group``,
``robot_radius``, ``goal_radius``, ``alpha``, ``seed``; newer files also hold the
optional ``names`` (formation names, ``(M,)`` strings) and ``scenario`` (the scenario's name). The
whole format is described in docs/formats.md.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from formctl.errors import ConfigError
from formctl.formations import FormationSet
from formctl.world import World

__all__ = [
    "EPISODE_KEYS",
    "OPTIONAL_EPISODE_KEYS",
    "atomic_write",
    "atomic_write_text",
    "save_episode",
    "load_episode",
    "episode_world",
    "write_metrics",
    "read_metrics",
    "strict_json",
]

EPISODE_KEYS = (
    "poses", "controls", "group", "offsets", "goals", "obstacles", "workspace",
    "dt", "d_min", "d_safe", "d_group", "robot_radius", "goal_radius", "alpha", "seed",
)

#: Keys newer episode files carry and older ones may lack: formation names ``(M,)`` and scenario name.
OPTIONAL_EPISODE_KEYS = ("names", "scenario")


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Write ``path`` through a temporary file in the same folder, renamed into place on success.

    ``mode`` is the file mode of the temporary file (``"wb"`` or ``"w"``).

    A crash mid-write leaves the previous file untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Atomically write ``text`` to ``path``."""
    with atomic_write(path, "w") as fh:
        fh.write(text)


def save_episode(
    path: str | Path, poses: np.ndarray, controls: np.ndarray, world: World, *, env: int = 0, alpha: float, seed: int
) -> None:
    """Write one episode of ``world`` (environment ``env``) in the episode schema (docs/formats.md).

    Parameters
    ----------
    path : path
    poses : ndarray, shape (K+1, N, 3)
    controls : ndarray, shape (K, N, 2)
    world : World
    env : int
        Which environment of ``world`` supplies goals and obstacles.
    alpha : float
        Projection fraction (0 when the projection is off).
    seed : int
    """
    if poses.shape[0] != controls.shape[0] + 1:
        raise ValueError(f"poses has {poses.shape[0]} rows, need controls rows + 1 = {controls.shape[0] + 1}")
    data = {
        "poses": np.asarray(poses, float),
        "controls": np.asarray(controls, float),
        "group": world.formations.group.astype(np.int64),
        "offsets": world.formations.offsets,
        "goals": world.goals[env],
        "obstacles": world.obstacles[env],
        "workspace": world.workspace,
        "dt": np.float64(world.dt),
        "d_min": np.float64(world.d_min),
        "d_safe": np.float64(world.d_safe),
        "d_group": np.float64(world.d_group),
        "robot_radius": np.float64(world.robot_radius),
        "goal_radius": np.float64(world.goal_radius),
        "alpha": np.float64(alpha),
        "seed": np.int64(seed),
        "names": np.array(world.formations.names, dtype=str),
        "scenario": np.array(world.names[env] if world.names else "", dtype=str),
    }
    with atomic_write(path) as fh:
        np.savez_compressed(fh, **data)


def load_episode(path: str | Path) -> dict[str, np.ndarray]:
    """Read the episode file ``path``; refuses one that lacks a schema key (named in the error)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable episode file ({exc})") from None
    missing = [k for k in EPISODE_KEYS if k not in data]
    if missing:
        raise ConfigError(f"{path}: not a formctl episode, missing {', '.join(missing)}")
    return data


def episode_world(data: dict[str, np.ndarray], horizon: int | None = None) -> World:
    """A batch-1 `World` rebuilt from an episode file's contents ``data`` (``horizon`` defaults to K)."""
    group = data["group"].astype(np.int64)
    m = int(group.max()) + 1
    fs = FormationSet(offsets=data["offsets"], group=group, names=tuple(f"formation{i}" for i in range(m)))
    poses = data["poses"]
    return World(
        formations=fs,
        goals=data["goals"][None],
        obstacles=data["obstacles"].reshape(1, -1, 3),
        start=poses[:1],
        workspace=data["workspace"],
        dt=float(data["dt"]),
        horizon=int(horizon if horizon is not None else len(poses) - 1),
        goal_radius=float(data["goal_radius"]),
        v_max=float("inf"),
        omega_max=float("inf"),
        robot_radius=float(data["robot_radius"]),
        d_min=float(data["d_min"]),
        d_safe=float(data["d_safe"]),
        d_group=float(data["d_group"]),
    )


def write_metrics(path: str | Path, episodes: list[dict[str, Any]], extra: dict[str, Any] | None = None,
                  summarize: Callable[[list[dict[str, Any]]], dict[str, Any]] | None = None) -> dict[str, Any]:
    """Atomically write ``path`` (``metrics.json``): ``{"episodes": [...], "summary": {...}, **extra}``.

    ``summarize`` turns the episode list into the summary (default `formctl.metrics.summarize`).
    """
    from formctl.metrics import summarize as default_summarize

    doc = {"episodes": episodes, "summary": (summarize or default_summarize)(episodes)}
    if extra:
        doc.update(extra)
    doc = strict_json(doc)
    atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return doc


def read_metrics(path: str | Path) -> dict[str, Any]:
    """Read the ``metrics.json`` at ``path``; a truncated or foreign file is a `ConfigError` naming it."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable metrics.json ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("episodes"), list):
        raise ConfigError(f"{path}: not a formctl metrics.json (no episode list)")
    return doc


def strict_json(obj: Any) -> Any:
    """``obj`` as plain JSON values: numpy scalars and arrays unwrapped, NaN and infinities as None.

    ``json.dumps(strict_json(x), allow_nan=False)`` then always gives standard JSON.
    """
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
