"""Where a study's runs execute: a local process pool, or a Dask cluster (local or remote).

A task is one plant of one trial (:func:`run_task`: the cell's files, the trial's values and the
plant variation's, the controller; every trajectory run in turn after one homing), so a trial's
plants run side by side.  Both executors answer :meth:`submit` with a future whose ``result()``
is the task's list of run figures, and take the same tasks, so a study gives the same trials and
scores on either.  Before the study, :meth:`warm` has every worker run :func:`warm_worker`
once (the bundle written, the run's kernels loaded from numba's cache), all workers side by side:
no trial waits for a worker's start, and each worker's start is paid once, in parallel, not in
the first trials.  Dask is optional (the ``tune`` extra) and imported only when asked for.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing as mp
import os
import warnings
from dataclasses import asdict

from arrowd.config import load_config_with
from arrowd.errors import ArrowdError
from arrowd.tune.cellfiles import Bundle, materialize
from arrowd.tune.lockstep import RunResult, run_variation, warm_up


def run_task(bundle: Bundle, overrides: dict, controller: str) -> list[dict]:
    """One plant of one trial, in a worker: its runs' figures (:class:`RunResult` as dicts).  A
    configuration the values make invalid, or a run that cannot end, fails each run with the
    reason (status ``error``) rather than the study."""
    logging.getLogger("arrowd").setLevel(logging.WARNING)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    where = materialize(bundle)
    try:
        cfg = load_config_with(where / bundle.config, overrides)
        results = run_variation(cfg, controller, [str(where / t) for t in bundle.trajectories])
    except (ArrowdError, RuntimeError) as exc:
        results = [RunResult("error", f"{type(exc).__name__}: {exc}")] * len(bundle.trajectories)
    return [asdict(r) for r in results]


def warm_worker(bundle: Bundle) -> int:
    """A worker made ready for its first task: ``bundle`` written to its directory, and the
    kernels of a run of the bundle's configuration loaded from numba's cache (the cycle and its
    soft plant started and shut down); the worker's pid.  A configuration that does not load or
    start is left for the tasks to report."""
    logging.getLogger("arrowd").setLevel(logging.WARNING)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    where = materialize(bundle)
    try:
        warm_up(load_config_with(where / bundle.config, {}))
    except (ArrowdError, RuntimeError):
        pass
    return os.getpid()


#: seconds a pool's worker waits for the others to start (:meth:`PoolExecutor.warm`)
START_TIMEOUT_S = 300.0
_STARTED = None          #: the pool's barrier, in each of its workers


def _keep_barrier(barrier) -> None:
    global _STARTED
    _STARTED = barrier


def _once_per_worker(fn, args):
    # a worker holds its task until every worker holds one: each runs exactly one
    _STARTED.wait(timeout=START_TIMEOUT_S)
    return fn(*args)


class PoolExecutor:
    """``workers`` local processes (started fresh, not forked from this one)."""

    kind = "pool"

    def __init__(self, workers: int):
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        self.workers = workers
        ctx = mp.get_context("spawn")
        self._pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                            initializer=_keep_barrier,
                                            initargs=(ctx.Barrier(workers),))

    def share(self, bundle: Bundle):
        return bundle

    def warm(self, fn, *args) -> list:
        """``fn(*args)`` once in every worker, all started now (the pool starts a worker for
        each task submitted while none is idle); their results."""
        futures = [self._pool.submit(_once_per_worker, fn, args) for _ in range(self.workers)]
        return [f.result() for f in futures]

    def submit(self, fn, *args):
        return self._pool.submit(fn, *args)

    def close(self, cancel: bool = False) -> None:
        """Wait for the workers to finish; with ``cancel`` (Ctrl-C) end them, their runs lost (the
        study runs those trials again when resumed).  Python 3.11's pool has no public way to end
        its workers: its process table is read for their pids."""
        if cancel:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
        self._pool.shutdown(wait=not cancel, cancel_futures=cancel)


class DaskExecutor:
    """A Dask cluster: ``local`` a ``LocalCluster`` of ``workers`` processes of one thread each
    (:data:`QUIET_WORKERS` unless ``settings`` gives others), or the address of a running cluster's scheduler (``tcp://HOST:PORT``;
    its workers' settings are the cluster's own: docs/tuning.md gives the same ones)."""

    kind = "dask"

    def __init__(self, address: str, workers: int, settings: dict | None = None):
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        # distributed is optional (the tune extra) and slow to import: only a Dask study needs it
        import dask
        from distributed import Client, LocalCluster

        self._cluster = None
        self._placed: dict[str, list] = {}      #: this executor's tasks by the worker chosen
        if address == "local":
            # on loopback, no dashboard; the scheduler's HTTP routes take a free port when
            # another cluster holds distributed's default one (and say so: a warning not needed)
            warnings.filterwarnings("ignore", message="Port .* is already in use")
            with dask.config.set(QUIET_WORKERS if settings is None else settings):
                self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1,
                                             processes=True, host="127.0.0.1",
                                             dashboard_address=None, silence_logs=logging.ERROR)
            self._client = Client(self._cluster)
            self.workers = workers
        else:
            self._client = Client(address)
            self._client.wait_for_workers(1)
            self.workers = len(self._client.scheduler_info().get("workers", {}))

    def share(self, bundle: Bundle):
        """The bundle sent once to every worker (tasks then name it)."""
        return self._client.scatter(bundle, broadcast=True, hash=False)

    def warm(self, fn, *args) -> list:
        """``fn(*args)`` once on every worker of the cluster (a task bound to each); their
        results."""
        futures = [self._client.submit(fn, *args, workers=[w], allow_other_workers=False,
                                       pure=False)
                   for w in self._client.scheduler_info()["workers"]]
        return [f.result() for f in futures]

    def submit(self, fn, *args):
        """``fn(*args)`` on the worker with the fewest of this executor's tasks not yet done (the
        first such in the scheduler's order), other workers allowed if it is lost.  The scheduler
        alone may place a task on a busy worker while another idles: with a running task past
        its estimated duration both look free, and the task waits until work stealing moves it
        (most of a second) or the busy worker is done."""
        workers = list(self._client.scheduler_info()["workers"])
        pending = {w: sum(1 for f in fs if not f.done()) for w, fs in self._placed.items()}
        worker = min(workers, key=lambda w: pending.get(w, 0))
        future = self._client.submit(fn, *args, pure=False, workers=[worker],
                                     allow_other_workers=True)
        self._placed.setdefault(worker, []).append(future)
        self._placed[worker] = [f for f in self._placed[worker] if not f.done()]
        return future

    def close(self, cancel: bool = False) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


#: a LocalCluster's settings for tasks of seconds of one CPU each: distributed's statistical
#: profiler samples every thread's stack every 10 ms and its event loop wakes every 20 ms to time
#: itself (and the memory and system monitors more often than a task of seconds needs); each takes
#: the GIL and a core from the run beside it, the run's time Dask adds over the pool
QUIET_WORKERS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}


def make_executor(workers: int | None, dask: str | None):
    """The executor the command line asks for (``workers`` None: every core)."""
    k = workers or os.cpu_count() or 1
    return DaskExecutor(dask, k) if dask else PoolExecutor(k)
