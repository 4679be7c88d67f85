"""A sweep's batches as tasks, run in-process, on local processes or on a Dask cluster.

Plan, then run: ``plan`` turns (methods, team sizes, seeds) into ``Task``s, each one call
of ``sitl.batch.simulate`` on a chunk of seeds (a batch is cut only as far as the workers
need, ``chunks_per_batch``, and the costliest go first, ``largest_first``); an executor
runs them and yields every result as it completes; ``merge`` puts a batch's chunks back
together in seed order.

Results equal the serial run's bit for bit because every run depends on its seed alone
(``sitl.batch``: start positions, wander and white noise come from per-seed streams,
and the vectorised arithmetic is row by row). That holds with ``--estimate`` too: each
run's target filter decides, collapses and re-seeds on its own
(``bridge.estimation.team_filter``), so those batches split like the others.

Executors:

* ``serial``: in this process, with per-step progress;
* ``local``: ``concurrent.futures.ProcessPoolExecutor`` with K processes;
* ``dask``: ``dask.distributed.Client(address)``; the workers import this package, so
  every machine needs the same version installed (``pip install 'nf-tracking[cluster]'``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from bridge.errors import ConfigError
from bridge.guidance.config import MissionConfig
from sitl.batch import MODEL, BatchResult, Drift, TrackingSpec, simulate
from sitl.tracking import merge_results


@dataclass(frozen=True)
class SweepParams:
    """Everything ``simulate`` takes besides the method, the team size and the seeds."""

    cfg: MissionConfig
    duration_s: float
    dt_s: float
    dynamics: str = "integrator"
    judge: str = "reported"
    tracking: TrackingSpec | None = None
    drift: Drift | str | None = MODEL  # sitl.batch.simulate's


@dataclass(frozen=True)
class Task:
    """One ``simulate`` call: ``batch`` indexes the (method, N) pair in serial order,
    ``part`` the chunk of seeds within it."""

    batch: int
    part: int
    method: str
    n: int
    seeds: tuple[int, ...]


def plan(
    methods: Sequence[str],
    counts: Sequence[int],
    seeds: Sequence[int],
    chunks: int,
    split: bool = True,
) -> list[Task]:
    """Tasks in the serial order (methods outer, team sizes inner): every batch split
    into ``chunks`` nearly equal runs of consecutive seeds, or whole if not ``split``."""
    if chunks < 1:
        raise ConfigError("chunks", chunks, "must be >= 1")
    parts = min(chunks, len(seeds)) if split else 1
    bounds = [round(i * len(seeds) / parts) for i in range(parts + 1)]
    tasks = []
    for b, (method, n) in enumerate((m, n) for m in methods for n in counts):
        for p in range(parts):
            chunk = tuple(int(s) for s in seeds[bounds[p] : bounds[p + 1]])
            tasks.append(Task(batch=b, part=p, method=method, n=n, seeds=chunk))
    return tasks


def chunks_per_batch(slots: int, batches: int) -> int:
    """How many chunks each batch is cut into so that all ``slots`` workers have work:
    one (the batch whole) when there are at least as many batches as workers. A chunk
    vectorises over fewer runs, and every step of ``simulate`` has a fixed cost, so a
    split batch costs more in all than the whole one (docs/benchmarks.md, "Parallel
    sweeps"): split only what the workers need."""
    if slots < 1 or batches < 1:
        raise ConfigError("slots", (slots, batches), "need at least one worker and one batch")
    return max(1, -(-slots // batches))


def largest_first(tasks: Sequence[Task]) -> list[Task]:
    """The tasks in the order to hand them out: the costliest first (runs x N^2, the
    pairwise terms), so that the last ones to finish are short and no worker waits long
    for another at the end; equal costs keep the serial order. Results are still put
    back in the serial order (``nf-sitl sweep`` emits a batch once all before it are in)."""
    return sorted(tasks, key=lambda t: -len(t.seeds) * t.n * t.n)


def run_task(
    task: Task, params: SweepParams, progress: Callable[[int, int], None] | None = None
) -> BatchResult:
    """Simulate one task; the result drops the per-step eta_D series (R, K + 1) that the
    sweep does not use, so that it is cheap to send back from a worker."""
    res = simulate(
        task.method, task.n, task.seeds, params.cfg, params.duration_s, params.dt_s,
        progress=progress, dynamics=params.dynamics, judge=params.judge,
        tracking=params.tracking, drift=params.drift,
    )  # fmt: skip
    return replace(res, eta_d_series=np.empty((len(task.seeds), 0)))


def merge(parts: Sequence[BatchResult]) -> BatchResult:
    """One batch from its chunks, given in seed order."""
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    tracked = [p.tracking for p in parts if p.tracking is not None]
    return replace(
        first,
        tracking=merge_results(tracked) if tracked else None,
        seeds=tuple(s for p in parts for s in p.seeds),
        metrics=tuple(m for p in parts for m in p.metrics),
        smoothness=tuple(sm for p in parts for sm in p.smoothness),
        final_ne_m=np.concatenate([p.final_ne_m for p in parts]),
        eta_d_series=np.concatenate([p.eta_d_series for p in parts]),
        trajectories=None,
        t_record_s=None,
    )


Done = tuple[Task, BatchResult]
Executor = Callable[[Sequence[Task], SweepParams], Iterator[Done]]


def serial(
    progress: Callable[[Task, float], None] | None = None,
) -> Executor:
    """In this process, in order; ``progress(task, fraction)`` during each task."""

    def execute(tasks: Sequence[Task], params: SweepParams) -> Iterator[Done]:
        for task in tasks:

            def tick(k: int, steps: int, task: Task = task) -> None:
                if progress is not None:
                    progress(task, k / steps)

            yield task, run_task(task, params, tick)

    return execute


def local(workers: int) -> Executor:
    """On ``workers`` local processes; results in completion order."""
    if workers < 1:
        raise ConfigError("--workers", workers, "must be >= 1", "e.g. --workers 2")

    def execute(tasks: Sequence[Task], params: SweepParams) -> Iterator[Done]:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            pending = {pool.submit(run_task, t, params): t for t in tasks}
            try:
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        yield pending.pop(fut), fut.result()
            finally:
                for fut in pending:
                    fut.cancel()

    return execute


def connect(address: str, timeout_s: float) -> Any:
    """A ``dask.distributed.Client`` on the scheduler at ``address``, or a ConfigError
    naming ``--scheduler`` within ``timeout_s`` seconds."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise ConfigError(
            "--scheduler",
            address,
            "needs dask.distributed, which is not installed",
            "pip install 'nf-tracking[cluster]', or use --workers K on this machine",
        ) from None
    fix = (
        "start one with `dask scheduler` and workers with `dask worker tcp://HOST:8786`, "
        "then pass --scheduler tcp://HOST:8786"
    )
    try:
        return _within(timeout_s + 1.0, lambda: Client(address, timeout=timeout_s))
    except (OSError, TimeoutError) as exc:
        raise ConfigError(
            "--scheduler",
            address,
            f"no Dask scheduler answered within {timeout_s:g} s ({type(exc).__name__})",
            fix,
        ) from None
    except Exception as exc:
        # A bad address (ValueError), TLS without a context (TypeError), or a peer that
        # is not a Dask scheduler and sends bytes that do not decode (MemoryError, ...).
        said = str(exc).splitlines()[0][:120] if str(exc) else ""
        raise ConfigError(
            "--scheduler",
            address,
            f"could not connect to a Dask scheduler ({type(exc).__name__}: {said})",
            fix,
        ) from None


def _within(timeout_s: float, make: Callable[[], Any]) -> Any:
    """``make()``, or TimeoutError after ``timeout_s``. Dask's own timeout covers the TCP
    connect, not a peer that accepts and then says nothing; that one would hang. The
    abandoned attempt is a daemon thread, which dies with the command."""
    box: list[Any] = []

    def attempt() -> None:
        try:
            box.append((True, make()))
        except BaseException as exc:
            box.append((False, exc))

    thread = threading.Thread(target=attempt, name="dask-connect", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if not box:
        raise TimeoutError(f"no answer in {timeout_s:g} s")
    ok, value = box[0]
    if not ok:
        raise value
    return value


def cluster_threads(client: Any) -> int:
    """How many tasks the cluster runs at once (its workers' threads)."""
    return max(1, sum(client.nthreads().values()))


def dask(client: Any) -> Executor:
    """On the workers of a connected ``dask.distributed.Client``."""
    from dask.distributed import as_completed

    def execute(tasks: Sequence[Task], params: SweepParams) -> Iterator[Done]:
        [remote_params] = client.scatter([params], broadcast=True)
        futures = {client.submit(run_task, t, remote_params, pure=False): t for t in tasks}
        try:
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        finally:
            client.cancel(list(futures))

    return execute
