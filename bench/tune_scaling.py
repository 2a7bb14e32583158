#!/usr/bin/env python3
"""How ``arrow-tune`` scales: trials per minute with 1 and 2 workers, on the local process pool and
on a Dask ``LocalCluster``.

Each setting runs one study of ``--trials`` trials (the seed fixed, so every setting with the same
workers runs the same trials) on the same cell and trajectory, in a fresh output directory, as
``arrow-tune`` runs it: the executor started, every worker warmed (``executor.warm``), then the
trials, ``workers`` of them in flight.  Two figures per setting, both printed:

- **whole**: trials per minute over the whole wall time, from the executor's start (processes
  started, packages imported, kernels loaded) to the last trial told;
- **steady**: trials per minute once the executor is up, i.e. the executor's start and the
  workers' warm-up excluded: the rate a long study runs at.

and where the time went: each task's start and end on its worker (the workers' busy share of the
steady window, the mean task time), so a worker waiting on the parent shows.  The speed-up of 2
workers over 1 and Dask's time per trial against the pool's are given on the steady rate.
``--rounds R`` runs every setting R times, alternating the order (one round pool first, the next
Dask first, ...) so that a change of the machine's load falls on both; the load average is read
before and after each setting.

``--paired ROUNDS`` measures Dask's overhead per trial instead, paired: every executor of
``--executors`` started with the same workers and warmed, then ROUNDS rounds of one study of
``--trials`` trials on each in turn (order alternated), so that each round's figures are minutes
closer together than the settings above; the median over the rounds of each executor's time per
trial against the pool's in the same round.  ``dask_defaults`` is the LocalCluster with
distributed's own settings instead of arrow-tune's (``QUIET_WORKERS``).

    bench/tune_scaling.py [--config FILE] [--trajectory FILE] [--controller NAME] [--trials N]
                          [--workers 1 2] [--rounds R] [--executors pool dask dask_defaults]
                          [--paired ROUNDS] [--json FILE]

The default cell is ``config/tune.yaml`` (its parameters and extended L1's first gain, merged; no
variation) with a quicker homing, and the short example trajectory: a trial of a few simulated
seconds, so the figures show the executors rather than one long run.
A benchmark: prints figures, never fails on a time.
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from arrowd.config import load_config  # noqa: E402
from arrowd.tune import cellfiles, study as st  # noqa: E402
from arrowd.tune.executors import DaskExecutor, PoolExecutor, warm_worker  # noqa: E402

QUICK_CELL = """include: {base}
homing: {{search_speed_m_s: 0.02, latch_speed_m_s: 0.002, home_move_s: 0.3}}
tune:
  parameters:
    control.extended_l1.xi[0]: {{low: 10.0, high: 200.0, log: true}}
    control.l1.filter_omega_n: {{low: 6.0, high: 30.0}}
  variations: []
