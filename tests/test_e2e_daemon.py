"""End to end: a real ``arrowd`` on config/sim.yaml, ``arrowctl`` and the test as separate processes.

The daemons run in private directories (their ``runs_dir`` ``runs`` resolves there) with
``--socket`` there.  A daemon is shared by the tests as long as it can serve them, since starting
and homing one is the slow part: each test asks for the state it needs (``daemon``: any running
daemon; ``unhomed``: one never homed; ``homed``: one homed, ready, at X0, the default controller,
not recording) and the fixture brings the shared daemon there, or starts a new one where that
cannot be done (homing cannot be undone; a test may end its daemon).  So every test passes alone
and in any order, and in file order one daemon serves them all: first what needs it unhomed, then
``test_home_with_subscription`` homes it, then motion, then estop and SIGTERM at the end.  Each
daemon, when retired, must exit 0 on SIGTERM with a log without tracebacks.  Moves are 0.2-0.4 s;
timeouts are generous and never asserted.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from arrowd.cli.run import UPLOAD_CHUNK_SAMPLES
from arrowd.config import load_model
from arrowd.metrics import tracking_rms_paper_units
from arrowd.server.client import Client
from arrowd.server.errors import RpcError
from arrowd.server.lock import blocks_of
from arrowd.telemetry import load_run
from arrowd.trajectory import parse

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
EXAMPLES = ROOT / "examples"
BIN = Path(sys.executable).parent
X0 = [0.0, 0.0, -0.30, 0.0]
DT = 2e-4
START_TIMEOUT_S = 420.0      # sim.yaml's loop.start_timeout_s (a first start compiles) and the supervisor's own start
MOTION_TIMEOUT_S = 180.0
DEFAULT_CONTROLLER = "extended_l1"        # control.controller of config/arrow.yaml (sim.yaml's base)

ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
ENV.pop("ARROWD_SOCKET", None)
ENV.pop("ARROWD_CONFIG", None)


def _exe(name: str, module: str) -> list[str]:
    """The installed console script (what a user runs), else ``python -m``."""
    script = BIN / name
    return [str(script)] if script.exists() else [sys.executable, "-m", module]


ARROWD = _exe("arrowd", "arrowd.daemon")
ARROWCTL = _exe("arrowctl", "arrowd.cli")


# ------------------------------------------------------------------ the daemon
class Daemon:
    def __init__(self, directory: Path):
        self.dir = directory
        self.socket = str(directory / "arrowd.sock")
        self.log_path = directory / "arrowd.log"
        self.runs = directory / "runs"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(ARROWD + ["--config", str(SIM), "--socket", self.socket],
                                     cwd=directory, env=ENV, stdout=self._log, stderr=subprocess.STDOUT)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_serving(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"arrowd exited with {self.proc.returncode}:\n{self.log()[-3000:]}")
            if os.path.exists(self.socket):
                try:
                    with Client(self.socket, timeout=5) as c:
                        if c.call("status")["state"] == "disabled":
                            return
                except (OSError, RpcError):
                    pass
            time.sleep(0.2)
        raise AssertionError(f"arrowd did not serve within {START_TIMEOUT_S} s:\n{self.log()[-3000:]}")

    def terminate(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            raise AssertionError(
                f"arrowd did not exit within 60 s of SIGTERM:\n{self.log()[-3000:]}") from None
        finally:
            self._log.close()

    def retire(self) -> None:
        """SIGTERM (unless a test ended it already), then what a clean exit leaves."""
        rc = self.terminate()
        log = self.log()
        assert rc == 0, f"arrowd ({self.dir}) exited with {rc} after SIGTERM:\n{log[-3000:]}"
        assert "arrowd: stopped" in log.splitlines()[-1], log[-2000:]
        assert "Traceback" not in log, log
        assert "leaked shared_memory" not in log, log[-2000:]     # status block and ring unlinked
        assert not os.path.exists(self.socket), f"the socket {self.socket} was not removed at exit"


class Daemons:
    """The module's shared daemon: the one running, replaced by a new one when asked to."""

    def __init__(self, tmp_path_factory):
        self._tmp = tmp_path_factory
        self.current: Daemon | None = None

    def running(self) -> Daemon:
        if self.current is not None and self.current.proc.poll() is not None:
            self.retire()                                   # a test ended it (SIGTERM)
        if self.current is None:
            d = Daemon(self._tmp.mktemp("e2e"))
            self.current = d                                # retired at the end even if it fails
            d.wait_serving()
        return self.current

    def fresh(self) -> Daemon:
        if self.current is not None:
            self.retire()
        return self.running()

    def retire(self) -> None:
        d, self.current = self.current, None
        if d is not None:
            d.retire()


@pytest.fixture(scope="module")
def daemons(tmp_path_factory):
    pool = Daemons(tmp_path_factory)
    try:
        yield pool
    finally:
        pool.retire()


@pytest.fixture
def daemon(daemons) -> Daemon:
    """A running daemon, in whatever state the tests before left it."""
    return daemons.running()


@pytest.fixture
def unhomed(daemons) -> Daemon:
    """A daemon never homed, disabled (a new one once the shared one was homed)."""
    d = daemons.running()
    st = status(d)
    if st["homed"] or st["state"] != "disabled":
        d = daemons.fresh()
        st = status(d)
    assert st["state"] == "disabled" and not st["homed"], st
    return d


def ctl(d: Daemon, *args: str, timeout: float = MOTION_TIMEOUT_S, socket_path: str | None = None):
    """Run arrowctl against the daemon; returns the CompletedProcess (text)."""
    return subprocess.run(ARROWCTL + ["--socket", socket_path or d.socket, *map(str, args)],
                          cwd=d.dir, env=ENV, capture_output=True, text=True, timeout=timeout)


def ctl_json(d: Daemon, *args: str, **kw):
    p = ctl(d, "--json", *args, **kw)
    return p, (json.loads(p.stdout) if p.stdout.strip() else None)


def rpc(d: Daemon, method: str, params: dict | None = None, timeout: float = 30.0):
    with Client(d.socket, timeout=timeout) as c:
        return c.call(method, params or {})


def rpc_error(d: Daemon, method: str, params: dict | None = None) -> RpcError:
    with pytest.raises(RpcError) as ei:
        rpc(d, method, params)
    return ei.value


def status(d: Daemon) -> dict:
    return rpc(d, "status")


def wait_state(d: Daemon, pred, timeout: float = MOTION_TIMEOUT_S) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        st = status(d)
        if pred(st["state"]):
            return st
        if time.monotonic() > deadline:
            raise AssertionError(f"state still {st['state']!r} after {timeout} s")
        time.sleep(0.05)


def assert_serving(d: Daemon, state: str | None = None) -> dict:
    st = status(d)
    if state is not None:
        assert st["state"] == state, st
    return st


def go_home_pose(d: Daemon) -> None:
    st = status(d)
    if np.max(np.abs(np.subtract(st["pose"], X0))) > 1e-5:
        p = ctl(d, "move", *X0[:3], 0, "--duration", 0.5)
        assert p.returncode == 0, p.stderr


