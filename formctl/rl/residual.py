"""The learned residual as a pipeline `Corrector`, and safe loading of policy files.

``u = u_guide + lambda * residual(o)``: the corrector returns ``scale_action(pi(o))`` in
physical units; the gate ``lambda`` and everything after it (safety filter, clip, plant,
projection) are the pipeline's, so a `ResidualPolicy` works in `formctl.simulator.simulate`,
on the command line and from Python without any environment class.

Policy files are ``torch.save`` dicts of tensors and plain types only, loaded with
``torch.load(weights_only=True)``; a file that needs pickle, or that lacks the formctl
``format`` tag, is refused with `CheckpointError`.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch

from formctl.errors import CheckpointError
from formctl.io import atomic_write
from formctl.rl.actions import scale_action
from formctl.rl.observations import OBS_DIM, local_observations
from formctl.rl.td3 import Actor
from formctl.world import World

__all__ = [
    "ResidualPolicy",
    "POLICY_FORMAT",
    "CHECKPOINT_FORMAT",
    "save_policy",
    "load_checkpoint_file",
    "load_corrector",
    "load_shipped_td3",
    "load_shipped_ddpg",
    "load_shipped_td3_virtual",
    "shipped_path",
]

POLICY_FORMAT = "formctl-residual-policy"
CHECKPOINT_FORMAT = "formctl-training-checkpoint"
FORMAT_VERSION = 1


@dataclass
class ResidualPolicy:
    """A trained actor used as a `formctl.pipeline.Corrector`.

    Parameters
    ----------
    actor : Actor
        Maps each robot's 18-value observation to an action in [-1, 1].
    residual_scale : float
        Residual bound as a fraction of ``(v_max, omega_max)`` (as trained).
    name : str
    meta : dict
        Training provenance (algorithm, guidance, seed, ...).
    """

    actor: Actor
    residual_scale: float = 1.0
    name: str = "residual"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.actor.eval()

    def action(self, poses: np.ndarray, world: World) -> np.ndarray:
        """Policy actions ``(B, N, 2)`` in [-1, 1] (each robot from its own observation)."""
        obs = local_observations(poses, world)
        with torch.no_grad():
            return self.actor(torch.from_numpy(obs)).double().numpy()

    def residual(self, poses: np.ndarray, world: World, u_guide: np.ndarray) -> np.ndarray:
        """Residual ``(B, N, 2)`` in m/s and rad/s, bounded by ``residual_scale * (v_max, omega_max)``."""
        return scale_action(self.action(poses, world), world, self.residual_scale)

    def to_dict(self) -> dict[str, Any]:
        """The policy-file payload."""
        return {
            "format": POLICY_FORMAT, "version": FORMAT_VERSION, "actor": self.actor.state_dict(),
            "actor_kwargs": dict(self.actor.kwargs), "residual_scale": float(self.residual_scale),
            "name": self.name, "meta": self.meta,
        }


def save_policy(policy: ResidualPolicy, path: str | Path) -> None:
    """Write a small policy file atomically (loadable with ``torch.load(weights_only=True)``)."""
    with atomic_write(path) as fh:
        torch.save(policy.to_dict(), fh)


def load_checkpoint_file(path: str | Path) -> dict[str, Any]:
    """Load a formctl policy or training checkpoint with ``weights_only=True``.

    Raises
    ------
    CheckpointError
        Missing file, corrupt file, a file that would need pickle, or a file without the
        formctl format tag.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path}: refused, it needs pickle to load (only weights-only formctl checkpoints are accepted): "
            f"{str(exc).splitlines()[0]}"
        ) from None
    except Exception as exc:  # noqa: BLE001 - torch raises many types (KeyError, RuntimeError, ...) on junk
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {first})") from None
    if not isinstance(data, dict) or data.get("format") not in (POLICY_FORMAT, CHECKPOINT_FORMAT):
        raise CheckpointError(f"{path}: not a formctl checkpoint (no 'format' tag {POLICY_FORMAT!r})")
    if int(data.get("version", -1)) != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')!r}, this formctl reads {FORMAT_VERSION}")
    return data


def _policy_from(data: dict[str, Any], path: Path, name: str | None) -> ResidualPolicy:
    if data["format"] == POLICY_FORMAT:
        state, kwargs, scale, meta = data["actor"], data["actor_kwargs"], data["residual_scale"], data.get("meta", {})
        name = name or data.get("name", "residual")
    else:  # a training checkpoint: its current actor
        agent = data["agent"]
        hidden = tuple(data["config"]["algo"]["hidden"])
        state, kwargs = agent["actor"], {"obs_dim": OBS_DIM, "act_dim": 2, "hidden": list(hidden)}
        scale = float(data["config"]["env"]["residual_scale"])
        meta = {"algo": data["config"]["algo"]["algo"], "source": "training checkpoint"}
        name = name or f"residual-{meta['algo']}"
    try:
        actor = Actor(int(kwargs["obs_dim"]), int(kwargs["act_dim"]), tuple(kwargs["hidden"]))
        actor.load_state_dict(state)
    except (KeyError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"{path}: actor weights do not match their architecture ({exc})") from None
    return ResidualPolicy(actor, float(scale), name, dict(meta))


def load_corrector(path: str | Path, name: str | None = None) -> ResidualPolicy:
    """A `ResidualPolicy` from a policy file or a training ``checkpoint.pt``.

    Raises
    ------
    CheckpointError
        See `load_checkpoint_file`.
    """
    return _policy_from(load_checkpoint_file(path), Path(path), name)


def shipped_path(algo: str, version: str | None = None) -> Path:
    """Path of the policy shipped inside the package: ``td3``, ``ddpg`` or ``td3_virtual``.

    ``version="v1"`` gives the first shipped policies (trained on random scenarios only), which
    stay in the package and load by file (``--controller PATH``, `load_corrector`).
    """
    folder = resources.files("formctl") / "policies"
    if version is not None:
        folder = folder / version
    return Path(str(folder / f"residual_{algo}.pt"))


def load_shipped_td3() -> ResidualPolicy:
    """The shipped residual TD3 policy (trained over the paper's guidance law; see docs/rl.md)."""
    return load_corrector(shipped_path("td3"), name="residual-td3")


def load_shipped_ddpg() -> ResidualPolicy:
    """The shipped residual DDPG policy (trained over the paper's guidance law; see docs/rl.md)."""
    return load_corrector(shipped_path("ddpg"), name="residual-ddpg")


def load_shipped_td3_virtual() -> ResidualPolicy:
    """The shipped residual TD3 policy trained over the virtual-structure guidance (``--guidance virtual``)."""
    return load_corrector(shipped_path("td3_virtual"), name="residual-td3-virtual")
