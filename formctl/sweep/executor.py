"""One executor for every multi-run command: cells run in a local process pool or as Ray tasks.

A *cell* is one unit of work (an evaluation run folder, a training run) given as a module-level
function and its keyword arguments, so it pickles by reference. Cells are deterministic: their
seeds come from their arguments, never from the worker that runs them, so every backend gives the
same files. A cell that raises is reported (its error in `CellResult.error`) and the others go on.

Backends
--------
``local``
    A `concurrent.futures.ProcessPoolExecutor` with the ``spawn`` start method (default workers:
    the CPUs this process may use). ``workers=1`` (or a single cell) runs in this process.
``ray``
    One Ray actor per CPU of the cluster (``num_cpus=1`` each) runs cell after cell, costliest
    first, so each worker process imports formctl once. Connects to ``address`` / ``RAY_ADDRESS`` when
    given, to an already initialised Ray, or else starts a local Ray with ``workers`` CPUs.
    Ray is imported only here, and only when asked for (the ``ray`` extra).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import pickle
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

from formctl.errors import ConfigError, FormctlError

__all__ = ["BACKENDS", "Cell", "CellResult", "default_workers", "run_cells", "failures_message", "raise_failures"]

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Cell:
    """One unit of work.

    Attributes
    ----------
    key : str
        Unique name (its run folder, relative to the command's output).
    func : callable
        A module-level function (pickled by reference).
    kwargs : dict
        Its keyword arguments (plain, picklable values).
    cost : float
        Relative expected run time; the pool starts costly cells first, so that one long cell
        does not run alone at the end (results do not depend on it).
    """

    key: str
    func: Callable[..., Any]
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    cost: float = 1.0


@dataclass
class CellResult:
    """What a cell returned, or why it failed.

    Attributes
    ----------
    key : str
    value : Any
        The function's return value (None when failed).
    error : str or None
        ``Type: message`` of the exception, None on success.
    traceback : str or None
    wall_s : float
        Seconds the cell ran (in its worker).
    exception : Exception or None
        The exception itself when it could be sent back from the worker.
    cpu_s : float
        CPU seconds of the worker process during the cell (``time.process_time``).
    """

    key: str
    value: Any = None
    error: str | None = None
    traceback: str | None = None
    wall_s: float = 0.0
    exception: BaseException | None = None
    cpu_s: float = 0.0

    @property
    def ok(self) -> bool:
        """True when the cell finished without an exception."""
        return self.error is None


def default_workers() -> int:
    """CPUs this process may run on (``os.sched_getaffinity`` where available)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def _single_thread() -> None:
    """Workers run one thread each (deterministic, and N workers share N cores)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


@contextlib.contextmanager
def _thread_env() -> Iterator[None]:
    """One BLAS/OpenMP thread in spawned workers (they read these when numpy loads, before any initializer)."""
    unset = [v for v in _THREAD_VARS if v not in os.environ]
    for v in unset:
        os.environ[v] = "1"
    try:
        yield
    finally:
        for v in unset:
            os.environ.pop(v, None)


def _call(func: Callable[..., Any], kwargs: Mapping[str, Any]) -> tuple[Any, ...]:
    """Run one cell in a worker: ``(value, error, traceback, wall_s, exception, cpu_s)``; exceptions are returned."""
    _single_thread()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        value = func(**kwargs)
    except Exception as exc:  # noqa: BLE001 - reported per cell; the others go on
        try:
            pickle.loads(pickle.dumps(exc))
            sent: BaseException | None = exc
        except Exception:  # noqa: BLE001 - an exception that does not pickle is sent as text only
            sent = None
        return (None, f"{type(exc).__name__}: {exc}", traceback.format_exc(), time.perf_counter() - t0, sent,
                time.process_time() - c0)
    finally:
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(1)
    return value, None, None, time.perf_counter() - t0, None, time.process_time() - c0


class _Progress:
    """tqdm bar over cells: done / running / failed in the postfix, ETA from tqdm."""

    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        self.bar = tqdm(total=total, desc=desc, unit="cell", disable=not enabled, dynamic_ncols=True)
        self.failed = 0
        self.running = -1

    def show(self, running: int) -> None:
        if running == self.running and self.bar.postfix:
            return
        self.running = running
        self._postfix()

    def _postfix(self) -> None:
        running = self.running
        self.bar.set_postfix_str(f"done {self.bar.n - self.failed}, running {running}, failed {self.failed}")

    def finish(self, res: CellResult, log: Callable[[str], None] | None) -> None:
        if not res.ok:
            self.failed += 1
            if log is not None:
                log(f"cell {res.key} failed: {res.error}")
        self.bar.update(1)
        self._postfix()

    def close(self) -> None:
        self.bar.close()


def run_cells(
    cells: Sequence[Cell],
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    desc: str = "cells",
) -> dict[str, CellResult]:
    """Run ``cells`` on ``backend``; returns their results keyed by `Cell.key`, in the order given.

    Parameters
    ----------
    cells : sequence of Cell
        Keys must be unique.
    backend : str
        ``local`` or ``ray``.
    workers : int, optional
        Processes of the local pool, or CPUs of a Ray started here (default: `default_workers`).
    address : str, optional
        Ray cluster address (default: ``RAY_ADDRESS``, else an initialised Ray, else a local one).
    progress : bool
        Show a progress bar over cells.
    log : callable, optional
        Called with a line for every failed cell.
    desc : str
        Label of the progress bar.

    Raises
    ------
    ConfigError
        Unknown backend, ``workers < 1``, duplicate keys, or Ray missing for ``backend="ray"``.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {workers}")
    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        raise ConfigError("executor: duplicate cell keys")
    if address is not None and backend != "ray":
        raise ConfigError("--address: only with --backend ray")
    results: dict[str, CellResult] = {}
    if not cells:
        return results
    bar = _Progress(len(cells), desc, progress)
    try:
        if backend == "ray":
            _run_ray(cells, workers, address, bar, log, results)
        else:
            _run_local(cells, workers or default_workers(), bar, log, results)
    finally:
        bar.close()
    return {k: results[k] for k in keys}


def _result(key: str, out: tuple[Any, ...]) -> CellResult:
    value, error, tb, wall, exc, cpu = out
    return CellResult(key, value, error, tb, wall, exc, cpu)


def _run_local(cells: Sequence[Cell], workers: int, bar: _Progress, log, results: dict[str, CellResult]) -> None:  # noqa: ANN001
    workers = min(workers, len(cells))
    if workers == 1:
        torch = sys.modules.get("torch")
        threads = torch.get_num_threads() if torch is not None else None
        omp = os.environ.get("OMP_NUM_THREADS")
        try:
            for c in cells:
                bar.show(1)
                res = _result(c.key, _call(c.func, c.kwargs))
                results[c.key] = res
                bar.finish(res, log)
        finally:
            torch = sys.modules.get("torch")  # imported by a cell, perhaps
            if torch is not None:
                torch.set_num_threads(threads if threads is not None else torch.get_num_threads())
            if omp is None:
                os.environ.pop("OMP_NUM_THREADS", None)
        bar.show(0)
        return
    ctx = multiprocessing.get_context("spawn")
    with _thread_env(), cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_single_thread) as pool:
        ordered = sorted(cells, key=lambda c: -c.cost)  # longest first: a shorter tail on the last worker
        futures = {pool.submit(_call, c.func, c.kwargs): c.key for c in ordered}
        pending = set(futures)
        try:
            while pending:
                bar.show(min(workers, len(pending)))
                done, pending = cf.wait(pending, timeout=1.0, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    key = futures[f]
                    try:
                        res = _result(key, f.result())
                    except Exception as exc:  # noqa: BLE001 - a worker died (killed, out of memory)
                        res = CellResult(key, error=f"{type(exc).__name__}: {exc}")
                    results[key] = res
                    bar.finish(res, log)
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    bar.show(0)


class _RayWorker:
    """A Ray actor that runs cells one after another in one warm process."""

    def run(self, func: Callable[..., Any], kwargs: Mapping[str, Any]) -> tuple[Any, ...]:
        """`_call` in this actor's process."""
        return _call(func, kwargs)


def _import_ray():  # noqa: ANN202 - the ray module
    try:
        import ray
    except ModuleNotFoundError:
        raise ConfigError("--backend ray: Ray is not installed; install the extra: pip install 'formctl[ray]'") from None
    return ray


def _run_ray(cells: Sequence[Cell], workers: int | None, address: str | None, bar: _Progress, log,  # noqa: ANN001
             results: dict[str, CellResult]) -> None:
    ray = _import_ray()
    started = False
    address = address or os.environ.get("RAY_ADDRESS") or None
    if not ray.is_initialized():
        if address is not None:
            ray.init(address=address, log_to_driver=False)
        else:
            # address="local": a new Ray of our own even when a cluster runs on this machine
            # (without it Ray joins that cluster and refuses num_cpus); join one with --address auto.
            ray.init(address="local", num_cpus=workers or default_workers(), include_dashboard=False,
                     log_to_driver=False)
        started = True
    actors: dict[Any, Any] = {}  # ref in flight -> (key, actor)
    made: list[Any] = []
    try:
        # One long-lived worker per CPU (an actor), fed cell after cell, longest first: each pays
        # formctl's import and the compiled kernels' loading once, as the local pool's workers do
        # (Ray tasks were spread over more worker processes, each paying it again).
        worker = ray.remote(num_cpus=1, max_restarts=0)(_RayWorker)
        cpus = int(ray.cluster_resources().get("CPU", 1)) or 1
        todo = sorted(cells, key=lambda c: -c.cost)[::-1]  # popped from the end: costliest first
        idle = [worker.remote() for _ in range(min(cpus, len(cells)))]
        made.extend(idle)
        while todo or actors:
            while todo and idle:
                c, actor = todo.pop(), idle.pop()
                actors[actor.run.remote(c.func, dict(c.kwargs))] = (c.key, actor)
            bar.show(len(actors))
            done, _ = ray.wait(list(actors), num_returns=1, timeout=1.0)
            for ref in done:
                key, actor = actors.pop(ref)
                try:
                    res = _result(key, ray.get(ref))
                    idle.append(actor)
                except Exception as exc:  # noqa: BLE001 - the actor's process died: a fresh one takes its place
                    res = CellResult(key, error=f"{type(exc).__name__}: {exc}")
                    idle.append(worker.remote())
                    made.append(idle[-1])
                results[key] = res
                bar.finish(res, log)
        bar.show(0)
    finally:
        # The actors hold their CPUs until killed (a later call in this process, or another
        # driver on the same cluster, needs them); on an interrupt this also stops the cells.
        for actor in made:
            try:
                ray.kill(actor)
            except Exception:  # noqa: BLE001, S110 - best effort on the way out
                pass
        if started:
            ray.shutdown()


def failures_message(results: Mapping[str, CellResult], limit: int = 5) -> str:
    """One line naming the failed cells and their errors (the first ``limit``)."""
    bad = [r for r in results.values() if not r.ok]
    parts = [f"{r.key}: {r.error}" for r in bad[:limit]]
    more = f"; and {len(bad) - limit} more" if len(bad) > limit else ""
    return f"{len(bad)} of {len(results)} cell(s) failed ({'; '.join(parts)}{more})"


def raise_failures(results: Mapping[str, CellResult], what: str) -> None:
    """Raise for failed cells (after all ran): a lone cell's own exception, else one error naming them all.

    The error is of the failures' common formctl class when they share one (a `ConfigError` stays a
    `ConfigError`, exit 2 on the command line), else `FormctlError`.

    Parameters
    ----------
    results : mapping of key -> CellResult
    what : str
        Prefix of the message (the command).
    """
    bad = [r for r in results.values() if not r.ok]
    if not bad:
        return
    if len(results) == 1 and bad[0].exception is not None:
        raise bad[0].exception
    kinds = {type(r.exception) for r in bad}
    cls = kinds.pop() if len(kinds) == 1 else FormctlError
    if not (isinstance(cls, type) and issubclass(cls, FormctlError)):
        cls = FormctlError
    raise cls(f"{what}: {failures_message(results)}; run again to retry them")
