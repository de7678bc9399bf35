"""The Dask engine: batches of patients on a LocalCluster or an existing cluster.

* Default: an embedded ``LocalCluster`` with one single-threaded worker
  process per core (``processes=True``, ``threads_per_worker=1``), scheduler
  and workers on 127.0.0.1 only, no dashboard unless asked for.
* ``scheduler="tcp://host:8786"``: connect to a running cluster instead
  (every worker needs the project installed: it imports
  ``preterm_lung_sim.cohort.worker``).
* Tasks are batches of patients (:func:`plan_batches`) so the scheduling
  overhead stays far below simulation time; at most a few batches per worker
  thread are in flight, so a million-patient cohort never sits in the
  scheduler's memory at once.
* Each worker loads the numba kernels once (:class:`WarmUp`, also run on a
  worker that the nanny restarts); the kernels are cached on disk.
* The client writes each finished batch as one Parquet part file
  (:mod:`results`), so Ctrl-C or a crash of the client loses no finished
  batch, and a rerun skips every patient already on disk. A worker process
  that dies takes no rows with it: the scheduler reruns its tasks elsewhere;
  a patient that kills its worker every time is a row of status ``error``
  (:func:`submit_all`).
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from distributed import Client, KilledWorker, LocalCluster, as_completed
from distributed.diagnostics.plugin import WorkerPlugin
from tqdm import tqdm

from preterm_lung_sim.model.params import ParameterError

from . import results
from .errors import CohortError
from .sampling import design
from .spec import CohortSpec
from .worker import Batch, run_batch, warm_up

#: Upper bound of patients per task (one task stays seconds long even for slow arms).
MAX_BATCH = 32
#: Tasks queued per worker thread (keeps every worker busy, memory bounded).
IN_FLIGHT_PER_THREAD = 3


@dataclass
class RunStats:
    """What one call of :func:`run_cohort` did."""

    out: Path
    total_rows: int
    done_before: int
    rows_written: int = 0
    batches: int = 0
    failed_batches: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    workers: int = 0
    batch_size: int = 0
    worker_warmup_s: list[float] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return self.done_before + self.rows_written >= self.total_rows


def plan_batches(spec: CohortSpec, done: set[int], batch_size: int) -> Iterator[Batch]:
    """Batches (one arm each) of every patient id not in ``done``, in id order (lazily)."""
    values = design(spec)
    names = tuple(spec.parameter_names)
    for a, arm in enumerate(spec.arms):
        arm_values = spec.arm_values(a, values)
        todo = [s for s in range(spec.patients) if a * spec.patients + s not in done]
        for i in range(0, len(todo), batch_size):
            samples = todo[i:i + batch_size]
            yield Batch(
                arm=arm.name, base=arm.base, max_hours=arm.max_hours, parameter_names=names,
                events=arm.events,
                patient_ids=tuple(a * spec.patients + s for s in samples),
                sample_indices=tuple(samples),
                values=tuple(tuple(float(v) for v in arm_values[s]) for s in samples))


def auto_batch_size(remaining: int, threads: int) -> int:
    """About 16 tasks per worker thread, at most :data:`MAX_BATCH` patients each."""
    return max(1, min(MAX_BATCH, math.ceil(remaining / max(1, 16 * threads))))


class WarmUp(WorkerPlugin):
    """Worker plugin: load the compiled model once when a worker (re)starts.

    ``ignore_sigint`` (our own local cluster only): the workers share the
    terminal's process group, so Ctrl-C would also hit them mid-task and print
    their tracebacks; the client handles Ctrl-C and closes the cluster.
    """

    name = "preterm-lung-warmup"
    idempotent = True

    def __init__(self, ignore_sigint: bool = False) -> None:
        self.ignore_sigint = ignore_sigint

    def setup(self, worker: Any) -> None:
        if self.ignore_sigint and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        worker.preterm_lung_warmup_s = warm_up()


def _worker_warmup(dask_worker: Any) -> float:
    return float(getattr(dask_worker, "preterm_lung_warmup_s", math.nan))


@contextlib.contextmanager
def open_client(scheduler: str | None = None, n_workers: int | None = None,
                dashboard: bool = False) -> Iterator[Any]:
    """A Client on ``scheduler`` or on a new local cluster (127.0.0.1 only)."""
    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise CohortError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    workers = n_workers or os.cpu_count() or 1
    if dashboard and importlib.util.find_spec("bokeh") is None:
        raise CohortError("--dashboard needs the 'bokeh' package (not installed: "
                             "pip install 'bokeh>=3.1')")
    if workers < 1:
        raise ParameterError(f"--workers = {workers}: must be at least 1")
    with _sigint_ignored():  # the worker processes inherit SIG_IGN: Ctrl-C is the client's
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address="127.0.0.1:8787" if dashboard else None,
            # CRITICAL: a worker logs errors with tracebacks when the cluster closes under
            # it (heartbeat, broadcast); a task's own failure is its row or a failed batch.
            worker_dashboard_address=None, silence_logs=logging.CRITICAL,
            # Without a dashboard the scheduler still serves /health on HTTP, by default on
            # 8787 (a UserWarning when another cluster holds it): any free port instead.
            scheduler_kwargs=None if dashboard else {"dashboard": False,
                                                     "dashboard_address": "127.0.0.1:0"},
        )
    local: Any = None
    try:
        local = Client(cluster)
        if dashboard:
            print(f"dashboard: {local.dashboard_link}", file=sys.stderr)
        yield local
    except BaseException:
        _quiet_teardown()
        raise
    finally:
        if local is not None:
            with contextlib.suppress(Exception):
                local.close()
        with contextlib.suppress(Exception):
            cluster.close()


def _quiet_teardown() -> None:
    """Ctrl-C (or an error) stops our cluster mid-flight: what it then logs is expected.

    Measured: a Ctrl-C during the workers' warm-up printed the scheduler's
    'broadcast failed' errors and an asyncio 'Future exception was never
    retrieved' traceback while the cluster closed; the process is ending.
    """
    for name in ("distributed", "asyncio", "tornado"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored while our local cluster starts (main thread only).

    The worker processes share the terminal's process group, so Ctrl-C reaches
    them too; one that gets it while it starts dies with a traceback and the
    cluster's start-up fails with more (measured: a Ctrl-C 4-14 s after the
    start printed tracebacks of the nanny and of ``close_clusters``). Processes
    spawned while SIGINT is ignored keep ignoring it (POSIX exec; Python keeps an
    inherited SIG_IGN), and :class:`WarmUp` does the same in a worker that the
    nanny restarts later. The price: a Ctrl-C during these seconds is lost;
    the next one stops the run.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)


def worker_threads(client: Any) -> int:
    """The Dask cluster's worker threads (at least 1)."""
    info = client.scheduler_info()
    return max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))


