"""An ``arrow-tune`` study: Optuna asks for trials, the executor runs their plants, Optuna is told.

One trial more than there are workers is in flight: trial ``n`` is asked once trial
``n - workers - 1`` is told, and trials are told in the order they were asked, so what the
sampler knows when it draws a trial depends on the seed and the number of workers alone, never on
which run finished first: the same seed and workers give the same trials and scores on the pool
and on Dask.  One trial per worker runs; the one beyond is asked ahead and submitted the moment
the oldest trial's runs are in, so that no worker waits while this process tells a trial and
asks the next (Optuna's storage is read and written then), nor for a whole batch to end, and no
task waits in a busy worker's queue.  The sampler is TPE for one objective, NSGA-II for two
(``rms_j,peak_force``), seeded with the seed plus the trials already in the study, so a resumed
study does not draw its first trials again.

The study lives in its storage (a SQLite file in the output directory unless ``--storage`` names
another URL, or ``journal:FILE`` for Optuna's journal file): each trial is stored when it is asked
(running, with this host and process) and when it is told.  A study stopped by Ctrl-C or killed
leaves its trials in flight running; the next start finds those trials (this host's, their
process gone), marks them ``interrupted`` and asks for their values again, so no trial is lost
and none is run twice.  The config's own values run once too (the baseline the report compares with), kept in
``baseline.json``.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

# optuna is optional (the tune extra): arrow-tune alone imports this module
import optuna

from arrowd.server.lock import process_alive
from arrowd.tune.executors import run_task

OBJECTIVES = ("rms_j", "peak_force")
INTERRUPTED = "interrupted"


@dataclass
class StudySpec:
    config_path: str
    tune: object                  #: arrowd.config.tune.TuneConfig
    controller: str
    trajectories: tuple           #: the files as given
    trials: int
    out: Path
    objectives: tuple = ("rms_j",)
    seed: int = 0
    study_name: str = "arrow-tune"
    storage: str | None = None

    @property
    def variations(self) -> list[tuple[str, dict]]:
        """(label, overrides): the nominal plant, then each variation of the tune section."""
        return [("nominal", {})] + [(f"v{i + 1}", dict(v)) for i, v in enumerate(self.tune.variations)]


def storage_of(spec: StudySpec):
    url = spec.storage or f"sqlite:///{(spec.out / 'study.db').absolute()}"
    if url.startswith("journal:"):
        from optuna.storages import JournalStorage
        from optuna.storages.journal import JournalFileBackend

        return JournalStorage(JournalFileBackend(url[len("journal:"):]))
    return url


def distributions(spec: StudySpec) -> dict:
    return {p.path: optuna.distributions.FloatDistribution(p.low, p.high, log=p.log, step=p.step)
            for p in spec.tune.parameters}


def _sampler(spec: StudySpec, done: int):
    seed = spec.seed + done
    if len(spec.objectives) == 1:
        return optuna.samplers.TPESampler(seed=seed)
    return optuna.samplers.NSGAIISampler(seed=seed, population_size=max(4, min(50, spec.trials // 4)))


def open_study(spec: StudySpec) -> optuna.Study:
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = storage_of(spec)
    probe = optuna.create_study(study_name=spec.study_name, storage=storage, load_if_exists=True,
                                directions=["minimize"] * len(spec.objectives))
    done = len(probe.get_trials(deepcopy=False))
    return optuna.load_study(study_name=spec.study_name, storage=storage,
                             sampler=_sampler(spec, done))



def requeue_interrupted(study: optuna.Study) -> list[int]:
    """This host's running trials whose process is gone: marked interrupted, their values asked
    again (the numbers of the trials requeued)."""
    host = socket.gethostname()
    requeued = []
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        a = t.user_attrs
        if a.get("host") != host or process_alive(int(a.get("pid", -1))):
            continue
        study._storage.set_trial_user_attr(t._trial_id, "status", INTERRUPTED)
        study.tell(t.number, state=optuna.trial.TrialState.FAIL)
        study.enqueue_trial(t.params, user_attrs={"rerun_of": t.number}, skip_if_exists=False)
        requeued.append(t.number)
    return requeued


def finished(study: optuna.Study) -> list:
    """The trials told (complete or failed), the interrupted ones left out."""
    done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
    return [t for t in study.get_trials(deepcopy=False, states=done)
            if t.user_attrs.get("status") != INTERRUPTED]


def score(spec: StudySpec, runs: list[list[dict]]) -> tuple[str, str, list[float] | None]:
    """(status, reason, objective values) of a trial's runs: ``runs[variation][trajectory]``."""
    for (label, _), per_traj in zip(spec.variations, runs):
        for path, r in zip(spec.trajectories, per_traj):
            if r["status"] != "ok":
                return r["status"], f"{label}, {Path(path).name}: {r['reason']}", None
    flat = [r for per_traj in runs for r in per_traj]
    values = {"rms_j": sum(r["rms_j_mm"] for r in flat) / len(flat),
              "peak_force": max(r["peak_force_n"] for r in flat)}
    return "ok", "", [values[o] for o in spec.objectives]


