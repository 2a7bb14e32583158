"""The live view and MCAP recordings end to end: one ``arrowd`` on the soft plant (config/sim.yaml
with ``live.enabled`` on a free port), a real WebSocket client (the ``websockets`` package,
subprotocol ``foxglove.sdk.v1``), and recordings read back with the ``mcap`` reader.

In file order: the channels advertised; ``/joint_states`` and ``/arrow/state`` decoded and held
to the telemetry of the same instants (a recorded move); a client that stops reading while the
robot moves; an MCAP recording read back; and last, the daemon SIGKILLed while it records, its
``.mcap`` read up to the last whole chunk.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from arrowd.live.channels import TOPICS
from arrowd.server.client import Client
from arrowd.server.errors import RpcError
from arrowd.telemetry import load_run
from arrowd.telemetry.mcap import TELEMETRY_TOPIC, summarize

from waiting import wait_for

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
BIN = Path(sys.executable).parent
START_TIMEOUT_S = 420.0
MOTION_TIMEOUT_S = 180.0
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
ENV.pop("ARROWD_SOCKET", None)
ENV.pop("ARROWD_CONFIG", None)
X0 = [0.0, 0.0, -0.30, 0.0]
SUBPROTOCOL = "foxglove.sdk.v1"


def _arrowd() -> list[str]:
    script = BIN / "arrowd"
    return [str(script)] if script.exists() else [sys.executable, "-m", "arrowd.daemon"]


class LiveDaemon:
    def __init__(self, directory: Path):
        self.dir = directory
        self.socket = str(directory / "arrowd.sock")
        self.config = directory / "live.yaml"
        self.config.write_text(f"include: {SIM}\nlive:\n  enabled: true\n  port: 0\n")
        self.log_path = directory / "arrowd.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(_arrowd() + ["--config", str(self.config), "--socket", self.socket],
                                     cwd=directory, env=ENV, stdout=self._log, stderr=subprocess.STDOUT)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def call(self, method: str, params: dict | None = None, timeout: float = 30.0):
        with Client(self.socket, timeout=timeout) as c:
            return c.call(method, params or {})

    def serving(self) -> bool:
        assert self.proc.poll() is None, self.log()[-3000:]
        try:
            return self.call("status", timeout=5)["state"] == "disabled"
        except (OSError, RpcError):
            return False


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = LiveDaemon(tmp_path_factory.mktemp("live"))
    try:
        wait_for(d.serving, "the daemon serving", START_TIMEOUT_S, poll_s=0.2)
        yield d
    finally:
        if d.proc.poll() is None:
            d.proc.send_signal(signal.SIGTERM)
            d.proc.wait(60)
        d._log.close()


# ------------------------------------------------------------------ a Foxglove client
class FoxgloveClient:
    """The Foxglove WebSocket protocol as a client speaks it: the server's ``advertise``, a
    ``subscribe``, and binary message data (opcode 1: subscription id, log time, payload)."""

    def __init__(self, address: str, max_queue: int | None = 4096):
        self.ws = connect(address, subprotocols=[SUBPROTOCOL], max_queue=max_queue,
                          open_timeout=30, close_timeout=1).__enter__()
        self.channels: dict[str, dict] = {}
        self.subscriptions: dict[int, str] = {}

    def read_advertised(self, topics) -> dict[str, dict]:
        while not set(topics) <= set(self.channels):
            frame = self.ws.recv(timeout=30)
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        self.channels[ch["topic"]] = ch
        return self.channels

    def subscribe(self, topics) -> None:
        subs = []
        for topic in topics:
            sid = len(self.subscriptions) + 1
            self.subscriptions[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def next_message(self, timeout: float = 1.0):
        """The next message data's (topic, log_time ns, payload); None when none came in time."""
        try:
            frame = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return None
        if isinstance(frame, bytes) and frame[0] == 1:
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            return self.subscriptions[sid], log_time, frame[13:]
        return None

    def messages(self, until, out: list | None = None) -> list:
        """(topic, log_time ns, payload) of the messages received until ``until()`` holds,
        appended to ``out`` as they come."""
        out = [] if out is None else out
        while not until():
            m = self.next_message()
            if m is not None:
                out.append(m)
        return out

    def close(self) -> None:
        self.ws.close()


