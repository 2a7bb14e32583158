"""SIGTERM and SIGINT at every stage of the daemon's start (reading the configuration, compiling on
a cold cache, the cycle process's start, homing) end it with exit 0 within the stated bound, and
leave no process, shared memory, socket or lock behind; a second SIGTERM while stopping shortens
the stop to the quick stop.

Each test runs a real ``arrowd`` (config/sim.yaml with quick homing) and signals it at a stage it
recognises by a log line or a state; a cold-cache test is signalled early in its first compile
(not after it: the compile is what the test must not wait for)."""

from __future__ import annotations

import errno
import os
import re
import signal

import pytest

from daemonhelp import Daemon, Daemons, write_config
from waiting import wait_for

#: the stated bound (docs/daemon.md, "Stopping"): a signal at any stage of the start ends the
#: daemon within this many seconds
STOP_BOUND_S = 15.0
DISABLING = re.compile(r"disabling the drives at cycle (\d+): state (\w+), reference (\w+), "
                       r"max joint speed ([0-9.]+) m/s")
STARTED = re.compile(r"cycle process \d+ started")


@pytest.fixture
def place(short_tmp):
    with Daemons(short_tmp) as start:
        yield start


def stopped_cleanly(d: Daemon, signame: str = "SIGTERM") -> str:
    assert d.wait_exit(STOP_BOUND_S) == 0, d.log()[-3000:]
    d.assert_nothing_left()
    log = d.log()
    assert f"{signame} received" in log and "arrowd: stopped" in log, log[-3000:]
    assert "Traceback" not in log, log[-3000:]
    return log


def test_a_signal_while_the_configuration_is_read_ends_the_daemon(place):
    """The configuration is a FIFO nobody writes: the daemon waits in its read, handlers set."""
    fifo = place.dir / "config.yaml"
    os.mkfifo(fifo)
    d = place(fifo)
    writer = None

    def reading():                         # a writer can open the FIFO once a reader has it open
        nonlocal writer
        try:
            writer = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
        except OSError as exc:
            assert exc.errno == errno.ENXIO and d.proc.poll() is None, d.log()
            return False
        return True
    try:
        wait_for(reading, "the daemon reading its configuration", 60)
        d.term()
        log = stopped_cleanly(d)
    finally:
        if writer is not None:
            os.close(writer)
    assert "holding" not in log and not STARTED.search(log)


def test_a_signal_while_compiling_on_a_cold_cache_abandons_the_compile(place):
    cache = place.dir / "kernels"
    cache.mkdir()
    d = place(write_config(place.dir, f"loop:\n  numba_cache_dir: {cache}\n"))
    d.wait_log("compiling the trajectory kernel")
    d.term()
    log = stopped_cleanly(d)
    assert "stopped while compiling" in log or "stopped before compiling" in log, log[-2000:]
    assert "trajectory kernel ready in" not in log and not STARTED.search(log)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_while_the_cycle_process_starts_ends_its_start(place, sig):
    d = place(write_config(place.dir))
    d.wait_log(" started (fork)")
    d.term(sig)
    log = stopped_cleanly(d, signal.Signals(sig).name)
    # the cycle was still starting (compiling or loading its kernels, the soft plant, the drives'
    # configuration) or had just reported up: either way no socket ever served
    assert ("is still starting: ending its start" in log) or ("stopped after the cycle's start" in log) \
        or ("stopped while the cycle process started" in log), log[-3000:]
    assert "serving on" not in log


def test_a_signal_while_homing_stops_the_homing_and_disables_the_drives(place):
    d = place(write_config(place.dir))
    d.wait_state("disabled")
    with d.client() as c:
        c.call("home")
    d.wait_state("homing")
    d.term()
    log = stopped_cleanly(d)
    m = DISABLING.findall(log)
    assert m, log[-3000:]
    _, state, _, speed = m[-1]
    assert state != "homing" and float(speed) < 1e-3, m[-1]     # stopped, at rest, then disabled


def test_a_second_sigterm_while_stopping_is_the_quick_stop(place):
    """A controlled stop decelerating at 0.01 m/s^2 lasts seconds: the second SIGTERM comes
    during it, and the drives are quick-stopped with the robot still moving."""
    d = place(write_config(place.dir, "safety:\n  stop_decel_m_s2: 0.01\n"))
    d.wait_state("disabled")
    with d.client() as c:
        c.call("home")
    d.wait_state("ready")
    with d.client() as c:
        c.call("move_to", pose=[0.06, 0.0, -0.30, 0.0], duration=4.0)

    def at_speed():
        p = d.status()["progress"]
        return p and p["done"] > 0.25 * p["total"]
    wait_for(at_speed, "the move at speed", 120)
    d.term()
    d.wait_log("stopping: ending motion")
    d.term()
    log = stopped_cleanly(d)
    assert "stop requested again while stopping: quick stop" in log
    assert "a second SIGTERM while stopping: quick stop" in log
    _, state, ref, speed = DISABLING.findall(log)[-1]
    assert float(speed) > 1e-3, (state, ref, speed)          # cut short: still moving


def test_a_signal_while_the_drives_are_commissioned_ends_their_configuration(place):
    """Drive 1 answers the two SDO reads of the boot's check (device type, supported modes) and
    then no SDO request (``sdo_silent`` after ``count`` answers), and the master waits up to 10
    minutes for each answer: the daemon is held inside the drives' configuration once the plant
    says a request went unanswered.  SIGTERM there ends the start within the bound, the drives
    reset to PRE-OPERATIONAL (never started, never enabled)."""
    d = place(write_config(place.dir, "buses:\n  sdo_timeout_ms: 600000\nplant:\n  faults:\n"
                                      "    - {at: 0, drive: 1, kind: sdo_silent, count: 2}\n"))
    d.wait_log("node 1: an SDO request left unanswered (sdo_silent)")
    d.term()
    log = stopped_cleanly(d)
    assert "is still starting: ending its start" in log, log[-3000:]
    assert "start-up abandoned (SIGTERM during start-up)" in log, log[-3000:]
    assert "NMT reset node to every drive" in log, log[-3000:]
    assert "node 1: reset with its SDO request unanswered: PRE-OPERATIONAL" in log, log[-3000:]
    assert "serving on" not in log and "no SDO reply" not in log, log[-3000:]
