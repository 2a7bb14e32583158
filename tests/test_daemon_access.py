"""Access to a real daemon's socket: its group and mode from the config, a read-only group, the
callers of motion commands in the log; and the config keys that set them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from arrowd.config import load_config
from arrowd.errors import ConfigError
from arrowd.server import Client, RpcError
from arrowd.server.errors import InvalidParams
from arrowd.server.request import Request

from conftest import ROOT

WAIT_S = 120.0
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))


def write_config(d: Path, daemon_lines: str) -> Path:
    cfg = d / "access.yaml"
    cfg.write_text(f"include: {ROOT}/config/sim.yaml\ndaemon:\n" + textwrap.indent(daemon_lines, "  "))
    return cfg


def test_daemon_access_keys_parse_with_defaults_and_errors(tmp_path):
    base = load_config(write_config(tmp_path, "runs_dir: runs\n")).daemon
    assert (base.socket_group, base.readonly_group, base.max_clients, base.max_line_bytes) == \
        (None, None, 256, 1 << 20)
    cfg = load_config(write_config(tmp_path, "socket_group: arrowd\nreadonly_group: 20\n"
                                             "max_clients: 32\nmax_line_bytes: 65536\n")).daemon
    assert (cfg.socket_group, cfg.readonly_group, cfg.max_clients, cfg.max_line_bytes) == \
        ("arrowd", "20", 32, 65536)
    for line, key in (("socket_group: []", "daemon.socket_group"), ("readonly_group: ''", "daemon.readonly_group"),
                      ("max_clients: 0", "daemon.max_clients"), ("max_line_bytes: 10", "daemon.max_line_bytes")):
        with pytest.raises(ConfigError, match=key):
            load_config(write_config(tmp_path, line + "\n"))


def test_numbers_too_large_for_a_float_are_invalid_params():
    with pytest.raises(InvalidParams, match="finite"):
        Request("m", {"x": 10 ** 400}).float("x")
    with pytest.raises(InvalidParams, match="element 1 must be a finite number"):
        Request("m", {"x": [0.0, 10 ** 400]}).floats("x")


def test_an_unknown_group_is_a_one_line_start_up_error_before_any_bus(short_tmp):
    d = short_tmp
    cfg = write_config(d, "socket_group: no-such-group-here\n")
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--config", str(cfg), "--socket",
                        str(d / "a.sock")], capture_output=True, text=True, timeout=WAIT_S, env=ENV)
    assert r.returncode == 1
    assert "daemon.socket_group: no group named 'no-such-group-here'" in r.stderr
    assert "arrowd[cycle]" not in r.stderr and "Traceback" not in r.stderr
    assert not (d / "a.sock").exists()


READONLY_CLIENT = textwrap.dedent("""
    import json, sys
    from arrowd.server import Client, RpcError
    out = {}
    with Client(sys.argv[1], timeout=30) as c:
        for method in ("status", "get_estimates", "home", "estop"):
            try:
                c.call(method)
                out[method] = "ok"
            except RpcError as e:
                out[method] = [e.code, e.message]
    print(json.dumps(out))
""")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give the socket to a group and to run a "
                                               "client in another group")
def test_socket_group_and_read_only_group_of_a_daemon(short_tmp):
    d = short_tmp
    cfg = write_config(d, "socket_group: dialout\nreadonly_group: audio\n")
    sock = d / "a.sock"
    log_path = d / "arrowd.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(cfg), "--socket",
                                 str(sock)], cwd=d, env=ENV, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + WAIT_S
        while True:
            assert proc.poll() is None, log_path.read_text()[-3000:]
            try:
                with Client(str(sock), timeout=10) as c:
                    if c.call("status")["state"] == "disabled":
                        break
            except (OSError, RpcError):
                pass
            assert time.monotonic() < deadline, "the daemon did not serve"
            time.sleep(0.1)
        st = os.stat(sock)
        assert st.st_gid == 20 and oct(st.st_mode & 0o777) == oct(0o660)
        r = subprocess.run([sys.executable, "-c", READONLY_CLIENT, str(sock)], capture_output=True, text=True,
                           timeout=WAIT_S, env=ENV, group=0, extra_groups=[20, 29])
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert out["status"] == out["get_estimates"] == "ok"
        for method in ("home", "estop"):
            assert out[method][0] == -32006 and "'audio' (daemon.readonly_group)" in out[method][1]
        with Client(str(sock)) as c:                  # root, not in audio: may command
            c.call("disable")
            assert c.call("status")["state"] == "disabled"
        text = log_path.read_text()
        assert f"(pid {os.getpid()} uid 0 gid 0) calls disable" in text
        assert "read-only) refused home" in text and "read-only) refused estop" in text
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0


def test_a_supervisor_whose_command_socket_thread_ended_stops_and_exits_1(tmp_path, caplog):
    """A deaf daemon must not go on moving a robot nobody can stop (the watchdog would stay happy)."""
    from arrowd.loop.shared import StatusBlock
    from arrowd.server import Server
    from arrowd.supervisor import Supervisor

    sup = Supervisor(str(write_config(tmp_path, "runs_dir: runs\n")), str(tmp_path / "s.sock"))
    sup.status_block = StatusBlock(local=True, ring=16)
    sup.server = Server(tmp_path / "s.sock").start()
    sup.server.transport._stopping.set()         # the I/O thread ends (as if it had died)
    sup.server.transport.wake()
    sup.server.transport._thread.join(10)
    assert not sup.server.running
    import threading

    t = threading.Thread(target=sup.serve_forever, daemon=True)
    t.start()
    t.join(WAIT_S)                               # returns instead of serving deaf
    assert not t.is_alive() and sup.exit_code == 1
    assert "command socket's thread ended" in caplog.text
