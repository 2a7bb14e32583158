#!/usr/bin/env python3
"""How ``arrow-tune`` scales: trials per minute with 1 and 2 workers, on the local process pool and
on a Dask ``LocalCluster``.

Each setting runs one study of ``--trials`` trials (the seed fixed, so every setting runs the same
trials) on the same cell and trajectory, in a fresh output directory; the executor's start and the
workers' first run (the kernels loaded from numba's cache, the baseline of the config's own
values) come before the clock starts.  Prints trials per minute, the speed-up of 2 workers over 1
on each executor, and Dask's time per trial against the pool's with the same workers (its
overhead: scheduling, the task's arguments and results through the scheduler).

    bench/tune_scaling.py [--config FILE] [--trajectory FILE] [--controller NAME] [--trials N]
                          [--workers 1 2] [--json FILE]

The default cell is ``config/tune.yaml`` (its parameters and extended L1's first gain, merged; no
variation) with a quicker homing, and the short example trajectory: a trial of a few simulated
seconds, so the figures show the executors rather than one long run.
A benchmark: prints figures, never fails on a time.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from arrowd.config import load_config  # noqa: E402
from arrowd.tune import cellfiles, study as st  # noqa: E402
from arrowd.tune.executors import DaskExecutor, PoolExecutor  # noqa: E402

QUICK_CELL = """include: {base}
homing: {{search_speed_m_s: 0.02, latch_speed_m_s: 0.002, home_move_s: 0.3}}
tune:
  parameters:
    control.extended_l1.xi[0]: {{low: 10.0, high: 200.0, log: true}}
    control.l1.filter_omega_n: {{low: 6.0, high: 30.0}}
  variations: []
"""


def one_setting(kind: str, workers: int, config: str, trajectory: str, controller: str,
                trials: int) -> dict:
    cfg = load_config(config)
    out = Path(tempfile.mkdtemp(prefix=f"tune-scaling-{kind}{workers}-"))
    spec = st.StudySpec(config, cfg.tune, controller, (trajectory,), trials, out, seed=5)
    executor = PoolExecutor(workers) if kind == "pool" else DaskExecutor("local", workers)
    try:
        shared = executor.share(cellfiles.collect(config, cfg, [trajectory]))
        # every worker's first run (kernels from the cache) before the clock
        for f in [executor.submit(st.run_task, shared, {}, controller) for _ in range(workers)]:
            f.result()
        study = st.open_study(spec)
        t0 = time.perf_counter()
        st.optimize(spec, executor, shared, study, st.Progress(trials, 0, io.StringIO()))
        wall = time.perf_counter() - t0
    finally:
        executor.close()
    scores = [t.values[0] for t in st.finished(study) if t.values]
    return {"executor": kind, "workers": workers, "trials": trials, "wall_s": wall,
            "s_per_trial": wall / trials, "trials_per_min": trials / wall * 60.0,
            "best_rms_j_mm": min(scores) if scores else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="a cell with a tune: section (default: a quick "
                                                   "cell over config/tune.yaml)")
    ap.add_argument("--trajectory", default=str(ROOT / "examples" / "short.csv"))
    ap.add_argument("--controller", default="extended_l1")
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    config = args.config
    if config is None:
        d = Path(tempfile.mkdtemp(prefix="tune-scaling-"))
        config = str(d / "cell.yaml")
        Path(config).write_text(QUICK_CELL.format(base=ROOT / "config" / "tune.yaml"))
    results = []
    for kind in ("pool", "dask"):
        for k in args.workers:
            r = one_setting(kind, k, config, args.trajectory, args.controller, args.trials)
            results.append(r)
            print(f"{kind:5s} {k} worker(s): {r['trials']} trials in {r['wall_s']:6.1f} s, "
                  f"{r['trials_per_min']:6.2f} trials/min, {r['s_per_trial']:5.2f} s per trial",
                  flush=True)
    by = {(r["executor"], r["workers"]): r for r in results}
    speedup = {kind: by[(kind, max(args.workers))]["trials_per_min"]
               / by[(kind, min(args.workers))]["trials_per_min"]
               for kind in ("pool", "dask") if len(args.workers) > 1}
    overhead = {k: 100.0 * (by[("dask", k)]["s_per_trial"] - by[("pool", k)]["s_per_trial"])
                / by[("pool", k)]["s_per_trial"] for k in args.workers}
    for kind, s in speedup.items():
        print(f"{kind}: {max(args.workers)} workers run {s:.2f} times the trials of "
              f"{min(args.workers)} per minute")
    for k, o in overhead.items():
        print(f"dask against the pool, {k} worker(s): {o:+.1f} % time per trial")
    print(f"on {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the end")
    if args.json:
        Path(args.json).write_text(json.dumps({"settings": results, "speedup": speedup,
                                               "dask_overhead_pct": overhead,
                                               "cores": os.cpu_count(),
                                               "load_average_end": os.getloadavg()[0]},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
