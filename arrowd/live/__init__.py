"""The live view: the robot in Foxglove or Lichtblick while it moves (docs/live.md).

The supervisor runs it, never the cycle's process; it is fed from the telemetry ring that the
writer thread drains, and needs the optional ``foxglove-sdk`` (``pip install 'arrowd[live]'``):

- :mod:`~arrowd.live.geometry`: what is drawn, as numbers, from the config's ``robot`` section;
- :mod:`~arrowd.live.channels`: the channels (their names are the interface) and their messages;
- :mod:`~arrowd.live.wire`: the per-instant protobuf messages written as the SDK writes them;
- :mod:`~arrowd.live.publisher`: rows to messages at ``live.rate_hz``, the log lines;
- :mod:`~arrowd.live.server`: the WebSocket server.

The same channels go into an MCAP recording (:mod:`arrowd.telemetry.mcap`).
"""
