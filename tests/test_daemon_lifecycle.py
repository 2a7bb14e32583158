"""The daemon's start and end on the soft plant: one daemon per cell (the lock next to the socket),
SIGHUP as a controlled stop, a killed supervisor's cycle process stopping the robot and exiting.

Each test runs real ``arrowd`` processes (config/sim.yaml with quick homing) and waits for the
states it expects, with generous upper bounds; the figures asserted are the cycle's own (its log
line when it disables the drives: state, reference and measured joint speed)."""

from __future__ import annotations

import os
import re
import signal
from pathlib import Path

import pytest

import waiting
from conftest import ROOT
from daemonhelp import WAIT_S, Daemon, Daemons, write_config
from waiting import cycle_pid

DISABLING = re.compile(r"disabling the drives at cycle (\d+): state (\w+), reference (\w+), "
                       r"max joint speed ([0-9.]+) m/s")
SIM = ROOT / "config" / "sim.yaml"


def wait_for(pred, what):
    return waiting.wait_for(pred, what, WAIT_S, 0.05)


def gone(pid: int) -> bool:
    """The process has exited (a zombie of a parent that does not reap counts as exited)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return True


@pytest.fixture
def place(short_tmp):
    """``place(name)`` starts a daemon on config/sim.yaml with quick homing (``quick_homing=False``:
    as shipped) in this test's directory."""
    quick = write_config(short_tmp)
    with Daemons(short_tmp) as start:
        yield lambda name="a", quick_homing=True: start(quick if quick_homing else SIM, name)


def disabling(log: str) -> tuple[int, str, str, float]:
    m = DISABLING.findall(log)
    assert m, log[-3000:]
    cycles, state, ref, speed = m[-1]
    return int(cycles), state, ref, float(speed)


# ------------------------------------------------------------------ two daemons
def test_a_second_daemon_stops_before_any_bus_naming_the_lock_and_its_holders(place):
    a = place("a")
    first = a.wait_state("disabled")
    inode = os.stat(a.socket).st_ino
    lock = Path(str(a.socket) + ".lock")
    a_cycle = cycle_pid(a.proc.pid)
    assert lock.read_text().split() == [str(a.proc.pid), str(a_cycle)]
    # the cycle process holds the same open file: the lock outlives a killed supervisor
    assert any(os.readlink(f"/proc/{a_cycle}/fd/{fd}") == str(lock) for fd in os.listdir(f"/proc/{a_cycle}/fd"))

    b = place("b")
    assert b.wait_exit() == 1
    text = b.log()
    assert f"another arrowd holds {lock}" in text
    assert f"pid {a.proc.pid} (supervisor)" in text and f"pid {a_cycle} (cycle process)" in text
    assert "one daemon per cell" in text and "Traceback" not in text
    assert "arrowd[cycle]" not in text and "numba" not in text     # no cycle process, no bus opened

    assert lock.read_text().split() == [str(a.proc.pid), str(a_cycle)]    # left as it was
    st = a.wait_state("disabled")                  # the first daemon never noticed
    assert st["fault"] is None and st["cycle"]["cycles"] > first["cycle"]["cycles"]
    assert os.stat(a.socket).st_ino == inode

    a.proc.send_signal(signal.SIGTERM)
    assert a.wait_exit() == 0
    assert not a.socket.exists() and not lock.exists()    # a clean stop frees the cell


def test_a_killed_daemon_leaves_a_stale_socket_and_lock_the_next_one_takes(place):
    a = place("a")
    a.wait_state("disabled")
    a.kill()                                          # SIGKILL to the group: nobody cleans up
    assert a.socket.exists()
    b = place("b")
    b.wait_state("disabled")
    assert "removing stale socket" in b.log()
    b.proc.send_signal(signal.SIGTERM)
    assert b.wait_exit() == 0


# ------------------------------------------------------------------ signals
def start_move(d: Daemon, duration: float = 4.0) -> None:
    with d.client() as c:
        c.call("move_to", pose=[0.06, 0.0, -0.30, 0.0], duration=duration)

    def at_speed():
        st = d.status()
        assert st["state"] == "running", st
        p = st["progress"]
        return p and p["done"] > 0.25 * p["total"]
    wait_for(at_speed, "the move at speed")


@pytest.mark.parametrize("to", ["supervisor", "process group"])
def test_sighup_is_a_controlled_stop(place, to):
    d = place("a")
    d.home()
    start_move(d)
    if to == "supervisor":
        os.kill(d.proc.pid, signal.SIGHUP)
    else:
        os.killpg(d.proc.pid, signal.SIGHUP)
    assert d.wait_exit() == 0, d.log()[-3000:]
    log = d.log()
    assert "SIGHUP received" in log and "arrowd: stopped" in log
    assert "Traceback" not in log and "cycle_process_died" not in log
    _, state, ref, speed = disabling(log)
    # the run decelerated along its path and the robot held, at rest, when the drives went off
    assert (state, ref) == ("ready", "hold")
    assert speed < 1e-3


def test_a_killed_supervisor_makes_the_cycle_stop_the_robot_then_disable_and_exit(place):
    d = place("a")
    d.home()
    cyc = cycle_pid(d.proc.pid)
    start_move(d)
    os.kill(d.proc.pid, signal.SIGKILL)
    d.proc.wait(30)
    wait_for(lambda: gone(cyc), "the orphaned cycle process to exit")
    log = d.log()
    m = re.search(r"the supervisor is gone \(([^)]*)\): stopping the robot \(state (\w+), reference (\w+), "
                  r"max joint speed ([0-9.]+) m/s\)", log)
    assert m, log[-3000:]
    assert m.group(2) == "running" and m.group(3) == "trajectory"
    assert float(m.group(4)) > 0.005                 # it was moving when it noticed
    _, state, ref, speed = disabling(log)
    assert (state, ref) == ("ready", "hold") and speed < 1e-3
    assert "(no supervisor)" in log


def test_an_orphaned_idle_cycle_process_exits(place):
    d = place("a", quick_homing=False)
    d.wait_state("disabled")
    cyc = cycle_pid(d.proc.pid)
    os.kill(d.proc.pid, signal.SIGKILL)
    d.proc.wait(30)
    wait_for(lambda: gone(cyc), "the orphaned cycle process to exit")
    log = d.log()
    assert "the supervisor is gone" in log
    _, state, ref, speed = disabling(log)
    assert state == "disabled" and ref == "none"
