"""SocketCAN's frame layout (``linux/can.h``, ``linux/can/raw.h``), shared by the cyclic codec
(:mod:`drivers.cyclic`) and the ``udp_can`` interface (:mod:`drivers.udpcan`).

::

    struct can_frame   { u32 can_id; u8 len; u8 __pad; u8 __res0; u8 len8_dlc; u8 data[8];  }  16 bytes
    struct canfd_frame { u32 can_id; u8 len; u8 flags; u8 __res0; u8 __res1;   u8 data[64]; }  72 bytes
    struct can_filter  { u32 can_id; u32 can_mask; }   (CAN_RAW_FILTER: a frame passes when
                         (frame.can_id & can_mask) == (can_id & can_mask) for one filter)

``can_id`` carries the 11- or 29-bit identifier and the flags CAN_EFF_FLAG (extended), CAN_RTR_FLAG
(remote) and CAN_ERR_FLAG (error frame).  Every field is in host byte order (the kernel's ``__u32``),
hence ``=`` in the structs below (little-endian on x86 and arm64).
"""

from __future__ import annotations

import select
import socket
import struct
from typing import Iterable, Sequence

import can

CAN_EFF_FLAG = 0x80000000     #: extended frame format (29-bit identifier)
CAN_RTR_FLAG = 0x40000000     #: remote transmission request
CAN_ERR_FLAG = 0x20000000     #: error frame (the identifier holds the error class)
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_FLAGS = CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG

CANFD_BRS = 0x01              #: bit-rate switch (second bit rate for the payload)
CANFD_ESI = 0x02              #: error state indicator of the transmitting node
CANFD_FDF = 0x04              #: "this canfd_frame is CAN FD" (Linux 6.0; set on send, like python-can)

CAN_MTU = 16                  #: sizeof(struct can_frame)
CANFD_MTU = 72                #: sizeof(struct canfd_frame)
DATA_OFFSET = 8               #: offset of the payload in both structs
CAN_MAX_DLEN, CANFD_MAX_DLEN = 8, 64

SOL_CAN_RAW = 101             #: SOL_CAN_BASE (100) + CAN_RAW (1)
CAN_RAW_FILTER = 1
CAN_RAW_ERR_FILTER = 2
CAN_RAW_FD_FRAMES = 5

#: can_id and len of either struct
HEADER = struct.Struct("=IB")
#: can_id, len, flags of either struct (flags are meaningful in canfd_frame only)
FD_HEADER = struct.Struct("=IBB2x")
CAN_FRAME = struct.Struct("=IB3x8s")
CANFD_FRAME = struct.Struct("=IBB2x64s")
CAN_FILTER = struct.Struct("=II")

#: mask of a filter that matches one 11-bit identifier in data frames only (not an extended or a
#: remote frame with the same low bits; error frames are governed by CAN_RAW_ERR_FILTER)
EXACT_SFF_MASK = CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_SFF_MASK


def can_id_of(msg: can.Message) -> int:
    """The ``can_id`` field (identifier and flags) of a python-can message."""
    cid = msg.arbitration_id
    if msg.is_extended_id:
        cid |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        cid |= CAN_RTR_FLAG
    if msg.is_error_frame:
        cid |= CAN_ERR_FLAG
    return cid


def pack_message(msg: can.Message) -> bytes:
    """A python-can message as the 16-byte ``can_frame`` or (``is_fd``) the 72-byte ``canfd_frame``.

    :raises ValueError: more data than the frame type carries.
    """
    data = bytes(msg.data)
    if msg.is_fd:
        if len(data) > CANFD_MAX_DLEN:
            raise ValueError(f"a CAN FD frame carries at most 64 bytes, got {len(data)}")
        flags = CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
        return CANFD_FRAME.pack(can_id_of(msg), len(data), flags, data)
    if len(data) > CAN_MAX_DLEN:
        raise ValueError(f"a classic CAN frame carries at most 8 bytes, got {len(data)}")
    n = len(data) if not msg.is_remote_frame else min(msg.dlc, CAN_MAX_DLEN)
    return CAN_FRAME.pack(can_id_of(msg), n, data)


