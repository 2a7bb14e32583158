"""The supervisor survives its cycle process: a killed cycle is a reported fault, and `reset`
starts a new one."""

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from arrowd.server import Client, RpcError

from conftest import ROOT
from waiting import cycle_pid, wait_for


def _start_daemon(config: Path, tmp_path: Path):
    """(the daemon's process, a client) once it is ``disabled``; its log in ``arrowd.log``."""
    sock = tmp_path / "d.sock"
    # the log to a file: a pipe nobody reads fills (64 kB: the config at start, the drives'
    # configuration logged twice) and the daemon blocks on its next log line
    log = open(tmp_path / "arrowd.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(config), "--socket", str(sock)],
                            stdout=subprocess.DEVNULL, stderr=log, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"),
                            cwd=str(tmp_path))
    log.close()
    try:
        wait_for(sock.exists, "the socket", 60.0)
        c = Client(str(sock))
        wait_for(lambda: c.call("status")["state"] == "disabled", "disabled", 60.0)
    except BaseException:
        proc.kill()
        raise
    return proc, c


def _stop_daemon(proc, c) -> None:
    c.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 0


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc")
def test_a_dead_cycle_process_is_a_fault_and_reset_restarts_it(tmp_path):
    proc, c = _start_daemon(ROOT / "config" / "sim.yaml", tmp_path)
    try:
        first = cycle_pid(proc.pid)
        os.kill(first, signal.SIGKILL)
        st = wait_for(lambda: (s := c.call("status"))["state"] == "fault" and s, "the fault", 60.0)
        assert st["fault"]["kind"] == "cycle_process_died"
        assert "exited" in st["fault"]["message"]
        with pytest.raises(RpcError) as err:                 # no motion without a cycle
            c.call("home")
        assert err.value.code == -32001
        r = c.call("reset", timeout=120)   # restarts the cycle process: seconds on a loaded machine
        assert r.get("restarted") is True
        st = wait_for(lambda: (s := c.call("status"))["state"] == "disabled" and s, "disabled again", 60.0)
        assert st["fault"] is None
        assert cycle_pid(proc.pid) != first
        # forked at the start (no thread yet: it shares the supervisor's pages), spawned again by
        # the reset (the supervisor's threads run by then); named arrowd-cycle both times
        text = (tmp_path / "arrowd.log").read_text()
        started = re.findall(r"cycle process (\d+) started \((\w+)\)", text)
        assert started == [(str(first), "fork"), (str(cycle_pid(proc.pid)), "spawn")]
        # the forked cycle logs as itself (its own handler, not the supervisor's inherited one)
        forked_part = text.split("started (fork)", 1)[1].split("started (spawn)", 1)[0]
        assert re.search(r" arrowd\[cycle\] INFO arrowd\.cycle: ", forked_part), forked_part[-2000:]
        assert not re.search(r" arrowd (DEBUG|INFO|WARNING|ERROR) arrowd\.cycle: ", text)
        _stop_daemon(proc, c)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_cycle_is_forked_only_from_a_lone_thread_that_will_not_lock_its_memory(tmp_path):
    """fork shares the supervisor's pages; with another thread running (a lock it holds would stay
    held in the child) or with loop.lock_memory (every page the cycle writes in its first cycles
    would be copied then) it is spawn.  Each case in a fresh interpreter: the test process's own
    threads do not decide it."""
    cfg = tmp_path / "c.yaml"
    code = ("import sys, threading\n"
            "from arrowd.supervisor import Supervisor\n"
            "if sys.argv[2] == 'thread':\n"
            "    threading.Thread(target=threading.Event().wait, daemon=True).start()\n"
            "print(Supervisor(sys.argv[1], sys.argv[3]).cycle_start_method())\n")

    def method(extra: str, thread: bool = False) -> str:
        cfg.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\n{extra}")
        r = subprocess.run([sys.executable, "-c", code, str(cfg), "thread" if thread else "-",
                            str(tmp_path / "s.sock")], capture_output=True, text=True, timeout=300,
                           env=dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1"))
        assert r.returncode == 0, r.stderr
        return r.stdout.strip()

    assert method("") == "fork"
    assert method("", thread=True) == "spawn"
    assert method("loop:\n  lock_memory: true\n") == "spawn"


LOCKED_ON_FAULT = """
import ctypes, ctypes.util, mmap, sys
from arrowd.realtime import lock_all_memory

def locked_kb():                               # resident and locked (VmLck counts whole mappings)
    for line in open("/proc/self/smaps_rollup"):
        if line.startswith("Locked:"):
            return int(line.split()[1])

libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
err = lock_all_memory(libc)
if err:
    print("skip", err)
    sys.exit(0)
before = locked_kb()
m = mmap.mmap(-1, 64 << 20)                   # mapped, not touched
mapped = locked_kb()
for at in range(0, 16 << 20, mmap.PAGESIZE):  # a quarter touched
    m[at] = 1
print(before, mapped, locked_kb())
"""


def test_memory_is_locked_as_it_is_touched():
    """lock_all_memory locks a page when it is first touched: a 64 MB mapping adds nothing locked
    until a quarter of it is written, then that quarter (the plain MCL_FUTURE would lock all 64 MB
    at the mmap: the whole of LLVM's library, a whole trajectory ring at its attach)."""
    r = subprocess.run([sys.executable, "-c", LOCKED_ON_FAULT], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr
    if r.stdout.startswith("skip"):
        pytest.skip(f"mlockall not permitted here (errno {r.stdout.split()[1]})")
    before, mapped, touched = map(int, r.stdout.split())
    assert before > 0
    assert mapped - before < 1024, (before, mapped)
    # the quarter, give or take the few pages the interpreter itself frees or touches meanwhile
    assert 16 * 1024 - 64 <= touched - before < 20 * 1024, (before, touched)


def _allowed(path: str) -> set[int]:
    """The CPUs in a ``/proc/.../status``'s ``Cpus_allowed_list`` ("0,2-5")."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("Cpus_allowed_list:"):
            cpus: set[int] = set()
            for part in line.split(":", 1)[1].strip().split(","):
                lo, _, hi = part.partition("-")
                cpus.update(range(int(lo), int(hi or lo) + 1))
            return cpus
    raise AssertionError(f"no Cpus_allowed_list in {path}")


@pytest.mark.skipif(not Path("/proc/self/task").exists() or not {0, 1} <= os.sched_getaffinity(0),
                    reason="needs /proc and CPUs 0 and 1")
def test_a_real_time_daemon_keeps_its_supervisor_off_the_cycles_cpus(tmp_path):
    """``loop.cpus: [1]`` in real time: the cycle process on CPU 1, every thread of the
    supervisor (the server's, the telemetry writer's, the main one) on the others, so its Python
    never runs on the cycle's CPU while the cycle sleeps."""
    cfg = tmp_path / "rt.yaml"
    cfg.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\nloop:\n  pacing: realtime\n  cpus: [1]\n")
    proc, c = _start_daemon(cfg, tmp_path)
    try:
        others = os.sched_getaffinity(0) - {1}

        def pinned():                           # the socket is up before the threads are moved
            tasks = list(Path(f"/proc/{proc.pid}/task").iterdir())
            return len(tasks) >= 3 and all(_allowed(str(t / "status")) == others for t in tasks)

        # the main thread, the server's, the writer's at least, all off CPU 1
        wait_for(pinned, "every supervisor thread off CPU 1", 60)
        assert _allowed(f"/proc/{cycle_pid(proc.pid)}/status") == {1}
        _stop_daemon(proc, c)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_an_idle_poller_spins_at_idle_priority_on_its_cpu_and_dies_with_its_parent():
    """plant.realtime.idle_poll: one process per CPU, pinned, SCHED_IDLE (it only takes time no
    one else wants), spinning; killed with the process that started it (PR_SET_PDEATHSIG)."""
    from arrowd.realtime import start_idle_pollers, stop_idle_pollers

    procs, warnings = start_idle_pollers([0])
    try:
        assert warnings == [] and len(procs) == 1
        pid = procs[0].pid
        wait_for(lambda: os.sched_getscheduler(pid) == os.SCHED_IDLE, "the poller at SCHED_IDLE", 60)
        assert os.sched_getaffinity(pid) == {0}
        started = _cpu_ticks(pid)            # its start-up's; spinning, it adds more
        wait_for(lambda: _cpu_ticks(pid) > started + 1, "the poller spinning", 60)
    finally:
        stop_idle_pollers(procs)
    assert procs[0].poll() is not None
    # started by a process that then dies: gone with it
    code = ("import sys, time\n"
            "from arrowd.realtime import start_idle_pollers\n"
            "procs, _ = start_idle_pollers([0])\n"
            "print(procs[0].pid, flush=True)\n"
            "time.sleep(0.5)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)
    assert out.returncode == 0, out.stderr
    orphan = int(out.stdout.split()[0])
    try:
        wait_for(lambda: not _alive(orphan), "the orphaned poller to die", 60)
    finally:                                          # never leave a spinner behind a failure
        if _alive(orphan):
            os.kill(orphan, signal.SIGKILL)


def _cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])          # utime + stime


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
