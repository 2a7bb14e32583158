"""The service: the unit file agrees with the daemon, and the daemon speaks sd_notify."""

import configparser
import os
import signal
import socket
import subprocess
import sys
import time

from conftest import ROOT


def unit():
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read(ROOT / "systemd" / "arrowd.service")
    return cp


def test_unit_file_runs_the_daemon_in_the_foreground_with_notify():
    u = unit()
    svc = u["Service"]
    assert svc["Type"] == "notify"
    assert svc["ExecStart"].split()[0].endswith("/bin/arrowd")
    assert "--config" in svc["ExecStart"] and "--check" in svc["ExecStartPre"]
    assert svc["KillSignal"] == "SIGTERM"
    assert float(svc["WatchdogSec"].rstrip("s")) > 0
    assert svc["RuntimeDirectory"] == "arrowd"          # /run/arrowd for the default socket
    assert "CAP_SYS_NICE" in svc["AmbientCapabilities"] and svc["LimitMEMLOCK"] == "infinity"
    from arrowd.config.daemon import DaemonConfig  # noqa: F401  (the default socket lives there)
    from arrowd.config import load_config
    assert load_config(ROOT / "config" / "arrow.yaml").daemon.socket == "/run/arrowd/arrowd.sock"


def test_daemon_notifies_ready_watchdog_and_stopping(tmp_path):
    notify = tmp_path / "notify.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(notify))
    rx.settimeout(60)
    env = dict(os.environ, NOTIFY_SOCKET=str(notify), WATCHDOG_USEC="400000", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config",
                             str(ROOT / "config" / "sim.yaml"), "--socket", str(tmp_path / "d.sock")],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=str(tmp_path))
    got = []
    try:
        deadline = time.monotonic() + 60
        while not ("READY=1" in got and got.count("WATCHDOG=1") >= 2):
            assert time.monotonic() < deadline, got
            got += rx.recv(4096).decode().split("\n")
        proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in got:
            got += rx.recv(4096).decode().split("\n")
        assert proc.wait(60) == 0, proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
        rx.close()
    assert any(g.startswith("STATUS=") for g in got)