def protobuf_fields(data: bytes) -> dict[int, list]:
    """The fields of a protobuf message (wire types varint, fixed64, length-delimited, fixed32):
    field number -> values (bytes for length-delimited, float for fixed64)."""
    out: dict[int, list] = {}
    i = 0

    def varint():
        nonlocal i
        shift = value = 0
        while True:
            b = data[i]
            i += 1
            value |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return value

    while i < len(data):
        key = varint()
        field, wire = key >> 3, key & 7
        if wire == 0:
            value = varint()
        elif wire == 1:
            value = struct.unpack_from("<d", data, i)[0]
            i += 8
        elif wire == 2:
            n = varint()
            value = data[i:i + n]
            i += n
        elif wire == 5:
            value = struct.unpack_from("<f", data, i)[0]
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(field, []).append(value)
    return out


def decode_joint_states(data: bytes) -> tuple[float, dict[str, tuple]]:
    """foxglove.JointStates: (timestamp s, {name: (position, velocity, effort)})."""
    f = protobuf_fields(data)
    ts = protobuf_fields(f[1][0]) if 1 in f else {}
    t = ts.get(1, [0])[0] + ts.get(2, [0])[0] * 1e-9
    joints = {}
    for raw in f.get(2, []):
        j = protobuf_fields(raw)
        joints[j[1][0].decode()] = (j.get(2, [0.0])[0], j.get(3, [0.0])[0], j.get(5, [0.0])[0])
    return t, joints


def home(d: LiveDaemon) -> None:
    if not d.call("status")["homed"]:
        d.call("home", {"wait": True}, timeout=MOTION_TIMEOUT_S)


# ------------------------------------------------------------------ the tests
def test_status_shows_the_live_address_on_loopback(daemon):
    address = daemon.call("status")["live"]
    assert address.startswith("ws://127.0.0.1:") and int(address.rsplit(":", 1)[1]) > 0
    assert f"live view on {address}" in daemon.log()


def test_the_channels_are_advertised_with_their_schemas(daemon):
    client = FoxgloveClient(daemon.call("status")["live"])
    try:
        channels = client.read_advertised(TOPICS)
    finally:
        client.close()
    assert set(TOPICS) <= set(channels)
    assert TELEMETRY_TOPIC not in channels                  # full rate: in recordings only
    assert channels["/joint_states"]["schemaName"] == "foxglove.JointStates"
    assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert channels["/arrow/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/arrow/log"]["schemaName"] == "foxglove.Log"
    assert channels["/arrow/state"]["encoding"] == "json"


def test_joint_states_and_state_match_the_telemetry_of_the_same_instant(daemon):
    home(daemon)
    client = FoxgloveClient(daemon.call("status")["live"])
    try:
        client.read_advertised(TOPICS)
        client.subscribe(["/joint_states", "/arrow/state", "/arrow/log"])
        done = threading.Event()
        got: list = []
        reader = threading.Thread(target=client.messages, args=(done.is_set, got))
        reader.start()
        st = daemon.call("move_to", {"pose": [0.02, 0.0, -0.30, 0.0], "duration": 0.3, "wait": True,
                                     "record": "live-move.npz"}, timeout=MOTION_TIMEOUT_S)
        run = load_run(st["record"]["path"])
        end_ns = round(run["t"][-1] * 1e9)
        # the instants up to the run's last row have reached the client
        wait_for(lambda: any(topic == "/joint_states" and t >= end_ns for topic, t, _ in list(got)),
                 "the live messages of the run's end", 60)
        done.set()
        reader.join(30)
    finally:
        done.set()
        client.close()
    by_t = {round(t * 1e9): k for k, t in enumerate(run["t"])}
    matched = 0
    for topic, log_time, payload in got:
        if topic != "/joint_states":
            continue
        t, joints = decode_joint_states(payload)
        assert abs(t * 1e9 - log_time) < 2
        k = by_t.get(log_time)
        if k is None:
            continue                                   # an instant before or after the run
        matched += 1
        for i in range(6):
            position, _, effort = joints[f"q{i + 1}"]
            assert position == run["q"][k, i] and effort == run["f"][k, i]
    # 0.3 s at 250 Hz: about 75 instants of the run, each exactly a row of its recording
    assert matched >= 50, matched
    # the daemon's log lines: the move's audit line at INFO (foxglove.Log: level 2, message 3)
    logs = [protobuf_fields(p) for topic, _, p in got if topic == "/arrow/log"]
    assert any(f.get(2) == [2] and b"calls move_to" in f[3][0] for f in logs), logs
    states = [json.loads(p) for topic, _, p in got if topic == "/arrow/state"]
    t_run = (run["t"][0], run["t"][-1])
    running = [s for s in states if t_run[0] <= s["t"] <= t_run[1] and s["state"] == "running"]
    assert running and all(s["homed"] and s["controller"] == "extended_l1" and s["fault"] is None
                           for s in running)


