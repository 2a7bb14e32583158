"""End to end: ``arrow-tune`` studies of a few trials on the short example trajectory (a cell with a
quicker homing), on the local pool of two workers and on a Dask ``LocalCluster`` of two worker
processes; the same seed gives the same trials and scores on both.  The pool's study is killed
while its last two trials run and resumed: no trial lost, none run twice.  A plant variation that
faults makes the trial a failed one with its reason (in this process: the study's own loop with
each task run at once).  The best trial's ``best.yaml``, included
into a cell, passes ``arrowd --check``, and ``make demo``'s run (the daemon, on that cell) prints
the RMS_J the study reported.
"""

from __future__ import annotations

import csv
import io
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from tunecell import CELL

from conftest import ROOT
from waiting import wait_for

ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
TUNE = [sys.executable, "-m", "arrowd.tune.cli"]
DEMO_RMS = re.compile(r"run, extended L1 [^\n]*\n\s+RMS_J ([0-9.]+) mm")


#: its command, run in the directory of cell.yaml and short.csv
COMMAND = ("arrow-tune --config cell.yaml --controller extended_l1 --trajectory short.csv "
           "--trials 2 --out out --seed 3 --dask local --workers 2")


def write_cell(d: Path, variations: str = "") -> Path:
    cell = d / "cell.yaml"
    cell.write_text(CELL + variations)
    (d / "short.csv").write_bytes((ROOT / "examples" / "short.csv").read_bytes())
    return cell


def tune_cmd(cell: Path, out: Path, trials: int, *where: str) -> list[str]:
    return TUNE + ["--config", str(cell), "--controller", "extended_l1", "--trajectory",
                   str(cell.parent / "short.csv"), "--trials", str(trials), "--out", str(out),
                   "--seed", "3", *where]


def rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def study_of(out: Path) -> optuna.Study:
    return optuna.load_study(study_name="arrow-tune", storage=f"sqlite:///{out / 'study.db'}")


def told_and_running(out: Path) -> bool:
    if not (out / "study.db").exists():
        return False
    try:
        trials = study_of(out).get_trials(deepcopy=False)
    except Exception:  # noqa: BLE001 - the study is being created
        return False
    states = [t.state for t in trials]
    running = [t for t in trials if t.state == optuna.trial.TrialState.RUNNING]
    return (states.count(optuna.trial.TrialState.COMPLETE) == 2 and len(running) == 2
            and all("pid" in t.user_attrs for t in running))


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """A pool study of 4 trials killed while its last two run (the first two told), then resumed."""
    d = tmp_path_factory.mktemp("pool")
    cell, out = write_cell(d), d / "out"
    cmd = tune_cmd(cell, out, 4, "--workers", "2")
    first = subprocess.Popen(cmd, cwd=d, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, start_new_session=True)
    try:
        wait_for(lambda: told_and_running(out) or first.poll() is not None,
                 "the first two trials told and the last two running", 600, poll_s=0.2)
    finally:
        os.killpg(first.pid, signal.SIGKILL)           # the study and its workers, as a crash would
        first.communicate()
    interrupted = sorted(t.number for t in study_of(out).get_trials(
        deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)))
    resumed = subprocess.run(cmd, cwd=d, env=ENV, capture_output=True, text=True, timeout=900)
    return d, cell, out, interrupted, resumed


@pytest.fixture(scope="module")
def dask(tmp_path_factory):
    """docs/tuning.md's walk-through: two trials on a LocalCluster of two worker processes."""
    d = tmp_path_factory.mktemp("dask")
    write_cell(d)
    p = subprocess.run(TUNE + COMMAND.split()[1:], cwd=d, env=ENV, capture_output=True, text=True,
                       timeout=900)
    return d / "out", p


def doc_block(title: str) -> str:
    """The console or YAML block after the line ``<!-- tests/test_tune_study.py: TITLE -->``."""
    text = (ROOT / "docs/tuning.md").read_text()
    m = re.search(rf"<!-- tests/test_tune_study.py: {re.escape(title)} -->\n```\w+\n(.*?)```", text, re.S)
    assert m, f"docs/tuning.md has no block {title!r}"
    return m.group(1)


