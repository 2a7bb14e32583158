"""A point-to-point CAN bus inside one process: two python-can buses, a frame sent on one received
by the other (never by itself), in SocketCAN's own layout (``struct can_frame`` 16 bytes,
``struct canfd_frame`` 72 bytes, :mod:`drivers.canframe`), so that the cycle's raw, batched path
(:mod:`drivers.cyclic`, :mod:`drivers.batchio`) and the soft plant's use the ends directly, as on
a SocketCAN or ``udp_can`` socket.  Two ends only: a third listener (a spy) needs a ``virtual``
or ``udp_can`` bus.

- :func:`memory_bus_pair`: the ends of :func:`drivers.memorybus.memory_end_pair`, frames copied
  between two rings in memory, for one thread (the in-process soft plant answering in the cycle's
  thread: what it runs on, lockstep and real time).  No system call per frame
  (``bench/lockstep_profile.py`` prints the master's and the plant's shares of a lockstep cycle).
- :func:`bus_pair`: the two ends of an AF_UNIX datagram socket pair, one datagram per frame, for
  two threads (an AF_UNIX datagram is in the peer's queue when ``send`` returns: no network stack
  and no softirq between the ends, so a lockstep run on it is deterministic too).

Filters: ``can_filters`` and :meth:`PairBus.set_can_filter_bytes` are applied in user space (the
codec's tables drop frames of other COB-IDs anyway); there is no kernel filter on either.
"""

from __future__ import annotations

import socket

import can
from can import BusABC, CanProtocol

from drivers.canframe import (
    CANFD_MTU,
    filter_pairs,
    pack_message,
    parse_filter_bytes,
    passes,
    receive_frame,
    unpack_message,
)

#: socket buffer of each end, bytes (a lockstep cycle queues a few dozen frames at most)
BUFFER_BYTES = 1 << 20


class PairBus(BusABC):
    """One end of a :func:`bus_pair` or a :func:`memory_bus_pair`.  ``sock``: a socket or a
    :class:`drivers.memorybus.MemoryEnd`; ``fd``: send and receive CAN FD frames."""

    def __init__(self, sock, channel: str = "pair", fd: bool = True, **kwargs):
        self.socket = sock
        self.fd = fd
        self.channel = channel
        self.channel_info = f"pair bus {channel!r}"
        self._rx_buf = bytearray(CANFD_MTU)
        self._pairs: list[tuple[int, int]] | None = None
        self._protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        super().__init__(channel=channel, **kwargs)

    def raw_frame_sockets(self) -> tuple[socket.socket, socket.socket]:
        """(send, receive) sockets: ``send(frame)`` / ``recv_into(buf)`` of raw SocketCAN frames."""
        return self.socket, self.socket

    def set_can_filter_bytes(self, data: bytes) -> None:
        """CAN_RAW_FILTER semantics (a ``struct can_filter`` array), applied to :meth:`recv`."""
        self._pairs = parse_filter_bytes(data)

    def _apply_filters(self, filters) -> None:
        self._pairs = filter_pairs(filters) or None

    def _recv_internal(self, timeout: float | None):
        buf = self._rx_buf
        while True:
            n = receive_frame(self.socket, buf, timeout, self.channel_info)
            if n is None:
                return None, True
            msg = unpack_message(buf, n, channel=self.channel)
            if msg.is_fd and not self.fd:
                continue
            if self._pairs is not None and not passes(self._pairs, int.from_bytes(buf[:4], "little")):
                continue
            return msg, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and not self.fd:
            raise can.CanOperationError(f"{self.channel_info}: a CAN FD frame on a bus opened without fd")
        try:
            self.socket.send(pack_message(msg), socket.MSG_DONTWAIT)
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}") from exc

    def fileno(self) -> int:
        """The socket's descriptor (what ``select`` takes).

        :raises NotImplementedError: a memory end has none (one thread: nothing to wait for)."""
        if not isinstance(self.socket, socket.socket):
            raise NotImplementedError(f"{self.channel_info}: a memory bus has no descriptor to wait on")
        return self.socket.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.socket.close()


def bus_pair(channel: str = "pair", fd: bool = True) -> tuple[PairBus, PairBus]:
    """Two connected ends: what one sends, the other receives."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, BUFFER_BYTES)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, BUFFER_BYTES)
    return PairBus(a, channel, fd), PairBus(b, channel, fd)


def memory_bus_pair(channel: str = "pair", fd: bool = True) -> tuple[PairBus, PairBus]:
    """Two connected ends in memory, for one thread (:mod:`drivers.memorybus`)."""
    # memorybus imports numba: imported only when a memory bus is made, once the cycle process has
    # set numba's cache directory (arrowd.control.configure_cache), never at import
    from drivers.memorybus import memory_end_pair

    a, b = memory_end_pair(f"memory bus {channel!r}")
    return PairBus(a, channel, fd), PairBus(b, channel, fd)