"""


def timed_call(fn, *args):
    """``fn(*args)`` in a worker, with the worker's pid and the task's start and end (the
    system's monotonic clock, one for every process of the machine)."""
    start = time.monotonic()
    result = fn(*args)
    return os.getpid(), start, time.monotonic(), result


class _Timed:
    def __init__(self, future, log: list):
        self.future, self.log = future, log

    def result(self):
        pid, start, end, result = self.future.result()
        self.log.append((pid, start, end))
        return result


class TimedExecutor:
    """An executor whose tasks' start and end on their worker are logged (``tasks``)."""

    def __init__(self, executor):
        self.executor, self.tasks = executor, []
        self.kind, self.workers = executor.kind, executor.workers

    def submit(self, fn, *args):
        return _Timed(self.executor.submit(timed_call, fn, *args), self.tasks)


def busy_figures(tasks: list, window: tuple, workers: int) -> dict:
    """The workers' busy share of ``window`` and the mean task time, from the tasks' log."""
    busy = sum(end - start for _, start, end in tasks)
    t0, t1 = window
    return {"tasks": len(tasks), "task_s_mean": busy / len(tasks),
            "workers_seen": len({pid for pid, _, _ in tasks}),
            "busy_share": busy / (workers * (t1 - t0))}


def one_setting(kind: str, workers: int, config: str, trajectory: str, controller: str,
                trials: int) -> dict:
    cfg = load_config(config)
    out = Path(tempfile.mkdtemp(prefix=f"tune-scaling-{kind}{workers}-"))
    spec = st.StudySpec(config, cfg.tune, controller, (trajectory,), trials, out, seed=5)
    load_before = os.getloadavg()[0]
    study = st.open_study(spec)
    t0 = time.monotonic()
    executor = _executor(kind, workers)
    try:
        shared = executor.share(cellfiles.collect(config, cfg, [trajectory]))
        executor.warm(warm_worker, shared)
        ready = time.monotonic()
        timed = TimedExecutor(executor)
        st.optimize(spec, timed, shared, study, st.Progress(trials, 0, io.StringIO()))
        end = time.monotonic()
    finally:
        executor.close()
    scores = [t.values[0] for t in st.finished(study) if t.values]
    steady = end - ready
    return {"executor": kind, "workers": workers, "trials": trials,
            "start_s": ready - t0, "whole_s": end - t0, "steady_s": steady,
            "whole_trials_per_min": trials / (end - t0) * 60.0,
            "steady_trials_per_min": trials / steady * 60.0,
            "steady_s_per_trial": steady / trials,
            **busy_figures(timed.tasks, (ready, end), workers),
            "best_rms_j_mm": min(scores) if scores else None,
            "load_average_before": load_before, "load_average_after": os.getloadavg()[0]}


def _executor(kind: str, workers: int):
    return (PoolExecutor(workers) if kind == "pool" else
            DaskExecutor("local", workers, {} if kind == "dask_defaults" else None))


def paired(kinds: list, workers: int, config: str, trajectory: str, controller: str,
           trials: int, rounds: int) -> dict:
    """Every executor of ``kinds`` started with ``workers`` workers and warmed, then ``rounds``
    rounds of one study of ``trials`` trials on each in turn (the order alternated; the same seed,
    so the same trials): each executor's time per trial in a round is measured within a minute or
    so of the others', where the settings above are minutes apart and the machine's speed drifts in
    between.  The median over the rounds of each executor's time per trial and of its ratio to
    the pool's in the same round."""
    cfg = load_config(config)
    bundle = cellfiles.collect(config, cfg, [trajectory])
    executors, shared = {}, {}
    try:
        for kind in kinds:
            executors[kind] = _executor(kind, workers)
            shared[kind] = executors[kind].share(bundle)
            executors[kind].warm(warm_worker, shared[kind])
        per_trial: dict[str, list] = {k: [] for k in kinds}
        for rnd in range(rounds):
            for kind in kinds if rnd % 2 == 0 else kinds[::-1]:
                out = Path(tempfile.mkdtemp(prefix=f"tune-paired-{kind}{workers}-"))
                spec = st.StudySpec(config, cfg.tune, controller, (trajectory,), trials, out, seed=5)
                study = st.open_study(spec)
                t0 = time.monotonic()
                st.optimize(spec, executors[kind], shared[kind], study,
                            st.Progress(trials, 0, io.StringIO()))
                per_trial[kind].append((time.monotonic() - t0) / trials)
    finally:
        for ex in executors.values():
            ex.close()
    pool = per_trial.get("pool")
    return {"workers": workers, "trials_per_round": trials, "rounds": rounds,
            "s_per_trial": per_trial,
            "s_per_trial_median": {k: statistics.median(v) for k, v in per_trial.items()},
            "overhead_pct_median": {k: 100.0 * (statistics.median(a / b for a, b in zip(v, pool)) - 1)
                                    for k, v in per_trial.items() if pool and k != "pool"}}


def summary(results: list, workers: list) -> dict:
    """Speed-ups and each Dask setting's overhead against the pool on the steady rate (each
    setting's median over the rounds)."""
    def median(kind, k, key):
        return statistics.median(r[key] for r in results if (r["executor"], r["workers"]) == (kind, k))

    kinds = list(dict.fromkeys(r["executor"] for r in results))
    lo, hi = min(workers), max(workers)
    out = {"speedup_steady": {}, "speedup_whole": {}, "dask_overhead_pct_steady": {}}
    for kind in kinds:
        if lo != hi:
            out["speedup_steady"][kind] = (median(kind, hi, "steady_trials_per_min")
                                           / median(kind, lo, "steady_trials_per_min"))
            out["speedup_whole"][kind] = (median(kind, hi, "whole_trials_per_min")
                                          / median(kind, lo, "whole_trials_per_min"))
    for kind in (k for k in kinds if k != "pool" and "pool" in kinds):
        table = out["dask_overhead_pct_steady"] if kind == "dask" else \
            out.setdefault(f"{kind}_overhead_pct_steady", {})
        for k in workers:
            pool, other = median("pool", k, "steady_s_per_trial"), median(kind, k, "steady_s_per_trial")
            table[str(k)] = 100.0 * (other - pool) / pool
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="a cell with a tune: section (default: a quick "
                                                   "cell over config/tune.yaml)")
    ap.add_argument("--trajectory", default=str(ROOT / "examples" / "short.csv"))
    ap.add_argument("--controller", default="extended_l1")
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rounds", type=int, default=1, help="every setting this many times, the "
                                                          "order alternated")
    ap.add_argument("--executors", nargs="+", default=["pool", "dask"],
                    choices=["pool", "dask", "dask_defaults"],
                    help="dask_defaults: the LocalCluster with distributed's own settings rather "
                         "than arrow-tune's (QUIET_WORKERS)")
    ap.add_argument("--paired", type=int, metavar="ROUNDS", default=0,
                    help="instead: every executor started at once, ROUNDS rounds of a study of "
                         "--trials trials on each in turn (Dask's overhead, paired by round)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    config = args.config
    if config is None:
        d = Path(tempfile.mkdtemp(prefix="tune-scaling-"))
        config = str(d / "cell.yaml")
        Path(config).write_text(QUICK_CELL.format(base=ROOT / "config" / "tune.yaml"))
    if args.paired:
        return main_paired(args, argv, config)
    settings = [(kind, k) for kind in args.executors for k in args.workers]
    results = []
    for rnd in range(args.rounds):
        for kind, k in settings if rnd % 2 == 0 else settings[::-1]:
            r = one_setting(kind, k, config, args.trajectory, args.controller, args.trials)
            r["round"] = rnd
            results.append(r)
            print(f"{kind:5s} {k} worker(s): {r['trials']} trials; whole {r['whole_s']:6.1f} s "
                  f"({r['whole_trials_per_min']:5.2f}/min, the start {r['start_s']:4.1f} s); "
                  f"steady {r['steady_trials_per_min']:5.2f}/min ({r['steady_s_per_trial']:4.2f} s "
                  f"per trial); workers busy {100 * r['busy_share']:3.0f} %, task "
                  f"{r['task_s_mean']:4.2f} s; load {r['load_average_before']:.2f} -> "
                  f"{r['load_average_after']:.2f}", flush=True)
    figures = summary(results, args.workers)
    for kind, s in figures["speedup_steady"].items():
        print(f"{kind}: {max(args.workers)} workers run {s:.2f} times the trials of "
              f"{min(args.workers)} per minute once started "
              f"({figures['speedup_whole'][kind]:.2f} times over the whole wall time)")
    for kind in args.executors:
        key = "dask_overhead_pct_steady" if kind == "dask" else f"{kind}_overhead_pct_steady"
        for k, o in figures.get(key, {}).items():
            print(f"{kind} against the pool, {k} worker(s): {o:+.1f} % time per trial once started")
    print(f"on {os.cpu_count()} cores (medians over {args.rounds} round(s))")
    if args.json:
        _write(args.json, argv, {"settings": results, **figures})
    return 0


def main_paired(args, argv, config) -> int:
    figures = []
    for k in args.workers:
        r = paired(args.executors, k, config, args.trajectory, args.controller, args.trials,
                   args.paired)
        figures.append(r)
        for kind, v in r["s_per_trial"].items():
            print(f"{kind:13s} {k} worker(s): {r['s_per_trial_median'][kind]:.3f} s per trial "
                  f"(median of {len(v)} rounds of {args.trials} trials: "
                  f"{', '.join(f'{x:.2f}' for x in v)})", flush=True)
        for kind, o in r["overhead_pct_median"].items():
            print(f"{kind} against the pool, {k} worker(s): {o:+.1f} % time per trial (median of "
                  f"the rounds' ratios)", flush=True)
    print(f"on {os.cpu_count()} cores")
    if args.json:
        _write(args.json, argv, {"paired": figures})
    return 0


def _write(path: str, argv, figures: dict) -> None:
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()
    Path(path).write_text(json.dumps({
        "bench": "bench/tune_scaling.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date": datetime.date.today().isoformat(), "commit": commit,
        "cores": os.cpu_count(), **figures}, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
