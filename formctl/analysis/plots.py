"""Figures from saved results (episodes, tables, training logs), never by re-running."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch, Polygon  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

__all__ = [
    "plot_trajectories",
    "draw_trajectories",
    "scenario_episode",
    "formation_names",
    "formation_colors",
    "legend_labels",
    "scene_legend",
    "formation_outline",
    "read_jsonl",
    "jsonl_path",
    "plot_learning_curves",
    "animate_episode",
    "plot_ablation_bars",
    "plot_deviation_sweep",
]

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def formation_colors(m_count: int) -> list:
    """One colour for each of ``m_count`` formations: `COLORS` for up to six, then tab10 / tab20, then a cycle of tab20."""
    if m_count <= len(COLORS):
        return list(COLORS[:m_count])
    cmap = plt.get_cmap("tab10" if m_count <= 10 else "tab20")
    return [cmap(m % cmap.N) for m in range(m_count)]


def formation_names(episode: Mapping[str, np.ndarray]) -> list[str]:
    """The formation names of an episode: its ``names`` entry, else ``formation0``, ``formation1``, ..."""
    m_count = int(np.asarray(episode["group"]).max()) + 1
    names = [str(n) for n in np.asarray(episode.get("names", ()), dtype=str).reshape(-1)]
    return names if len(names) == m_count else [f"formation{m}" for m in range(m_count)]


def scenario_episode(cfg) -> dict[str, np.ndarray]:
    """The episode-file contents (one recorded pose: the start) of the scenario ``cfg``.

    ``cfg`` is a `formctl.scenario.ScenarioConfig`; the result lets every drawing function show
    a scenario before it is run.
    """
    from formctl.world import build_world

    world = build_world(cfg)
    return {
        "poses": world.start[:1].copy(),
        "group": world.group.astype(np.int64),
        "offsets": world.formations.offsets,
        "goals": world.goals[0],
        "obstacles": world.obstacles[0],
        "workspace": world.workspace,
        "dt": np.float64(world.dt),
        "d_safe": np.float64(world.d_safe),
        "goal_radius": np.float64(world.goal_radius),
        "robot_radius": np.float64(world.robot_radius),
        "names": np.array(world.formations.names, dtype=str),
        "scenario": np.array(cfg.scenario.name, dtype=str),
    }


def _scene(episode: Mapping[str, np.ndarray], size: float, dpi: int, *, legend_title: str | None = None
           ) -> tuple[plt.Figure, plt.Axes, list]:
    """The workspace of an episode with everything that does not move, and the legend explaining it.

    Draws the obstacles with their dashed safety margin (``d_safe``), every formation's goal (a
    star) with the goal radius, and its start centroid (a square, numbered), and puts a legend
    outside the axes on the right: one entry per formation (colour, number, name, robot count),
    then the markers. Returns the figure, the axes and the formation colours.
    """
    xmin, xmax, ymin, ymax = (float(v) for v in episode["workspace"])
    group = np.asarray(episode["group"])
    m_count = int(group.max()) + 1
    names = formation_names(episode)
    colors = formation_colors(m_count)
    aspect = float(np.clip((ymax - ymin) / (xmax - xmin), 0.4, 1.6))
    ncol = 1 if m_count + 4 <= 14 else 2
    height = size * min(aspect, 1.0) + 0.6  # room for the title and the x label
    width = (height - 0.6) / aspect + 0.9 + 2.5 * ncol  # axes, y label, legend columns (8 pt text)
    fig = plt.figure(figsize=(width, height), dpi=dpi, layout="constrained")
    ax = fig.add_subplot()
    pad = 0.02 * max(xmax - xmin, ymax - ymin)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.add_patch(plt.Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, color="0.2", lw=1))
    d_safe, goal_r = float(episode["d_safe"]), float(episode["goal_radius"])
    for x, y, r in episode["obstacles"]:
        ax.add_patch(Circle((x, y), r, color="0.35"))
        ax.add_patch(Circle((x, y), r + d_safe, fill=False, ls="--", color="0.45", lw=1))
    ms = float(np.clip(110 / max(xmax - xmin, ymax - ymin) * size / 7, 5, 11))
    start_c = np.array([episode["poses"][0, group == m, :2].mean(axis=0) for m in range(m_count)])
    for m, col in enumerate(colors):
        gx, gy = episode["goals"][m]
        ax.add_patch(Circle((gx, gy), goal_r, fill=False, color=col, lw=1.5))
        ax.plot(gx, gy, marker="*", ms=ms * 1.5, color=col, mec="k", mew=0.6, zorder=5, ls="none")
        sx, sy = start_c[m]
        ax.plot(sx, sy, marker="s", ms=ms, color=col, mec="k", mew=0.6, zorder=5, ls="none")
        if m_count > 1:
            ax.annotate(str(m + 1), (sx, sy), xytext=(0, ms * 0.9), textcoords="offset points", ha="center",
                        va="bottom", fontsize=8, fontweight="bold", color="k", zorder=6,
                        bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7})
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    handles = [Line2D([], [], color=col, lw=2.5, label=f"{m + 1} {names[m]} ({int(np.sum(group == m))} robots)")
               for m, col in enumerate(colors)]
    handles += [
        Line2D([], [], marker="s", color="0.6", mec="k", ls="none", ms=8, label="start (formation centroid)"),
        Line2D([], [], marker="*", color="0.6", mec="k", ls="none", ms=11, label=f"goal, radius {goal_r:g} m"),
    ]
    if len(episode["obstacles"]):
        handles += [
            Patch(color="0.35", label="obstacle"),
            Line2D([], [], color="0.45", ls="--", lw=1, label=f"margin d_safe = {d_safe:g} m"),
        ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8,
              ncols=ncol, title=legend_title, title_fontsize=8, frameon=False)
    return fig, ax, colors


def legend_labels(fig: plt.Figure) -> list[str]:
    """The texts of every legend of ``fig`` (figure and axes legends), in order."""
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return [t.get_text() for leg in legends for t in leg.get_texts()]


def scene_legend(episode: Mapping[str, np.ndarray]) -> list[str]:
    """The legend entries of ``episode``'s scene (the same in `plot_trajectories` and `animate_episode`)."""
    fig, _, _ = _scene(episode, size=3, dpi=40)
    labels = legend_labels(fig)
    plt.close(fig)
    return labels


