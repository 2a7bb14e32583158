"""Drives powered on late (a cabinet switched on after the PC): the start-up waits for them as
``buses.boot_wait_s`` says (default: indefinitely), serving the socket meanwhile.

The soft plant's fault ``powered_off`` keeps a drive silent (no boot-up, no SDO answers) until a
file exists: a test powers the drive on by creating it, once it has seen the daemon waiting (a
state, never a time).  First the master alone (the wait and its reports), then one daemon as a
process: ``status`` lists the awaited drive while the socket serves, READY=1 goes out with a
STATUS naming it, requests that need the drives are refused with a clear error; the drive powered
on, the daemon homes and runs a short move.  A second daemon is stopped by SIGTERM while waiting:
exit 0, nothing left behind.  (``boot_wait_s`` elapsed: tests/test_boot_wait.py.)
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading

import pytest
from test_can_support import Rig, network

from arrowd.config.bus import network_settings
from arrowd.errors import ConfigError
from arrowd.server import RpcError
from drivers import DriveTimeoutError

import waiting
from daemonhelp import ENV, Daemon, short_dir, write_config

Q3 = {"name": "q3", "node": 3, "bus": "arrow0"}


# ------------------------------------------------------------------ the master's wait
def test_the_master_awaits_a_drive_powered_on_late_and_reports_it():
    r = Rig(net=network(n=3), start=False)
    reports = []
    power = f"/tmp/arrowd-test-power-{os.getpid()}"

    def on_awaiting(drives):
        reports.append(drives)
        if drives:                              # seen waiting: now the cabinet is powered
            open(power, "w").close()

    try:
        r.plant.power_off(1, power)
        r.master.BOOT_TIMEOUT_S, r.master.BOOT_WAIT_S = 0.05, None
        r.master.on_awaiting = on_awaiting
        r.master.start()
        assert reports == [[{"name": "q2", "node": 2, "bus": "can0"}], []]
        assert r.master.nmt_state == ["OPERATIONAL"] * 3
        assert r.plant.drives[1].get(0x1017) == r.master.drives[1].heartbeat_ms     # configured
    finally:
        r.close()
        if os.path.exists(power):
            os.unlink(power)


def test_the_master_gives_up_after_boot_wait_naming_the_silent_drive():
    r = Rig(net=network(n=2), start=False)
    try:
        r.plant.power_off(1)                    # never powered on
        r.master.BOOT_TIMEOUT_S, r.master.BOOT_WAIT_S = 0.05, 0.2
        reports = []
        r.master.on_awaiting = reports.append
        with pytest.raises(DriveTimeoutError, match=r"^no boot-up within 0.2 s after NMT reset node from "
                                                    r"q2 \(node 2\) \(buses.boot_wait_s\)$"):
            r.master.start()
        assert reports == [[{"name": "q2", "node": 2, "bus": "can0"}]]
    finally:
        r.close()


def test_arrow_sim_powers_a_drive_on_once_its_file_exists(tmp_path):
    """The stand-alone plant's loop (``arrow-sim``) checks the file on each pass, as the
    in-process plant does at each ``process_pending``."""
    r = Rig(net=network(n=2), start=False)
    try:
        power = tmp_path / "power-q2"
        r.plant.power_off(1, str(power))
        r.frames()
        r.plant.run_forever(duration_s=0.01)
        assert r.plant.drives[1].muted
        assert [m for m in r.frames() if m.arbitration_id == 0x702] == []     # still off
        power.write_text("")
        r.plant.run_forever(duration_s=0.01)            # one pass: the file is seen at its start
        assert [bytes(m.data) for m in r.frames() if m.arbitration_id == 0x702] == [b"\x00"]   # boot-up
    finally:
        r.close()


def test_boot_wait_s_is_indefinite_unless_given(tmp_path):
    from arrowd.config import load_config

    cfg = write_config(tmp_path)
    assert network_settings(load_config(cfg)).boot_wait_s is None
    cfg = write_config(tmp_path, "buses:\n  boot_wait_s: 30\n", name="b.yaml")
    assert network_settings(load_config(cfg)).boot_wait_s == 30.0
    with pytest.raises(ConfigError, match=r"boot_wait_s: must be at least 0"):
        load_config(write_config(tmp_path, "buses:\n  boot_wait_s: -1\n", name="c.yaml"))


# ------------------------------------------------------------------ the daemon
def late_config(directory, power_file: str | None) -> str:
    until = f", until_file: {power_file}" if power_file else ""
    return f"plant:\n  faults:\n    - {{at: 0, drive: 3, kind: powered_off{until}}}\n"


class Notifications:
    """systemd's side of $NOTIFY_SOCKET: every datagram the daemon sends, as a list of fields,
    read by a thread (as systemd reads them)."""

    def __init__(self, path):
        self.path = str(path)
        self.rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.rx.bind(self.path)
        self.datagrams: list[list[str]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                self.datagrams.append(self.rx.recv(4096).decode().split("\n"))
            except OSError:
                return

    def wait_for(self, pred, what: str) -> list[str]:
        def seen():
            return next((d for d in list(self.datagrams) if pred(d)), None)
        return waiting.wait_for(seen, what, 120)

    def close(self):
        self.rx.shutdown(socket.SHUT_RDWR)
        self.rx.close()


@pytest.fixture(scope="module")
def late(tmp_path_factory):
    """One daemon on the soft plant whose drive q3 is off until the file ``power`` exists:
    (daemon, notifications, power file)."""
    directory = short_dir(tmp_path_factory.mktemp("late"))
    power = directory / "power-q3"
    notes = Notifications(directory / "notify.sock")
    env = dict(ENV, NOTIFY_SOCKET=notes.path, WATCHDOG_USEC="2000000")
    d = Daemon(directory, write_config(directory, late_config(directory, str(power))), env=env)
    try:
        yield d, notes, power
    finally:
        d.kill()
        notes.close()


def test_status_lists_the_awaited_drive_while_the_socket_serves(late):
    d, notes, _ = late
    st = d.wait_state("awaiting_drives")
    assert st["awaiting_drives"] == [Q3]
    assert st["homed"] is False and st["fault"] is None
    ready = notes.wait_for(lambda g: "READY=1" in g, "READY=1")
    assert "STATUS=awaiting drives: q3 (node 3 on bus arrow0)" in ready, ready
    assert "awaiting the boot-up of q3 (node 3 on bus arrow0) (buses.boot_wait_s: indefinitely)" in d.log()
    notes.wait_for(lambda g: "WATCHDOG=1" in g, "a watchdog ping while waiting")   # WatchdogSec runs
    shown = subprocess.run([sys.executable, "-m", "arrowd.cli", "--socket", str(d.socket), "status"],
                           env=ENV, capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert "awaiting    q3 (node 3 on bus arrow0)" in shown.stdout.splitlines(), shown.stdout


def test_requests_that_need_the_drives_are_refused_while_waiting(late):
    d, _, _ = late
    d.wait_state("awaiting_drives")
    for method in ("home", "enable"):
        with d.client() as c, pytest.raises(RpcError, match=r"the drives are not all up yet: awaiting "
                                                            r"q3 \(node 3 on bus arrow0\)"):
            c.call(method)
    assert d.status()["state"] == "awaiting_drives"


def test_once_the_drive_is_powered_on_the_daemon_homes_and_moves(late):
    d, notes, power = late
    d.wait_state("awaiting_drives")
    power.write_text("")
    st = d.wait_state("disabled")
    assert st["awaiting_drives"] == []
    notes.wait_for(lambda g: "STATUS=every drive has booted: commissioning" in g, "the STATUS update")
    with d.client() as c:
        c.call("home", wait=True)
        c.call("move_to", pose=[0.01, 0.0, -0.30, 0.0], duration=0.3, wait=True)
        assert c.call("status")["state"] == "ready"
    d.term()
    assert d.wait_exit() == 0
    d.assert_nothing_left()
    assert "Traceback" not in d.log()


def test_sigterm_while_waiting_ends_the_daemon_with_nothing_left(tmp_path):
    directory = short_dir(tmp_path)
    d = Daemon(directory, write_config(directory, late_config(directory, None)))
    try:
        d.wait_state("awaiting_drives")
        d.term()
        assert d.wait_exit() == 0
        d.assert_nothing_left()
    finally:
        d.kill()
    log = d.log()
    assert "the start-up ends here" in log and "Traceback" not in log