class Progress:
    """One line per trial told: trials done, the best so far, the rate and the time left (rewritten
    in place on a terminal)."""

    def __init__(self, total: int, start: int, stream):
        self.total, self.start, self.stream = total, start, stream
        self.t0 = time.monotonic()
        self.tty = stream.isatty()

    def update(self, done: int, best: str) -> None:
        elapsed = time.monotonic() - self.t0
        rate = (done - self.start) / elapsed * 60.0 if elapsed > 0 and done > self.start else 0.0
        left = (self.total - done) / rate if rate > 0 else math.nan
        n = int(20 * done / max(1, self.total))
        text = (f"[{'#' * n}{'-' * (20 - n)}] {done}/{self.total} trials, best {best}, "
                f"{rate:.2f} trials/min, "
                + (f"~{left:.1f} min left" if math.isfinite(left) else "time left unknown"))
        if self.tty:
            self.stream.write("\r" + text + " " * 4)
            if done >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def _best_text(study: optuna.Study, spec: StudySpec, told: list) -> str:
    ok = [t for t in told if t.state == optuna.trial.TrialState.COMPLETE]
    if not ok:
        return "none yet"
    if len(spec.objectives) == 1:
        b = min(ok, key=lambda t: t.values[0])
        return f"RMS_J {b.values[0]:.5f} mm (trial {b.number})"
    return f"{len(study.best_trials)} on the Pareto front"


def _submit_plants(executor, shared, spec: StudySpec, params: dict) -> list:
    return [executor.submit(run_task, shared, {**params, **var}, spec.controller)
            for _, var in spec.variations]


def baseline(executor, shared, spec: StudySpec) -> list[list[dict]]:
    """The config's own values on every plant (``baseline.json`` in the output, run once)."""
    path = spec.out / "baseline.json"
    if path.exists():
        return json.loads(path.read_text())
    runs = [f.result() for f in _submit_plants(executor, shared, spec, {})]
    path.write_text(json.dumps(runs, indent=1) + "\n")
    return runs


def optimize(spec: StudySpec, executor, shared, study: optuna.Study, progress: Progress,
             on_told=None) -> None:
    """Ask, run and tell until ``spec.trials`` trials are told: ``executor.workers`` running and
    the next one asked, submitted as soon as the oldest trial's runs are in (``on_told(study)``
    after each trial told)."""
    dists = distributions(spec)
    host, pid = socket.gethostname(), os.getpid()
    asked = len(finished(study))

    def ask():
        nonlocal asked
        trial = study.ask(dists)
        trial.set_user_attr("host", host)
        trial.set_user_attr("pid", pid)
        asked += 1
        return trial

    in_flight: deque = deque()
    while asked < spec.trials and len(in_flight) < executor.workers:
        trial = ask()
        in_flight.append((trial, _submit_plants(executor, shared, spec, trial.params)))
    held = ask() if asked < spec.trials else None
    while in_flight:
        trial, futures = in_flight.popleft()
        runs = [f.result() for f in futures]
        if held is not None:          # to the worker just freed, before this trial is told
            in_flight.append((held, _submit_plants(executor, shared, spec, held.params)))
            held = None
        status, reason, values = score(spec, runs)
        trial.set_user_attr("runs", runs)
        trial.set_user_attr("status", status)
        trial.set_user_attr("reason", reason)
        if values is None:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        else:
            study.tell(trial, values)
        if asked < spec.trials:
            held = ask()
        told = finished(study)
        progress.update(len(told), _best_text(study, spec, told))
        if on_told is not None:
            on_told(study)