def formation_outline(points: np.ndarray) -> np.ndarray:
    """Outline of one formation's ``(n, 2)`` positions: the convex hull (or the points for n < 3)."""
    if len(points) < 3:
        return points
    try:
        return points[ConvexHull(points).vertices]
    except Exception:  # collinear robots
        return points


def draw_trajectories(episode: Mapping[str, np.ndarray], *, every_s: float = 5.0, title: str | None = None,
                      dpi: int = 110) -> plt.Figure:
    """The figure `plot_trajectories` saves (the caller closes it); see there for ``episode``, ``every_s``,
    ``title`` and ``dpi``.
    """
    poses, group = episode["poses"], np.asarray(episode["group"])
    dt = float(episode["dt"])
    fig, ax, colors = _scene(episode, size=7, dpi=dpi)
    stride = max(1, int(round(every_s / dt)))
    frames = list(range(0, len(poses), stride))
    if frames[-1] != len(poses) - 1:
        frames.append(len(poses) - 1)
    k_last = len(poses) - 1
    for m, col in enumerate(colors):
        idx = np.flatnonzero(group == m)
        if k_last == 0:  # a scenario before running: the straight line from start to goal
            c = poses[0, idx, :2].mean(axis=0)
            ax.annotate("", episode["goals"][m], c, arrowprops={"arrowstyle": "->", "color": col, "lw": 1, "ls": ":",
                                                                "shrinkA": 4, "shrinkB": 6})
        for i in idx:
            ax.plot(poses[:, i, 0], poses[:, i, 1], color=col, lw=0.8, alpha=0.7)
        for k in frames:
            pts = formation_outline(poses[k, idx, :2])
            ax.add_patch(Polygon(pts, closed=True, fill=False, color=col, lw=1.2, alpha=0.4 + 0.6 * k / max(frames[-1], 1)))
            ax.plot(poses[k, idx, 0], poses[k, idx, 1], "o", color=col, ms=2.5)
    name = str(episode.get("scenario", "")) if "scenario" in episode else ""
    if title is None and k_last == 0:
        title = f"scenario {name}: before running (arrows: start to goal)" if name else "scenario before running"
    elif title is None:
        title = f"{name + ': ' if name else ''}{k_last} steps ({k_last * dt:.1f} s); outlines every {stride * dt:.0f} s"
    ax.set_title(title, fontsize=10)
    return fig


def plot_trajectories(
    episode: Mapping[str, np.ndarray], path: str | Path, *, every_s: float = 5.0, title: str | None = None,
    dpi: int = 110,
) -> Path:
    """Draw an episode (the `.npz` contents, or `scenario_episode` of a scenario) to a PNG.

    Obstacles with their safety margin (dashed), goals with the goal radius, start centroids,
    every robot's path coloured by formation, and each formation's outline every ``every_s``
    seconds; a legend names the formations and the markers. An episode of one recorded pose (a
    scenario before running) shows arrows from each start to its goal instead of paths. ``dpi``
    sets the resolution (the figure is about 10 x 7 inches).

    Returns
    -------
    Path
        The PNG written.
    """
    return _save(draw_trajectories(episode, every_s=every_s, title=title, dpi=dpi), path)