def start_output(spec: Any, out: Path) -> tuple[RunStats, set[int]]:
    """Prepare ``out`` for ``spec`` (new, or a resume of the same spec) and count the rows
    already there: the run's stats so far and the row ids done."""
    results.prepare_output(out, spec)
    done = results.done_ids(out)
    return RunStats(out=out, total_rows=spec.n_rows,
                    done_before=len(done & set(range(spec.n_rows)))), done


@contextlib.contextmanager
def warm_client(client: Any = None, scheduler: str | None = None,
                n_workers: int | None = None, dashboard: bool = False) -> Iterator[Any]:
    """``client``, or one opened on ``scheduler`` / a local cluster, with every worker
    loading the compiled model (:class:`WarmUp`); CohortError if they cannot."""
    owned = client is None
    ctx: Any = (open_client(scheduler, n_workers, dashboard) if owned
                else contextlib.nullcontext(client))
    with ctx as cl:
        try:
            cl.register_plugin(WarmUp(ignore_sigint=owned))
        except Exception as exc:  # noqa: BLE001 - e.g. ModuleNotFoundError on a worker
            raise CohortError(f"the Dask workers cannot load the model ({type(exc).__name__}: "
                              f"{exc}); every worker needs the project installed") from None
        yield cl


def run_cohort(spec: CohortSpec, out: str | Path, *, client: Any = None,
               scheduler: str | None = None, n_workers: int | None = None,
               dashboard: bool = False, batch_size: int | None = None,
               progress: bool = False,
               on_batch: Callable[[RunStats], None] | None = None) -> RunStats:
    """Run (or resume) a cohort into ``out``; every finished batch is on disk at once.

    ``client``: an existing ``distributed.Client`` (tests, notebooks); else one
    is opened on ``scheduler`` or on a local cluster of ``n_workers`` processes.
    ``on_batch`` is called after each part file is written.
    """
    out = Path(out)
    stats, done = start_output(spec, out)
    remaining = spec.n_rows - stats.done_before
    if remaining == 0:
        return stats
    start = time.perf_counter()
    with warm_client(client, scheduler, n_workers, dashboard) as cl:
        threads = worker_threads(cl)
        stats.workers = threads
        size = batch_size or spec.batch_size or auto_batch_size(remaining, threads)
        stats.batch_size = size
        batches = plan_batches(spec, done, size)
        submit_all(cl, batches, spec, out, stats, threads, progress, on_batch)
        stats.worker_warmup_s = [v for v in cl.run(_worker_warmup).values()
                                 if not math.isnan(v)]
    stats.wall_s = time.perf_counter() - start
    return stats


