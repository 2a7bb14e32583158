"""An ``arrowd`` process for the tests of its life (signals, shared memory, boot wait): started
in a session of its own (so that what it leaves behind is its process group), its log in a file,
its states waited for over the socket or in the log, never for a wall-clock margin."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from arrowd.server import Client, RpcError
from arrowd.server.lock import blocks_of

import waiting
from conftest import ROOT

#: generous upper bound of a wait for a state (both cores may be busy)
WAIT_S = 120.0
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
#: config/sim.yaml with quick homing (20 mm/s search, 2 mm/s latch, a 0.3 s move to X0)
QUICK = """include: {root}/config/sim.yaml
homing:
  search_speed_m_s: 0.02
  latch_speed_m_s: 0.002
  home_move_s: 0.3
"""


def short_dir(tmp_path: Path) -> Path:
    """``tmp_path``, or a shorter directory under /tmp when a socket path there would be too long."""
    if len(str(tmp_path)) > 80:
        return Path(tempfile.mkdtemp(prefix="arl", dir="/tmp"))
    return tmp_path


def write_config(directory: Path, extra: str = "", name: str = "quick.yaml") -> Path:
    path = directory / name
    path.write_text(QUICK.format(root=ROOT) + extra)
    return path


class Daemon:
    """``arrowd --config CONFIG --socket DIR/arrowd.sock`` in its own session."""

    def __init__(self, directory: Path, config: Path, name: str = "a", env: dict | None = None):
        self.dir = directory
        self.socket = directory / "arrowd.sock"
        self.log_path = directory / f"arrowd-{name}.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(config),
                                      "--socket", str(self.socket)], cwd=directory,
                                     env=env or ENV, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout: float = WAIT_S) -> None:
        def seen():
            if text in self.log():
                return True
            assert self.proc.poll() is None, f"arrowd exited ({self.proc.returncode}) before " \
                                             f"{text!r}:\n{self.log()[-3000:]}"
            return False
        waiting.wait_for(seen, repr(text), timeout)

    def client(self) -> Client:
        return Client(str(self.socket), timeout=30)

    def status(self) -> dict:
        with self.client() as c:
            return c.call("status")

    def wait_state(self, state: str, timeout: float = WAIT_S) -> dict:
        def ok():
            assert self.proc.poll() is None, f"arrowd exited ({self.proc.returncode}):\n{self.log()[-3000:]}"
            try:
                st = self.status()
            except (OSError, RpcError):
                return None
            return st if st["state"] == state else None
        return waiting.wait_for(ok, f"state {state}", timeout, 0.05)

    def home(self) -> None:
        """Homed from DISABLED: ``home``, then READY."""
        self.wait_state("disabled")
        with self.client() as c:
            c.call("home")
        self.wait_state("ready")

    def term(self, sig: int = signal.SIGTERM) -> None:
        os.kill(self.proc.pid, sig)

    def wait_exit(self, timeout: float = WAIT_S) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self._log.close()

    def group_gone(self) -> bool:
        """No process of its group is left (the cycle process, multiprocessing's resource tracker)."""
        try:
            os.killpg(self.proc.pid, 0)
        except ProcessLookupError:
            return True
        return False

    def assert_nothing_left(self) -> None:
        """After its exit: no process of its group, no shared memory of its socket, no socket and
        no lock file."""
        waiting.wait_for(self.group_gone, "every process of the daemon's group to exit", 60)
        assert blocks_of(self.socket) == []
        assert not self.socket.exists()
        assert not Path(str(self.socket) + ".lock").exists()

    def kill(self) -> None:
        """SIGKILL to the whole group (the clean-up of a test that failed)."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if self.proc.poll() is None:
            self.proc.wait(30)
        self._log.close()


class Daemons:
    """The daemons one test starts in one directory (``start(config, name)``), each SIGKILLed
    with its group at the test's end: a test's ``place`` fixture yields one."""

    def __init__(self, directory: Path):
        self.dir = directory
        self._started: list[Daemon] = []

    def __call__(self, config: Path, name: str = "a", env: dict | None = None) -> Daemon:
        d = Daemon(self.dir, config, name, env)
        self._started.append(d)
        return d

    def __enter__(self) -> "Daemons":
        return self

    def __exit__(self, *exc) -> None:
        for d in self._started:
            d.kill()
