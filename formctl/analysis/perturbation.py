"""Bounded-perturbation checks of Section V.D: Eq. (9) step by step, and deviation sweeps.

Eq. (9) says that before the safety filter ``||u - u_guide|| <= lambda ||u_res||`` with
``lambda`` in ``[lambda_min, 1]`` and ``u_res`` bounded by ``(v_max, omega_max)``. `check_eq9`
verifies that on recorded stages and measures how far the filter and the clip then move the
applied control. `deviation_sweep` measures how far the perturbed closed loop drifts from the
unperturbed guidance loop started in the same state, as a function of the residual bound,
worst case over random bounded residuals, and fits the gain from residual size to deviation.

Norms are taken on controls normalised by the input bounds, ``(v / v_max, omega / omega_max)``,
so that m/s and rad/s are comparable; Eq. (9) itself holds in any norm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from formctl.correctors import RandomResidual
from formctl.errors import ConfigError
from formctl.metrics import goal_distances
from formctl.pipeline import Pipeline
from formctl.safety.gate import ConstantGate, ResidualGate
from formctl.simulator import Rollout, simulate
from formctl.world import World

__all__ = [
    "Eq9Check",
    "check_eq9",
    "check_rollout",
    "DeviationSweep",
    "deviation_sweep",
    "fit_gain",
    "BiasResidual",
]


@dataclass(frozen=True)
class Eq9Check:
    """Result of checking Eq. (9) on ``S`` robot-steps.

    Attributes
    ----------
    steps : int
        Robot-steps checked (``B * T * N`` over active steps).
    gate_ok : float
        Fraction of robot-steps with ``||u_prop - u_guide|| <= lambda ||u_res|| + tol``.
    lambda_ok : float
        Fraction with ``lambda`` in ``[lambda_min, 1]``.
    residual_ok : float
        Fraction with ``|u_res| <= (v_max, omega_max)`` componentwise.
    max_excess : float
        Largest ``||u_prop - u_guide|| - lambda ||u_res||`` (normalised units; <= tol when it holds).
    applied_within : float
        Fraction of robot-steps where the applied control (after filter and clip) still satisfies
        ``||u_applied - u_guide|| <= lambda ||u_res|| + tol``; NaN without applied controls.
    filter_change : dict
        ``mean``, ``p95``, ``max`` of ``||u_applied - u_prop||`` (normalised), and ``changed``, the
        fraction of robot-steps it exceeds ``tol``.
    violations : ndarray of int, shape (V, 3)
        ``(env, step, robot)`` of the first robot-steps that break Eq. (9) or the bounds (at most 50).
    """

    steps: int
    gate_ok: float
    lambda_ok: float
    residual_ok: float
    max_excess: float
    applied_within: float
    filter_change: dict[str, float]
    violations: np.ndarray

    @property
    def holds(self) -> bool:
        """Eq. (9) and its premises (bounded gate, bounded residual) hold on every robot-step."""
        return self.gate_ok == 1.0 and self.lambda_ok == 1.0 and self.residual_ok == 1.0

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for JSON reports)."""
        return {
            "steps": self.steps, "holds": self.holds, "gate_ok": self.gate_ok, "lambda_ok": self.lambda_ok,
            "residual_ok": self.residual_ok, "max_excess": self.max_excess, "applied_within": self.applied_within,
            "filter_change": self.filter_change, "violations": self.violations[:10].tolist(),
        }


