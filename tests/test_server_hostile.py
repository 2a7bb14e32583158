"""The command socket against hostile and broken clients, over a real Unix socket: nothing one
client sends, or fails to read, silences the server for the others."""

from __future__ import annotations

import json
import logging
import os
import resource
import socket
import subprocess
import sys
import textwrap
import threading

import pytest

from arrowd.server import (
    Client,
    ErrorCode,
    RpcError,
    Server,
    transport,
)

import waiting
from conftest import ROOT

WAIT_S = 60.0          # upper bound of every wait below (never a figure the test asserts)


@pytest.fixture
def sock_path(tmp_path, short_tmp):
    path = tmp_path / "run" / "arrowd.sock"
    if len(str(path)) > 100:
        path = short_tmp / "run" / "arrowd.sock"
    return path


def wait_for(pred, what, timeout=WAIT_S):
    return waiting.wait_for(pred, what, timeout, 0.02)


def connect(path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(path))            # blocking: waits while the listen backlog is full
    s.settimeout(WAIT_S)
    return s


def read_line(s: socket.socket) -> dict | None:
    buf = b""
    while b"\n" not in buf:
        chunk = s.recv(65536)
        if not chunk:
            return None
        buf += chunk
    return json.loads(buf.split(b"\n")[0])


class Robot:
    """Handlers with the daemon's shape: status inline, estop and stop in the priority lane,
    the rest in the pool; ``work`` counts its calls per caller and may be held."""

    def __init__(self):
        self.release = threading.Event()
        self.release.set()
        self.calls: dict[str, int] = {}
        self.lock = threading.Lock()
        self.estops = 0

    def register(self, srv: Server) -> None:
        srv.register("status", lambda req: {"state": "running", "pad": "x" * 900}, params=(),
                     inline=True, readonly=True)
        srv.register("estop", self.estop, params=(), priority=True, audit=True)
        srv.register("stop", lambda req: {"state": "running"}, params=(), priority=True, audit=True)
        srv.register("work", self.work, params=("who",))
        srv.register("move_to", lambda req: {"pose": req.pose("pose")}, params=("pose",), audit=True)
        srv.register("get_estimates", lambda req: {"Theta_hat": [1.0, 2.0, 3.0, 4.0]}, params=(),
                     readonly=True)

    def estop(self, req):
        self.estops += 1
        return {"state": "estop"}

    def work(self, req):
        who = req.str("who")
        self.release.wait(WAIT_S)
        with self.lock:
            self.calls[who] = self.calls.get(who, 0) + 1
            return {"who": who, "calls": dict(self.calls)}


@pytest.fixture
def robot():
    return Robot()


def serve(path, robot: Robot, **kw) -> Server:
    srv = Server(path, workers=3, **kw)
    robot.register(srv)
    return srv              # started by `with`


# ------------------------------------------------------------------ one short line
@pytest.mark.parametrize("line", [
    b"[" * 100_000,                                        # RecursionError in json.loads
    b'{"a":' * 50_000,
    b'{"jsonrpc":"2.0","id":1,"method":"status","params":' + b"[" * 5000 + b"]" * 5000 + b"}",
])
def test_deeply_nested_json_is_a_parse_error_and_the_server_serves_on(sock_path, robot, line):
    with serve(sock_path, robot) as srv:
        with connect(sock_path) as s:
            s.sendall(line + b"\n")
            reply = read_line(s)
        assert reply["error"]["code"] in (ErrorCode.PARSE_ERROR, ErrorCode.INVALID_REQUEST)
        assert srv.running and srv.exception is None
        with Client(sock_path) as c:
            assert c.call("status")["state"] == "running"


def test_an_unexpected_error_while_reading_one_client_closes_only_that_client(sock_path, robot,
                                                                               monkeypatch, caplog):
    with serve(sock_path, robot) as srv:
        real = srv.rpc._dispatch_line

        def broken(conn, line):
            if b"poison" in line:
                raise MemoryError("the fake allocation failure")    # not an Exception the checks foresee
            return real(conn, line)

        monkeypatch.setattr(srv.rpc, "_dispatch_line", broken)
        with connect(sock_path) as s:
            s.sendall(b'{"jsonrpc":"2.0","id":1,"method":"poison"}\n')
            reply = read_line(s)
        assert reply["error"]["code"] == -32603
        assert srv.counters["dispatch_errors"] == 1 and srv.running

        def boom(conn):
            raise OSError(5, "the fake I/O error")

        monkeypatch.setattr(srv.transport, "_read", boom)
        with connect(sock_path) as s:
            s.sendall(b'{"jsonrpc":"2.0","id":1,"method":"status"}\n')
            try:
                assert s.recv(100) == b""                  # that client is closed...
            except ConnectionResetError:                   # (with its request unread)
                pass
        monkeypatch.undo()
        with Client(sock_path) as c:                        # ...and the server serves on
            assert c.call("status")["state"] == "running"
        assert srv.counters["client_errors"] >= 1 and srv.exception is None


