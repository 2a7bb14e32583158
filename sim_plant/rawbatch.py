"""Frames queued for one raw socket and sent with one ``sendmmsg``: the soft plant's side of a raw bus.

:class:`sim_plant.plant.SimPlant` queues every frame its drives send on a raw bus (``udp_can``,
SocketCAN) here, serialised in SocketCAN's layout, and flushes once per frame handling; the drive
bank's kernels (:mod:`sim_plant.drive_kernels`) write their TPDOs straight into the same rows.
"""

from __future__ import annotations

import os

import can
import numpy as np

from drivers import batchio
from drivers.bus import CanPort
from drivers.canframe import CAN_MTU, CANFD_BRS, CANFD_FDF, CANFD_MTU, DATA_OFFSET, FD_HEADER
from drivers.errors import BusError


class RawBatch:
    """Frames queued for one raw socket, sent with one ``sendmmsg`` (``drivers.batchio``'s)."""

    ROWS = 64

    def __init__(self, port: CanPort):
        batchio.warm_up()
        self.name = port.name
        self._sock = port.bus.raw_frame_sockets()[0] if hasattr(port.bus, "raw_frame_sockets") else port.bus.socket
        self._send_all = batchio.send_all
        self.rows = np.zeros((self.ROWS, CANFD_MTU), dtype=np.uint8)
        self._iov = np.zeros(self.ROWS, dtype=batchio.IOVEC)
        self._iov["iov_base"] = self.rows.ctypes.data + np.arange(self.ROWS, dtype=np.uint64) * CANFD_MTU
        self._hdr = np.zeros(self.ROWS, dtype=batchio.MMSGHDR)
        self._hdr["msg_iov"] = self._iov.ctypes.data + np.arange(self.ROWS, dtype=np.uint64) * 16
        self._hdr["msg_iovlen"] = 1
        self._hdr_address = self._hdr.ctypes.data
        self._iov_len = self._iov["iov_len"]
        self._st = np.zeros(batchio.ST_SIZE, dtype=np.int64)
        self._buf = memoryview(self.rows.reshape(-1))
        self.count = 0

    def add(self, msg: can.Message) -> None:
        """Queue ``msg`` (serialised now: the caller may pack its frame again at once)."""
        if self.count == self.ROWS:
            self.flush()
        k = self.count
        at = k * CANFD_MTU
        data = msg.data
        n = len(data)
        buf = self._buf
        if msg.is_fd:
            FD_HEADER.pack_into(buf, at, msg.arbitration_id, n, CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0))
            self._iov_len[k] = CANFD_MTU
        else:
            FD_HEADER.pack_into(buf, at, msg.arbitration_id, n, 0)
            buf[at + DATA_OFFSET + n:at + CAN_MTU] = bytes(8 - n)
            self._iov_len[k] = CAN_MTU
        buf[at + DATA_OFFSET:at + DATA_OFFSET + n] = data
        self.count = k + 1

    def flush(self) -> None:
        """:raises BusError: the socket refused a frame (naming the bus and the errno)."""
        count, self.count = self.count, 0
        if self._send_all(self._sock.fileno(), self._hdr_address, 0, count, self._st) < 0:
            self.failed(count, int(self._st[batchio.ST_ERRNO]))

    def failed(self, count: int, e: int) -> None:
        """:raises BusError: the sendmmsg of ``count`` frames failed with errno ``e``."""
        raise BusError(self.name, f"sendmmsg of {count} frames failed: [Errno {e}] {os.strerror(e)}")
