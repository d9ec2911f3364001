"""Model mismatch beyond the paper: actuator gain and bias, and wheel slip (numpy only).

The controller plans with the nominal unicycle; `MismatchPlant` is the true system it then
drives. Compensating such unmodelled dynamics is what a residual policy is for.

``v_true = (1 - s) * (gain_v * v + bias_v)``, ``omega_true = gain_omega * omega + bias_omega``,
with a slip fraction ``s ~ U(0, slip)`` drawn per robot and per step, and the paper's Gaussian
disturbance added afterwards when given. Velocities are then clipped to the input bounds
(actuators saturate).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from formctl.dynamics import OMEGA, GaussianDisturbance, V, clip_controls, unicycle_step, wrap_angle
from formctl.errors import ConfigError

__all__ = ["Mismatch", "MismatchPlant", "BatchMismatchPlant", "parse_mismatch"]


@dataclass(frozen=True)
class Mismatch:
    """Actuator and wheel mismatch parameters.

    Attributes
    ----------
    gain_v, gain_omega : float
        Multiplicative actuator gains (1 = nominal).
    bias_v : float
        Additive speed bias, m/s.
    bias_omega : float
        Additive turn-rate bias, rad/s.
    slip : float
        Largest fraction of forward speed lost to wheel slip per step, in [0, 1).
    """

    gain_v: float = 1.0
    gain_omega: float = 1.0
    bias_v: float = 0.0
    bias_omega: float = 0.0
    slip: float = 0.0

    def __post_init__(self) -> None:
        for name in ("gain_v", "gain_omega"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"mismatch.{name}: must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.slip < 1.0:
            raise ConfigError(f"mismatch.slip: must be in [0, 1), got {self.slip}")

    @property
    def nominal(self) -> bool:
        """True when the mismatch changes nothing."""
        return self == Mismatch()

    def as_dict(self) -> dict[str, float]:
        """Plain dict (for result files)."""
        return asdict(self)


def parse_mismatch(text: str | None) -> Mismatch:
    """Parse ``"gain_v=0.8,bias_omega=0.1,slip=0.2"`` (the ``--mismatch`` flag); ``None`` is nominal.

    Raises
    ------
    ConfigError
        For an unknown key or a value that is not a number.
    """
    if not text:
        return Mismatch()
    known = set(Mismatch.__dataclass_fields__)
    kwargs: dict[str, float] = {}
    for item in text.split(","):
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise ConfigError(f"--mismatch: {item!r} is not KEY=VALUE with KEY one of {', '.join(sorted(known))}")
        try:
            kwargs[key] = float(val)
        except ValueError:
            raise ConfigError(f"--mismatch: {key} = {val!r} is not a number") from None
    return Mismatch(**kwargs)


def _uniform(rng: np.random.Generator | list[np.random.Generator], shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(rng, np.random.Generator):
        return rng.random(shape)
    return np.stack([g.random(shape[1:]) for g in rng])


@dataclass(frozen=True)
class MismatchPlant:
    """A `formctl.pipeline.Plant` whose actuators and wheels differ from the model.

    Parameters
    ----------
    mismatch : Mismatch
    disturbance : GaussianDisturbance or None
        The paper's additive disturbance, applied after the mismatched step.
    """

    mismatch: Mismatch = Mismatch()
    disturbance: GaussianDisturbance | None = None

    def step(self, poses: np.ndarray, controls: np.ndarray, world, rng) -> np.ndarray:  # noqa: ANN001
        """Next poses ``(B, N, 3)`` under the mismatched actuators."""
        m = self.mismatch
        u = np.array(controls, dtype=float)
        u[..., V] = m.gain_v * u[..., V] + m.bias_v
        u[..., OMEGA] = m.gain_omega * u[..., OMEGA] + m.bias_omega
        if m.slip > 0:
            u[..., V] *= 1.0 - m.slip * _uniform(rng, u.shape[:-1])
        u = clip_controls(u, world.v_max, world.omega_max)
        nxt = unicycle_step(poses, u, world.dt)
        if self.disturbance is not None:
            nxt += self.disturbance.sample(rng, poses.shape)
            nxt[..., 2] = wrap_angle(nxt[..., 2])
        return nxt


@dataclass(frozen=True)
class BatchMismatchPlant:
    """A `MismatchPlant` whose mismatch and disturbance differ per environment (domain randomisation).

    Environment ``b`` is driven exactly as ``MismatchPlant(Mismatch(*dynamics[b, :5]),
    GaussianDisturbance() if dynamics[b, 5] else None)`` would drive it alone: it draws its
    slip (when its slip bound is > 0) and then its disturbance (when on) from its own generator,
    so its stream depends neither on the batch it runs in nor on the other environments.

    Parameters
    ----------
    dynamics : ndarray, shape (B, 6)
        Per environment: ``gain_v, gain_omega`` (-), ``bias_v`` (m/s), ``bias_omega`` (rad/s),
        ``slip`` (fraction) and ``noise`` (1 = the disturbance is on), see
        `formctl.rl.mixture.DYNAMICS_FIELDS`.
    disturbance : GaussianDisturbance
        The disturbance of the environments whose ``noise`` is on.
    """

    dynamics: np.ndarray
    disturbance: GaussianDisturbance = field(default_factory=GaussianDisturbance)

    def step(self, poses: np.ndarray, controls: np.ndarray, world, rng) -> np.ndarray:  # noqa: ANN001
        """Next poses ``(B, N, 3)``; ``rng`` is one generator per environment."""
        d = np.asarray(self.dynamics, float)
        if d.shape != (poses.shape[0], 6):
            raise ConfigError(f"BatchMismatchPlant: dynamics must be (B, 6) = ({poses.shape[0]}, 6), got {d.shape}")
        u = np.array(controls, dtype=float)
        u[..., V] = d[:, 0, None] * u[..., V] + d[:, 2, None]
        u[..., OMEGA] = d[:, 1, None] * u[..., OMEGA] + d[:, 3, None]
        rngs = [rng] * poses.shape[0] if isinstance(rng, np.random.Generator) else list(rng)
        slip = [b for b in range(poses.shape[0]) if d[b, 4] > 0]
        for b in slip:
            u[b, :, V] *= 1.0 - d[b, 4] * rngs[b].random(u.shape[1])
        u = clip_controls(u, world.v_max, world.omega_max)
        nxt = unicycle_step(poses, u, world.dt)
        for b in range(poses.shape[0]):
            if d[b, 5]:
                nxt[b] += self.disturbance.sample([rngs[b]], poses[b : b + 1].shape)[0]
                nxt[b, :, 2] = wrap_angle(nxt[b, :, 2])
        return nxt