def test_a_killed_study_resumes_with_no_trial_lost_or_run_twice(pool):
    _, _, out, interrupted, resumed = pool
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert interrupted == [2, 3]
    assert "trials 2, 3 were interrupted: run again" in resumed.stdout
    study = study_of(out)
    trials = study.get_trials(deepcopy=False)
    done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert [t.number for t in done] == [0, 1, 4, 5]
    again = {t.user_attrs["rerun_of"]: t for t in done if "rerun_of" in t.user_attrs}
    assert sorted(again) == [2, 3]
    for n, t in again.items():
        assert trials[n].user_attrs["status"] == "interrupted" and trials[n].params == t.params
    values = [tuple(sorted(t.params.items())) for t in done]
    assert len(set(values)) == 4                          # four different trials, each told once
    table = rows(out / "trials.csv")
    assert [r["trial"] for r in table] == ["0", "1", "4", "5"]
    assert all(r["status"] == "ok" and float(r["short/nominal:rms_j_mm"]) > 0 for r in table)
    assert "4 trials told, 0 failed" in resumed.stdout and "mean RMS_J" in resumed.stdout
    for name in ("best.yaml", "report.txt", "history.png", "baseline.json"):
        assert (out / name).is_file(), name


def test_dask_local_cluster_gives_the_pools_trials_and_scores(pool, dask):
    out_dask, p = dask
    assert p.returncode == 0, p.stdout + p.stderr
    assert "dask of 2 workers" in p.stdout
    a, b = rows(pool[2] / "trials.csv")[:2], rows(out_dask / "trials.csv")
    assert len(b) == 2
    assert a == b                        # parameters, every figure and estimate, as written


def test_the_docs_walk_through_is_this_study(dask):
    out, p = dask
    assert doc_block("cell.yaml") == CELL
    shown = [line for line in p.stdout.splitlines() if not line.startswith("[")]   # the progress
    assert doc_block("the study") == f"$ {COMMAND}\n" + "\n".join(shown) + "\n"
    assert doc_block("best.yaml") == (out / "best.yaml").read_text()


def test_best_yaml_passes_check_and_the_demo_reproduces_its_rms_j(pool):
    d, _, out, _, _ = pool
    best_trial = min(rows(out / "trials.csv"), key=lambda r: float(r["objective_rms_j"]))
    assert f"trial {best_trial['trial']} " in (out / "best.yaml").read_text().splitlines()[0]
    tuned = d / "tuned.yaml"
    tuned.write_text(f"include: {out / 'best.yaml'}\n")
    check = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--check", "--config", str(tuned)],
                           env=ENV, capture_output=True, text=True, timeout=300)
    assert check.returncode == 0, check.stdout + check.stderr
    demo = subprocess.run([sys.executable, "-m", "arrowd.demo", "--config", str(tuned), "--moves",
                           str(ROOT / "examples" / "short.csv"), "--out", str(d / "demo")],
                          cwd=d, env=ENV, capture_output=True, text=True, timeout=600)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    shown = DEMO_RMS.search(demo.stdout).group(1)
    assert shown == f"{float(best_trial['short/nominal:rms_j_mm']):.4f}", demo.stdout


class InlineExecutor:
    """The executors' interface, each task run here at once (no process to start)."""

    kind, workers = "inline", 1

    def share(self, bundle):
        return bundle

    def submit(self, fn, *args):
        result = fn(*args)
        return type("Done", (), {"result": lambda self: result})()


def test_a_variation_that_faults_fails_the_trial_with_its_reason(tmp_path):
    from arrowd.config import load_config
    from arrowd.tune import cellfiles, outputs, study as st

    cell = write_cell(tmp_path, "  variations:\n    - {homing.timeout_s: 0.5}\n")
    cfg = load_config(cell)
    out = tmp_path / "out"
    out.mkdir()
    traj = str(tmp_path / "short.csv")
    spec = st.StudySpec(str(cell), cfg.tune, "extended_l1", (traj,), 1, out, seed=3)
    study = st.open_study(spec)
    executor = InlineExecutor()
    st.optimize(spec, executor, cellfiles.collect(str(cell), cfg, [traj]), study,
                st.Progress(1, 0, io.StringIO()))
    (trial,) = study.get_trials(deepcopy=False)
    assert trial.state == optuna.trial.TrialState.FAIL and trial.user_attrs["status"] == "fault"
    outputs.write_trials_csv(spec, study, out / "trials.csv")
    (row,) = rows(out / "trials.csv")
    assert row["status"] == "fault" and row["objective_rms_j"] == ""
    assert row["reason"].startswith("v1, short.csv: fault during homing: homing_failed"), row
    assert row["short/nominal:status"] == "ok" and float(row["short/nominal:rms_j_mm"]) > 0
    assert row["short/v1:status"] == "fault"
    assert outputs.best_trial(spec, study) is None
    assert "no trial survived every plant" in outputs.report(spec, study, [])
