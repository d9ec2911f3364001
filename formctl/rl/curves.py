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

    A mixture run (log lines with a ``source``) also gets one thin training-success line per
    source, and an evaluation over several sources one dashed line per source.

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
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    if log:
        ep = np.array([r["episode"] for r in log])
        w = max(1, min(window, len(log)))
        ax1.plot(ep[w - 1 :], _moving([r["reward"] for r in log], w), label=f"training (mean of {w})")
        ax2.plot(ep[w - 1 :], 100 * _moving([float(r["success"]) for r in log], w),
                 label=f"training, curriculum r_g (mean of {w})")
        sources = list(dict.fromkeys(r["source"] for r in log if "source" in r))
        for src in sources if len(sources) > 1 else ():
            rows = [r for r in log if r.get("source") == src]
            ws = max(1, min(window, len(rows)))
            ax2.plot([r["episode"] for r in rows][ws - 1 :], 100 * _moving([float(r["success"]) for r in rows], ws),
                     lw=0.7, alpha=0.7, label=f"training, {src}")
    if ev:
        ax1.plot([r["episode"] for r in ev], [r["mean_reward"] for r in ev], "o-", label="evaluation")
        mean = " (mean over sources)" if "sources" in ev[0] else ""
        ax2.plot([r["episode"] for r in ev], [100 * r["success_rate"] for r in ev], "o-",
                 label=f"evaluation, r_g = 0.18 m{mean}")
        for src in ev[0].get("sources", {}):
            ax2.plot([r["episode"] for r in ev], [100 * r["sources"][src]["success_rate"] for r in ev], "--", lw=0.8,
                     label=f"evaluation, {src}")
    ax1.set(xlabel="episode", ylabel="average episode reward", title="Average reward")
    ax2.set(xlabel="episode", ylabel="success %", title="Success rate", ylim=(-2, 102))
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6 if len(ax.lines) > 4 else 8)
    fig.tight_layout()
    out = run / "learning_curve.png"
    with atomic_write(out) as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return out