def check_eq9(
    u_guide: np.ndarray,
    u_res: np.ndarray,
    lam: np.ndarray,
    u_proposed: np.ndarray,
    bounds: np.ndarray,
    *,
    u_applied: np.ndarray | None = None,
    lambda_min: float = 0.2,
    mask: np.ndarray | None = None,
    tol: float = 1e-9,
) -> Eq9Check:
    """Check Eq. (9) on recorded stages.

    Parameters
    ----------
    u_guide, u_res, u_proposed : ndarray, shape (..., N, 2)
        Guidance, residual and proposed (pre-filter) controls, m/s and rad/s.
    lam : ndarray, shape (..., N)
        Gate value per robot-step.
    bounds : ndarray, shape (2,)
        ``(v_max, omega_max)``.
    u_applied : ndarray, shape (..., N, 2), optional
        Controls after the filter and the clip.
    lambda_min : float
        Floor of the gate.
    mask : ndarray of bool, shape (...,) or (..., N), optional
        Robot-steps to check (e.g. steps before each episode ended).
    tol : float
        Absolute tolerance in normalised units.

    Returns
    -------
    Eq9Check
    """
    bounds = np.asarray(bounds, float)
    if bounds.shape != (2,) or not np.all(bounds > 0):
        raise ConfigError(f"bounds: need (v_max, omega_max) > 0, got {bounds}")
    shape = np.shape(lam)
    for name, arr in (("u_guide", u_guide), ("u_res", u_res), ("u_proposed", u_proposed)):
        if np.shape(arr) != shape + (2,):
            raise ConfigError(f"{name}: shape {np.shape(arr)} does not match lam {shape} + (2,)")
    if mask is None:
        m = np.ones(shape, bool)
    else:
        m = np.asarray(mask, bool)
        m = np.broadcast_to(m[..., None] if m.ndim < len(shape) else m, shape)
    norm = lambda a: np.linalg.norm(np.asarray(a) / bounds, axis=-1)  # noqa: E731
    allowed = lam * norm(u_res)
    excess = norm(u_proposed - u_guide) - allowed
    g_ok = excess <= tol
    l_ok = (lam >= lambda_min - tol) & (lam <= 1.0 + tol)
    r_ok = np.all(np.abs(u_res) <= bounds * (1 + 1e-12), axis=-1)
    bad = m & ~(g_ok & l_ok & r_ok)
    n = int(m.sum())
    frac = lambda ok: float((ok & m).sum() / n) if n else 1.0  # noqa: E731
    if u_applied is not None:
        within = frac(norm(u_applied - u_guide) - allowed <= tol)
        change = norm(u_applied - u_proposed)[m]
        fc = {
            "mean": float(change.mean()) if n else 0.0,
            "p95": float(np.percentile(change, 95)) if n else 0.0,
            "max": float(change.max()) if n else 0.0,
            "changed": float((change > tol).mean()) if n else 0.0,
        }
    else:
        within, fc = float("nan"), {}
    viol = np.argwhere(bad)[:50]
    return Eq9Check(
        steps=n, gate_ok=frac(g_ok), lambda_ok=frac(l_ok), residual_ok=frac(r_ok),
        max_excess=float(excess[m].max()) if n else 0.0, applied_within=within, filter_change=fc,
        violations=viol.reshape(-1, len(shape)),
    )


def check_rollout(rollout: Rollout, world: World, *, lambda_min: float = 0.2, tol: float = 1e-9) -> Eq9Check:
    """`check_eq9` on a rollout simulated with ``record=True, record_stages=True``.

    Parameters
    ----------
    rollout : Rollout
    world : World
        The rollout's world (supplies the input bounds).
    lambda_min : float
        Floor of the gate.
    tol : float
        Absolute tolerance in normalised units.

    Steps after an episode's end are not checked.
    """
    st = rollout.stages
    if not st or rollout.controls is None:
        raise ConfigError("rollout: simulate with record=True and record_stages=True to check Eq. (9)")
    t = st["lam"].shape[1]
    mask = np.arange(t)[None, :] < rollout.steps[:, None]
    return check_eq9(
        st["u_guide"], st["u_res"], st["lam"], st["u_proposed"], world.bounds,
        u_applied=rollout.controls[:, :t], lambda_min=lambda_min, mask=mask, tol=tol,
    )


# --------------------------------------------------------------------------- deviation sweeps


def fit_gain(size: np.ndarray, deviation: np.ndarray) -> tuple[float, float]:
    """Least-squares gain through the origin and the smallest upper-bounding gain.

    Parameters
    ----------
    size : ndarray, shape (K,)
        Perturbation sizes (> 0).
    deviation : ndarray, shape (K,)

    Returns
    -------
    (fit, bound) : tuple of float
        ``argmin_g sum (d - g s)^2`` and ``max d / s``.
    """
    s, d = np.asarray(size, float), np.asarray(deviation, float)
    keep = s > 0
    s, d = s[keep], d[keep]
    if not s.size:
        return float("nan"), float("nan")
    return float((s @ d) / (s @ s)), float((d / s).max())


