"""The live server alone (arrowd.live.server): loopback by default, a free port for port 0, a port
in use a configuration error naming the key, its channels advertised to a WebSocket client."""

from __future__ import annotations

import json
import socket

import pytest
from websockets.sync.client import connect

from arrowd.config.live import LiveConfig, parse_live
from arrowd.config.reader import parse_yaml
from arrowd.errors import ConfigError
from arrowd.live.channels import TOPICS
from arrowd.live.server import LiveServer


def test_the_live_section_defaults_to_off_on_loopback():
    assert parse_live(parse_yaml("live: {}\n", "t.yaml").section("live")) == LiveConfig(
        enabled=False, host="127.0.0.1", port=8765, rate_hz=250.0)
    with pytest.raises(ConfigError, match="live.rate_hz"):
        parse_live(parse_yaml("live: {rate_hz: 0}\n", "t.yaml").section("live"))


def test_port_0_serves_on_a_free_port_and_advertises_the_channels():
    server = LiveServer(LiveConfig(True, "127.0.0.1", 0, 250.0), "t.yaml")
    server.start()
    try:
        assert server.address == f"ws://127.0.0.1:{server.port}" and server.port > 0
        with connect(server.address, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            topics = set()
            while not set(TOPICS) <= topics:
                msg = json.loads(ws.recv(timeout=10))
                if msg["op"] == "advertise":
                    topics |= {c["topic"] for c in msg["channels"]}
            assert ws.subprotocol == "foxglove.sdk.v1"
    finally:
        server.stop()
    assert server.address is None


def test_a_port_in_use_is_an_error_naming_the_key():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        server = LiveServer(LiveConfig(True, "127.0.0.1", port, 250.0), "cell.yaml")
        with pytest.raises(ConfigError, match=rf"cell.yaml: live.port: cannot serve the live view on 127.0.0.1:{port}"):
            server.start()
