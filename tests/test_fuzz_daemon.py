"""Fuzzing the command socket of a real daemon while it runs trajectories on the soft plant.

One ``arrowd`` on config/sim.yaml (quick homing, ``daemon.max_line_bytes: 65536``), homed, runs
a move out and back again and again while 12 clients send 10 200 bad messages (malformed,
truncated, oversized, type-confused and pathological JSON; seeded, so a failure repeats), some
pipelined, some a few bytes at a time, beside clients that pipeline requests and never read,
a subscriber that never reads and a slow one.  Asserted: every bad message gets exactly one error
reply (no result, no internal error), ``status`` and ``get_estimates`` keep answering, every run
ends ``ready`` without a fault, the overrun and missed-feedback counts do not rise, no thread of
the daemon ends, and the supervisor's memory stays within a bound.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from arrowd.server import Client

import waiting
from conftest import ROOT

WAIT_S = 120.0
LINE_LIMIT = 65536
CLIENTS = 12
PER_CLIENT = 850                   # 12 x 850 = 10 200 bad messages
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
CONFIG = f"""include: {ROOT}/config/sim.yaml
homing:
  search_speed_m_s: 0.02
  latch_speed_m_s: 0.002
  home_move_s: 0.3
daemon:
  max_line_bytes: {LINE_LIMIT}