@dataclass
class DeviationSweep:
    """Deviation of the perturbed loop from the guidance loop, per residual bound.

    Attributes
    ----------
    bounds : ndarray, shape (K,)
        Residual bounds beta (fraction of ``(v_max, omega_max)``).
    draws : int
        Random residual sequences per episode and bound.
    max_dev : ndarray, shape (K, E, D)
        Largest robot position deviation over the common horizon, metres.
    goal_growth : ndarray, shape (K, E, D)
        Mean centroid-to-goal distance at the guidance loop's final step, minus the guidance loop's, metres.
    form_growth : ndarray, shape (K, E, D)
        Mean formation error over the episode, minus the guidance loop's, metres.
    success : ndarray of bool, shape (K, E, D)
    mean_lambda : ndarray, shape (K, E, D)
        Mean gate value over active robot-steps.
    base_success : ndarray of bool, shape (E,)
    eq9 : list of Eq9Check
        One per bound.
    gate : str
        ``min-rule`` or ``none``.
    dev_t, clearance_t, goal_t : ndarray, shape (K, E, D, H+1)
        Per step: largest robot deviation, smallest obstacle clearance (m, ``inf`` without
        obstacles) and mean centroid-to-goal distance of the perturbed run (m).
    lam_t : ndarray, shape (K, E, D, H)
        Mean gate value over robots per step (0 after the episode's end).
    """

    bounds: np.ndarray
    draws: int
    max_dev: np.ndarray
    goal_growth: np.ndarray
    form_growth: np.ndarray
    success: np.ndarray
    mean_lambda: np.ndarray
    base_success: np.ndarray
    eq9: list[Eq9Check] = field(default_factory=list)
    gate: str = "min-rule"
    dev_t: np.ndarray | None = None
    lam_t: np.ndarray | None = None
    clearance_t: np.ndarray | None = None
    goal_t: np.ndarray | None = None

    def gains(self, small: float = 0.25) -> dict[str, dict[str, float]]:
        """Gains from beta to the worst case (over episodes and draws) of each figure.

        ``fit`` uses bounds <= ``small`` (the small-residual regime), ``bound`` all bounds.
        """
        out = {}
        for key in ("max_dev", "goal_growth", "form_growth"):
            worst = getattr(self, key).max(axis=(1, 2))
            sel = self.bounds <= small
            fit, _ = fit_gain(self.bounds[sel], worst[sel])
            _, bnd = fit_gain(self.bounds, worst)
            out[key] = {"fit": fit, "bound": bnd}
        return out

    def typical_gain(self, small: float = 0.25) -> float:
        """Gain from beta to the median run's ``max_dev`` over bounds <= ``small``, m per unit beta."""
        med = np.median(self.max_dev, axis=(1, 2))
        sel = self.bounds <= small
        return fit_gain(self.bounds[sel], med[sel])[0]

    def within(self, small: float = 0.25, slack: float = 2.0) -> np.ndarray:
        """Fraction of (episode, draw) runs whose ``max_dev`` stays below ``slack * g * beta``, ``(K,)``.

        ``small`` is the largest bound used to fit ``g``.

        ``g`` is `typical_gain`: runs outside are those that leave the linear bounded-neighbourhood
        regime (another way round an obstacle or another formation, a late or missed goal).
        """
        lim = slack * self.typical_gain(small) * self.bounds[:, None, None]
        return (self.max_dev <= lim + 1e-12).mean(axis=(1, 2))

    def outside(self, small: float = 0.25, slack: float = 2.0) -> list[dict[str, float]]:
        """The runs outside the linear regime: beta, episode, draw, ``max_dev``, success, mean lambda.

        ``small`` and ``slack`` as in `within`.
        """
        lim = slack * self.typical_gain(small) * self.bounds[:, None, None]
        idx = np.argwhere(self.max_dev > lim + 1e-12)
        return [
            {"beta": float(self.bounds[i]), "episode": int(j), "draw": int(d), "max_dev": float(self.max_dev[i, j, d]),
             "success": bool(self.success[i, j, d]), "base_success": bool(self.base_success[j]),
             "mean_lambda": float(self.mean_lambda[i, j, d])}
            for i, j, d in idx
        ]

    def where_outside(self, small: float = 0.25, slack: float = 2.0, lambda_min: float = 0.2) -> dict[str, float]:
        """Where the runs outside the linear regime first leave ``slack * typical_gain * beta``.

        ``small`` and ``slack`` as in `within`; ``lambda_min`` is the gate floor.
        Returns the count, and at the first step outside: the median gate value, the fraction
        of those steps with the gate at its floor, the median smallest obstacle clearance and
        mean goal distance (m), the fraction within 1 m of an obstacle margin, and for
        comparison the median clearance and that fraction over all active steps of all runs.
        """
        if self.dev_t is None:
            raise ConfigError("where_outside: the sweep holds no per-step series")
        lim = slack * self.typical_gain(small) * self.bounds
        lam, clear, goal = [], [], []
        for i, j, d in np.argwhere(self.max_dev > lim[:, None, None] + 1e-12):
            k = int(np.argmax(self.dev_t[i, j, d] > lim[i] + 1e-12))
            kk = min(max(k - 1, 0), self.lam_t.shape[-1] - 1)
            lam.append(self.lam_t[i, j, d, kk])
            clear.append(self.clearance_t[i, j, d, k])
            goal.append(self.goal_t[i, j, d, k])
        if not lam:
            return {"count": 0}
        lam_a, clear_a = np.asarray(lam), np.asarray(clear)
        active = self.lam_t > 0  # the gate is >= lambda_min > 0 on every step before an episode ends
        return {
            "count": len(lam), "median_lambda": float(np.median(lam_a)),
            "at_floor": float((lam_a <= lambda_min + 1e-9).mean()),
            "median_clearance": float(np.median(clear_a)),
            "median_clearance_all_steps": float(np.median(self.clearance_t[..., :-1][active])),
            "near_obstacle": float((clear_a < 1.0).mean()),
            "near_obstacle_all_steps": float((self.clearance_t[..., :-1][active] < 1.0).mean()),
            "median_goal_distance": float(np.median(goal)),
        }

    def rows(self, small: float = 0.25, slack: float = 2.0) -> list[dict[str, float]]:
        """One summary row per bound (for tables); ``small`` and ``slack`` as in `within`."""
        inside = self.within(small, slack)
        return [
            {
                "beta": float(b),
                "max_dev_worst": float(self.max_dev[i].max()),
                "max_dev_mean": float(self.max_dev[i].mean()),
                "goal_growth_worst": float(self.goal_growth[i].max()),
                "form_growth_worst": float(self.form_growth[i].max()),
                "form_growth_mean": float(self.form_growth[i].mean()),
                "success": float(self.success[i].mean()),
                "mean_lambda": float(self.mean_lambda[i].mean()),
                "within_linear": float(inside[i]),
                "eq9_holds": bool(self.eq9[i].holds) if self.eq9 else None,
                "eq9_applied_within": float(self.eq9[i].applied_within) if self.eq9 else None,
            }
            for i, b in enumerate(self.bounds)
        ]


