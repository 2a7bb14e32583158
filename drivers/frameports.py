"""Frame ports: how the cyclic codec (:mod:`drivers.cyclic`) sends and receives single frames on
one bus.  Either way a frame reaches the codec as ``(can_id, buffer, offset, length)``; ``can_id``
carries the SocketCAN flags, so an extended, remote or error frame never matches an 11-bit COB-ID.

- :class:`RawFramePort`: the bus's own socket, frames as SocketCAN structs (``struct can_frame``
  16 bytes, ``struct canfd_frame`` 72 bytes, :mod:`drivers.canframe`): ``sock.send(buf)`` of
  preallocated buffers and ``sock.recv_into(buf)`` into one receive buffer, both MSG_DONTWAIT,
  ``select`` for a timeout.  Kernel filters pass only the COB-IDs of the master's drives (data
  frames with an 11-bit identifier: CAN_EFF_FLAG and CAN_RTR_FLAG are in every mask).  Used on
  python-can's ``socketcan`` (its ``socket``; CAN_RAW_FILTER) and on ``udp_can`` (same structs,
  filters compiled to a socket filter).  The codec's cycle takes the batched path of
  :mod:`drivers.batchio` on such a port's sockets; the port's ``send``/``recv`` serve what is
  not the cycle.
- :class:`PythonCanFramePort`: python-can ``send``/``recv`` of preallocated :class:`CopyableMessage`
  frames, for buses without a raw socket (``virtual``) and for recorded buses (the recorder sees
  python-can messages).  No filters are set there: python-can filters a virtual bus in Python, on
  every frame; the codec's table lookup does the same job.
"""

from __future__ import annotations

import socket
import struct
from copy import deepcopy
from typing import Callable, Sequence

import can

from drivers.bus import CanPort
from drivers.canerror import ERROR_MASK
from drivers.canframe import (
    CAN_MTU,
    CAN_RAW_ERR_FILTER,
    CAN_RAW_FILTER,
    CANFD_BRS,
    CANFD_FDF,
    CANFD_MTU,
    DATA_OFFSET,
    FD_HEADER,
    HEADER,
    SOL_CAN_RAW,
    can_id_of,
    exact_filters,
    filter_bytes,
    recv_datagram,
)
from drivers.errors import BusError

_DONTWAIT = socket.MSG_DONTWAIT


class CopyableMessage(can.Message):
    """A ``can.Message`` whose deep copy is cheap.

    python-can's ``virtual`` bus deep-copies every frame it delivers; ``Message.__deepcopy__`` runs
    the full constructor and deep-copies the data through ``copy``'s reduce protocol (for each
    of the 19 frames of a cycle).  This one copies the slots directly: the same frame, with
    its own data buffer, so a sender that packs its preallocated frames in place never changes a
    frame already sent.  Used for the frames of the python-can path (SYNC, RPDOs, heartbeat; the
    simulated drives' TPDOs).
    """

    __slots__ = ()

    def __deepcopy__(self, memo=None) -> "CopyableMessage":
        new = _new_message(CopyableMessage)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        ch = self.channel
        new.channel = ch if ch is None or type(ch) in (str, int) else deepcopy(ch, memo)
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new


_new_message = object.__new__