# ------------------------------------------------------------------ lines over the limit
def test_line_limit_default_one_mib_error_reply_and_the_connection_goes_on(sock_path, robot):
    with serve(sock_path, robot) as srv:
        assert srv.max_line_bytes == 1024 * 1024
        with connect(sock_path) as s:
            s.sendall(b'{"jsonrpc":"2.0","id":1,"method":"status","params":{"x":"' + b"y" * (2 << 20))
            reply = read_line(s)                          # answered before the line even ends
            assert reply["error"]["code"] == ErrorCode.INVALID_REQUEST
            assert "longer than 1048576 bytes" in reply["error"]["message"]
            assert "max_line_bytes" in reply["error"]["message"]
            s.sendall(b'"}}\n{"jsonrpc":"2.0","id":2,"method":"status"}\n')
            assert read_line(s)["id"] == 2               # the rest was skipped, the next line served
        with connect(sock_path) as s:                      # over the limit with its newline in one piece
            s.sendall(b'{"jsonrpc":"2.0","id":3,"method":"status","pad":"' + b"z" * (1 << 20) + b'"}\n'
                      + b'{"jsonrpc":"2.0","id":4,"method":"status"}\n')
            assert read_line(s)["error"]["code"] == ErrorCode.INVALID_REQUEST
        assert srv.counters["overlong_lines"] == 2


# ------------------------------------------------------------------ many connections
def test_two_hundred_clients_connecting_at_once_are_all_served(sock_path, robot):
    n = 200
    barrier = threading.Barrier(n)
    results: list = [None] * n

    def one(i):
        barrier.wait(WAIT_S)
        try:
            with Client(sock_path, timeout=WAIT_S) as c:
                results[i] = c.call("status")["state"]
        except Exception as exc:  # noqa: BLE001 - counted below
            results[i] = repr(exc)

    with serve(sock_path, robot):
        threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(WAIT_S * 2)
    refused = [r for r in results if r != "running"]
    assert refused == []


def test_a_thousand_connections_past_the_limit_are_refused_politely(sock_path, robot, monkeypatch):
    # the overflow lane's idle connections stay open until every connection is in (a loaded
    # machine takes seconds to connect a thousand: closed after 2 s, they let later ones in)
    monkeypatch.setattr(transport, "OVERFLOW_IDLE_S", 3600.0)

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < 2200:
        if hard != resource.RLIM_INFINITY and hard < 2200:
            pytest.skip(f"needs 2200 descriptors for both ends of 1000 connections (hard limit {hard})")
        resource.setrlimit(resource.RLIMIT_NOFILE, (2200, hard))
    limit = 40
    with serve(sock_path, robot, max_clients=limit) as srv:
        socks = [connect(sock_path) for _ in range(1000)]
        try:
            wait_for(lambda: len(srv.transport._conns) + srv.counters["refused_clients"] >= 1000
                     or srv.counters["refused_clients"] >= 1000 - limit - 16, "every connection taken")
            refused = 0
            for s in socks[limit + 16:]:
                s.settimeout(WAIT_S)
                reply = read_line(s)
                assert reply["error"]["code"] == ErrorCode.OVERLOADED and "daemon.max_clients" in reply["error"]["message"]
                assert s.recv(100) == b""
                refused += 1
            assert refused == 1000 - limit - 16
            # the idle connections past the limit are closed; a new one may then send its estop
            monkeypatch.setattr(transport, "OVERFLOW_IDLE_S", 0.2)
            wait_for(lambda: srv.transport._overflow == 0, "the idle overflow connections closed")
            with Client(sock_path) as c:
                assert c.call("estop") == {"state": "estop"}
            with Client(sock_path) as c:
                with pytest.raises(RpcError) as err:
                    c.call("move_to", pose=[0, 0, -0.3, 0])
                assert err.value.code == ErrorCode.OVERLOADED and "estop" in err.value.message
            assert srv.running and srv.exception is None
        finally:
            for s in socks:
                s.close()
        # the server sees the thousand closes in its own time (seconds on a loaded machine)
        wait_for(lambda: len(srv.transport._conns) < limit and srv.transport._overflow == 0, "the closed connections gone")
        with Client(sock_path) as c:                  # room again: served normally
            assert c.call("work", who="late")["who"] == "late"