@dataclass
class BiasResidual:
    """A constant residual ``beta * (+-v_max, +-omega_max)``, signs drawn once per environment and robot.

    Parameters
    ----------
    bound : float
        beta, fraction of the input bounds.
    seed : int
        Seed of the signs.
    """

    bound: float = 1.0
    seed: int = 0
    name: str = "bias"
    signs: np.ndarray | None = field(default=None, init=False, repr=False)

    def residual(self, poses: np.ndarray, world: World, u_guide: np.ndarray) -> np.ndarray:
        """Residual ``(B, N, 2)`` in m/s and rad/s (the same every step); ``poses`` and ``u_guide`` give the
        shape, ``world`` the bounds."""
        if self.signs is None or self.signs.shape != u_guide.shape:
            self.signs = np.random.default_rng(self.seed).choice([-1.0, 1.0], size=u_guide.shape)
        return self.signs * self.bound * world.bounds


def _pad(poses: np.ndarray, length: int) -> np.ndarray:
    """Repeat the last pose so ``(B, T+1, N, 3)`` has ``length`` rows."""
    if poses.shape[1] >= length:
        return poses[:, :length]
    tail = np.repeat(poses[:, -1:], length - poses.shape[1], axis=1)
    return np.concatenate([poses, tail], axis=1)


