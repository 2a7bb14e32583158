"""``arrow-tune``: tune a cell's controller on its own soft plant (docs/tuning.md).

    arrow-tune --config CELL.yaml --controller NAME --trajectory FILE [FILE ...] --trials N
               --out DIR [--workers K] [--dask local | --dask tcp://HOST:PORT]
               [--study NAME --storage URL] [--seed S] [--objectives rms_j[,peak_force]]

Exit code 0 when the study ran (its trials told, the outputs written), 1 on a refused
configuration or when no trial survived every plant, 130 on Ctrl-C (the study resumes where it
stopped when the same command is given again).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from arrowd.errors import ArrowdError
from arrowd.states import CONTROLLER_NAMES


def _count(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else (many or one + 's')}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="arrow-tune", description="Tune a cell's controller on its "
                                "own soft plant: an Optuna study (docs/tuning.md).")
    p.add_argument("--config", required=True, metavar="CELL.yaml",
                   help="the cell's configuration, with a tune: section")
    p.add_argument("--controller", required=True, choices=CONTROLLER_NAMES,
                   help="the controller whose gains the study tunes")
    p.add_argument("--trajectory", required=True, nargs="+", metavar="FILE",
                   help="trajectory files (as arrowctl run takes them), run in this order")
    p.add_argument("--trials", required=True, type=int, metavar="N",
                   help="trials in the study (a resumed study runs the ones missing)")
    p.add_argument("--out", required=True, metavar="DIR", help="the study and its outputs")
    p.add_argument("--workers", type=int, metavar="K",
                   help="worker processes of the local pool, or of the LocalCluster with --dask "
                        "local (default: every core)")
    p.add_argument("--dask", metavar="local|tcp://HOST:PORT",
                       help="run on a Dask LocalCluster (local) or a running cluster's scheduler")
    p.add_argument("--study", default="arrow-tune", metavar="NAME", help="the study's name")
    p.add_argument("--storage", metavar="URL",
                   help="an Optuna storage URL, or journal:FILE (default: sqlite in DIR)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="the sampler's seed")
    p.add_argument("--objectives", default="rms_j", metavar="LIST",
                   help="rms_j (TPE), or rms_j,peak_force (NSGA-II, a Pareto front)")
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    objectives = tuple(o.strip() for o in args.objectives.split(",") if o.strip())
    if objectives not in (("rms_j",), ("rms_j", "peak_force")):
        parser.error("--objectives: rms_j or rms_j,peak_force")
    if args.trials < 1:
        parser.error("--trials: at least 1")
    if args.workers is not None and args.workers < 1:
        parser.error("--workers: at least 1")
    for t in args.trajectory:
        if not Path(t).is_file():
            parser.error(f"--trajectory: no such file {t}")
    # Optuna, the executors and the cycle are imported only once the options are known good
    from arrowd.config import load_config
    from arrowd.tune import cellfiles, outputs, study as st
    from arrowd.tune.executors import make_executor, warm_worker

    try:
        cfg = load_config(args.config)
    except ArrowdError as exc:
        print(f"arrow-tune: {exc}", file=sys.stderr)
        return 1
    tune = cfg.sections.get("tune")
    if tune is None:
        print(f"arrow-tune: {args.config}: no tune: section (docs/tuning.md)", file=sys.stderr)
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = st.StudySpec(args.config, tune, args.controller, tuple(args.trajectory), args.trials,
                        out, objectives, args.seed, args.study, args.storage)
    bundle = cellfiles.collect(args.config, cfg, args.trajectory)
    study = st.open_study(spec)
    requeued = st.requeue_interrupted(study)
    if requeued:
        print(f"arrow-tune: trials {', '.join(map(str, requeued))} were interrupted: run again")
    done = len(st.finished(study))
    executor = make_executor(args.workers, args.dask)
    print(f"arrow-tune: study {spec.study_name!r} in {out}: {done} of {spec.trials} trials done; "
          f"{_count(len(tune.parameters), 'parameter')}, "
          f"{_count(len(spec.trajectories), 'trajectory', 'trajectories')} x "
          f"{_count(len(spec.variations), 'plant')}, {executor.kind} of "
          f"{_count(executor.workers, 'worker')}",
          flush=True)
    cancel = False
    try:
        shared = executor.share(bundle)
        executor.warm(warm_worker, shared)
        base = st.baseline(executor, shared, spec)
        progress = st.Progress(spec.trials, done, sys.stdout)

        def write_csv(s):
            outputs.write_trials_csv(spec, s, out / "trials.csv")

        st.optimize(spec, executor, shared, study, progress, on_told=write_csv)
        text = outputs.write_all(spec, study, base)
    except KeyboardInterrupt:
        cancel = True
        print("\narrow-tune: interrupted; the same command resumes the study", file=sys.stderr)
        return 130
    finally:
        executor.close(cancel=cancel)
    print(text)
    print(f"outputs     {out}: trials.csv, best.yaml, report.txt, "
          + ("pareto.png" if len(objectives) == 2 else "history.png"))
    return 0 if outputs.best_trial(spec, study) is not None else 1


if __name__ == "__main__":
    sys.exit(main())
