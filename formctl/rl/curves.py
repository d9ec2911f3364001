"""Training run logs: reading and cutting back ``.jsonl`` files, and the learning-curve figure."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from formctl.io import atomic_write, atomic_write_text

__all__ = ["read_jsonl", "truncate_jsonl", "plot_learning_curve"]


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a ``.jsonl`` file (none when it does not exist).

    Parameters
    ----------
    path : Path
    """
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_jsonl(path: Path, n: int) -> None:
    """Keep the first ``n`` lines of ``path`` (atomically).

    Parameters
    ----------
    path : Path
    n : int
    """
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    atomic_write_text(path, "".join(lines[:n]))


def _moving(values: list[float], window: int) -> np.ndarray:
    w = max(1, min(window, len(values)))
    return np.convolve(values, np.ones(w) / w, mode="valid")


def plot_learning_curve(run: Path, window: int = 50) -> Path:
    """Write ``learning_curve.png``: average reward and success rate (moving average) and the evaluations.

    A mixture run (log lines with a ``source``, or evaluations over several sources) gets a third
    panel: the success of every source, in training (moving average) and in evaluation.

    Parameters
    ----------
    run : Path
        The run folder (reads ``log.jsonl`` and ``eval.jsonl``).
    window : int
        Moving-average window, episodes.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log, ev = read_jsonl(run / "log.jsonl"), read_jsonl(run / "eval.jsonl")
    sources = list(dict.fromkeys([r["source"] for r in log if "source" in r] + list(ev[0].get("sources", {}) if ev else [])))
    if len(sources) > 1:
        fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(16, 4))
    else:
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    if log:
        ep = np.array([r["episode"] for r in log])
        w = max(1, min(window, len(log)))
        ax1.plot(ep[w - 1 :], _moving([r["reward"] for r in log], w), label=f"training (mean of {w})")
        ax2.plot(ep[w - 1 :], 100 * _moving([float(r["success"]) for r in log], w),
                 label=f"training, curriculum r_g (mean of {w})")
    if ev:
        ax1.plot([r["episode"] for r in ev], [r["mean_reward"] for r in ev], "o-", label="evaluation")
        mean = " (mean over sources)" if "sources" in ev[0] else ""
        ax2.plot([r["episode"] for r in ev], [100 * r["success_rate"] for r in ev], "o-",
                 label=f"evaluation, r_g = 0.18 m{mean}")
    axes = [ax1, ax2]
    if len(sources) > 1:  # one colour per source: training (line, moving average) and evaluation (markers)
        axes.append(ax3)
        for k, src in enumerate(sources):
            colour = f"C{k % 10}"
            rows = [r for r in log if r.get("source") == src]
            if rows:
                ws = max(1, min(window, len(rows) // 5))  # a curve even for a source of few episodes
                ax3.plot([r["episode"] for r in rows][ws - 1 :], 100 * _moving([float(r["success"]) for r in rows], ws),
                         color=colour, lw=0.8, label=f"{src} (training)")
            points = [(r["episode"], r["sources"][src]["success_rate"]) for r in ev if src in r.get("sources", {})]
            if points:
                ax3.plot(*zip(*[(e, 100 * v) for e, v in points]), "o--", color=colour, ms=4, lw=0.8,
                         label=f"{src} (evaluation)")
        ax3.set(xlabel="episode", ylabel="success %", title=f"Success by source (training: mean of <= {window})",
                ylim=(-2, 102))
    ax1.set(xlabel="episode", ylabel="average episode reward", title="Average reward")
    ax2.set(xlabel="episode", ylabel="success %", title="Success rate", ylim=(-2, 102))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6 if len(ax.lines) > 4 else 8)
    fig.tight_layout()
    out = run / "learning_curve.png"
    with atomic_write(out) as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return out
