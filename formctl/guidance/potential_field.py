"""The paper's guidance law: goal attraction, obstacle repulsion and separation.

Formation-agnostic: every robot of formation m is attracted along the direction from its
formation's centroid to the formation's goal (so a rigid formation translates as a whole),
repelled by obstacles within an influence distance of the obstacle margin (Khatib's
potential), by robots closer than a separation distance, and by other formations whose
centroids come within ``d_group + group_influence``. The sum is a desired planar velocity
that a unicycle follows with ``v = |v_des| cos(e)`` and ``omega = k_heading * e``, ``e``
being the heading error. No per-shape code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from formctl._kernels import field_velocity
from formctl.dynamics import THETA, check_poses, wrap_angle
from formctl.kabsch import centroids
from formctl.world import World

__all__ = ["PotentialFieldGains", "PotentialFieldGuidance", "desired_velocity_to_unicycle"]


@dataclass(frozen=True)
class PotentialFieldGains:
    """Gains of the paper's guidance law (the paper lists none; these are ours).

    Attributes
    ----------
    cruise_speed : float
        Attraction speed far from the goal, m/s.
    slow_radius : float
        Within this distance of the goal the attraction falls linearly to zero, m.
    k_obstacle : float
        Repulsion gain, m^3/s (Khatib: ``k (1/h - 1/h0) / h^2`` with clearance ``h``).
    obstacle_influence : float
        ``h0``: clearance beyond the margin at which repulsion starts, m.
    k_separation : float
        Robot-robot repulsion gain, m^3/s.
    separation_distance : float
        Robots closer than this repel each other, m.
    k_group : float
        Formation-formation repulsion gain, m/s per m of intrusion.
    group_influence : float
        Extra distance beyond d_group at which formations start to repel, m.
    k_heading : float
        Heading-error gain, 1/s.
    """

    cruise_speed: float = 1.0
    slow_radius: float = 1.5
    k_obstacle: float = 0.6
    obstacle_influence: float = 1.5
    k_separation: float = 0.05
    separation_distance: float = 0.6
    k_group: float = 0.8
    group_influence: float = 1.0
    k_heading: float = 3.0


def desired_velocity_to_unicycle(
    v_des: np.ndarray, poses: np.ndarray, k_heading: float, v_max: float, omega_max: float
) -> np.ndarray:
    """Turn desired planar velocities ``(B, N, 2)`` (m/s) into unicycle controls ``(B, N, 2)``."""
    speed = np.sqrt(v_des[..., 0] ** 2 + v_des[..., 1] ** 2)
    err = wrap_angle(np.arctan2(v_des[..., 1], v_des[..., 0]) - poses[..., THETA])
    err = np.where(speed > 1e-9, err, 0.0)
    u = np.empty(poses.shape[:-1] + (2,))
    u[..., 0] = np.clip(speed * np.cos(err), -v_max, v_max)
    u[..., 1] = np.clip(k_heading * err, -omega_max, omega_max)
    return u


@dataclass(frozen=True)
class PotentialFieldGuidance:
    """The paper's guidance law as a stateless `Guidance` stage.

    Parameters
    ----------
    gains : PotentialFieldGains
    """

    gains: PotentialFieldGains = PotentialFieldGains()
    name: str = "paper"
    #: ``command`` needs no state: the clearance shield may run it as its backup (`formctl.builder.make_gate`).
    stateless: ClassVar[bool] = True

    def reset(self, world: World, poses: np.ndarray) -> None:
        """Stateless: returns ``None`` (after checking ``poses``)."""
        check_poses(poses, world)
        return None

    def desired_velocity(self, poses: np.ndarray, world: World) -> np.ndarray:
        """Desired planar velocity of every robot, ``(B, N, 2)`` m/s."""
        g = self.gains
        fs = world.formations
        c = centroids(poses, fs)
        vx, vy = field_velocity(
            poses[..., 0], poses[..., 1], fs.group, c, world.goals, g.cruise_speed, g.slow_radius, world.obstacles,
            world.d_safe, g.k_obstacle, g.obstacle_influence, g.k_separation, g.separation_distance,
            g.k_group, world.d_group + g.group_influence,
        )
        return np.stack([vx, vy], axis=-1)

    def command(self, poses: np.ndarray, world: World, state: None) -> tuple[np.ndarray, None]:
        """Proposed controls ``(B, N, 2)``."""
        poses = check_poses(poses, world)
        v = self.desired_velocity(poses, world)
        return desired_velocity_to_unicycle(v, poses, self.gains.k_heading, world.v_max, world.omega_max), None
