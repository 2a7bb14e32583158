"""The live server: a Foxglove WebSocket server (``foxglove-sdk``) in the supervising process,
bound to ``live.host``:``live.port`` (loopback unless the configuration says otherwise; port 0
takes a free one), with its own context holding the live channels.

The SDK serves clients from its own threads and queues each client's messages (at most
:data:`BACKLOG` of them): a client that reads too slowly loses the oldest, and a vanished one is
dropped, so no client slows the supervisor.
"""

from __future__ import annotations

import foxglove

from arrowd.config.live import LiveConfig
from arrowd.errors import ConfigError
from arrowd.live.channels import LiveChannels

BACKLOG = 1024            #: messages queued per client before the oldest are dropped


class LiveServer:
    """The WebSocket server and its channel set; ``source`` names the configuration in errors."""

    def __init__(self, cfg: LiveConfig, source: str = "config"):
        self.cfg = cfg
        self.source = source
        self.context: foxglove.Context | None = None
        self.channels: LiveChannels | None = None
        self._server = None

    def start(self) -> LiveChannels:
        """Bind and serve; the channel set to publish to.

        :raises ConfigError: the address cannot be bound (in use, not this machine's), naming
            the key.
        """
        self.context = foxglove.Context()
        self.channels = LiveChannels(self.context, every_instant=False)
        try:
            self._server = foxglove.start_server(name="arrowd", host=self.cfg.host,
                                                 port=self.cfg.port, context=self.context,
                                                 message_backlog_size=BACKLOG)
        except RuntimeError as exc:
            self.channels.close()
            self.channels = None
            raise ConfigError(f"{self.source}: live.port: cannot serve the live view on "
                              f"{self.cfg.host}:{self.cfg.port}: {exc} (live.host, live.port; "
                              "port 0 takes a free one)") from None
        return self.channels

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.port)

    @property
    def address(self) -> str | None:
        """``ws://HOST:PORT``, what a Foxglove or Lichtblick client opens."""
        if self._server is None:
            return None
        host = self.cfg.host if ":" not in self.cfg.host else f"[{self.cfg.host}]"
        return f"ws://{host}:{self.port}"

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self.channels is not None:
            self.channels.close()
            self.channels = None


__all__ = ["LiveServer", "BACKLOG"]
