"""The ``live`` section: the Foxglove live view the supervisor serves (docs/live.md)."""

from __future__ import annotations

from dataclasses import dataclass

from arrowd.config.reader import Section


@dataclass(frozen=True)
class LiveConfig:
    enabled: bool        #: serve the live view (a Foxglove WebSocket server in the supervisor)
    host: str            #: the address it binds to: loopback unless a cell says otherwise
    port: int            #: its TCP port; 0 takes a free one (logged, and shown by ``status``)
    rate_hz: float       #: the live channels' rate, and theirs in an MCAP recording


def parse_live(sec: Section) -> LiveConfig:
    cfg = LiveConfig(
        enabled=sec.bool("enabled", False),
        host=sec.str("host", "127.0.0.1"),
        port=sec.int("port", 8765, minval=0, maxval=65535),
        rate_hz=sec.float("rate_hz", 250.0, above=0.0, maxval=1000.0),
    )
    sec.check_unused()
    return cfg
