"""One client of the command socket: its socket, its buffers and queues, and what it has cost.

The I/O thread (``arrowd.server.transport``) reads into ``rbuf`` and writes ``wbuf`` out;
replies (never dropped) and notifications (a bounded queue: the oldest are dropped and counted)
are queued from any thread under ``lock``.
"""

from __future__ import annotations

import collections
import socket
import threading
import time

from arrowd.server.access import UNKNOWN_PEER
from arrowd.server.notifications import Subscription


class Connection:
    """One client.  Its subscription and drop counters are read by ``client_info``."""

    def __init__(self, sock: socket.socket, cid: int, queue_len: int, *, peer=UNKNOWN_PEER,
                 read_only: bool = False, overflow: bool = False):
        self.sock = sock
        self.id = cid
        self.peer = peer
        self.read_only = read_only
        self.overflow = overflow         #: past max_clients: one status/stop/estop, then closed
        self.accepted = time.monotonic()
        self.rbuf = bytearray()
        self.scanned = 0                 #: bytes of rbuf already searched for a newline
        self.discarding = False          #: skipping the rest of an overlong line
        self.backlog = False             #: complete lines left in rbuf until replies drain
        self.wbuf = bytearray()
        self.replies: collections.deque[bytes] = collections.deque()
        self.notes: collections.deque[bytes] = collections.deque(maxlen=queue_len)
        self.lock = threading.Lock()
        self.subscription = Subscription()
        self.dropped = 0
        self.sent_notifications = 0
        self.requests = 0
        self.pending = 0                 #: requests handed to a pool, not answered yet
        self.stuck_since: float | None = None   #: replies waiting on a full socket since then
        self.registered = True           #: in the selector
        self.closed = False
        self.close_after_write = False   #: stop reading; close once every reply is out

    def push_reply(self, data: bytes) -> None:
        """Queue a reply line (from any thread); a closed connection takes none."""
        with self.lock:
            if not self.closed:
                self.replies.append(data)

    def push_note(self, data: bytes) -> None:
        """Queue a notification line (from any thread); a full queue drops its oldest."""
        with self.lock:
            if len(self.notes) == self.notes.maxlen:
                self.dropped += 1
            self.notes.append(data)

    def take_output(self, chunk: int) -> None:
        """Move queued lines into ``wbuf``, replies first, until it holds ``chunk`` bytes."""
        with self.lock:
            while self.replies and len(self.wbuf) < chunk:
                self.wbuf += self.replies.popleft()
            while self.notes and len(self.wbuf) < chunk:
                self.wbuf += self.notes.popleft()
                self.sent_notifications += 1

    def has_output(self) -> bool:
        return bool(self.wbuf or self.replies or self.notes)

    def outstanding(self) -> int:
        return self.pending + len(self.replies)

    def info(self) -> dict:
        sub = self.subscription
        return {"id": self.id, "topics": sorted(sub.topics), "decimation": sub.decimation,
                "queued": len(self.notes), "dropped": self.dropped,
                "sent_notifications": self.sent_notifications, "requests": self.requests,
                "pending": self.pending, "unsent_replies": len(self.replies),
                "peer": {"pid": self.peer.pid, "uid": self.peer.uid, "gid": self.peer.gid},
                "read_only": self.read_only}
