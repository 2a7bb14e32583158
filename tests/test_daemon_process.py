"""The supervisor survives its cycle process: a killed cycle is a reported fault, and `reset`
starts a new one."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from arrowd.server import Client, RpcError
from conftest import ROOT
from waiting import children, wait_for




def cycle_pid(pid: int) -> int:
    for c in children(pid):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if b"spawn_main" in cmd:
            return c
    raise AssertionError("no cycle process found")


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc")
def test_a_dead_cycle_process_is_a_fault_and_reset_restarts_it(tmp_path):
    sock = tmp_path / "d.sock"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    # the log to a file: a pipe nobody reads fills (64 kB: the config at start, the drives'
    # configuration logged twice) and the daemon blocks on its next log line
    log = open(tmp_path / "arrowd.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(ROOT / "config" / "sim.yaml"),
                             "--socket", str(sock)], stdout=subprocess.DEVNULL, stderr=log,
                            env=env, cwd=str(tmp_path))
    log.close()
    try:
        wait_for(sock.exists, "the socket", 60.0)
        c = Client(str(sock))
        wait_for(lambda: c.call("status")["state"] == "disabled", "disabled", 60.0)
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
        c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
