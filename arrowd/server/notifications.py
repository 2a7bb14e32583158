"""Notifications of the command socket: who subscribed to which topic, and the fan-out of events.

A client calls ``subscribe`` (``topics``, optional ``decimation``) and from then on gets
``{"jsonrpc": "2.0", "method": TOPIC, "params": ...}`` lines for each of them; ``unsubscribe``
ends that.  ``decimation`` N keeps one in N of a stream topic (``telemetry``); events (``state``,
``fault``, ``progress``) are always delivered.

:meth:`Notifier.notify` may be called from any thread and never blocks on a client: the line is
queued on each subscriber's bounded notification queue (the transport's; when a client does not
read, the oldest are dropped and counted) and the I/O thread is woken to send it.

The topics are :class:`arrowd.states.EventTopic` members (a member compares equal to its
string); this module says which of them a client may subscribe to unless the server is built with
others (:data:`DEFAULT_TOPICS`) and which are streams (:data:`STREAM_TOPICS`).
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable, Iterable

from arrowd.server.errors import InvalidParams
from arrowd.server.jsonrpc import encode
from arrowd.server.request import Request
from arrowd.states import EventTopic

log = logging.getLogger("arrowd.server")

#: topics a client may subscribe to unless the server is built with others
DEFAULT_TOPICS = (EventTopic.STATE, EventTopic.FAULT, EventTopic.PROGRESS, EventTopic.TELEMETRY)
#: topics that are streams: ``decimation`` applies to them; the others are events, always delivered
STREAM_TOPICS = frozenset({EventTopic.TELEMETRY})


class Subscription:
    """What one connection subscribed to: its topics, its decimation and, per stream topic, how
    many notifications it has been offered (for the decimation)."""

    __slots__ = ("topics", "decimation", "counters")

    def __init__(self) -> None:
        self.topics: frozenset[str] = frozenset()
        self.decimation = 1
        self.counters: dict[str, int] = {}


class Notifier:
    """The subscribers and the topics they may choose from.

    :param topics: the topics clients may subscribe to.
    :param wake: called when a notification was queued (wakes the I/O thread).

    A connection is anything with ``id``, ``closed``, ``subscription`` (a :class:`Subscription`)
    and ``push_note(data)``: the transport's :class:`~arrowd.server.transport.Connection`.
    """

    def __init__(self, topics: Iterable[str], wake: Callable[[], None]):
        self.topics = tuple(topics)
        self._wake = wake
        self._members: dict[int, Any] = {}         # id -> connection with topics
        self._subscribers: tuple[Any, ...] = ()    # replaced, never mutated (read lock-free)
        self._lock = threading.Lock()

    # ------------------------------------------------------------ fan-out
    def notify(self, topic: str, params: Any) -> int:
        """Send a notification ``{"method": topic, "params": params}`` to every subscriber of
        ``topic``.  Never blocks on a client; returns how many clients it was queued for."""
        subs = self._subscribers
        if not subs:
            return 0
        data: bytes | None = None
        queued = 0
        stream = topic in STREAM_TOPICS
        for conn in subs:
            sub = conn.subscription
            if topic not in sub.topics or conn.closed:
                continue
            if stream and sub.decimation > 1:
                n = sub.counters.get(topic, 0)
                sub.counters[topic] = n + 1
                if n % sub.decimation:
                    continue
            if data is None:
                try:
                    data = encode({"jsonrpc": "2.0", "method": topic, "params": params})
                except (TypeError, ValueError) as exc:
                    log.error("notification %r not serialisable: %s", topic, exc)
                    return 0
            conn.push_note(data)
            queued += 1
        if queued:
            self._wake()
        return queued

    # ------------------------------------------------------------ the methods
    def subscribe(self, req: Request) -> dict:
        """The ``subscribe`` method: ``topics`` (a list of topic names), ``decimation``."""
        topics = req.list("topics")
        for t in topics:
            if not isinstance(t, str) or t not in self.topics:
                raise InvalidParams(f"parameter 'topics': unknown topic {t!r} "
                                    f"(expected some of {', '.join(self.topics)})", "topics")
        decimation = req.int("decimation", 1, minval=1)
        conn = req.connection
        sub = conn.subscription
        sub.topics = frozenset(topics)
        sub.decimation = decimation
        sub.counters = {}
        self._update(conn)
        return {"topics": sorted(sub.topics), "decimation": decimation}

    def unsubscribe(self, req: Request) -> dict:
        """The ``unsubscribe`` method: no topics any more; returns how many were dropped."""
        conn = req.connection
        conn.subscription.topics = frozenset()
        self._update(conn)
        return {"topics": [], "dropped": conn.dropped}

    def forget(self, conn) -> None:
        """``conn`` is closed: it gets nothing more."""
        if conn.id in self._members:
            self._update(conn)

    def _update(self, conn) -> None:
        with self._lock:
            if conn.subscription.topics and not conn.closed:
                self._members[conn.id] = conn
            else:
                self._members.pop(conn.id, None)
            self._subscribers = tuple(self._members[i] for i in sorted(self._members))