class RawFramePort:
    """Frames as SocketCAN structs on a bus's raw socket(s); see the module docstring.

    :param tx: socket ``send(frame)`` writes to; ``rx``: socket ``recv_into`` reads (the same
        socket on SocketCAN).
    :param set_filter_bytes: applies a ``struct can_filter`` array (CAN_RAW_FILTER semantics).
    """

    raw = True

    def __init__(self, name: str, tx: socket.socket, rx: socket.socket,
                 set_filter_bytes: Callable[[bytes], None]):
        self.name = name
        self.tx_socket, self.rx_socket = tx, rx
        self._send = tx.send
        self._recv_into = rx.recv_into
        self._rx = rx
        self._set_filter_bytes = set_filter_bytes
        self.rx_buf = bytearray(CANFD_MTU)

    @classmethod
    def of(cls, port: CanPort) -> "RawFramePort | None":
        """The raw port of ``port``'s bus: python-can ``socketcan`` or ``udp_can``; None for any
        other bus or when the bus is recorded (the recorder takes python-can messages)."""
        if port.recorder is not None:
            return None
        bus = port.bus
        sockets = getattr(bus, "raw_frame_sockets", None)
        if sockets is not None:                         # drivers.udpcan.UdpCanBus
            tx, rx = sockets()
            return cls(port.name, tx, rx, bus.set_can_filter_bytes)
        if type(bus).__name__ == "SocketcanBus" and isinstance(getattr(bus, "socket", None), socket.socket):
            sock = bus.socket
            try:                # every error class but lost arbitration (drivers.canerror)
                sock.setsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, struct.pack("=I", ERROR_MASK))
            except OSError as exc:
                raise BusError(port.name, f"cannot enable error frames: {exc.strerror or exc}") from exc
            return cls(port.name, sock, sock,
                       lambda data: sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, data))
        return None

    def frame(self, can_id: int, size: int, fd: bool) -> tuple[bytearray, bytearray, int]:
        """A preallocated frame for ``can_id`` with ``size`` data bytes: (frame, buffer to pack
        the data into, offset of the data)."""
        buf = bytearray(CANFD_MTU if fd else CAN_MTU)
        FD_HEADER.pack_into(buf, 0, can_id, size, CANFD_FDF | CANFD_BRS if fd else 0)
        return buf, buf, DATA_OFFSET

    def send(self, frame: bytearray) -> None:
        """:raises BusError: the socket refused the frame (naming the bus and the COB-ID)."""
        try:
            self._send(frame, _DONTWAIT)
        except OSError as exc:
            cid = HEADER.unpack_from(frame)[0]
            raise BusError(self.name, f"send 0x{cid:03X} failed: {exc.strerror or exc}") from exc

    def recv(self, timeout: float):
        """The next frame as ``(can_id, buffer, offset, length)`` (valid until the next call), or
        None when none arrives within ``timeout`` seconds (0: do not wait).

        :raises BusError: the socket failed.
        """
        buf = self.rx_buf
        try:
            n = recv_datagram(self._rx, buf, timeout)
        except (OSError, ValueError) as exc:
            raise BusError(self.name, f"receive failed: {exc}") from exc
        if n is None:
            return None
        cid, length = HEADER.unpack_from(buf)
        if n < CAN_MTU:                      # never from the kernel; a short datagram carries nothing
            length = 0
        elif length > n - DATA_OFFSET:       # a len beyond the datagram: only what arrived
            length = n - DATA_OFFSET
        return cid, buf, DATA_OFFSET, length

    def set_filters(self, cob_ids: Sequence[int]) -> None:
        """Only data frames with these 11-bit COB-IDs reach :meth:`recv`.

        :raises BusError: the socket refused the filters.
        """
        try:
            self._set_filter_bytes(filter_bytes(exact_filters(cob_ids)))
        except (OSError, can.CanError) as exc:
            raise BusError(self.name, f"cannot set the receive filters: {exc}") from exc


class PythonCanFramePort:
    """Frames as python-can messages on a :class:`CanPort` (python-can errors wrapped there)."""

    raw = False

    def __init__(self, port: CanPort):
        self.name = port.name
        self._port = port
        if port.recorder is None:            # straight to the bus (errors wrapped below)
            self._bus_send, self._bus_recv = port.bus.send, port.bus.recv
        else:
            self._bus_send, self._bus_recv = port.send, port.recv

    def frame(self, can_id: int, size: int, fd: bool) -> tuple[CopyableMessage, bytearray, int]:
        msg = CopyableMessage(arbitration_id=can_id, data=bytearray(size), is_extended_id=False,
                              is_fd=fd, bitrate_switch=fd)
        return msg, msg.data, 0

    def send(self, frame: can.Message) -> None:
        try:
            self._bus_send(frame)
        except can.CanError as exc:
            raise BusError(self.name, f"send 0x{frame.arbitration_id:03X} failed: {exc}") from exc

    def recv(self, timeout: float):
        try:
            msg = self._bus_recv(timeout)
        except can.CanError as exc:
            raise BusError(self.name, f"receive failed: {exc}") from exc
        if msg is None:
            return None
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            cid = can_id_of(msg)
        data = msg.data
        return cid, data, 0, len(data)

    def set_filters(self, cob_ids: Sequence[int]) -> None:
        """Nothing: filtering a python-can bus in Python costs every frame (see the module docstring)."""


def frame_port(port: CanPort, raw: bool = True) -> RawFramePort | PythonCanFramePort:
    """The raw port of ``port`` when it has one and ``raw``, else the python-can port."""
    fp = RawFramePort.of(port) if raw else None
    return fp if fp is not None else PythonCanFramePort(port)


__all__ = ["CopyableMessage", "RawFramePort", "PythonCanFramePort", "frame_port"]