@pytest.fixture
def homed(daemon):
    """The daemon homed, ready and at rest at X0, with the default controller and no recording
    open (in file order it was homed by test_home_with_subscription and all this holds already)."""
    st = wait_state(daemon, lambda s: s not in ("homing", "running"))
    if st["state"] in ("fault", "estop"):
        p = ctl(daemon, "reset")
        assert p.returncode == 0, p.stderr
        st = wait_state(daemon, lambda s: s == "disabled", 30)
    if not st["homed"]:
        p = ctl(daemon, "home")
        assert p.returncode == 0, p.stderr
        st = wait_state(daemon, lambda s: s not in ("homing", "running"))
    if st["state"] == "disabled":
        assert ctl(daemon, "enable").returncode == 0
        st = wait_state(daemon, lambda s: s == "ready", 30)
    assert st["state"] == "ready" and st["homed"], st
    if st["recording"]:
        assert ctl(daemon, "record", "stop").returncode == 0
    if st["controller"] != DEFAULT_CONTROLLER:
        assert ctl(daemon, "controller", DEFAULT_CONTROLLER).returncode == 0
    go_home_pose(daemon)
    return daemon


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# ------------------------------------------------------------------ without a daemon
def test_unreachable_daemon_exits_3(tmp_path):
    missing = str(tmp_path / "none.sock")
    p = subprocess.run(ARROWCTL + ["--socket", missing, "status"], env=ENV, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 3
    assert "cannot reach arrowd at" in p.stderr and missing in p.stderr
    # a stale socket file (bound, nobody listening): refused
    stale = str(tmp_path / "stale.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(stale)
    s.close()
    for args in (["status"], ["home"], ["move", "0", "0", "-0.3", "0"], ["run", str(EXAMPLES / "short.csv")]):
        p = subprocess.run(ARROWCTL + ["--socket", stale, *args], env=ENV, capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 3, (args, p.stderr)
        assert "refused" in p.stderr.lower(), p.stderr


@pytest.mark.parametrize("args", [[], ["fly"], ["move", "0.1", "0"], ["move", "a", "0", "-0.3", "0"],
                                  ["controller", "mpc"], ["run"], ["watch", "--count", "x"],
                                  ["record", "pause"]])
def test_usage_errors_exit_2(tmp_path, args):
    p = subprocess.run(ARROWCTL + ["--socket", str(tmp_path / "none.sock"), *args], env=ENV,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (args, p.stderr)
    assert "usage: arrowctl" in p.stderr


# ------------------------------------------------------------------ before homing
def test_status_before_homing(unhomed):
    p = ctl(unhomed, "status")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0] == "state       disabled (not homed)"
    assert "controller  extended_l1" in lines
    assert "pose        x +0.0000 m  y +0.0000 m  z -0.3000 m  theta +0.000 deg  (desired)" in lines
    assert not any(ln.startswith("measured") for ln in lines)    # not homed: no measured pose
    assert "fault       none" in lines
    assert any(ln.startswith("cycle       5000.0 Hz, ") for ln in lines)
    assert any(ln.startswith("compute_us  p50 ") for ln in lines)

    p1, st1 = ctl_json(unhomed, "status")
    p2, st2 = ctl_json(unhomed, "status")
    assert p1.returncode == p2.returncode == 0
    for st in (st1, st2):
        assert st["state"] == "disabled" and st["homed"] is False
        assert st["controller"] == "extended_l1"
        assert st["pose"] == pytest.approx(X0, abs=1e-12) and st["pose_measured"] is None
        assert st["fault"] is None and st["progress"] is None
        assert st["recording"] is False
        cyc = st["cycle"]
        assert cyc["rate_hz"] == 5000.0 and cyc["pacing"] == "lockstep"
        assert cyc["overruns"] == 0 and cyc["missed_feedback"] == 0
        assert set(cyc["compute_us"]) == {"p50", "p99", "max"} == set(cyc["latency_us"])
        assert 0 < cyc["compute_us"]["p50"] <= cyc["compute_us"]["p99"] <= cyc["compute_us"]["max"]
        assert len(st["q"]) == 6 and len(st["force_n"]) == 6
    # the cycle free-runs in lockstep even when idle
    assert st2["cycle"]["cycles"] > st1["cycle"]["cycles"] > 0


def test_server_info(daemon):
    info = rpc(daemon, "server_info")
    methods = set(info["methods"])
    assert {"status", "enable", "disable", "home", "move_to", "run", "stop", "estop", "reset",
            "set_controller", "get_estimates", "record", "subscribe", "unsubscribe",
            "server_info"} <= methods
    assert set(info["topics"]) == {"state", "fault", "progress", "telemetry"}
    assert len(info["clients"]) >= 1


def test_motion_refused_before_homing(unhomed):
    p = ctl(unhomed, "move", 0.05, 0, -0.3, 0, "--duration", 0.3)
    assert p.returncode == 1 and "arrowctl: move: not homed" in p.stderr
    p, out = ctl_json(unhomed, "move", 0.05, 0, -0.3, 0)
    assert p.returncode == 1 and out["error"]["code"] == -32000 and out["error"]["message"] == "not homed"
    p = ctl(unhomed, "run", EXAMPLES / "short.csv")
    assert p.returncode == 1 and "arrowctl: run: not homed" in p.stderr
    p = ctl(unhomed, "run", EXAMPLES / "reference.yaml", "--record", "never.csv")
    assert p.returncode == 1 and "not homed" in p.stderr
    p = ctl(unhomed, "enable")
    assert p.returncode == 1 and "not homed" in p.stderr
    for method, params in (("move_to", {"pose": X0, "duration": 0.3}),
                           ("run", {"moves": [{"to": X0, "duration": 0.3}]})):
        err = rpc_error(unhomed, method, params)
        assert (err.code, err.message) == (-32000, "not homed")
    p = ctl(unhomed, "record", "stop")
    assert p.returncode == 1 and "not recording" in p.stderr
    assert not (unhomed.dir / "never.csv").exists()
    assert_serving(unhomed, "disabled")


def _raw_exchange(c: Client, line: bytes) -> dict:
    c.send_raw(line)
    msg = c.read_message(10.0)
    assert msg is not None, f"no reply to {line!r}"
    return msg


PROTOCOL_CASES = [
    # (line, code, id of the reply, param named in data)
    (b"{not json\n", -32700, None, None),
    (b'{"jsonrpc": "2.0", "id": 1, "method": "status"\n', -32700, None, None),
    (b"[1, 2]\n", -32600, None, None),
    (b'[{"jsonrpc": "2.0", "id": 2, "method": "status"}]\n', -32600, None, None),
    (b'"status"\n', -32600, None, None),
    (b'{"jsonrpc": "1.0", "id": 3, "method": "status"}\n', -32600, 3, None),
    (b'{"id": 4, "method": "status"}\n', -32600, 4, None),
    (b'{"jsonrpc": "2.0", "id": 5}\n', -32600, 5, None),
    (b'{"jsonrpc": "2.0", "id": 6, "method": 7}\n', -32600, 6, None),
    (b'{"jsonrpc": "2.0", "id": {"a": 1}, "method": "status"}\n', -32600, None, None),
    (b'{"jsonrpc": "2.0", "id": 8, "method": "status", "extra": 1}\n', -32600, 8, None),
    (b'{"jsonrpc": "2.0", "id": 9, "method": "fly"}\n', -32601, 9, None),
    (b'{"jsonrpc": "2.0", "id": 10, "method": "get_status"}\n', -32601, 10, None),
    (b'{"jsonrpc": "2.0", "id": 11, "method": "set_controller", "params": ["pd"]}\n', -32602, 11, None),
    (b'{"jsonrpc": "2.0", "id": 12, "method": "status", "params": {"verbose": true}}\n', -32602, 12, None),
]

PARAM_CASES = [
    # (method, params, parameter named in data)
    ("move_to", {"pose": "home"}, "pose"),
    ("move_to", {"pose": [0.0, 0.0, -0.3]}, "pose"),
    ("move_to", {"pose": [0.0, 0.0, "low", 0.0]}, "pose"),
    ("move_to", {"pose": [0.0, 0.0, -0.3, None]}, "pose"),
    ("move_to", {"pose": X0, "duration": "fast"}, "duration"),
    ("move_to", {"pose": X0, "duration": -1.0}, "duration"),
    ("move_to", {"pose": X0, "duration": 0}, "duration"),
    ("move_to", {"pose": X0, "wait": "yes"}, "wait"),
    ("move_to", {"duration": 1.0}, "pose"),
    ("move_to", {"pose": X0, "speed": 1.0}, "speed"),
    ("home", {"wait": 1}, "wait"),
    ("set_controller", {"name": "mpc"}, "name"),
    ("set_controller", {"name": 3}, "name"),
    ("set_controller", {}, "name"),
    ("run", {}, None),
    ("run", {"moves": [], "samples": {}}, None),
    ("run", {"moves": [{"to": X0, "duration": 0.3}], "approach": "no"}, "approach"),
    ("run", {"moves": [{"to": X0, "duration": 0.3}], "record": 5}, "record"),
    ("record", {"action": "pause"}, "action"),
    ("record", {"action": "start"}, "path"),
    ("record", {"action": "start", "path": "run.txt"}, None),
    ("subscribe", {"topics": ["weather"]}, None),
    ("enable", {"now": True}, "now"),
]


def test_protocol_errors_leave_the_daemon_serving(unhomed):
    with Client(unhomed.socket, timeout=10) as c:
        for line, code, rid, _ in PROTOCOL_CASES:
            msg = _raw_exchange(c, line)
            assert msg.get("jsonrpc") == "2.0" and "result" not in msg, (line, msg)
            assert msg["error"]["code"] == code, (line, msg)
            assert msg["id"] == rid, (line, msg)
            assert isinstance(msg["error"]["message"], str) and msg["error"]["message"]
        # a notification (no id) gets no reply, even for an unknown method; the next reply is ours
        c.send_raw(b'{"jsonrpc": "2.0", "method": "fly"}\n')
        c.send_raw(b'{"jsonrpc": "2.0", "method": "status"}\n')
        msg = _raw_exchange(c, b'{"jsonrpc": "2.0", "id": "last", "method": "status"}\n')
        assert msg["id"] == "last" and msg["result"]["state"] == "disabled"
        # the same connection still serves typed calls
        for method, params, param in PARAM_CASES:
            with pytest.raises(RpcError) as ei:
                c.call(method, params)
            assert ei.value.code == -32602, (method, params, ei.value.message)
            if param is not None:
                assert ei.value.data == {"param": param}, (method, params, ei.value.data)
        assert c.call("status")["state"] == "disabled"
    # and new connections too; nothing was recorded or moved
    st = assert_serving(unhomed, "disabled")
    assert st["recording"] is False and st["pose"] == pytest.approx(X0, abs=1e-12)


def test_json_errors_through_arrowctl(daemon):
    p, out = ctl_json(daemon, "move", 0, 0, -0.3, 0, "--duration", "-1")
    assert p.returncode == 1
    assert out["error"]["code"] == -32602 and out["error"]["data"] == {"param": "duration"}
    assert "duration" in p.stderr


# ------------------------------------------------------------------ homing
def test_home_with_subscription(unhomed):
    notes: list = []
    seen_states: list = []
    stop = threading.Event()
    sub = Client(unhomed.socket, timeout=10)
    result = sub.call("subscribe", {"topics": ["state", "progress", "telemetry"], "decimation": 5})
    assert sorted(result["topics"]) == ["progress", "state", "telemetry"] and result["decimation"] == 5

    def drain():
        while not stop.is_set():
            n = sub.next_notification(0.2)
            if n is not None:
                notes.append(n)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        home = subprocess.Popen(ARROWCTL + ["--socket", unhomed.socket, "home"], cwd=unhomed.dir,
                                env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # while homing: other clients are answered, motion and controller changes are refused
        st = wait_state(unhomed, lambda s: s != "disabled", 60)
        seen_states.append(st["state"])
        assert st["state"] == "homing", st
        refusals = {m: rpc_error(unhomed, m, p) for m, p in
                    (("home", {}), ("move_to", {"pose": X0}), ("set_controller", {"name": "pd"}),
                     ("enable", {}), ("disable", {}), ("run", {"moves": [{"to": X0, "duration": 0.3}]}))}
        for m, err in refusals.items():
            assert err.code == -32000, (m, err.code, err.message)
        assert "homing" in refusals["home"].message
        assert "homing" in refusals["set_controller"].message
        assert status(unhomed)["state"] == "homing"
        out, err = home.communicate(timeout=MOTION_TIMEOUT_S)
        assert home.returncode == 0, err
        assert out.strip() == "home: done (ready)"
    finally:
        # wait for the notification of the state the status already shows (it is queued after
        # the state changes; a loaded machine may deliver it late), generously bounded
        deadline = time.monotonic() + 60
        while not any(t == "state" and p["state"] in ("ready", "fault") for t, p in list(notes)) \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        stop.set()
        reader.join(5)
    states = [p["state"] for t, p in notes if t == "state"]
    assert states[:1] == ["homing"] and states[-1] == "ready", states
    assert any(t == "progress" and p.get("homed") for t, p in notes)
    offsets = next(p["offsets_m"] for t, p in notes if t == "progress" and p.get("homed"))
    assert len(offsets) == 6 and max(abs(v) for v in offsets) <= 0.03 + 1e-9   # plant: up to +-30 mm
    tel = [p for t, p in notes if t == "telemetry"]
    assert len(tel) > 10
    assert all(len(p["q"]) == 6 and len(p["qd"]) == 6 and len(p["f"]) == 6 for p in tel)
    ts = [p["t"] for p in tel]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    # decimation 5 of the daemon's 1-in-50 telemetry: samples 250 cycles apart when none dropped
    gaps = np.round(np.diff(ts) / DT).astype(int)
    assert np.all(gaps % 250 == 0) and np.min(gaps) == 250, set(gaps.tolist())
    r = sub.call("unsubscribe")
    assert r["topics"] == [] and isinstance(r["dropped"], int)
    sub.close()

    st = assert_serving(unhomed, "ready")
    assert st["homed"] is True and st["fault"] is None
    assert st["pose"] == pytest.approx(X0, abs=2e-5)
    # homing ends at X0 with the controller holding it: joint positions of the model at X0
    q0 = load_model(ROOT / "config" / "arrow.yaml").inverse_kinematics(np.array(X0))
    assert np.max(np.abs(np.array(st["q"]) - q0)) < 1e-4


# ------------------------------------------------------------------ once homed
def test_disable_enable_reset(homed):
    p = ctl(homed, "disable")
    assert p.returncode == 0 and p.stdout.strip() == "disable: state disabled"
    st = assert_serving(homed, "disabled")
    assert st["homed"] is True
    p = ctl(homed, "move", 0.01, 0, -0.3, 0)
    assert p.returncode == 1 and "needs ready" in p.stderr
    p = ctl(homed, "enable")
    assert p.returncode == 0, p.stderr
    st = wait_state(homed, lambda s: s == "ready", 30)
    assert st["homed"] is True
    p = ctl(homed, "reset")
    assert p.returncode == 1 and "nothing to reset in state ready" in p.stderr
    assert rpc(homed, "enable") == {"state": "ready"}          # already enabled: nothing to do
    assert rpc(homed, "disable") == {"state": "disabled"}
    rpc(homed, "enable")
    wait_state(homed, lambda s: s == "ready", 30)


def test_move_and_move_to(homed):
    target = [0.02, 0.01, -0.29, math.radians(2.0)]
    p = ctl(homed, "move", 0.02, 0.01, -0.29, 2, "--duration", 0.3)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "move: done (ready)"
    st = assert_serving(homed, "ready")
    assert np.max(np.abs(np.subtract(st["pose"][:3], target[:3]))) < 2e-4
    assert abs(st["pose"][3] - target[3]) < math.radians(0.02)
    # the measured pose: forward kinematics of the measured joints, beside the desired one
    q_fk = load_model(SIM).inverse_kinematics(np.array(st["pose_measured"]))
    np.testing.assert_allclose(q_fk, st["q"], atol=1e-6)   # FK of q (redundant: least squares)
    assert np.max(np.abs(np.subtract(st["pose_measured"][:3], target[:3]))) < 1e-4
    p = ctl(homed, "status")
    assert any(ln.startswith("measured    x +0.02") and ln.endswith("(from the joints)")
               for ln in p.stdout.splitlines()), p.stdout
    # --json: the accepted result and the final status
    p, out = ctl_json(homed, "move", 0, 0, -0.3, 0, "--duration", 0.3)
    assert p.returncode == 0, p.stderr
    assert out["result"]["state"] == "running" and out["result"]["samples"] > 0.3 / DT
    assert out["status"]["state"] == "ready"
    assert np.max(np.abs(np.subtract(out["status"]["pose"], X0))) < 2e-4
    # move_to with wait: returns the final status; with a relative record path: under runs_dir
    st = rpc(homed, "move_to", {"pose": [0.0, -0.01, -0.3, 0.0], "duration": 0.2, "wait": True,
                                "record": "moves/m1.csv"}, timeout=MOTION_TIMEOUT_S)
    assert st["state"] == "ready" and abs(st["pose"][1] + 0.01) < 2e-4
    rec = st["record"]
    assert rec["path"] == str(homed.runs / "moves" / "m1.csv") and rec["dropped_rows"] == 0
    run = load_run(rec["path"])
    # plan_move_to: 0.2 s quintic then 0.02 s at rest, one row per cycle
    assert len(run["t"]) == rec["rows"] == round(0.22 / DT) + 1
    assert np.all(np.diff(run["cycle"]) == 1)
    assert run["xd"][-1] == pytest.approx([0.0, -0.01, -0.3, 0.0], abs=1e-12)
    go_home_pose(homed)


def test_move_refusals(homed):
    go_home_pose(homed)
    p, out = ctl_json(homed, "move", 0, 0, -0.5, 0)
    assert p.returncode == 1 and out["error"]["code"] == -32002
    assert out["error"]["data"] == {"limit": "box.z"}
    assert "target pose refused" in p.stderr and "outside the workspace [-0.4, -0.22] m" in p.stderr
    p, out = ctl_json(homed, "move", 0.1, 0, -0.3, 0, "--duration", 0.01)
    assert p.returncode == 1 and out["error"]["code"] == -32002
    assert "joint speed" in p.stderr or "joint acceleration" in p.stderr
    assert assert_serving(homed, "ready")["pose"] == pytest.approx(X0, abs=2e-5)


def test_motion_faster_than_the_cycle_or_too_long_is_refused(homed):
    """The limits hold for the reference as the cycle samples it: 1.5 mm in 0.1 ms is one step of
    7.5 m/s (it used to pass every check and hit the drives at 600 N for 159 cycles); sizes have
    bounds checked before anything is planned."""
    go_home_pose(homed)
    err = rpc_error(homed, "move_to", {"pose": [0.0015, 0.0, -0.3, 0.0], "duration": 1e-4})
    assert err.code == -32002, err.message
    assert "joint speed" in err.message and "as the cycle samples it at 5000 Hz" in err.message
    # samples that jump: 2 mm between two samples 0.2 ms apart, given with zero derivatives (so
    # every grid point is at rest)
    jump = {"t": [0.0, 0.0002, 0.0004], "x": [0.0, 0.002, 0.002], "y": [0.0] * 3, "z": [-0.3] * 3,
            "theta": [0.0] * 3, **{c: [0.0] * 3 for c in ("vx", "vy", "vz", "vtheta",
                                                            "ax", "ay", "az", "atheta")}}
    err = rpc_error(homed, "run", {"samples": jump})
    assert err.code == -32002 and "as the cycle samples it" in err.message, err.message
    err = rpc_error(homed, "move_to", {"pose": [0.01, 0.0, -0.3, 0.0], "duration": 1e5})
    assert err.code == -32602 and err.data == {"param": "duration"}, err.message
    assert "safety.max_trajectory_s = 3600 s" in err.message
    # two samples 4000 s apart: refused before anything is interpolated
    long = {"t": [0.0, 4000.0], "x": [0.0, 0.001], "y": [0.0] * 2, "z": [-0.3] * 2, "theta": [0.0] * 2}
    err = rpc_error(homed, "run", {"samples": long})
    assert err.code == -32602 and err.data == {"param": "samples"}, err.message
    assert "would last 4000 s, above safety.max_trajectory_s = 3600 s" in err.message
    binary = parse.columns_to_params({k: np.array(v) for k, v in long.items()}, binary=True)
    err = rpc_error(homed, "run", {"samples": binary})          # as arrowctl sends them
    assert err.code == -32602 and err.data == {"param": "samples"}, err.message
    assert "would last 4000 s, above safety.max_trajectory_s = 3600 s" in err.message
    err = rpc_error(homed, "run", {"moves": [{"to": X0, "duration": 1800.0}, {"to": X0, "duration": 1800.0}]})
    assert err.code == -32602 and err.data == {"param": "moves"}, err.message
    assert assert_serving(homed, "ready")["pose"] == pytest.approx(X0, abs=2e-5)


def test_state_violations_while_running_and_stop(homed):
    go_home_pose(homed)
    # a slow move (40 s simulated: the lockstep daemon runs at several times real time, and the
    # checks below take a dozen arrowctl calls) so that every check happens while it runs; stop ends it
    p = ctl(homed, "move", 0.1, 0, -0.3, 0, "--duration", 40, "--no-wait")
    assert p.returncode == 0 and p.stdout.strip() == "move: accepted"
    assert status(homed)["state"] == "running"        # the contract: running once accepted
    err = rpc_error(homed, "set_controller", {"name": "l1"})
    assert err.code == -32000
    err = rpc_error(homed, "run", {"moves": [{"to": X0, "duration": 0.3}]})
    assert err.code == -32000 and "running" in err.message
    err = rpc_error(homed, "move_to", {"pose": X0})
    assert err.code == -32000 and "running" in err.message
    for args, text in ((("move", 0, 0, -0.3, 0), "a trajectory is running"),
                       (("controller", "pd"), "cannot change the controller while running"),
                       (("run", EXAMPLES / "short.csv"), "a trajectory is running"),
                       (("disable",), "refused while running"),
                       (("home",), "cannot home in state running"),
                       (("enable",), "refused in state running"),
                       (("reset",), "nothing to reset in state running")):
        p = ctl(homed, *args)
        assert p.returncode == 1, (args, p.stdout, p.stderr)
        assert text in p.stderr, (args, p.stderr)
    st = status(homed)
    assert st["state"] == "running"
    assert st["controller"] == "extended_l1"
    p = ctl(homed, "stop")
    assert p.returncode == 0, p.stderr
    st = wait_state(homed, lambda s: s == "ready", 60)
    # stopped on the way: short of the target
    assert 0.0 < st["pose"][0] < 0.1 - 1e-3, st["pose"]
    assert st["pose"][1:] == pytest.approx(X0[1:], abs=2e-4)
    assert ctl(homed, "stop").returncode == 0                # stop when idle: nothing to do
    go_home_pose(homed)


SHORT_CSV = """# 0.4 s around (0.01, 0, -0.3, 0): needs --approach from X0
t,x,y,z,theta
0.0,0.010,0.000,-0.300,0.0
0.1,0.015,0.000,-0.300,0.0

0.2,0.020,0.004,-0.298,0.01
0.3,0.015,0.004,-0.299,0.01
0.4,0.010,0.000,-0.300,0.0
"""


def _check_recording(path: Path, samples: int, controller: str) -> "object":
    run = load_run(path)
    n = len(run["t"])
    assert n == samples, (n, samples)
    assert np.all(np.diff(run["cycle"]) == 1), "the cycle column is not contiguous"
    assert np.allclose(np.diff(run["t"]), DT, rtol=0, atol=1e-9)
    assert run.meta["dropped_rows"] == 0 and run.meta["fault"] is None
    assert run.meta["controller"] == controller
    assert run.meta["config"] == str(SIM)
    assert run["q"].shape == (n, 6) and run["qd"].shape == (n, 6) and run["f"].shape == (n, 6)
    assert np.all(np.isfinite(run["q"])) and np.all(np.isfinite(run["f"]))
    # tracking on the soft plant: well under a millimetre in every joint
    assert np.max(np.abs(run["qd"] - run["q"])) < 1e-3
    return run


def test_run_csv_with_approach_recorded_and_reported(homed, tmp_path):
    go_home_pose(homed)
    f = write(tmp_path / "short.csv", SHORT_CSV)
    p = ctl(homed, "run", f)
    assert p.returncode == 1 and "(use approach)" in p.stderr
    assert f"{f}:3" in p.stderr                         # the first sample's line, named by arrowctl
    out_csv = tmp_path / "run.csv"
    p, out = ctl_json(homed, "run", f, "--approach", "--record", out_csv)
    assert p.returncode == 0, p.stderr
    res, st = out["result"], out["status"]
    assert res["record"] == str(out_csv) and st["state"] == "ready"
    # the daemon wrote under its runs_dir, arrowctl copied the file to OUT
    assert st["last_record"]["path"] == res["daemon_record"] and st["last_record"]["dropped_rows"] == 0
    assert Path(res["daemon_record"]).parent == homed.runs / "arrowctl"
    assert Path(res["daemon_record"]).read_bytes() == out_csv.read_bytes()
    samples = res["samples"]
    assert samples > 0.4 / DT + 1                                 # the approach came first
    run = _check_recording(out_csv, samples, "extended_l1")
    assert st["last_record"]["rows"] == samples
    assert run["xd"][0] == pytest.approx(X0, abs=1e-4)           # from where it was
    assert run["xd"][-1] == pytest.approx([0.01, 0.0, -0.3, 0.0], abs=1e-12)   # the last sample
    assert st["pose"] == pytest.approx([0.01, 0.0, -0.3, 0.0], abs=2e-4)

    # report: the same numbers as arrowd.metrics on the file
    expect = tracking_rms_paper_units(load_model(SIM), run["xd"], run["qd"], run["q"])
    p, rep = ctl_json(homed, "report", out_csv)
    assert p.returncode == 0, p.stderr
    assert rep["rows"] == samples and rep["dropped_rows"] == 0 and rep["fault"] is None
    assert rep["controller"] == "extended_l1" and rep["config"] == str(SIM)
    for k in ("rms_j_mm", "rms_t_mm", "rms_r_deg"):
        assert rep[k] == pytest.approx(expect[k], rel=1e-12)
    assert 0.0 < rep["rms_j_mm"] < 0.1 and 0.0 < rep["rms_t_mm"] < 0.1
    assert rep["duration_s"] == pytest.approx((samples - 1) * DT, abs=1e-9)
    plots = tmp_path / "plots"
    p = ctl(homed, "report", out_csv, "--plot", plots)
    assert p.returncode == 0, p.stderr
    assert f"RMS_J (26)  {expect['rms_j_mm']:.4f} mm" in p.stdout
    assert f"RMS_T (27)  {expect['rms_t_mm']:.4f} mm" in p.stdout
    assert f"{samples} rows" in p.stdout and "dropped rows 0" in p.stdout
    for name in ("joint_errors.png", "cartesian_errors.png", "forces.png", "estimates.png"):
        png = plots / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"plot        {png}" in p.stdout
    go_home_pose(homed)


def test_run_long_csv_sent_in_pieces(homed, tmp_path):
    """A sample file longer than one request may carry goes up in chunks (``upload``) and runs as
    one trajectory: the recording's desired pose is the file's path through every chunk."""
    go_home_pose(homed)
    n = 2 * UPLOAD_CHUNK_SAMPLES + 500
    t = np.linspace(0.0, 0.8, n)
    s = 0.5 - 0.5 * np.cos(np.pi * t / 0.8)                  # at rest at both ends
    lines = ["t,x,y,z,theta"] + [f"{ti:.9f},{0.015 * si:.9f},{0.004 * si:.9f},-0.30,0.0" for ti, si in zip(t, s)]
    f = write(tmp_path / "long.csv", "\n".join(lines) + "\n")
    out_npz = tmp_path / "long.npz"
    p, out = ctl_json(homed, "run", f, "--record", out_npz)
    assert p.returncode == 0, p.stderr
    assert out["status"]["state"] == "ready"
    run = _check_recording(out_npz, out["result"]["samples"], "extended_l1")
    assert out["result"]["samples"] == int(round(0.8 / DT)) + 1
    assert run["xd"][-1] == pytest.approx([0.015, 0.004, -0.30, 0.0], abs=1e-9)
    k = int(round(0.4 / DT))                                  # mid-path, in the second chunk
    assert run["xd"][k][0] == pytest.approx(0.015 * 0.5, abs=1e-6)
    # an unknown or used token is refused naming the parameter
    with Client(homed.socket, timeout=30) as c:
        with pytest.raises(RpcError) as exc:
            c.call("run", {"upload": "0123456789abcdef"})
        assert exc.value.code == -32602 and "no open upload" in exc.value.message
    go_home_pose(homed)


SHORT_YAML = """# two short moves from X0 and back (theta in degrees)
moves:
  - {to: [0.02, 0.0, -0.30, 3], duration: 0.25}
  - {to: [0.00, 0.0, -0.30, 0], duration: 0.25, rest: 0.1}
"""


def test_run_yaml_recorded_npz_with_l1_and_estimates(homed, tmp_path):
    go_home_pose(homed)
    p = ctl(homed, "controller", "l1")
    assert p.returncode == 0 and p.stdout.strip() == "controller: l1"
    assert status(homed)["controller"] == "l1"
    f = write(tmp_path / "short.yaml", SHORT_YAML)
    out = tmp_path / "runs" / "l1.npz"                # arrowctl sends the path absolute
    p, res = ctl_json(homed, "run", f, "--record", out)
    assert p.returncode == 0, p.stderr
    samples = res["result"]["samples"]
    # prepare_moves: 0.25 s move, 0.25 s rest, 0.25 s move, the file's 0.1 s rest
    assert samples == round(0.85 / DT) + 1
    run = _check_recording(out, samples, "l1")
    assert np.degrees(run["xd"][:, 3]).max() == pytest.approx(3.0, abs=1e-9)
    assert run["xd"][-1] == pytest.approx(X0, abs=1e-12)
    # L1's estimates move during the run
    assert np.ptp(run["sigma_hat"], axis=0).max() > 0
    p = ctl(homed, "report", out)
    assert p.returncode == 0 and "controller l1" in p.stdout

    p = ctl(homed, "estimates")
    assert p.returncode == 0, p.stderr
    keys = [ln.split()[0] for ln in p.stdout.splitlines()]
    assert "theta_hat" in keys and "sigma_hat" in keys
    p, est = ctl_json(homed, "estimates")
    assert len(est["theta_hat"]) == 6 and len(est["sigma_hat"]) == 6
    assert all(math.isfinite(v) for v in est["sigma_hat"])
    assert rpc(homed, "get_estimates").keys() == est.keys()

    for name in ("pd", "extended_l1"):
        p = ctl(homed, "controller", name)
        assert p.returncode == 0 and p.stdout.strip() == f"controller: {name}"
        assert status(homed)["controller"] == name
    est = rpc(homed, "get_estimates")
    assert len(est["Theta_hat"]) == 4 and all(math.isfinite(v) for v in est["Theta_hat"])


def test_friction_controller_through_arrowctl(homed, tmp_path):
    """extended_l1_friction as a user selects it: arrowctl controller, a recorded run, its six
    estimates in SI from get_estimates, the telemetry and arrowctl report."""
    go_home_pose(homed)
    p = ctl(homed, "controller", "extended_l1_friction")
    assert p.returncode == 0 and p.stdout.strip() == "controller: extended_l1_friction", p.stderr
    assert status(homed)["controller"] == "extended_l1_friction"
    f = write(tmp_path / "short.yaml", SHORT_YAML)
    out = tmp_path / "runs" / "friction.npz"
    p, res = ctl_json(homed, "run", f, "--record", out)
    assert p.returncode == 0, p.stderr
    run = _check_recording(out, res["result"]["samples"], "extended_l1_friction")
    est = rpc(homed, "get_estimates")
    assert est["Theta_names"] == ["m_as", "m_ap", "m_p", "I_p", "viscous_n_s_per_m", "coulomb_n"]
    assert len(est["Theta_hat"]) == 6 and all(0.0 <= v for v in est["Theta_hat"])
    assert est["Theta_hat"][4] > 0.0 and est["Theta_hat"][5] > 0.0       # the friction adapted
    assert run["est"][-1] == pytest.approx(est["Theta_hat"], rel=0.05)    # telemetry: the same, in SI
    p = ctl(homed, "report", out)
    assert p.returncode == 0 and "controller extended_l1_friction" in p.stdout
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("estimates"))
    assert " N s/m" in line and "coulomb" in line and "m_p" in line
    p = ctl(homed, "estimates")
    assert p.returncode == 0 and "viscous_n_s_per_m" in p.stdout, p.stderr
    assert ctl(homed, "controller", "extended_l1").returncode == 0


def test_record_start_stop_mat(homed, tmp_path):
    out = homed.runs / "idle.mat"                  # record start names a file under runs_dir
    p = ctl(homed, "record", "start", "idle.mat")
    assert p.returncode == 0, p.stderr
    assert status(homed)["recording"] is True
    p = ctl(homed, "record", "start", "second.csv")
    assert p.returncode == 1 and "already recording" in p.stderr
    p = ctl(homed, "move", 0.0, 0.01, -0.3, 0, "--duration", 0.2)
    assert p.returncode == 0, p.stderr
    p, rec = ctl_json(homed, "record", "stop")
    assert p.returncode == 0, p.stderr
    assert rec["path"] == str(out) and rec["dropped_rows"] == 0 and rec["rows"] > 0.2 / DT
    run = load_run(out)
    assert len(run["t"]) == rec["rows"]
    assert np.all(np.diff(run["cycle"]) == 1) and run.meta["dropped_rows"] == 0
    assert run["q"].shape == (rec["rows"], 6)
    assert status(homed)["recording"] is False
    go_home_pose(homed)


def _shm_blocks(d: Daemon) -> set:
    """The shared-memory blocks of daemons on ``d``'s socket (named after it: other tests' daemons
    may run beside this one)."""
    return set(blocks_of(d.socket))


def test_record_paths_stay_under_runs_dir(homed, tmp_path):
    """The daemon writes recordings only under daemon.runs_dir: a path outside it, a '..', a
    symlink out of it or an existing file is refused with -32602 naming the parameter, and a
    refused request creates nothing (no directory, no file, no shared memory)."""
    runs = homed.runs
    runs.mkdir(exist_ok=True)          # the daemon makes it at its first recording: maybe none yet
    outside = tmp_path / "outside"
    outside.mkdir()
    (runs / "out-link").symlink_to(outside)                    # a directory link leading out
    (runs / "file-link.csv").symlink_to(outside / "victim.csv")
    (runs / "exists.csv").write_text("keep")
    cases = [str(tmp_path / "x.csv"), "/etc/arrowd-x.csv", "../x.csv", "sub/../../x.csv",
             "out-link/x.csv", "file-link.csv", "exists.csv", str(runs / ".." / "y.csv"),
             str(tmp_path / "newdir" / "sub" / "x.csv")]
    before = _shm_blocks(homed)
    for path in cases:
        err = rpc_error(homed, "record", {"action": "start", "path": path})
        assert (err.code, (err.data or {}).get("param")) == (-32602, "path"), (path, err)
        err = rpc_error(homed, "run", {"moves": [{"to": X0, "duration": 0.3}], "record": path})
        assert (err.code, (err.data or {}).get("param")) == (-32602, "record"), (path, err)
    assert status(homed)["recording"] is False and status(homed)["state"] == "ready"
    assert list(outside.iterdir()) == [] and not (tmp_path / "newdir").exists()
    assert not (tmp_path / "x.csv").exists() and not os.path.exists("/etc/arrowd-x.csv")
    assert (runs / "exists.csv").read_text() == "keep" and not (runs / "sub").exists()
    assert _shm_blocks(homed) <= before, _shm_blocks(homed) - before      # no shared block left
    # inside runs_dir, absolute or relative, new directories made: accepted
    p = ctl(homed, "record", "start", str(runs / "deep" / "a.csv"))
    assert p.returncode == 0, p.stderr
    p, rec = ctl_json(homed, "record", "stop")
    assert p.returncode == 0 and rec["path"] == str(runs / "deep" / "a.csv") and rec["error"] is None
    err = rpc_error(homed, "record", {"action": "start", "path": "deep/a.csv"})     # never overwrite
    assert err.code == -32602 and "exists" in err.message


def test_run_rpc_samples_and_moves(homed):
    go_home_pose(homed)
    # samples as JSON, derivatives from the daemon's spline; wait: the final status with the record
    t = [0.0, 0.1, 0.2, 0.3]
    samples = {"t": t, "x": [0.0, 0.003, 0.006, 0.006], "y": [0.0] * 4, "z": [-0.3] * 4, "theta": [0.0] * 4}
    st = rpc(homed, "run", {"samples": samples, "record": "rpc/s.csv", "wait": True},
             timeout=MOTION_TIMEOUT_S)
    assert st["state"] == "ready" and st["record"]["path"] == str(homed.runs / "rpc" / "s.csv")
    assert st["record"]["rows"] == round(0.3 / DT) + 1 and st["record"]["dropped_rows"] == 0
    assert st["pose"][0] == pytest.approx(0.006, abs=2e-4)
    r = rpc(homed, "run", {"moves": [{"to": X0, "duration": 0.2, "rest": 0.0}], "approach": False})
    assert r["state"] == "running" and r["samples"] == round(0.2 / DT) + 1
    wait_state(homed, lambda s: s == "ready")
    # bad content is refused with the sample or move that is wrong (-32002, data.index)
    for params, index, text in (
            ({"samples": {"t": [0.0, 0.1, 0.1], "x": [0.0] * 3, "y": [0.0] * 3, "z": [-0.3] * 3,
                          "theta": [0.0] * 3}}, 2, "increase"),
            ({"samples": {"t": [0.0, 0.1], "x": [0.0, None], "y": [0.0] * 2, "z": [-0.3] * 2,
                          "theta": [0.0] * 2}}, 1, None),
            ({"samples": {"t": [0.0, 0.5, 1.0], "x": [0.0, 0.0, 0.0], "y": [0.0] * 3,
                          "z": [-0.3, -0.45, -0.3], "theta": [0.0] * 3}}, 1, "outside the workspace"),
            ({"moves": [{"to": X0, "duration": 0.3}, {"to": [0.0, 0.0, -0.6, 0.0], "duration": 0.3}]},
             1, "outside the workspace"),
            ({"moves": [{"to": X0, "duration": -0.3}]}, 0, "duration"),
            ({"moves": [{"to": X0, "duration": 0.3, "speed": 2}]}, 0, "speed"),
            # wrong shapes of the trajectory itself are trajectory refusals too (docs/json-rpc.md: -32002)
            ({"samples": "abc"}, None, "expected an object"),
            ({"samples": {"t": [0.0, 0.1], "x": [0.0, 0.0], "y": [0.0, 0.0], "z": [-0.3, -0.3]}},
             None, "missing column 'theta'"),
            ({"moves": {"to": X0, "duration": 0.3}}, None, None),
            ({"moves": [{"to": "X0", "duration": 0.3}]}, 0, None)):
        err = rpc_error(homed, "run", params)
        assert err.code == -32002, (params, err.code, err.message)
        assert (err.data or {}).get("index") == index, (params, err.message, err.data)
        if text:
            assert text in err.message, err.message
    # an upload's chunk: its samples' reachability checked as it comes (-32002, the upload's index)
    ok = {"t": [0.0, 0.1], "x": [0.0] * 2, "y": [0.0] * 2, "z": [-0.3] * 2, "theta": [0.0] * 2}
    token = rpc(homed, "upload", {"samples": ok})["upload"]
    far = dict(ok, t=[0.2, 0.3, 0.4], x=[0.0] * 3, y=[0.0] * 3, z=[-0.3, -0.45, -0.3], theta=[0.0] * 3)
    err = rpc_error(homed, "upload", {"upload": token, "samples": far})
    assert err.code == -32002 and err.data == {"index": 3, "limit": "box.z"}, (err.message, err.data)
    assert err.message.startswith("upload: sample 3 (t = 0.3 s): ") and "outside the workspace" in err.message
    assert rpc(homed, "upload", {"upload": token, "samples": ok})["samples"] == 4   # the upload stays
    assert assert_serving(homed, "ready")["pose"] == pytest.approx(X0, abs=2e-5)


# ------------------------------------------------------------------ trajectory files with mistakes
HEADER = "t,x,y,z,theta\n"
BAD_FILES = [
    # (name, text, line named, words in the message)
    ("header.csv", "# comment\nt,x,y,z,angle\n0,0,0,-0.3,0\n1,0,0,-0.3,0\n", 2, "angle"),
    ("missing_column.csv", "t,x,y,z\n0,0,0,-0.3\n1,0,0,-0.3\n", 1, "theta"),
    ("columns.csv", HEADER + "0,0,0,-0.3,0\n0.5,0,0,-0.3\n1,0,0,-0.3,0\n", 3, None),
    ("number.csv", HEADER + "0,0,0,-0.3,0\n0.5,0,zero,-0.3,0\n1,0,0,-0.3,0\n", 3, "zero"),
    ("nan.csv", HEADER + "0,0,0,-0.3,0\n0.5,nan,0,-0.3,0\n1,0,0,-0.3,0\n", 3, None),
    ("inf.csv", HEADER + "0,0,0,-0.3,0\n0.5,0,0,-inf,0\n1,0,0,-0.3,0\n", 3, None),
    ("time.csv", HEADER + "0,0,0,-0.3,0\n0.5,0.01,0,-0.3,0\n\n0.5,0.02,0,-0.3,0\n", 5, "increase"),
    ("backwards.csv", HEADER + "0,0,0,-0.3,0\n0.5,0.01,0,-0.3,0\n0.4,0.02,0,-0.3,0\n", 4, "increase"),
    ("one.csv", HEADER + "0,0,0,-0.3,0\n", None, "2 samples"),
    ("velocities.csv", "t,x,y,z,theta,vx,vy\n0,0,0,-0.3,0,0,0\n1,0,0,-0.3,0,0,0\n", 1, None),
    ("key.yaml", "moves:\n  - {to: [0, 0, -0.3, 0], duration: 0.3}\n  - {to: [0.01, 0, -0.3, 0]}\n", 3,
     "duration"),
    ("unknown.yaml", "moves:\n  - {to: [0, 0, -0.3, 0], duration: 0.3}\n  - {to: [0, 0, -0.3, 0], "
     "duration: 0.3, speed: 1}\n", 3, "speed"),
    ("value.yaml", "moves:\n  - to: [0, 0, -0.3, 0]\n    duration: -0.3\n", 3, "duration"),
    ("target.yaml", "moves:\n  - {to: [0, 0, -0.3], duration: 0.3}\n", 2, "to"),
    ("syntax.yaml", "moves:\n  - {to: [0, 0, -0.3, 0], duration: 0.3\n", None, None),
    ("rest.yaml", "moves:\n  - {to: [0, 0, -0.3, 0], duration: 0.3, rest: fast}\n", 2, "rest"),
]


@pytest.mark.parametrize("name,text,line,words", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_trajectory_file_refused_with_its_line(homed, tmp_path, name, text, line, words):
    f = write(tmp_path / name, text)
    p = ctl(homed, "run", f, "--record", tmp_path / "never.csv")
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert p.stderr.startswith(f"arrowctl: run: {f}"), p.stderr
    if line is not None:
        assert p.stderr.startswith(f"arrowctl: run: {f}:{line}: "), p.stderr
    if words:
        assert words in p.stderr, p.stderr
    assert not (tmp_path / "never.csv").exists()


UNREACHABLE_CSV = HEADER + "0,0,0,-0.3,0\n0.5,0.05,0,-0.3,0\n# deeper than the workspace\n1.0,0.05,0,-0.45,0\n1.5,0,0,-0.3,0\n"
UNREACHABLE_YAML = "moves:\n  - {to: [0.0, 0.0, -0.3, 0], duration: 0.3}\n\n  - {to: [0.0, 0.0, -0.6, 0], duration: 0.3}\n"
FAST_CSV = HEADER + "0,0,0,-0.3,0\n0.05,0.05,0,-0.3,0\n0.5,0,0,-0.3,0\n"


def test_unreachable_and_too_fast_files_refused_by_the_daemon(homed, tmp_path):
    go_home_pose(homed)
    # without --config arrowctl does not check the robot: the daemon refuses, naming the sample,
    # and arrowctl names its line in the file
    f = write(tmp_path / "deep.csv", UNREACHABLE_CSV)
    p, out = ctl_json(homed, "run", f)
    assert p.returncode == 1
    assert out["error"]["code"] == -32002 and out["error"]["data"] == {"index": 2, "limit": "box.z"}
    assert "sample 2 (t = 1 s): pose z = -0.45 m is outside the workspace" in p.stderr
    assert p.stderr.rstrip().endswith(f"({f}:5)"), p.stderr
    # with --config arrowctl refuses it itself, with the same line
    p = ctl(homed, "run", f, "--config", ROOT / "config" / "arrow.yaml")
    assert p.returncode == 1
    assert p.stderr.startswith(f"arrowctl: run: {f}:5: sample 2 (t = 1 s): pose z = -0.45 m"), p.stderr
    y = write(tmp_path / "deep.yaml", UNREACHABLE_YAML)
    p, out = ctl_json(homed, "run", y)
    assert p.returncode == 1 and out["error"]["data"]["index"] == 1
    assert "move 2 (target): pose z = -0.6 m is outside the workspace" in p.stderr
    assert p.stderr.rstrip().endswith(f"({y}:4)"), p.stderr
    # reachable samples, but the spline between them is too fast for the drives
    f = write(tmp_path / "fast.csv", FAST_CSV)
    p, out = ctl_json(homed, "run", f)
    assert p.returncode == 1 and out["error"]["code"] == -32002
    assert "joint speed" in p.stderr or "joint acceleration" in p.stderr
    assert assert_serving(homed, "ready")["pose"] == pytest.approx(X0, abs=2e-5)


# ------------------------------------------------------------------ watch
def test_watch(homed):
    go_home_pose(homed)
    p = ctl(homed, "watch", "--count", 3, "--interval", 0.05)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert len(lines) == 3
    for ln in lines:
        assert ln[2] == ":" and ln[5] == ":" and ln[8] == " ", ln
        words = ln[9:].split()
        assert words[:2] == ["ready", "pose"] and words[5].endswith("deg"), ln
        assert [float(w) for w in words[2:5]] == pytest.approx(X0[:3], abs=1e-4), ln
    # two refreshes a second apart: the daemon cycled between them (a second is a bound a loaded
    # machine keeps; the cycle process runs all the time in lockstep)
    p = ctl(homed, "--json", "watch", "--count", 2, "--interval", 1.0)
    assert p.returncode == 0
    rows = [json.loads(ln) for ln in p.stdout.splitlines()]
    assert len(rows) == 2 and all(r["state"] == "ready" for r in rows)
    assert rows[1]["cycle"]["cycles"] > rows[0]["cycle"]["cycles"]
    # without --count it runs until interrupted; Ctrl-C ends it with 0
    # (SIGINT at its default in the child: a suite started in the background by a shell without
    # job control inherits it ignored, and Python then installs no handler for it)
    w = subprocess.Popen(ARROWCTL + ["--socket", homed.socket, "watch", "--interval", "0.05"],
                         cwd=homed.dir, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = w.stdout.readline()
    assert " ready pose " in first
    w.send_signal(signal.SIGINT)
    out, err = w.communicate(timeout=30)
    assert w.returncode == 0, err


# ------------------------------------------------------------------ faults (last: they latch)
def test_estop_flushes_the_recording_then_reset(homed, tmp_path):
    go_home_pose(homed)
    out = tmp_path / "estop.csv"
    sub = Client(homed.socket, timeout=10)
    sub.call("subscribe", {"topics": ["fault"]})
    # 20 s at rest at X0 before a move: the emergency stop below comes while the robot rests
    # however fast the lockstep daemon runs (homing again afterwards then starts where it ended)
    resting = tmp_path / "resting.yaml"
    resting.write_text("moves:\n  - {to: [0.00, 0.00, -0.30, 0], duration: 0.25, rest: 20.0}\n"
                       "  - {to: [0.10, 0.00, -0.30, 0], duration: 1.0}\n")
    p = ctl(homed, "run", resting, "--record", out, "--no-wait")
    assert p.returncode == 0 and p.stdout.splitlines()[-1] == "run: accepted", p.stdout
    assert f"run: recording to the daemon's {homed.runs / 'arrowctl'}/estop-" in p.stdout
    # let it record a little (still at rest), then emergency stop
    deadline = time.monotonic() + 60
    while ((status(homed).get("progress") or {}).get("done") or 0) < 1000:
        assert time.monotonic() < deadline, status(homed)
        time.sleep(0.05)
    p = ctl(homed, "estop")
    assert p.returncode == 0 and p.stdout.strip() == "estop: state estop"
    st = assert_serving(homed, "estop")
    assert st["fault"] == {"kind": "estop", "drive": None, "message": "emergency stop requested"}
    assert st["homed"] is True
    note = sub.next_notification(10.0)
    assert note == ("fault", st["fault"]), note
    sub.close()
    p, err = ctl_json(homed, "move", 0, 0, -0.3, 0)
    assert p.returncode == 1 and err["error"]["code"] == -32001 and "reset first" in p.stderr
    p = ctl(homed, "home")
    assert p.returncode == 1 and "reset first" in p.stderr
    p = ctl(homed, "run", EXAMPLES / "short.csv")
    assert p.returncode == 1 and "reset first" in p.stderr
    p = ctl(homed, "disable")
    assert p.returncode == 1 and "reset first" in p.stderr
    p = ctl(homed, "status")
    assert "fault       estop: emergency stop requested" in p.stdout
    # the recording was flushed at the fault: contiguous, the fault in its metadata
    rec = st["last_record"]                          # --no-wait: the daemon's file, under runs_dir
    assert Path(rec["path"]).parent == homed.runs / "arrowctl" and rec["dropped_rows"] == 0
    assert not out.exists()
    run = load_run(rec["path"])
    n = len(run["t"])
    assert n == rec["rows"] and 1000 <= n < 20.25 / 2e-4
    assert np.all(np.diff(run["cycle"]) == 1)
    assert run.meta["fault"]["kind"] == "estop" and run.meta["dropped_rows"] == 0

    p = ctl(homed, "reset")
    assert p.returncode == 0 and p.stdout.strip() == "reset: state disabled"
    st = assert_serving(homed, "disabled")
    assert st["fault"] is None and st["homed"] is True
    # home again with wait: the call returns the final status when homing is over, while other
    # connections are answered meanwhile
    box: dict = {}

    def home_wait():
        try:
            box["result"] = rpc(homed, "home", {"wait": True}, timeout=MOTION_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - reported below
            box["error"] = exc

    th = threading.Thread(target=home_wait)
    th.start()
    seen = set()
    while th.is_alive():
        seen.add(status(homed)["state"])
        time.sleep(0.1)
    th.join()
    assert "error" not in box, box
    assert "homing" in seen, seen
    st = box["result"]
    assert st["state"] == "ready" and st["homed"] is True and st["fault"] is None
    assert st["pose"] == pytest.approx(X0, abs=2e-5)
    assert assert_serving(homed, "ready")["homed"] is True


def test_sigterm_while_running_stops_and_writes_the_recording(homed, tmp_path):
    """SIGTERM during a recorded run ends the motion, writes the file, exits 0 (last in file
    order: it ends the shared daemon, and a test after it gets a new one)."""
    out = tmp_path / "sigterm.csv"
    p, res = ctl_json(homed, "run", EXAMPLES / "reference.yaml", "--record", out, "--no-wait")
    assert p.returncode == 0, p.stderr
    deadline = time.monotonic() + 60
    while ((status(homed).get("progress") or {}).get("done") or 0) < 5000:   # into move 1
        assert time.monotonic() < deadline
        time.sleep(0.05)
    rc = homed.terminate()
    assert rc == 0, homed.log()[-3000:]
    log = homed.log()
    tail = log[log.index("SIGTERM received"):]
    assert "running -> ready" in tail and "arrowd: stopped" in tail
    assert not out.exists()                      # --no-wait: the file stays in the daemon's runs_dir
    run = load_run(res["record"])
    n = len(run["t"])
    assert 5000 <= n < res["samples"] == 48001
    assert np.all(np.diff(run["cycle"]) == 1) and run.meta["dropped_rows"] == 0
    # the controlled stop brought the reference to rest before the file was closed
    xd_rate = np.abs(np.diff(run["xd"][-3:], axis=0)).max() / DT
    assert xd_rate < 1e-3, xd_rate
    assert not os.path.exists(homed.socket)