EMFILE_SERVER = textwrap.dedent("""
    import resource, sys, threading
    from arrowd.server import Server
    resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))
    srv = Server(sys.argv[1], max_clients=500)
    srv.register("status", lambda req: {"state": "running"}, params=(), inline=True)
    srv.register("counters", lambda req: dict(srv.counters, alive=srv.running), params=(), inline=True)
    srv.start()
    print("serving", flush=True)
    sys.stdin.read()
    srv.stop()
""")


def test_out_of_file_descriptors_in_accept_is_survived(sock_path):
    proc = subprocess.Popen([sys.executable, "-c", EMFILE_SERVER, str(sock_path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert proc.stdout.readline().strip() == b"serving"
        socks = [connect(sock_path) for _ in range(200)]     # far past the 64 descriptors
        refusals = 0
        for s in socks[-20:]:
            reply = read_line(s)
            if reply is not None:
                assert reply["error"]["code"] == ErrorCode.OVERLOADED
                assert "out of file descriptors" in reply["error"]["message"]
                refusals += 1
        assert refusals == 20
        for s in socks:
            s.close()

        def counters():
            try:
                with Client(sock_path) as c:
                    return c.call("counters")
            except RpcError as exc:                 # still out of descriptors: refused politely
                assert exc.code == ErrorCode.OVERLOADED
                return None

        st = wait_for(counters, "the server to have descriptors again")
        assert st["accept_errors"] > 0 and st["alive"] is True
        with Client(sock_path) as c:
            assert c.call("status") == {"state": "running"}
    finally:
        proc.stdin.close()
        proc.wait(WAIT_S)
    assert proc.returncode == 0, proc.stderr.read().decode()


# ------------------------------------------------------------------ pipelining and not reading
def test_a_pipelining_client_that_never_reads_delays_no_status_or_estop(sock_path, robot):
    robot.release.clear()                       # every worker will hang in the hostile's work
    with serve(sock_path, robot) as srv:
        hostile = connect(sock_path)
        hostile.setblocking(False)
        line = b'{"jsonrpc":"2.0","id":1,"method":"work","params":{"who":"hostile"}}\n'
        sent = 0
        try:
            while sent < 100_000:
                sent += hostile.send(line * 100)
        except BlockingIOError:                 # the server stopped reading it: backpressure
            pass
        info = wait_for(lambda: [c for c in srv.client_info() if c["pending"] >= srv.max_pending],
                        "the hostile's queue full")
        assert info[0]["pending"] == srv.max_pending
        with Client(sock_path) as c:            # all three workers are held: only the lanes answer
            assert c.call("status")["state"] == "running"
            assert c.call("estop") == {"state": "estop"}
            assert c.call("stop") == {"state": "running"}
        assert robot.estops == 1 and robot.calls == {}
        robot.release.set()
        hostile.close()


def test_the_pool_serves_clients_in_turn(sock_path, robot):
    with serve(sock_path, robot) as srv:
        hostile = connect(sock_path)
        line = b'{"jsonrpc":"2.0","id":1,"method":"work","params":{"who":"hostile"}}\n'
        robot.release.clear()
        hostile.sendall(line * 40)                         # 40 jobs queued ahead
        wait_for(lambda: sum(c["pending"] for c in srv.client_info()) == 40, "the jobs queued")
        result: dict = {}
        t = threading.Thread(target=lambda: result.update(Client(sock_path).call("work", who="other")))
        t.start()
        wait_for(lambda: sum(c["pending"] for c in srv.client_info()) == 41, "the other's job queued")
        robot.release.set()
        t.join(WAIT_S)
        # the other client waited for at most one job of the hostile's per worker (3 held at the
        # start, then its turn), not for the 40 (FIFO)
        assert result["calls"]["other"] == 1
        assert result["calls"].get("hostile", 0) <= 3 + 1
        hostile.close()


def test_a_client_that_reads_none_of_its_replies_is_dropped_and_its_queue_stays_bounded(sock_path, robot):
    with serve(sock_path, robot, write_timeout_s=0.3) as srv:
        hostile = connect(sock_path)
        hostile.setblocking(False)
        line = b'{"jsonrpc":"2.0","id":1,"method":"status"}\n'   # ~1 KB replies, answered inline
        try:
            for _ in range(2000):
                hostile.send(line * 50)
        except (BlockingIOError, BrokenPipeError, ConnectionResetError):
            pass
        peak = 0

        def dropped():
            nonlocal peak
            for c in srv.client_info():
                peak = max(peak, c["unsent_replies"] + c["pending"])
            return srv.counters["slow_readers_dropped"] == 1

        wait_for(dropped, "the slow reader dropped")
        assert peak <= srv.max_pending
        assert srv.client_info() == []
        with Client(sock_path) as c:
            assert c.call("status")["state"] == "running"
        hostile.close()


# ------------------------------------------------------------------ access
def test_world_writable_modes_are_refused(sock_path):
    for mode in (0o777, 0o662, 0o666):
        with pytest.raises(ValueError, match="world-writable"):
            Server(sock_path, mode=mode)


def test_socket_mode_and_group_and_what_is_never_replaced(sock_path, robot):
    gid = 20 if os.geteuid() == 0 else os.getgid()
    with serve(sock_path, robot, group=gid):
        st = os.stat(sock_path)
        assert oct(st.st_mode & 0o777) == oct(0o660) and st.st_gid == gid
        assert not any(p.name.endswith(".new") for p in sock_path.parent.iterdir())
    assert not sock_path.exists()
    sock_path.write_text("not a socket")
    with pytest.raises(OSError, match="is not a socket"):
        Server(sock_path).start()
    assert sock_path.read_text() == "not a socket"
    sock_path.unlink()
    target = sock_path.parent / "elsewhere"
    target.write_text("x")
    sock_path.symlink_to(target)
    with pytest.raises(OSError, match="is not a socket"):
        Server(sock_path).start()
    assert sock_path.is_symlink()
    sock_path.unlink()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_path))
    stale.close()                                  # a stale socket of ours: replaced
    with serve(sock_path, robot):
        pass
    if os.geteuid() == 0:                          # a stale socket of another user: left alone
        stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        stale.bind(str(sock_path))
        stale.close()
        os.chown(sock_path, 1, 1)
        with pytest.raises(OSError, match="not of this daemon"):
            Server(sock_path).start()
        assert os.stat(sock_path).st_uid == 1


def test_motion_commands_are_logged_with_the_peers_credentials(sock_path, robot, caplog):
    caplog.set_level(logging.INFO, logger="arrowd.server")
    with serve(sock_path, robot):
        with Client(sock_path) as c:
            c.call("move_to", pose=[0.0, 0.0, -0.3, 0.0])
            c.call("status")
    lines = [r.getMessage() for r in caplog.records if "calls" in r.getMessage()]
    me = f"pid {os.getpid()} uid {os.getuid()} gid {os.getgid()}"
    assert any("move_to" in m and me in m and "(pose)" in m for m in lines), lines
    assert not any("calls status" in m for m in lines)


READONLY_CLIENT = textwrap.dedent("""
    import json, sys
    from arrowd.server import Client, RpcError
    out = {}
    with Client(sys.argv[1]) as c:
        for method, params in (("status", {}), ("get_estimates", {}), ("subscribe", {"topics": ["state"]}),
                               ("move_to", {"pose": [0, 0, -0.3, 0]}), ("estop", {})):
            try:
                c.call(method, params)
                out[method] = "ok"
            except RpcError as e:
                out[method] = [e.code, e.message]
    print(json.dumps(out))
""")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client in another group")
@pytest.mark.parametrize("how", ["primary", "supplementary"])
def test_the_read_only_group_may_only_look(sock_path, robot, how):
    kw = {"group": 20} if how == "primary" else {"group": 0, "extra_groups": [20]}
    with serve(sock_path, robot, readonly_gid=20):
        r = subprocess.run([sys.executable, "-c", READONLY_CLIENT, str(sock_path)], capture_output=True,
                           text=True, timeout=WAIT_S, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                           **kw)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert out["status"] == out["get_estimates"] == out["subscribe"] == "ok"
        for method in ("move_to", "estop"):
            code, message = out[method]
            assert code == ErrorCode.FORBIDDEN
            assert "read-only group" in message and "daemon.readonly_group" in message
        assert robot.estops == 0
        with Client(sock_path) as c:               # this process (gid 0) is not read-only
            assert c.call("estop") == {"state": "estop"}