def unpack_message(buf, nbytes: int, timestamp: float = 0.0, channel=None) -> can.Message:
    """The python-can message of a received ``can_frame`` (``nbytes`` 16) or ``canfd_frame`` (72).

    :raises ValueError: ``nbytes`` is neither size.
    """
    if nbytes not in (CAN_MTU, CANFD_MTU):
        raise ValueError(f"a SocketCAN frame has 16 or 72 bytes, got {nbytes}")
    can_id, length, flags = FD_HEADER.unpack_from(buf)
    fd = nbytes == CANFD_MTU
    length = min(length, CANFD_MAX_DLEN if fd else CAN_MAX_DLEN)
    remote = bool(can_id & CAN_RTR_FLAG)
    return can.Message(
        timestamp=timestamp, arbitration_id=can_id & CAN_EFF_MASK,
        is_extended_id=bool(can_id & CAN_EFF_FLAG), is_remote_frame=remote,
        is_error_frame=bool(can_id & CAN_ERR_FLAG), channel=channel,
        dlc=length, data=None if remote else bytes(buf[DATA_OFFSET:DATA_OFFSET + length]),
        is_fd=fd, bitrate_switch=fd and bool(flags & CANFD_BRS),
        error_state_indicator=fd and bool(flags & CANFD_ESI), is_rx=True)


def filter_pairs(can_filters: Sequence[dict] | None) -> list[tuple[int, int]]:
    """python-can filter dicts as kernel ``(can_id, can_mask)`` pairs, the way python-can's
    socketcan interface packs them: an ``extended`` key adds CAN_EFF_FLAG to the mask (and to the
    identifier when True).  None or empty: no filtering, ``[]``."""
    pairs = []
    for f in can_filters or ():
        can_id, mask = int(f["can_id"]), int(f["can_mask"])
        if "extended" in f:
            mask |= CAN_EFF_FLAG
            if f["extended"]:
                can_id |= CAN_EFF_FLAG
        pairs.append((can_id & 0xFFFFFFFF, mask & 0xFFFFFFFF))
    return pairs


def exact_filters(cob_ids: Iterable[int]) -> list[tuple[int, int]]:
    """One filter per 11-bit COB-ID, data frames only (:data:`EXACT_SFF_MASK`), sorted, unique."""
    out = []
    for cid in sorted(set(cob_ids)):
        if not 0 <= cid <= CAN_SFF_MASK:
            raise ValueError(f"COB-ID 0x{cid:X} is not an 11-bit identifier")
        out.append((cid, EXACT_SFF_MASK))
    return out


def filter_bytes(pairs: Sequence[tuple[int, int]]) -> bytes:
    """The ``struct can_filter`` array ``setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, ...)`` takes."""
    return b"".join(CAN_FILTER.pack(i & 0xFFFFFFFF, m & 0xFFFFFFFF) for i, m in pairs)


def parse_filter_bytes(data: bytes) -> list[tuple[int, int]]:
    """The ``(can_id, can_mask)`` pairs of a ``struct can_filter`` array.

    :raises ValueError: the length is not a multiple of 8.
    """
    if len(data) % CAN_FILTER.size:
        raise ValueError(f"a struct can_filter array has a multiple of 8 bytes, got {len(data)}")
    return [CAN_FILTER.unpack_from(data, k) for k in range(0, len(data), CAN_FILTER.size)]


def passes(pairs: Sequence[tuple[int, int]], can_id: int) -> bool:
    """The kernel's CAN_RAW_FILTER test for a data frame's ``can_id`` (no filters: passes)."""
    if not pairs:
        return True
    return any((can_id & m) == (i & m) for i, m in pairs)


def recv_datagram(sock: socket.socket, buf, timeout: float | None) -> int | None:
    """One datagram (a frame) into ``buf``: its size in bytes, or None when none comes within
    ``timeout`` seconds (None: wait as long as it takes; 0 or less: do not wait).

    :raises OSError, ValueError: the socket failed (the caller names its bus).
    """
    try:
        return sock.recv_into(buf, len(buf), socket.MSG_DONTWAIT)
    except BlockingIOError:
        if timeout is not None and timeout <= 0.0:
            return None
    if not isinstance(sock, socket.socket):          # a memory bus's end (drivers.memorybus)
        if not sock.wait_readable(timeout):
            return None
    elif not select.select((sock,), (), (), timeout)[0]:
        return None
    try:
        return sock.recv_into(buf, len(buf), socket.MSG_DONTWAIT)
    except BlockingIOError:
        return None


def receive_frame(sock: socket.socket, buf, timeout: float | None, where: str) -> int | None:
    """:func:`recv_datagram` for a python-can bus: a failing socket is a ``can.CanOperationError``
    naming the bus (``where``)."""
    try:
        return recv_datagram(sock, buf, timeout)
    except (OSError, ValueError) as exc:
        raise can.CanOperationError(f"{where}: receive failed: {exc}") from exc