def deviation_sweep(
    world: World,
    pipeline: Pipeline,
    bounds: Sequence[float] = (0.05, 0.1, 0.2, 0.4, 0.7, 1.0),
    *,
    draws: int = 4,
    gate: str = "min-rule",
    seed: int = 0,
    horizon: int | None = None,
    residual: str = "random",
) -> DeviationSweep:
    """Perturb ``pipeline``'s guidance loop with random bounded residuals and measure the drift.

    The reference is ``pipeline`` without corrector (its filter and projection kept, plant
    without disturbance so the only difference is the residual). For each bound beta, every
    episode of ``world`` is run ``draws`` times with `RandomResidual` (beta) through ``gate``.

    Parameters
    ----------
    world : World
        E episodes.
    pipeline : Pipeline
        Supplies guidance, control terms, safety filter and projection.
    bounds : sequence of float
        Residual bounds beta in (0, 1].
    draws : int
        Random residual sequences per episode and bound.
    gate : str
        ``min-rule`` (the paper's gate) or ``none`` (lambda = 1).
    seed : int
        Seed of the residual generators.
    horizon : int, optional
    residual : str
        ``random`` (i.i.d. uniform in the bound every step, `RandomResidual`) or ``bias`` (a
        constant residual of full size beta with random signs per run and robot, `BiasResidual`:
        it does not average out, so it is closer to the worst case for the integrating modes).

    Returns
    -------
    DeviationSweep
    """
    bounds_arr = np.asarray(bounds, float)
    if bounds_arr.ndim != 1 or not np.all((bounds_arr > 0) & (bounds_arr <= 1)):
        raise ConfigError(f"bounds: residual bounds must lie in (0, 1], got {list(bounds)}")
    if draws < 1:
        raise ConfigError(f"draws: must be >= 1, got {draws}")
    if gate not in ("min-rule", "none"):
        raise ConfigError(f"gate: choose min-rule or none, got {gate!r}")
    if residual not in ("random", "bias"):
        raise ConfigError(f"residual: choose random or bias, got {residual!r}")
    make = RandomResidual if residual == "random" else BiasResidual
    from formctl.pipeline import UnicyclePlant

    e = world.batch
    base_pipe = replace(pipeline, corrector=None, gate=None, plant=UnicyclePlant())
    base = simulate(world, base_pipe, horizon=horizon)
    big = world.take(np.tile(np.arange(e), draws))  # env index = draw * E + episode
    g = ResidualGate() if gate == "min-rule" else ConstantGate(1.0)
    lmin = g.lambda_min if gate == "min-rule" else 1.0
    fs = world.formations
    k_base = base.steps
    shapes = (len(bounds_arr), e, draws)
    max_dev, goal_g, form_g, mean_lam = (np.zeros(shapes) for _ in range(4))
    succ = np.zeros(shapes, bool)
    h = world.horizon if horizon is None else int(horizon)
    dev_t, clear_t, goal_t = (np.zeros(shapes + (h + 1,)) for _ in range(3))
    lam_t = np.zeros(shapes + (h,))
    checks = []
    for i, beta in enumerate(bounds_arr):
        pipe = replace(base_pipe, corrector=make(float(beta), seed=seed + i), gate=g)
        roll = simulate(big, pipe, horizon=horizon, record_stages=True)
        checks.append(check_rollout(roll, big, lambda_min=lmin))
        length = max(roll.poses.shape[1], base.poses.shape[1])
        pp = _pad(roll.poses, length).reshape(draws, e, length, -1, 3)
        pb = _pad(base.poses, length)[None]
        dev_series = np.linalg.norm(pp[..., :2] - pb[..., :2], axis=-1).max(axis=-1)  # (D, E, length)
        max_dev[i] = dev_series.max(-1).T
        dev_t[i] = _pad(dev_series.reshape(draws * e, length, 1, 1), h + 1)[..., 0, 0].reshape(draws, e, -1).transpose(1, 0, 2)
        full = _pad(roll.poses, h + 1)
        if big.obstacles.shape[1]:
            od = np.linalg.norm(full[:, :, :, None, :2] - big.obstacles[:, None, None, :, :2], axis=-1)
            cl = (od - big.obstacles[:, None, None, :, 2] - big.d_safe).min(axis=(-1, -2))
        else:
            cl = np.full(full.shape[:2], np.inf)
        clear_t[i] = cl.reshape(draws, e, -1).transpose(1, 0, 2)
        gdt = goal_distances(full.reshape(-1, full.shape[2], 3), fs,
                             np.repeat(big.goals, h + 1, axis=0)).mean(-1).reshape(draws, e, -1)
        goal_t[i] = gdt.transpose(1, 0, 2)
        at = pp[:, np.arange(e), k_base]  # (D, E, N, 3) at the guidance loop's final step
        gd = goal_distances(at.reshape(draws * e, -1, 3), fs, np.tile(world.goals, (draws, 1, 1))).mean(-1)
        gd0 = goal_distances(pb[0, np.arange(e), k_base], fs, world.goals).mean(-1)
        goal_g[i] = (gd.reshape(draws, e) - gd0).T
        form_g[i] = (roll.formation_error.reshape(draws, e) - base.formation_error).T
        succ[i] = roll.success.reshape(draws, e).T
        t = roll.stages["lam"].shape[1]
        active = (np.arange(t)[None] < roll.steps[:, None])[..., None]
        lam_mean = (roll.stages["lam"] * active).sum((1, 2)) / np.maximum(active.sum((1, 2)) * fs.n_robots, 1)
        mean_lam[i] = lam_mean.reshape(draws, e).T
        lam_steps = (roll.stages["lam"] * active).mean(-1)  # (B, t)
        lam_t[i, ..., :t] = lam_steps.reshape(draws, e, t).transpose(1, 0, 2)
    return DeviationSweep(
        bounds=bounds_arr, draws=draws, max_dev=max_dev, goal_growth=goal_g, form_growth=form_g,
        success=succ, mean_lambda=mean_lam, base_success=base.success, eq9=checks, gate=gate,
        dev_t=dev_t, lam_t=lam_t, clearance_t=clear_t, goal_t=goal_t,
    )
