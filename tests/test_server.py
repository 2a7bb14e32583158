"""The command socket against an in-process registry of fake handlers, over a real Unix socket."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time

import pytest

from arrowd.errors import SafetyFault, TrajectoryError
from arrowd.server import (
    CODE_NAMES,
    DEFAULT_TOPICS,
    STREAM_TOPICS,
    Client,
    ErrorCode,
    RpcError,
    Server,
    StateRefused,
    Unreachable,
)
from arrowd.states import EventTopic


@pytest.fixture
def sock_path(tmp_path, short_tmp):
    path = tmp_path / "run" / "arrowd.sock"
    if len(str(path)) > 100:   # AF_UNIX paths are limited to 107 bytes
        path = short_tmp / "run" / "arrowd.sock"
    return path


def _handlers(server: Server, release: threading.Event) -> None:
    state = {"homed": False}

    def status(req):
        return {"state": "disabled", "homed": state["homed"], "pose": [0.0, 0.0, -0.3, 0.0]}

    def move_to(req):
        pose = req.pose("pose")
        duration = req.float("duration", 1.0, above=0)
        if not state["homed"]:
            raise StateRefused("not homed")
        return {"pose": pose, "duration": duration}

    def set_controller(req):
        return {"controller": req.str("name", choices=("pd", "l1", "extended_l1"))}

    def slow(req):
        release.wait(10)
        return "slow done"

    def boom(req):
        raise ZeroDivisionError("division by zero in the fake handler")

    def refuse(req):
        kind = req.str("kind")
        if kind == "state":
            raise StateRefused("a trajectory is running")
        if kind == "fault":
            raise SafetyFault("following_error", "drive 3: following error 4.1 mm > 2 mm", drive=3)
        err = TrajectoryError("sample 12 (t = 0.24 s): pose z outside the workspace")
        err.index = 12
        err.limit = "box.z"
        raise err

    def checked(req):
        n = req.int("n", minval=0)
        flag = req.bool("flag", False)
        opts = req.dict("opts", None)
        req.check_unused()
        return {"n": n, "flag": flag, "opts": opts}

    def home(req):
        state["homed"] = True
        return {"homed": True}

    server.register("status", status, params=(), inline=True)
    server.register("move_to", move_to, params=("pose", "duration"))
    server.register("set_controller", set_controller, params=("name",))
    server.register("slow", slow)
    server.register("boom", boom)
    server.register("refuse", refuse, params=("kind",))
    server.register("checked", checked)
    server.register("home", home, params=())
    server.register("numpy_like", lambda req: {"v": _FakeArray([1.5, 2.5])}, params=())


class _FakeArray:
    def __init__(self, v):
        self.v = v

    def tolist(self):
        return list(self.v)


@pytest.fixture
def server(sock_path):
    release = threading.Event()
    srv = Server(sock_path, workers=3, notify_queue=8)
    _handlers(srv, release)
    srv.start()
    srv.release = release
    yield srv
    release.set()
    srv.stop()


def _raw(path, line: bytes, timeout=5.0) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(line)
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            assert chunk, "server closed without replying"
            buf += chunk
        return json.loads(buf.split(b"\n")[0])


def _still_serving(path) -> None:
    with Client(path) as c:
        assert c.call("status")["state"] == "disabled"


def test_socket_file_mode_and_parent_created(server, sock_path):
    st = os.stat(sock_path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660


def test_status_round_trip_and_numpy_like_results(server, sock_path):
    with Client(sock_path) as c:
        assert c.call("status") == {"state": "disabled", "homed": False, "pose": [0.0, 0.0, -0.3, 0.0]}
        assert c.call("numpy_like") == {"v": [1.5, 2.5]}


@pytest.mark.parametrize("line, code", [
    (b"{not json\n", ErrorCode.PARSE_ERROR),
    (b"\xff\xfe\n", ErrorCode.PARSE_ERROR),
    (b"[1, 2]\n", ErrorCode.INVALID_REQUEST),
    (b"[]\n", ErrorCode.INVALID_REQUEST),
    (b"42\n", ErrorCode.INVALID_REQUEST),
    (b'{"jsonrpc": "1.0", "id": 1, "method": "status"}\n', ErrorCode.INVALID_REQUEST),
    (b'{"id": 1, "method": "status"}\n', ErrorCode.INVALID_REQUEST),
    (b'{"jsonrpc": "2.0", "id": 1, "method": 7}\n', ErrorCode.INVALID_REQUEST),
    (b'{"jsonrpc": "2.0", "id": {"a": 1}, "method": "status"}\n', ErrorCode.INVALID_REQUEST),
    (b'{"jsonrpc": "2.0", "id": 1, "method": "status", "extra": 1}\n', ErrorCode.INVALID_REQUEST),
    (b'{"jsonrpc": "2.0", "id": 1, "method": "no_such"}\n', ErrorCode.METHOD_NOT_FOUND),
    (b'{"jsonrpc": "2.0", "id": 1, "method": "move_to", "params": [1, 2]}\n', ErrorCode.INVALID_PARAMS),
])
def test_malformed_requests_get_standard_errors_and_server_keeps_serving(server, sock_path, line, code):
    reply = _raw(sock_path, line)
    assert reply["jsonrpc"] == "2.0"
    assert reply["error"]["code"] == code
    assert isinstance(reply["error"]["message"], str) and len(reply["error"]["message"]) > 5
    if code in (ErrorCode.PARSE_ERROR,) or line.startswith((b"[", b"42")):
        assert reply["id"] is None
    _still_serving(sock_path)


def test_reply_keeps_string_id(server, sock_path):
    reply = _raw(sock_path, b'{"jsonrpc": "2.0", "id": "abc", "method": "status"}\n')
    assert reply["id"] == "abc" and reply["result"]["state"] == "disabled"


def test_unknown_method_message_names_it(server, sock_path):
    with Client(sock_path) as c, pytest.raises(RpcError) as ei:
        c.call("fly")
    assert ei.value.code == ErrorCode.METHOD_NOT_FOUND and "'fly'" in ei.value.message


@pytest.mark.parametrize("params, param, fragment", [
    ({}, "pose", "missing parameter 'pose'"),
    ({"pose": [0, 0, 0]}, "pose", "expected 4 numbers, got 3"),
    ({"pose": [0, 0, "a", 0]}, "pose", "element 2 must be a finite number"),
    ({"pose": "home"}, "pose", "expected a list of numbers"),
    ({"pose": [0, 0, 0, 0], "duration": -1}, "duration", "must be above 0, got -1.0"),
    ({"pose": [0, 0, 0, 0], "duration": "2"}, "duration", "expected a number, got '2'"),
    ({"pose": [0, 0, 0, 0], "duration": True}, "duration", "expected a number, got True"),
    ({"pose": [0, 0, 0, 0], "speed": 2}, "speed", "unknown parameter 'speed'"),
])
def test_bad_params_name_the_parameter(server, sock_path, params, param, fragment):
    with Client(sock_path) as c:
        with pytest.raises(RpcError) as ei:
            c.call("move_to", params)
        assert ei.value.code == ErrorCode.INVALID_PARAMS
        assert fragment in ei.value.message
        assert ei.value.data == {"param": param}
        assert c.call("status")["state"] == "disabled"   # same connection still served


def test_choices_and_check_unused(server, sock_path):
    with Client(sock_path) as c:
        assert c.call("set_controller", name="l1") == {"controller": "l1"}
        with pytest.raises(RpcError) as ei:
            c.call("set_controller", name="pid")
        assert "must be one of 'pd', 'l1', 'extended_l1', got 'pid'" in ei.value.message
        assert c.call("checked", n=3.0) == {"n": 3, "flag": False, "opts": None}
        with pytest.raises(RpcError) as ei:
            c.call("checked", n=3, bogus=1)
        assert ei.value.code == ErrorCode.INVALID_PARAMS and "'bogus'" in ei.value.message
        with pytest.raises(RpcError) as ei:
            c.call("checked", n=-1)
        assert "must be at least 0, got -1" in ei.value.message
        with pytest.raises(RpcError) as ei:
            c.call("checked", n=1, opts=[1])
        assert "parameter 'opts': expected an object" in ei.value.message


def test_application_errors_carry_code_sentence_and_data(server, sock_path):
    with Client(sock_path) as c:
        with pytest.raises(RpcError) as ei:
            c.call("move_to", pose=[0, 0, -0.3, 0])
        assert (ei.value.code, ei.value.message) == (ErrorCode.STATE_REFUSED, "not homed")
        c.call("home")
        assert c.call("move_to", pose=[0, 0, -0.3, 0], duration=2) == {"pose": [0, 0, -0.3, 0],
                                                                       "duration": 2.0}
        with pytest.raises(RpcError) as ei:
            c.call("refuse", kind="state")
        assert (ei.value.code, ei.value.message) == (ErrorCode.STATE_REFUSED, "a trajectory is running")
        with pytest.raises(RpcError) as ei:
            c.call("refuse", kind="fault")
        assert ei.value.code == ErrorCode.FAULT_ACTIVE
        assert ei.value.data == {"kind": "following_error", "drive": 3}
        with pytest.raises(RpcError) as ei:
            c.call("refuse", kind="trajectory")
        assert ei.value.code == ErrorCode.TRAJECTORY_REFUSED
        assert ei.value.data == {"index": 12, "limit": "box.z"}


def test_error_codes_are_one_enum_written_as_json_numbers(server, sock_path):
    assert ({c.name: int(c) for c in ErrorCode}
            == {"PARSE_ERROR": -32700, "INVALID_REQUEST": -32600, "METHOD_NOT_FOUND": -32601,
                "INVALID_PARAMS": -32602, "INTERNAL_ERROR": -32603, "STATE_REFUSED": -32000,
                "FAULT_ACTIVE": -32001, "TRAJECTORY_REFUSED": -32002, "FAILED": -32003,
                "UNAVAILABLE": -32004, "OVERLOADED": -32005, "FORBIDDEN": -32006})
    assert set(CODE_NAMES) == set(ErrorCode) and ErrorCode.STATE_REFUSED is ErrorCode.STATE_REFUSED
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(str(sock_path))
        s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "move_to", "params": {"pose": [0, 0, 0, 0]}}\n')
        buf = b""
        while b"\n" not in buf:
            buf += s.recv(65536)
    assert buf == b'{"jsonrpc":"2.0","id":1,"error":{"code":-32000,"message":"not homed"}}\n'


def test_the_topics_come_from_one_list(sock_path):
    assert all(type(t) is EventTopic for t in (*DEFAULT_TOPICS, *STREAM_TOPICS))
    assert STREAM_TOPICS <= set(DEFAULT_TOPICS)
    with Server(sock_path) as srv, Client(sock_path) as c:
        assert c.call("server_info")["topics"] == list(DEFAULT_TOPICS) == list(srv.topics)
        assert c.call("subscribe", topics=list(DEFAULT_TOPICS))["topics"] == sorted(DEFAULT_TOPICS)
    with Server(sock_path, topics=("state",)), Client(sock_path) as c:
        with pytest.raises(RpcError) as ei:
            c.call("subscribe", topics=["fault"])
        assert ei.value.code == ErrorCode.INVALID_PARAMS and "expected some of state)" in ei.value.message


def test_unexpected_exception_is_internal_error_logged_and_server_serves(server, sock_path, caplog):
    with Client(sock_path) as c:
        with caplog.at_level("ERROR", logger="arrowd.server"):
            with pytest.raises(RpcError) as ei:
                c.call("boom")
        assert ei.value.code == ErrorCode.INTERNAL_ERROR
        assert "boom failed unexpectedly: ZeroDivisionError" in ei.value.message
        assert any("Traceback" in r.getMessage() for r in caplog.records)
        assert c.call("status")["homed"] is False


def test_notification_request_gets_no_reply(server, sock_path):
    with Client(sock_path) as c:
        c.send_raw(b'{"jsonrpc": "2.0", "method": "home"}\n')
        c.send_raw(b'{"jsonrpc": "2.0", "method": "no_such"}\n')
        assert c.read_message(timeout=0.3) is None
        assert c.call("status")["homed"] is True


def test_slow_handler_does_not_block_status_of_others(server, sock_path):
    slow_client = Client(sock_path)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("r", slow_client.call("slow")))
    t.start()
    try:
        # every worker busy with slow calls: inline status still answers
        others = [Client(sock_path) for _ in range(3)]
        for o in others:
            o.send_raw(b'{"jsonrpc": "2.0", "id": 1, "method": "slow"}\n')
        with Client(sock_path) as c:
            for _ in range(5):
                assert c.call("status")["state"] == "disabled"
        assert "r" not in result
    finally:
        server.release.set()
        t.join(5)
    assert result["r"] == "slow done"
    for o in others:
        assert o.read_message(timeout=5)["result"] == "slow done"
        o.close()
    slow_client.close()


def test_several_clients_at_once(server, sock_path):
    errors = []

    def worker(k):
        try:
            with Client(sock_path) as c:
                for i in range(20):
                    assert c.call("set_controller", name=("pd", "l1")[i % 2]) == {"controller": ("pd", "l1")[i % 2]}
        except Exception as exc:   # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert errors == []


def test_pipelined_requests_on_one_connection(server, sock_path):
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(sock_path))
        lines = b"".join(json.dumps({"jsonrpc": "2.0", "id": i, "method": "status"}).encode() + b"\n"
                         for i in range(50))
        s.sendall(lines + b"{bad\n")
        buf = b""
        while buf.count(b"\n") < 51:
            buf += s.recv(65536)
    replies = [json.loads(x) for x in buf.splitlines()]
    assert sorted(r["id"] for r in replies if r["id"] is not None) == list(range(50))
    assert [r["error"]["code"] for r in replies if "error" in r] == [ErrorCode.PARSE_ERROR]


def test_register_refuses_duplicates(server):
    with pytest.raises(ValueError, match="'status' is already registered"):
        server.register("status", lambda req: None)


def test_stale_socket_removed_live_socket_refused(sock_path):
    sock_path.parent.mkdir(parents=True)
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_path))
    stale.close()   # file left behind, nobody listening
    with Server(sock_path) as srv:
        srv.register("ping", lambda req: "pong")
        with Client(sock_path) as c:
            assert c.call("ping") == "pong"
        with pytest.raises(OSError, match="another server is listening"):
            Server(sock_path).start()
    assert not sock_path.exists()
    sock_path.write_text("not a socket")
    with pytest.raises(OSError, match="is not a socket"):
        Server(sock_path).start()


def test_stop_is_idempotent_and_client_sees_unreachable(sock_path):
    srv = Server(sock_path).start()
    c = Client(sock_path)
    srv.stop()
    srv.stop()
    with pytest.raises(Unreachable):
        c.call("server_info")
    with pytest.raises(Unreachable):
        Client(sock_path)


# ------------------------------------------------------------ notifications
def test_subscribe_validation(server, sock_path):
    with Client(sock_path) as c:
        with pytest.raises(RpcError) as ei:
            c.call("subscribe", topics=["state", "weather"])
        assert ei.value.code == ErrorCode.INVALID_PARAMS and "unknown topic 'weather'" in ei.value.message
        with pytest.raises(RpcError) as ei:
            c.call("subscribe", topics=["state"], decimation=0)
        assert "must be at least 1" in ei.value.message
        assert c.call("subscribe", topics=["state"], decimation=5) == {"topics": ["state"], "decimation": 5}


def test_notifications_by_topic_with_decimation(server, sock_path):
    with Client(sock_path) as a, Client(sock_path) as b:
        a.call("subscribe", topics=["telemetry", "state"], decimation=10)
        b.call("subscribe", topics=["state"])
        for i in range(50):   # 5 after decimation + 1 event: within the queue of 8 even unread
            server.notify("telemetry", {"i": i})
        server.notify("state", {"state": "ready"})
        server.notify("fault", {"kind": "x"})   # nobody subscribed
        got = []
        while True:
            n = a.next_notification(timeout=0.5)
            if n is None:
                break
            got.append(n)
        assert got[:-1] == [("telemetry", {"i": i}) for i in range(0, 50, 10)]
        assert got[-1] == ("state", {"state": "ready"})   # events are never decimated
        assert b.next_notification(timeout=2) == ("state", {"state": "ready"})
        assert b.next_notification(timeout=0.2) is None
        b.call("unsubscribe")
        server.notify("state", {"state": "running"})
        assert b.next_notification(timeout=0.2) is None


def test_slow_client_drops_oldest_and_counts_without_blocking_notify(server, sock_path):
    payload = "x" * 4000
    with Client(sock_path) as slow, Client(sock_path) as fast:
        slow.call("subscribe", topics=["telemetry"])
        total = 2000
        queued = []
        pusher = threading.Thread(target=lambda: queued.extend(
            server.notify("telemetry", {"i": i, "pad": payload}) for i in range(total)))
        pusher.start()
        pusher.join(60)   # a deadlock guard, not a speed figure: notify must return though nobody reads
        assert not pusher.is_alive() and queued == [1] * total
        assert fast.call("status")["state"] == "disabled"
        info = {c["id"]: c for c in fast.call("server_info")["clients"]}
        me = fast.call("server_info")["you"]
        slow_info = [c for cid, c in info.items() if cid != me and c["topics"] == ["telemetry"]][0]
        assert slow_info["dropped"] > 0
        received = []
        while True:
            n = slow.next_notification(timeout=0.5)
            if n is None:
                break
            received.append(n[1]["i"])
        # the newest always arrive, in order; what is missing is exactly what was counted
        assert received[-1] == total - 1
        assert received == sorted(received)
        assert len(received) + slow_info["dropped"] == total


def test_nan_in_a_result_becomes_null(sock_path):
    with Server(sock_path) as srv:
        srv.register("figures", lambda req: {"p99": float("nan"), "max": 3.0, "v": [float("inf"), 1.0]})
        with Client(sock_path) as c:
            assert c.call("figures") == {"p99": None, "max": 3.0, "v": [None, 1.0]}


def test_unserialisable_result_is_internal_error(sock_path):
    with Server(sock_path) as srv:
        srv.register("obj", lambda req: {"x": object()})
        with Client(sock_path) as c:
            with pytest.raises(RpcError) as ei:
                c.call("obj")
            assert ei.value.code == ErrorCode.INTERNAL_ERROR and "could not be encoded as JSON" in ei.value.message
            assert c.call("server_info")["methods"] == ["obj", "server_info", "subscribe", "unsubscribe"]


def test_overlong_line_refused_and_connection_closed(sock_path):
    with Server(sock_path, max_line_bytes=1000) as srv:
        srv.register("ping", lambda req: "pong")
        reply = _raw(sock_path, b"x" * 5000)
        assert reply["error"]["code"] == ErrorCode.INVALID_REQUEST and "longer than 1000 bytes" in reply["error"]["message"]
        with Client(sock_path) as c:
            assert c.call("ping") == "pong"


def test_request_without_final_newline_answered_at_eof(server, sock_path):
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(sock_path))
        s.sendall(b'{"jsonrpc": "2.0", "id": 9, "method": "slow"}')
        s.shutdown(socket.SHUT_WR)
        server.release.set()
        buf = b""
        while True:
            chunk = s.recv(4096)
            if not chunk:
                break
            buf += chunk
    assert json.loads(buf) == {"jsonrpc": "2.0", "id": 9, "result": "slow done"}


def test_half_closed_client_waiting_for_a_slow_reply_does_not_spin(server, sock_path):
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(sock_path))
        s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "slow"}\n')
        s.shutdown(socket.SHUT_WR)
        time.sleep(0.1)
        r0 = server.rounds
        time.sleep(0.3)
        # the I/O thread sleeps in select instead of reading the EOF again and again
        assert server.rounds - r0 < 50
        with Client(sock_path) as c:
            assert c.call("status")["state"] == "disabled"
        server.release.set()
        assert json.loads(s.recv(4096))["result"] == "slow done"
        assert s.recv(4096) == b""
