"""``arrow-tune --dask tcp://HOST:PORT`` on a running cluster: a scheduler and two workers, each its
own process (``python -m dask scheduler`` / ``python -m dask worker``), all of it and arrow-tune
inside a private network namespace that this test makes (``unshare -n``, lo up: no socket of the
cluster on the host's network).

Each worker starts in a directory of its own, in a mount namespace of its own where the cell's
directory is an empty tmpfs: the configuration, the file it includes and the trajectory reach the
workers only in the bundle that arrow-tune's ``share()`` sends them (each worker writes it under its
``TMPDIR``).  A study of two trials there gives the trials and scores, figure for figure, of the
same study on the local pool of two workers.  Run as a script (``FILE CELL_DIR WORK_DIR``), this
file is the part inside the namespace.
"""

from __future__ import annotations

import csv
import ctypes
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tunecell import CELL

from sim_plant import netns

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1",
           # a worker's connection to the scheduler on a loaded machine: distributed's 30 s is short
           DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT="300s")
WORKERS = 2


def tune_cmd(cell_dir: Path, *where: str) -> list[str]:
    return [sys.executable, "-m", "arrowd.tune.cli", "--config", "cell.yaml", "--controller",
            "extended_l1", "--trajectory", "short.csv", "--trials", "2", "--out", "out",
            "--seed", "3", *where]


def write_cell(d: Path) -> Path:
    d.mkdir(parents=True)
    (d / "cell.yaml").write_text(CELL)
    (d / "short.csv").write_bytes((ROOT / "examples" / "short.csv").read_bytes())
    return d


def rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def die_with_parent() -> None:
    """In a cluster process before its exec: SIGKILLed when this script ends, however it ends
    (PR_SET_PDEATHSIG), so that a study cut short leaves no scheduler or worker behind."""
    ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))


def listening(port: int, proc: subprocess.Popen, timeout: float = 600.0) -> None:
    """Once the scheduler accepts connections on ``port`` (a loaded machine may take long)."""
    deadline = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, f"the scheduler exited with {proc.returncode}"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=5).close()
            return
        except OSError:
            assert time.monotonic() < deadline, f"the scheduler not listening within {timeout} s"
            time.sleep(0.1)


def cluster_study(cell_dir: Path, work: Path) -> int:
    """Inside the namespace: the scheduler, the workers (the cell's directory hidden from each),
    then the study against the scheduler's address; arrow-tune's exit code."""
    from distributed import Client

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    logs = work / "logs"
    logs.mkdir(parents=True)
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], cwd=work, env=ENV,
                              preexec_fn=die_with_parent,
                              stdout=(logs / "scheduler.log").open("w"), stderr=subprocess.STDOUT)]
    listening(port, procs[0])            # a worker started before gives up connecting after 30 s
    for i in range(WORKERS):
        home = work / f"worker{i}"
        home.mkdir()
        worker = [sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                  "--no-nanny", "--no-dashboard", "--name", f"w{i}", "--local-directory", str(home)]
        hide = (f"mount -t tmpfs tmpfs {shlex.quote(str(cell_dir))} && "
                f"test ! -e {shlex.quote(str(cell_dir / 'cell.yaml'))} && "
                f"exec {' '.join(shlex.quote(a) for a in worker)}")
        procs.append(subprocess.Popen(["unshare", "-m", "sh", "-c", hide], cwd=home,
                                      env=dict(ENV, TMPDIR=str(home)), preexec_fn=die_with_parent,
                                      stdout=(logs / f"worker{i}.log").open("w"),
                                      stderr=subprocess.STDOUT))
    try:
        with Client(address, timeout=120) as client:
            # arrow-tune counts the workers it finds: both must be there, as in the pool's study
            client.wait_for_workers(WORKERS, timeout=600)
        return subprocess.run(tune_cmd(cell_dir, "--dask", address), cwd=cell_dir, env=ENV,
                              timeout=900).returncode
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:  # a worker's graceful close can outlast a loaded minute
                p.kill()
                p.wait(timeout=60)


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    """The same study on the cluster (inside the namespace) and on the local pool."""
    reason = netns.problem()
    if reason:
        pytest.skip(reason)
    d = tmp_path_factory.mktemp("tcp")
    cluster_cell, pool_cell = write_cell(d / "cluster-cell"), write_cell(d / "pool-cell")
    cluster = subprocess.run(netns.command([sys.executable, __file__, str(cluster_cell),
                                            str(d / "cluster")]),
                             cwd=d, env=ENV, capture_output=True, text=True, timeout=1200)
    pool = subprocess.run(tune_cmd(pool_cell, "--workers", str(WORKERS)), cwd=pool_cell, env=ENV,
                          capture_output=True, text=True, timeout=900)
    return d, cluster_cell, cluster, pool


def test_a_study_on_a_tcp_cluster_gives_the_pools_trials_and_scores(studies):
    d, cluster_cell, cluster, pool = studies
    logs = "".join(f"\n--- {p.name}\n{p.read_text()[-3000:]}"
                   for p in sorted((d / "cluster" / "logs").glob("*.log")))
    assert cluster.returncode == 0, cluster.stdout + cluster.stderr + logs
    assert pool.returncode == 0, pool.stdout + pool.stderr
    assert f"dask of {WORKERS} workers" in cluster.stdout
    assert f"pool of {WORKERS} workers" in pool.stdout
    a, b = rows(d / "pool-cell" / "out" / "trials.csv"), rows(cluster_cell / "out" / "trials.csv")
    assert len(a) == len(b) == 2
    assert all(r["status"] == "ok" and float(r["short/nominal:rms_j_mm"]) > 0 for r in b)
    assert a == b                        # parameters, every figure and estimate, as written


def test_the_workers_ran_on_the_bundle_they_were_sent(studies):
    d, cluster_cell, cluster, _ = studies
    assert cluster.returncode == 0, cluster.stdout + cluster.stderr
    for i in range(WORKERS):
        (written,) = (d / "cluster" / f"worker{i}").glob("arrow-tune-*")
        (cell,) = written.rglob("cell.yaml")
        assert cell.read_text() == CELL
        assert (cell.parent / "short.csv").read_bytes() == (cluster_cell / "short.csv").read_bytes()
        assert [p.name for p in written.rglob("sim.yaml")] == ["sim.yaml"]    # its include


if __name__ == "__main__":
    sys.exit(cluster_study(Path(sys.argv[1]), Path(sys.argv[2])))