# --------------------------------------------------------------------------- learning curves, animation, bars


def jsonl_path(path: str | Path) -> Path:
    """``path``, or its gzip-compressed twin ``path.gz`` when only that exists (shipped logs are compressed)."""
    path = Path(path)
    gz = path.with_name(path.name + ".gz")
    return gz if not path.exists() and gz.exists() else path


def read_jsonl(path: str | Path) -> list[dict]:
    """Rows of the ``.jsonl`` file at ``path`` (blank lines skipped); a malformed line raises naming its number."""
    import json

    from formctl.errors import ConfigError

    path = jsonl_path(path)
    if path.suffix == ".gz":
        import gzip

        text = gzip.decompress(path.read_bytes()).decode()
    else:
        text = path.read_text()
    rows = []
    for i, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{path}:{i}: not JSON ({exc.msg})") from None
    return rows


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (shorter at the start)."""
    c = np.cumsum(np.insert(np.asarray(y, float), 0, 0.0))
    idx = np.arange(1, len(y) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_learning_curves(runs: Mapping[str, str | Path], path: str | Path, *, window: int = 20) -> Path:
    """The paper's Fig. 1 from training logs: (a) average reward, (b) success rate, against env steps.

    Parameters
    ----------
    runs : mapping of label -> folder
        Each folder holds ``log.jsonl`` (one line per training episode) and optionally
        ``eval.jsonl`` (one line per evaluation); see the RL training-log contract.
    path : path
        PNG to write.
    window : int
        Smallest moving-average window over training episodes (long runs use 1 % of their length).

    Returns
    -------
    Path
    """
    fig, (ax_r, ax_s) = plt.subplots(1, 2, figsize=(12, 4.5), dpi=110)
    for i, (label, folder) in enumerate(runs.items()):
        col = COLORS[i % len(COLORS)]
        log = read_jsonl(Path(folder) / "log.jsonl")
        steps = np.array([r["env_steps"] for r in log], float)
        reward = np.array([r["reward"] for r in log], float)
        succ = np.array([float(r["success"]) for r in log])
        win = max(window, len(log) // 100)
        ax_r.plot(steps, reward, color=col, alpha=0.1, lw=0.5)
        ax_r.plot(steps, _smooth(reward, win), color=col, lw=1.8, label=f"{label} ({win}-episode mean)")
        ev_path = jsonl_path(Path(folder) / "eval.jsonl")
        if ev_path.exists() and ev_path.stat().st_size:
            ev = read_jsonl(ev_path)
            ax_s.plot([r["env_steps"] for r in ev], [100 * r["success_rate"] for r in ev], "o-", color=col,
                      label=f"{label} (eval)")
        ax_s.plot(steps, 100 * _smooth(succ, win), color=col, lw=1.2, ls="--", alpha=0.8,
                  label=f"{label} (train, {win}-episode mean)")
    ax_r.set_xlabel("environment steps")
    ax_r.set_ylabel("episode reward")
    ax_r.set_title("(a) average reward")
    ax_s.set_xlabel("environment steps")
    ax_s.set_ylabel("success rate [%]")
    ax_s.set_ylim(-3, 103)
    ax_s.set_title("(b) success rate")
    for ax in (ax_r, ax_s):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fig.get_layout_engine() is None:
        fig.tight_layout()
        fig.savefig(path)
    else:  # a scene: crop the margin its equal-aspect axes leave
        fig.savefig(path, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    return path


def animate_episode(episode: Mapping[str, np.ndarray], path: str | Path, *, fps: int = 10, stride: int = 2,
                    trail: int = 40) -> Path:
    """A GIF of an episode (the `.npz` contents) at ``path`` with matplotlib's PillowWriter.

    Every ``stride``-th recorded step is a frame, shown at ``fps`` frames per second; each robot
    shows a ``trail``-step tail and each formation its outline; the scene and legend are those of
    `plot_trajectories`. Returns the GIF written.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    poses, group = episode["poses"], np.asarray(episode["group"])
    dt = float(episode["dt"])
    fig, ax, colors = _scene(episode, size=5, dpi=80)
    members = [np.flatnonzero(group == m) for m in range(len(colors))]
    outlines, dots, tails = [], [], []
    for m, col in enumerate(colors):
        poly = Polygon(np.zeros((3, 2)), closed=True, fill=False, color=col, lw=1.5)
        ax.add_patch(poly)
        outlines.append(poly)
        (d,) = ax.plot([], [], "o", color=col, ms=3)
        dots.append(d)
        tails.append([ax.plot([], [], color=col, lw=0.8, alpha=0.6)[0] for _ in members[m]])
    title = ax.set_title("")
    frames = list(range(0, len(poses), max(1, stride)))
    if frames[-1] != len(poses) - 1:
        frames.append(len(poses) - 1)

    def draw(k: int) -> list:
        lo = max(0, k - trail)
        for m, idx in enumerate(members):
            outlines[m].set_xy(formation_outline(poses[k, idx, :2]))
            dots[m].set_data(poses[k, idx, 0], poses[k, idx, 1])
            for line, i in zip(tails[m], idx):
                line.set_data(poses[lo : k + 1, i, 0], poses[lo : k + 1, i, 1])
        title.set_text(f"t = {k * dt:5.1f} s")
        return [*outlines, *dots, title]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def ci_bars(live: list, names: list[str], cond: str, key: str, scale: float, offset: float,
            width: float) -> tuple[list[float], list[float], list[float], list[float]]:
    """Positions, means and lower/upper whisker lengths of the bars of condition ``cond`` for figure ``key``.

    ``live`` holds `formctl.analysis.tables.Row` objects; bar ``i`` (row named ``names[i]``) sits at
    ``i + offset * width``. Values are multiplied by ``scale``; whiskers are the 95 % CI clipped at
    zero (every figure is >= 0: a whisker below zero says nothing for skewed counts).
    """
    xs, ms, lo, hi = [], [], [], []
    for i, name in enumerate(names):
        r = next((r for r in live if r.name == name and r.condition == cond), None)
        s = r.stats()[key] if r is not None else None
        if s is None or s.n == 0:
            continue
        xs.append(i + offset * width)
        ms.append(s.mean * scale)
        lo.append(min(max(s.mean - (s.lo if np.isfinite(s.lo) else s.mean), 0.0), s.mean) * scale)
        hi.append(max((s.hi if np.isfinite(s.hi) else s.mean) - s.mean, 0.0) * scale)
    return xs, ms, lo, hi