def submit_all(client: Any, batches: Iterator[Any], spec: Any, out: Path,
               stats: RunStats, threads: int, progress: bool,
               on_batch: Callable[[RunStats], None] | None,
               task: Callable[[Any], dict[str, list[Any]]] = run_batch,
               types: dict[str, Any] | None = None) -> None:
    """Keep a bounded number of ``task(batch)`` in flight; write each result as a part file.

    ``task`` and ``types`` (the row schema) default to the cohort's; the population
    trial (:mod:`preterm_lung_sim.trial.population`) passes its own.

    A worker process that dies takes no rows with it: the scheduler reruns its
    tasks elsewhere. A batch under which workers died more often than the
    scheduler allows (``KilledWorker``: an infant that crashes its process, or
    exhausts its memory) is rerun one infant at a time, one such task in flight
    at once (so a crashing infant cannot take another one with it); an infant
    that kills its worker again is a row of status ``error`` saying so
    (``batch.lost_rows``), never a lost row.
    """
    names = spec.parameter_names
    queue = batches
    limit = max(2, IN_FLIGHT_PER_THREAD * threads)
    alone: list[Any] = []  # single infants to rerun after a KilledWorker, one at a time
    second_chance: set[str] = set()  # keys of those reruns

    pending: dict[str, Any] = {}  # key -> its batch

    def submit(batch: Any) -> Any:
        fut = client.submit(task, batch, pure=False, key=_key(batch))
        pending[fut.key] = batch
        return fut

    def next_alone() -> None:
        if alone and not second_chance:
            fut = submit(alone.pop(0))
            second_chance.add(fut.key)
            futures.add(fut)

    futures = as_completed([submit(b) for b in _take(queue, limit)])
    bar = tqdm(total=stats.total_rows, initial=stats.done_before, desc=spec.name,
               unit="patient", file=sys.stderr, disable=not progress, smoothing=0.1,
               dynamic_ncols=True)
    try:
        for fut in futures:
            batch = pending.pop(fut.key)
            rerun = fut.key in second_chance
            second_chance.discard(fut.key)
            columns = None
            try:
                columns = fut.result()
            except KilledWorker:
                if rerun:
                    columns = batch.lost_rows(
                        "KilledWorker: the worker process died running this infant, also "
                        "when it ran alone (a crash or out of memory in its run)")
                else:
                    alone.extend(batch.one_by_one())
            except Exception as exc:  # noqa: BLE001 - e.g. the task cannot be unpickled
                stats.failed_batches.append(f"{fut.key}: {type(exc).__name__}: {exc}")
            finally:
                fut.release()
            if columns is not None:
                results.write_part(out, columns, names, types)
                n = len(columns["patient_id"])
                stats.rows_written += n
                stats.batches += 1
                bar.update(n)
                if on_batch is not None:
                    on_batch(stats)
            next_alone()
            if not rerun:
                for b in _take(queue, 1):
                    futures.add(submit(b))
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(list(futures.futures))
        raise
    finally:
        bar.close()


def _key(batch: Any) -> str:
    return f"cohort-{batch.arm}-{batch.patient_ids[0]}-{os.getpid()}-{time.monotonic_ns()}"


def _take(it: Iterator[Any], n: int) -> list[Any]:
    out = []
    for _ in range(n):
        try:
            out.append(next(it))
        except StopIteration:
            break
    return out