def test_a_client_that_stops_reading_slows_nothing(daemon):
    home(daemon)
    address = daemon.call("status")["live"]
    stalled = FoxgloveClient(address, max_queue=1)
    reading = FoxgloveClient(address)
    try:
        for c in (stalled, reading):
            c.read_advertised(TOPICS)
            c.subscribe(TOPICS)
        before = daemon.call("status")
        daemon.call("move_to", {"pose": [-0.02, 0.0, -0.30, 0.0], "duration": 1.0})
        answered = 0
        while daemon.call("status", timeout=5)["state"] == "running":   # still answering
            answered += 1
        after = daemon.call("status")
        assert after["state"] == "ready" and answered > 0
        assert after["cycle"]["overruns"] == before["cycle"]["overruns"]
        assert after["telemetry_dropped_rows"] == before["telemetry_dropped_rows"]
        # the client that reads still gets the robot's instants after the move
        wait_for(lambda: (m := reading.next_message()) is not None and m[0] == "/joint_states",
                 "joint states after the move", 60, poll_s=0)
    finally:
        stalled.close()
        reading.close()


def test_an_mcap_recording_has_a_message_per_row_and_the_live_channels(daemon):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    home(daemon)
    st = daemon.call("move_to", {"pose": [0.0, 0.01, -0.30, 0.0], "duration": 0.3, "wait": True,
                                 "record": "move.mcap"}, timeout=MOTION_TIMEOUT_S)
    rec = st["record"]
    assert rec["error"] is None and rec["rows"] > 1000
    run = load_run(rec["path"])
    assert run.data.shape[0] == rec["rows"] and "truncated" not in run.meta
    assert np.all(np.diff(run["cycle"]) == 1)                 # every cycle's row, in order
    with open(rec["path"], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts[TELEMETRY_TOPIC] == rec["rows"]
        assert {"/joint_states", "/tf", "/arrow/scene", "/arrow/state"} <= set(counts)
        # the typed schema, decoded by mcap-ros2-support: every column of the row
        for k, (_, _, _, row) in enumerate(reader.iter_decoded_messages(topics=[TELEMETRY_TOPIC])):
            assert [getattr(row, c.lower()) for c in run.columns] == run.data[k].tolist()
            if k == 20:
                break


def test_a_daemon_killed_while_recording_leaves_an_mcap_read_to_its_last_chunk(daemon):
    from mcap.reader import NonSeekingReader

    path = daemon.dir / "runs" / "killed.mcap"
    daemon.call("record", {"action": "start", "path": "killed.mcap"})
    # two whole chunks written (about 1 MB each) while the cycle holds the robot
    wait_for(lambda: summarize(path)["chunks"] >= 2, "two chunks on disk", 120, poll_s=0.1)
    os.kill(daemon.proc.pid, signal.SIGKILL)
    daemon.proc.wait(30)
    summary = summarize(path)
    assert not summary["complete"] and summary["chunks"] >= 2
    run = load_run(path)
    assert run.meta["truncated"] and run.data.shape[0] == summary["messages"][TELEMETRY_TOPIC]
    assert np.all(np.diff(run["cycle"]) == 1)
    with open(path, "rb") as fh:                   # the mcap package's own reader, without a footer
        n = 0
        try:
            for _ in NonSeekingReader(fh).iter_messages(topics=[TELEMETRY_TOPIC], log_time_order=False):
                n += 1
        except Exception:  # noqa: BLE001 - it stops at the cut, as ours does
            pass
    assert n == run.data.shape[0]
    p = subprocess.run([sys.executable, "-m", "arrowd.cli", "report", str(path)], env=ENV,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "cut short: read up to its last whole chunk" in p.stdout
