"""Nothing left behind: the daemon's shared-memory blocks are named after its lock (socket path and
supervisor pid), and a daemon killed with SIGKILL (the supervisor alone, the cycle process alone,
or the whole process group, as systemd does after ``TimeoutStopSec``) leaves ``/dev/shm`` as it
was once the next daemon on the same socket has started (and as it was before, once that one
stopped)."""

from __future__ import annotations

import os
import signal

import pytest

from arrowd.server.lock import blocks_of, shm_name, shm_prefix

from conftest import ROOT
from daemonhelp import Daemon, Daemons
from waiting import cycle_pid, wait_for

SIM = ROOT / "config" / "sim.yaml"


def test_block_names_carry_the_socket_and_the_supervisor():
    a, b = "/run/arrowd/arrowd.sock", "/tmp/other.sock"
    assert shm_prefix(a) != shm_prefix(b) and shm_prefix(a) == shm_prefix(a)
    assert shm_name(a, "status", 1234) == f"{shm_prefix(a)}-1234-status"
    assert shm_name(a, "telemetry") == f"{shm_prefix(a)}-{os.getpid()}-telemetry"
    assert len(shm_name(a, "telemetry", 2**22)) < 64


@pytest.fixture
def place(short_tmp):
    with Daemons(short_tmp) as start:
        yield start


def own_blocks(d: Daemon) -> list[str]:
    return sorted(shm_name(d.socket, role, d.pid) for role in ("status", "telemetry"))


def test_killed_daemons_leave_shm_as_it_was_after_the_next_start(place):
    """In turn (four daemons in a row on one socket): the supervisor SIGKILLed, the cycle process
    SIGKILLed, the whole process group SIGKILLed; after each the next daemon finds only its own
    blocks, and the last one's clean stop leaves /dev/shm as it was before the first."""
    sock = place.dir / "arrowd.sock"
    before = blocks_of(sock)

    def started(name) -> Daemon:
        d = place(SIM, name)
        d.wait_state("disabled")
        assert blocks_of(sock) == sorted(before + own_blocks(d))
        return d

    a = started("a")                        # the supervisor killed: its orphan stops and exits
    os.kill(a.pid, signal.SIGKILL)
    a.proc.wait(60)
    wait_for(a.group_gone, "the orphaned cycle process to stop the robot and exit", 120)

    b = started("b")                        # the cycle process killed: the supervisor stops clean
    os.kill(cycle_pid(b.pid), signal.SIGKILL)
    st = wait_for(lambda: (s := b.status())["state"] == "fault" and s, "the fault", 120)
    assert st["fault"]["kind"] == "cycle_process_died"
    b.term()
    assert b.wait_exit() == 0, b.log()[-3000:]
    b.assert_nothing_left()

    c = started("c")                        # the whole group killed: nobody unlinks anything
    os.killpg(c.pid, signal.SIGKILL)
    c.proc.wait(60)
    wait_for(c.group_gone, "every process of the group to die", 60)
    assert blocks_of(sock) == sorted(before + own_blocks(c))

    d = started("d")                        # ...which the next daemon on the socket removes
    assert "removed the shared memory a dead daemon" in d.log()
    d.term()
    assert d.wait_exit() == 0, d.log()[-3000:]
    d.assert_nothing_left()
    assert blocks_of(sock) == before


def test_the_sweep_removes_every_block_of_its_socket_and_no_other(tmp_path):
    """A dead daemon's blocks, this pid's too (a PID namespace gives each start the same pid);
    another socket's left alone."""
    from arrowd.server.lock import sweep_stale_blocks

    mine, other = "/run/arrowd/arrowd.sock", "/run/other/arrowd.sock"
    names = [shm_name(mine, "status", 4242), shm_name(mine, "telemetry"), shm_name(other, "status", 4242)]
    for n in names:
        (tmp_path / n).write_bytes(b"\0")
    assert sweep_stale_blocks(mine, tmp_path) == sorted(names[:2])
    assert sorted(p.name for p in tmp_path.iterdir()) == [names[2]]
    assert blocks_of(mine, tmp_path) == [] and blocks_of(other, tmp_path) == [names[2]]