"""
OUT_AND_BACK = [{"to": [0.02, 0.01, -0.29, 0.05], "duration": 0.4},
                {"to": [0.0, 0.0, -0.30, 0.0], "duration": 0.4}]
#: the codes a bad message may get (an internal error, -32603, would be a bug)
EXPECTED_CODES = {-32700, -32600, -32601, -32602, -32000, -32001, -32002}


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def req(method, params=None, rid=1, **extra) -> bytes:
    msg = {"jsonrpc": "2.0", "id": rid, "method": method}
    if params is not None:
        msg["params"] = params
    msg.update(extra)
    return json.dumps(msg, separators=(",", ":")).encode()


def bad_messages(rng: random.Random, n: int) -> list[bytes]:
    """``n`` lines (no newline inside), each of which must be answered by one error reply."""
    good = [req("status"), req("estop"), req("move_to", {"pose": [0.01, 0, -0.3, 0]}),
            req("run", {"moves": OUT_AND_BACK}), req("subscribe", {"topics": ["state"]})]
    junk_values = [None, True, 0, -1, 1.5, 1e308, "", "x" * 300, [], {}, [1, 2], {"a": 1},
                   "\u0000", "\ud800", [[[]]], -0.0]

    def pick():
        return rng.choice(junk_values)

    makers = [
        # malformed
        lambda: bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))),
        lambda: b"\xff\xfe" + "{\"jsonrpc\":\"2.0\"}".encode("utf-16-le")[:rng.randrange(1, 30)],
        lambda: rng.choice([b"{", b"}", b"[", b"]", b'{"', b'{"jsonrpc":', b"nul", b"tru", b"'x'",
                            b"{'jsonrpc': '2.0'}", b"{,}", b'{"a":1,}', b"[1,]", b"NaN", b"Infinity"]),
        # truncated valid requests (a strict prefix of an object is never JSON)
        lambda: (lambda g: g[:rng.randrange(1, len(g))])(rng.choice(good)),
        # oversized: over the line limit
        lambda: req("status", {"pad": "y" * (LINE_LIMIT + rng.randrange(1, 5000))}),
        # not a request object
        lambda: json.dumps(rng.choice([1, "status", None, True, [], [req("status").decode()],
                                       [{"jsonrpc": "2.0", "id": 1, "method": "status"}]])).encode(),
        # type-confused envelope
        lambda: json.dumps({"jsonrpc": rng.choice(["1.0", 2.0, None, "2", 2]), "id": 1,
                            "method": "status"}).encode(),
        lambda: json.dumps({"jsonrpc": "2.0", "id": rng.choice([{}, [], True, False, [1]]),
                            "method": "estop"}).encode(),
        lambda: json.dumps({"jsonrpc": "2.0", "id": 1,
                            "method": rng.choice([None, 5, [], {}, True, "", "no_such", "status\u0000",
                                                  "x" * 1000, "__init__", "_request"])}).encode(),
        lambda: json.dumps({"jsonrpc": "2.0", "id": 1, "method": "estop",
                            "params": rng.choice([[], [1], "x", 5, None, True])}).encode(),
        lambda: json.dumps({"jsonrpc": "2.0", "id": 1, "method": "stop", "extra": 1}).encode(),
        # type-confused parameters of real methods
        lambda: req(rng.choice(["stop", "estop", "enable", "disable", "reset", "status", "get_estimates"]),
                    {rng.choice(["x", "force", "now", "pose"]): pick()}),
        lambda: req("move_to", {"pose": rng.choice([pick(), [pick()] * 4, [0, 0, -0.3], [1e999, 0, 0, 0],
                                                    [0, 0, -0.3, 0, 0], ["0", 0, -0.3, 0]])}),
        lambda: req("move_to", {"pose": [0, 0, -0.3, 0], "duration": rng.choice([0, -1, "1", None, 1e999, []])}),
        lambda: req("run", rng.choice([{}, {"samples": pick()}, {"moves": pick()},
                                       {"samples": {}, "moves": []},
                                       {"moves": [{"to": [0, 0], "duration": 1}]},
                                       {"moves": [{"to": [0, 0, -0.3, 0], "duration": -1}]},
                                       {"moves": OUT_AND_BACK, "approach": "yes"},
                                       {"samples": {"t": [0, 1], "x": [0, 0]}}])),
        lambda: req("home", {"wait": rng.choice(["yes", 1, None, [], {}])}),
        lambda: req("set_controller", {"name": rng.choice([5, None, "mpc", "", ["pd"], "PD"])}),
        lambda: req("record", rng.choice([{}, {"action": "delete"}, {"action": 1}, {"action": "start"},
                                          {"action": "start", "path": 5}])),
        lambda: req("subscribe", rng.choice([{}, {"topics": "state"}, {"topics": [1]}, {"topics": [[]]},
                                             {"topics": [{}]}, {"topics": ["nope"]},
                                             {"topics": ["state"], "decimation": rng.choice([0, -1, 1.5, "2"])}])),
        # pathological
        lambda: b"[" * rng.randrange(2000, 60000),
        lambda: b'{"a":' * rng.randrange(2000, 20000),
        lambda: req("move_to", {"pose": json.loads("[" * 500 + "]" * 500)}),
        lambda: req("move_to", {"pose": [int("9" * 4000), 0, 0, 0]}),
        lambda: b'{"jsonrpc":"2.0","id":1,"method":"move_to","params":{"pose":[' + b"9" * 5000 + b',0,0,0]}}',
        lambda: req("get_estimates", {f"k{i}": i for i in range(rng.randrange(1, 3000))}),
        lambda: json.dumps({"jsonrpc": "2.0", "id": "\ud83d" * 50, "method": "nope\ud800"}).encode(),
    ]
    out = []
    for _ in range(n):
        line = rng.choice(makers)().replace(b"\n", b" ").replace(b"\r", b" ")
        if not line.strip():
            line = b"\x01" + line
        out.append(line)
    return out


class Fuzzer(threading.Thread):
    def __init__(self, path: str, seed: int, mode: str):
        super().__init__(name=f"fuzz-{seed}", daemon=True)
        self.path, self.mode = path, mode
        self.messages = bad_messages(random.Random(seed), PER_CLIENT)
        self.replies: list[dict] = []
        self.error: BaseException | None = None

    def run(self):
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.connect(self.path)
                s.settimeout(WAIT_S)
                f = s.makefile("rb")
                if self.mode == "pipelined":      # everything at once, from another thread
                    sender = threading.Thread(target=s.sendall, args=(b"\n".join(self.messages) + b"\n",))
                    sender.start()
                    for _ in self.messages:
                        self.replies.append(json.loads(f.readline()))
                    sender.join(WAIT_S)
                else:
                    for m in self.messages:
                        data = m + b"\n"
                        if self.mode == "trickle" and len(data) < 400:
                            for i in range(0, len(data), 7):   # a few bytes per send
                                s.sendall(data[i:i + 7])
                        else:
                            s.sendall(data)
                        self.replies.append(json.loads(f.readline()))
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc


def never_reader(path: str, stop: threading.Event, line: bytes) -> None:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(path)
        s.setblocking(False)
        while not stop.is_set():
            try:
                s.send(line * 20)
            except BlockingIOError:
                stop.wait(0.05)
            except OSError:              # dropped by the daemon as a slow reader
                return


@pytest.fixture
def daemon(tmp_path, short_tmp):
    d = tmp_path if len(str(tmp_path)) < 80 else short_tmp
    (d / "fuzz.yaml").write_text(CONFIG)
    sock = d / "arrowd.sock"
    log = open(d / "arrowd.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(d / "fuzz.yaml"),
                             "--socket", str(sock)], cwd=d, env=ENV, stdout=log, stderr=subprocess.STDOUT)
    proc.socket = str(sock)
    proc.log = lambda: (d / "arrowd.log").read_text(errors="replace")
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()


def wait_for(pred, what, timeout=WAIT_S):
    return waiting.wait_for(pred, what, timeout, 0.05)


def test_ten_thousand_bad_messages_while_trajectories_run(daemon):
    path = daemon.socket

    def status():
        assert daemon.poll() is None, daemon.log()[-3000:]
        try:
            with Client(path, timeout=30) as c:
                return c.call("status")
        except OSError:
            return None

    wait_for(lambda: (s := status()) and s["state"] == "disabled", "disabled")
    with Client(path, timeout=30) as c:
        c.call("home")
    wait_for(lambda: (s := status()) and s["state"] == "ready", "homed")

    control = Client(path, timeout=30)
    before = control.call("status")
    threads_before = set(control.call("server_info")["threads"])
    rss_before = rss_kb(daemon.pid)

    # the robot moves the whole time: runs back to back until the fuzzing is over
    fuzz_done = threading.Event()
    runs: list[dict] = []
    run_error: list[BaseException] = []

    def runner():
        try:
            with Client(path, timeout=60) as c:
                while True:
                    c.call("run", moves=OUT_AND_BACK)
                    st = wait_for(lambda: (s := c.call("status"))["state"] != "running" and s, "run end")
                    runs.append(st)
                    if st["state"] != "ready" or fuzz_done.is_set():
                        return
        except BaseException as exc:  # noqa: BLE001
            run_error.append(exc)

    run_thread = threading.Thread(target=runner, daemon=True)
    run_thread.start()
    wait_for(lambda: control.call("status")["state"] == "running", "the first run")

    stop_pests = threading.Event()
    pests = [threading.Thread(target=never_reader, args=(path, stop_pests, req("status") + b"\n"), daemon=True),
             threading.Thread(target=never_reader, args=(path, stop_pests, req("get_estimates") + b"\n"),
                              daemon=True)]
    mute = Client(path, timeout=30)                      # subscribes and never reads
    mute.call("subscribe", topics=["telemetry", "state", "progress"])
    slow = Client(path, timeout=30)
    slow.call("subscribe", topics=["telemetry"])
    modes = ["pipelined"] * 4 + ["trickle"] * 2 + ["lockstep"] * (CLIENTS - 6)
    fuzzers = [Fuzzer(path, seed, modes[seed]) for seed in range(CLIENTS)]
    for t in pests + fuzzers:
        t.start()
    answered = 0
    while any(f.is_alive() for f in fuzzers):           # others are served meanwhile
        st = control.call("status")
        assert st["fault"] is None, st["fault"]
        control.call("get_estimates")
        slow.next_notification(timeout=0.01)
        answered += 1
    fuzz_done.set()
    stop_pests.set()
    for t in fuzzers + pests:
        t.join(WAIT_S)
    run_thread.join(WAIT_S)

    assert not run_error, run_error
    for f in fuzzers:
        assert f.error is None, (f.name, f.mode, f.error)
        assert len(f.replies) == len(f.messages) == PER_CLIENT
        for msg, reply in zip(f.messages, f.replies):
            assert "result" not in reply, (msg[:200], reply)
        codes = {r["error"]["code"] for r in f.replies}
        assert codes <= EXPECTED_CODES, (f.name, codes - EXPECTED_CODES)
    total = sum(len(f.replies) for f in fuzzers)
    assert total >= 10_000

    # the robot: every run ended ready, no fault, nothing late
    assert runs and all(r["state"] == "ready" and r["fault"] is None for r in runs), runs[-1]
    after = control.call("status")
    assert after["fault"] is None and after["state"] == "ready"
    assert after["cycle"]["overruns"] == before["cycle"]["overruns"]
    assert after["cycle"]["missed_feedback"] == before["cycle"]["missed_feedback"]
    assert after["cycle"]["cycles"] > before["cycle"]["cycles"]
    assert answered > 0

    # the daemon: every thread still there, queues bounded, memory bounded
    info = control.call("server_info")
    assert threads_before <= set(info["threads"]), threads_before - set(info["threads"])
    assert info["counters"].get("overlong_lines", 0) > 0 and info["counters"].get("bad_requests", 0) > 0
    assert "io_errors" not in info["counters"] and "client_errors" not in info["counters"]
    for c in info["clients"]:
        assert c["unsent_replies"] + c["pending"] <= info["limits"]["max_pending"]
    grown_mb = (rss_kb(daemon.pid) - rss_before) / 1024
    assert grown_mb < 64, f"the supervisor grew by {grown_mb:.0f} MB"
    log = daemon.log()
    assert "Traceback" not in log and "raised" not in log, log[-3000:]
    print(f"\n{total} bad messages, {len(runs)} runs, {answered} status rounds, "
          f"supervisor RSS {rss_before / 1024:.0f} -> {rss_kb(daemon.pid) / 1024:.0f} MB, "
          f"counters {info['counters']}")
    for c in (control, mute, slow):
        c.close()
