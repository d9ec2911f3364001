"""Design of the slot-tracking gains: casadi linearisation, discrete LQR from the Riccati equation.

Every robot tracks its moving formation slot through a look-ahead point
``P = p + l [cos theta, sin theta]`` (feedback linearisation): with

    [v, omega] = M(theta)^-1 (r + w),   M^-1 = [[cos, sin], [-sin / l, cos / l]],

the point moves with the reference velocity ``r`` plus a correction ``w``. The discrete
error map (forward Euler, step ``dt``) of ``x = [e_x, e_y, theta]`` with
``e = P - P_ref`` (the reference point moving at ``r``) is `error_step`. Its Jacobians,
taken by casadi at an operating point (heading ``theta0``, reference speed along it), give
``A, B``; the position-error block is regulated by a discrete LQR (the DARE solved by
``scipy.linalg.solve_discrete_are``, as ``control.dlqr`` does; importing python-control would
cost every process that builds a virtual structure about a second), the heading being the zero dynamics of the look-ahead transform. The
closed loop is the discrete one: stable means every eigenvalue strictly inside the unit circle.

Weights follow Bryson's rule: ``Q = I / e_max^2`` (largest acceptable tracking error, m),
``R = I / w_max^2`` (largest correction speed, m/s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["TrackingDesign", "error_step", "linearize_tracking", "design_tracking_gains", "DEFAULT_DESIGN"]


def error_step(x: Any, w: Any, r: Any, dt: float, lookahead: float, lib: Any = np) -> Any:
    """One step of the look-ahead tracking error map.

    Parameters
    ----------
    x : array, shape (..., 3)
        ``[e_x, e_y, theta]``: look-ahead point error (m) and heading (rad).
    w : array, shape (..., 2)
        Correction of the look-ahead velocity, m/s.
    r : array, shape (..., 2)
        Reference velocity of the look-ahead point, m/s.
    dt, lookahead : float
        Step (s) and look-ahead distance ``l`` (m).
    lib : module
        ``numpy`` (batched arrays) or ``casadi`` (symbolic column vectors, no batch).

    Returns
    -------
    array, shape (..., 3)
        The next ``[e_x, e_y, theta]``.
    """
    if lib is np:
        ex, ey, th = x[..., 0], x[..., 1], x[..., 2]
        ux, uy = r[..., 0] + w[..., 0], r[..., 1] + w[..., 1]
        rx, ry = r[..., 0], r[..., 1]
    else:
        ex, ey, th = x[0], x[1], x[2]
        ux, uy = r[0] + w[0], r[1] + w[1]
        rx, ry = r[0], r[1]
    c, s = lib.cos(th), lib.sin(th)
    v = c * ux + s * uy
    om = (-s * ux + c * uy) / lookahead
    th1 = th + dt * om
    ex1 = ex + dt * v * c + lookahead * (lib.cos(th1) - c) - dt * rx
    ey1 = ey + dt * v * s + lookahead * (lib.sin(th1) - s) - dt * ry
    if lib is np:
        return np.stack([ex1, ey1, th1], axis=-1)
    return lib.vertcat(ex1, ey1, th1)


def linearize_tracking(
    dt: float, lookahead: float, theta0: float = 0.0, speed: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of `error_step` at ``e = 0, w = 0``, reference velocity ``speed`` along ``theta0``.

    Returns
    -------
    A : ndarray, shape (3, 3)
    B : ndarray, shape (3, 2)
    """
    import casadi as ca

    x = ca.SX.sym("x", 3)
    w = ca.SX.sym("w", 2)
    r = ca.DM([speed * np.cos(theta0), speed * np.sin(theta0)])
    f = error_step(x, w, r, dt, lookahead, lib=ca)
    jac = ca.Function("tracking_jacobians", [x, w], [ca.jacobian(f, x), ca.jacobian(f, w)])
    a, b = jac(ca.DM([0.0, 0.0, theta0]), ca.DM.zeros(2))
    return np.array(a), np.array(b)


@dataclass(frozen=True)
class TrackingDesign:
    """The result of `design_tracking_gains`.

    Attributes
    ----------
    A, B : ndarray, shapes (2, 2), (2, 2)
        Position-error block of the linearised discrete error map.
    K : ndarray, shape (2, 2)
        LQR gain: ``w = -K e`` (1/s after dividing by nothing: ``w`` in m/s, ``e`` in m).
    eigenvalues : ndarray of complex, shape (2,)
        Of the discrete closed loop ``A - B K`` (stable: all ``|z| < 1``).
    dt, lookahead, e_max, w_max, speed : float
        The design inputs (s, m, m, m/s, m/s).
    """

    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    eigenvalues: np.ndarray
    dt: float
    lookahead: float
    e_max: float
    w_max: float
    speed: float

    @property
    def gain(self) -> float:
        """The scalar feedback gain ``K[0, 0]``, 1/s (``K`` is ``gain * I`` for this plant)."""
        return float(self.K[0, 0])

    @property
    def stable(self) -> bool:
        """All closed-loop eigenvalues strictly inside the unit circle."""
        return bool(np.all(np.abs(self.eigenvalues) < 1.0))


def design_tracking_gains(
    dt: float = 0.2, lookahead: float = 0.2, e_max: float = 0.1, w_max: float = 0.3, speed: float = 0.8
) -> TrackingDesign:
    """Linearise the slot-tracking error (casadi) and design its gain by discrete LQR.

    Parameters
    ----------
    dt : float
        Control step, s.
    lookahead : float
        Look-ahead distance ``l``, m.
    e_max : float
        Bryson weight: acceptable tracking error, m.
    w_max : float
        Bryson weight: acceptable correction speed, m/s.
    speed : float
        Reference speed of the operating point, m/s (the formations' cruise speed).

    Returns
    -------
    TrackingDesign
    """
    from scipy.linalg import solve_discrete_are

    a3, b3 = linearize_tracking(dt, lookahead, 0.0, speed)
    a, b = a3[:2, :2], b3[:2, :]
    q = np.eye(2) / e_max**2
    r = np.eye(2) / w_max**2
    p = solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    eig = np.linalg.eigvals(a - b @ k)
    return TrackingDesign(
        A=a, B=b, K=np.asarray(k), eigenvalues=np.asarray(eig), dt=dt, lookahead=lookahead,
        e_max=e_max, w_max=w_max, speed=speed,
    )


#: The design behind the default gains of `VirtualStructureGuidance` (computed on first use).
DEFAULT_DESIGN: dict[str, float] = {"dt": 0.2, "lookahead": 0.2, "e_max": 0.1, "w_max": 0.3, "speed": 0.8}