def plot_ablation_bars(rows, path: str | Path, keys: tuple[str, ...] = ("success", "formation_error", "collisions",
                                                                       "safety_violations")) -> Path:
    """Bar charts of an ablation table (`formctl.analysis.tables.Row` list): mean with 95 % CI whiskers.

    One panel per figure in ``keys``; bars grouped by configuration, coloured by condition;
    skipped rows are left out. Returns the PNG written at ``path``.
    """
    from formctl.analysis.tables import FIGURES

    titles = {k: (t, sc) for k, t, sc, _ in FIGURES}
    live = [r for r in rows if not r.skipped and r.episodes]
    names = list(dict.fromkeys(r.name for r in live))
    conds = list(dict.fromkeys(r.condition for r in live))
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 4.2), dpi=110, squeeze=False)
    width = 0.8 / max(len(conds), 1)
    for ax, key in zip(axes[0], keys):
        title, scale = titles[key]
        for j, cond in enumerate(conds):
            xs, ms, lo, hi = ci_bars(live, names, cond, key, scale, j - (len(conds) - 1) / 2, width)
            ax.bar(xs, ms, width, yerr=[lo, hi], capsize=3, color=COLORS[j % len(COLORS)], label=cond)
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=40, ha="right", fontsize=8)
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
        if key in ("formation_error", "collisions", "safety_violations") and live:
            ax.set_yscale("symlog", linthresh=0.01 if key == "formation_error" else 1.0)
    axes[0][0].legend(fontsize=8)
    return _save(fig, path)


def plot_deviation_sweep(rows_by_gate: Mapping[str, list[dict]], path: str | Path) -> Path:
    """Deviation from the guidance loop against the residual bound (saved `DeviationSweep.rows`).

    ``rows_by_gate`` maps a label (e.g. ``min-rule``, ``none``) to its rows. Left: worst and
    mean largest position deviation; right: worst and mean formation-error growth. Returns the
    PNG written at ``path``.
    """
    fig, (ax_d, ax_f) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=110)
    for i, (label, rows) in enumerate(rows_by_gate.items()):
        col = COLORS[i % len(COLORS)]
        b = [r["beta"] for r in rows]
        ax_d.plot(b, [r["max_dev_worst"] for r in rows], "o-", color=col, label=f"gate {label}: worst")
        ax_d.plot(b, [r["max_dev_mean"] for r in rows], "s--", color=col, label=f"gate {label}: mean")
        ax_f.plot(b, [1000 * r["form_growth_worst"] for r in rows], "o-", color=col, label=f"gate {label}: worst")
        ax_f.plot(b, [1000 * r["form_growth_mean"] for r in rows], "s--", color=col, label=f"gate {label}: mean")
    ax_d.set_ylabel("largest robot deviation from the guidance loop [m]")
    ax_f.set_ylabel("formation-error growth [mm]")
    for ax in (ax_d, ax_f):
        ax.set_xlabel("residual bound beta (fraction of v_max, omega_max)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)
