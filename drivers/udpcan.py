"""``udp_can``: a python-can interface carrying SocketCAN's own frames as UDP multicast on loopback.

Every datagram is exactly one ``struct can_frame`` (16 bytes) or ``struct canfd_frame`` (72 bytes),
byte for byte what a raw CAN socket reads (:mod:`drivers.canframe`), sent to one multicast group on
this host.  So several processes (arrowd, arrow-sim, candump-like tools, any canopen/python-can
user: ``can.Bus(interface="udp_can", channel="arrow0")``) share one bus as they would share a vcan,
and the cycle's raw path (:mod:`drivers.cyclic`) does ``send``/``recv_into`` of the same buffers on
these sockets as on a SocketCAN socket.

Like SocketCAN: a bus does not receive its own frames (``receive_own_messages=True`` does); every
other bus on the host does.  ``fd=True`` lets the bus send and receive CAN FD frames (without it FD
frames are not received, as on a socket without CAN_RAW_FD_FRAMES).  ``can_filters`` follow
python-can's semantics and run in the kernel: a classic BPF socket filter (SO_ATTACH_FILTER) on the
UDP payload drops own frames, frames of a size this bus does not take and frames no filter passes,
so they never wake the receiver.  :meth:`UdpCanBus.set_can_filter_bytes` takes the ``struct
can_filter`` array of CAN_RAW_FILTER itself (kernel semantics: an empty array receives nothing);
error frames (CAN_ERR_FLAG) pass unless ``ignore_rx_error_frames``, as python-can's socketcan sets
CAN_RAW_ERR_FILTER.

Safety: multicast must never leave the machine.  The sending socket has TTL 0, IP_MULTICAST_LOOP on
and IP_MULTICAST_IF 127.0.0.1, and the bus refuses to open unless the host routes the group to
loopback (``ip route add 224.0.0.0/4 dev lo``); tests and benches do that only inside a private
network namespace they create (``unshare -n``, :mod:`sim_plant.netns`).

Channel: ``"239.x.y.z"`` or ``"239.x.y.z:port"``, or a name (``"arrow0"``) that maps to a group in
239.74.0.0/16 (CRC-32 of the name) on :attr:`UdpCanBus.DEFAULT_PORT`: every process that names the
same channel joins the same bus.

What was checked before writing this (PyPI and python-can's plugin list, 2025): python-can's own
``udp_multicast`` packs each frame with msgpack (a cost per frame, a different layout, no
kernel filtering); ``can-cannelloni`` speaks the cannelloni protocol (point to point, big-endian
header, a receive thread and queue); ``python-can-hub`` needs the can-hub daemon (unix/tcp/quic);
``python-can-remote`` is a websocket bridge; ``python-can-coe`` is CAN over Ethernet for TA
devices; ArduPilot's/DroneCAN's multicast CAN has its own magic+CRC header.  None carries the
SocketCAN structs, so this module exists.
"""

from __future__ import annotations

import ctypes
import errno
import ipaddress
import re
import select
import socket
import struct
import subprocess
import time
import zlib
from typing import Any

import can
from can import BusABC, CanProtocol

from drivers.canframe import (
    CAN_ERR_FLAG,
    CAN_MTU,
    CANFD_MTU,
    filter_pairs,
    pack_message,
    parse_filter_bytes,
    receive_frame,
    unpack_message,
)

SO_ATTACH_FILTER = 26         #: linux/asm-generic/socket.h
UDP_HEADER = 8                #: a UDP socket's filter sees the UDP header, then the payload

# classic BPF opcodes (linux/filter.h)
_LDH_ABS, _LD_ABS, _LD_LEN = 0x28, 0x20, 0x80
_JEQ, _JSET, _AND = 0x15, 0x45, 0x54
_RET, _TAX, _TXA = 0x06, 0x07, 0x87
_ACCEPT, _DROP = 0xFFFFFFFF, 0
_INSN = struct.Struct("=HBBI")


def _be(value: int) -> int:
    """A host-order u32 as a BPF word load (network order) reads it."""
    return struct.unpack(">I", struct.pack("=I", value & 0xFFFFFFFF))[0]


def compile_filter(pairs: list[tuple[int, int]] | None, *, own_port: int | None, fd: bool,
                   error_frames: bool) -> list[tuple[int, int, int, int]]:
    """The classic BPF program (code, jt, jf, k) of a bus: drop datagrams from ``own_port``
    (None: keep them), of another size than 16 (or 72 with ``fd``), and, unless ``pairs`` is None
    (no filtering), those whose ``can_id`` no ``(can_id, can_mask)`` pair passes; error frames pass
    when ``error_frames``.  Every jump is local, so the program has no length limit but the
    kernel's 4096 instructions (about 1000 filters)."""
    p: list[tuple[int, int, int, int]] = []
    if own_port is not None:
        p += [(_LDH_ABS, 0, 0, 0), (_JEQ, 0, 1, own_port), (_RET, 0, 0, _DROP)]
    p.append((_LD_LEN, 0, 0, 0))
    if fd:
        p += [(_JEQ, 2, 0, UDP_HEADER + CAN_MTU), (_JEQ, 1, 0, UDP_HEADER + CANFD_MTU)]
    else:
        p += [(_JEQ, 1, 0, UDP_HEADER + CAN_MTU)]
    p.append((_RET, 0, 0, _DROP))
    if pairs is None:
        p.append((_RET, 0, 0, _ACCEPT))
        return p
    p += [(_LD_ABS, 0, 0, UDP_HEADER), (_TAX, 0, 0, 0)]
    if error_frames:
        p += [(_JSET, 0, 1, _be(CAN_ERR_FLAG)), (_RET, 0, 0, _ACCEPT)]
    for can_id, mask in pairs:
        p += [(_TXA, 0, 0, 0), (_AND, 0, 0, _be(mask)), (_JEQ, 0, 1, _be(can_id & mask)),
              (_RET, 0, 0, _ACCEPT)]
    p.append((_RET, 0, 0, _DROP))
    if len(p) > 4096:
        raise ValueError(f"{len(pairs)} filters do not fit a socket filter (at most about 1000)")
    return p


def attach_filter(sock: socket.socket, program: list[tuple[int, int, int, int]]) -> None:
    """SO_ATTACH_FILTER ``program`` on ``sock`` (the kernel copies it).

    :raises OSError: the kernel refused it.
    """
    code = b"".join(_INSN.pack(*insn) for insn in program)
    buf = ctypes.create_string_buffer(code, len(code))
    fprog = struct.pack("@HP", len(program), ctypes.addressof(buf))
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)


def resolve_channel(channel: Any, default_port: int) -> tuple[str, int]:
    """(group, port) of a channel: ``"239.1.2.3[:port]"`` or a name hashed into 239.74.0.0/16.

    :raises ValueError: an address that is not IPv4 multicast, or a bad port.
    """
    text = str(channel if channel not in (None, "") else "default")
    host, _, port_text = text.partition(":")
    try:
        addr = ipaddress.IPv4Address(host)
    except ValueError:
        h = zlib.crc32(text.encode())
        return f"239.74.{h >> 8 & 0xFF}.{max(h & 0xFF, 1)}", default_port
    if not addr.is_multicast:
        raise ValueError(f"udp_can channel {text!r}: {host} is not an IPv4 multicast address")
    port = int(port_text) if port_text else default_port
    if not 0 < port < 65536:
        raise ValueError(f"udp_can channel {text!r}: port {port} out of range")
    return host, port


def loopback_route_problem(group: str, port: int) -> str | None:
    """Why ``group`` is not routed to loopback here (None when it is): the route the kernel takes
    without the interface pin must have a 127.0.0.0/8 source or (``ip route get``) go to lo."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.connect((group, port))
        src = s.getsockname()[0]
    except OSError as exc:
        return f"no route to {group} ({exc.strerror})"
    finally:
        s.close()
    if ipaddress.IPv4Address(src).is_loopback:
        return None
    try:
        out = subprocess.run(["ip", "-o", "route", "get", group], capture_output=True, text=True,
                             timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    dev = re.search(r"\bdev (\S+)", out)
    if dev and dev.group(1) == "lo":
        return None
    where = f"device {dev.group(1)}" if dev else f"source address {src}"
    return f"{group} is routed off this host ({where}), not to lo"


class UdpCanBus(BusABC):
    """SocketCAN frames over UDP multicast on loopback; see the module docstring.

    :param channel: a multicast group ``"239.x.y.z[:port]"`` or a bus name.
    :param fd: send and receive CAN FD frames too.
    :param receive_own_messages: also receive the frames this bus sends.
    :param can_filters: python-can filters, applied in the kernel.
    :param ignore_rx_error_frames: drop error frames in the kernel as well.
    :raises can.CanInitializationError: the group is not routed to lo, or a socket option failed.
    """

    DEFAULT_PORT = 43114                 #: UDP port of named channels (udp_multicast uses 43113)
    RCVBUF_BYTES = 1 << 20               #: receive buffer asked for (the kernel caps it at rmem_max)
    LOCAL_ADDRESS = "127.0.0.1"          #: the interface multicast is pinned to

    def __init__(self, channel: Any = "default", fd: bool = False, receive_own_messages: bool = False,
                 can_filters=None, ignore_rx_error_frames: bool = False, **kwargs: Any):
        try:
            self.group, self.port = resolve_channel(channel, self.DEFAULT_PORT)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        problem = loopback_route_problem(self.group, self.port)
        if problem:
            raise can.CanInitializationError(
                f"udp_can channel {channel!r}: {problem}. udp_can multicasts on loopback only: run it "
                f"where 224.0.0.0/4 goes to lo, e.g. in a private network namespace: unshare -n sh -c "
                f"'ip link set lo up && ip route add 224.0.0.0/4 dev lo; exec CMD'")
        self.fd = bool(fd)
        self.receive_own_messages = bool(receive_own_messages)
        self.error_frames = not ignore_rx_error_frames
        self.channel = str(channel)
        self.channel_info = f"udp_can channel {channel!r} ({self.group}:{self.port}{', FD' if fd else ''})"
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._rx_buf = bytearray(CANFD_MTU)
        self.tx_socket = self.socket = None
        try:
            self.tx_socket = tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.LOCAL_ADDRESS))
            tx.bind((self.LOCAL_ADDRESS, 0))
            tx.connect((self.group, self.port))
            self.own_port = tx.getsockname()[1]
            self.socket = rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.RCVBUF_BYTES)
            # the filter goes on before bind: nothing unfiltered is ever queued
            self._attach(None)
            rx.bind((self.group, self.port))
            rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                          socket.inet_aton(self.group) + socket.inet_aton(self.LOCAL_ADDRESS))
        except OSError as exc:
            self._close_sockets()
            raise can.CanInitializationError(f"udp_can channel {channel!r}: {exc}") from exc
        super().__init__(channel=channel, can_filters=can_filters, fd=fd, **kwargs)

    # ------------------------------------------------------------------ filters
    def _attach(self, pairs: list[tuple[int, int]] | None) -> None:
        program = compile_filter(pairs, own_port=None if self.receive_own_messages else self.own_port,
                                 fd=self.fd, error_frames=self.error_frames)
        attach_filter(self.socket, program)

    def _apply_filters(self, filters) -> None:
        pairs = filter_pairs(filters)
        try:
            self._attach(pairs or None)
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"{self.channel_info}: cannot set filters: {exc}") from exc

    def set_can_filter_bytes(self, data: bytes) -> None:
        """Filter with a ``struct can_filter`` array, as ``setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER,
        data)`` on a CAN socket (an empty array: receive no data frames).

        :raises can.CanOperationError: a malformed array or the kernel refused the program.
        """
        try:
            self._attach(parse_filter_bytes(data))
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"{self.channel_info}: cannot set filters: {exc}") from exc
        self._filters = None            # python-can's user-space check would only repeat the kernel's

    def raw_frame_sockets(self) -> tuple[socket.socket, socket.socket]:
        """(send, receive) sockets: ``send(frame)`` / ``recv_into(buf)`` of raw SocketCAN frames."""
        return self.tx_socket, self.socket

    # ------------------------------------------------------------------ python-can API
    def _recv_internal(self, timeout: float | None):
        buf = self._rx_buf
        n = receive_frame(self.socket, buf, timeout, self.channel_info)
        if n is None:
            return None, True
        return unpack_message(buf, n, time.time(), self.channel), True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and not self.fd:
            raise can.CanOperationError(f"{self.channel_info}: a CAN FD frame on a bus opened without fd")
        try:
            frame = pack_message(msg)
        except ValueError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from None
        deadline = time.monotonic() + (timeout or 0.0)
        while True:
            try:
                self.tx_socket.send(frame, socket.MSG_DONTWAIT)
                return
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self.tx_socket], [], left)[1]:
                    raise can.CanOperationError(f"{self.channel_info}: transmit buffer full") from None
            except OSError as exc:
                raise can.CanOperationError(f"{self.channel_info}: send failed: {exc.strerror}",
                                            exc.errno or errno.EIO) from exc

    def fileno(self) -> int:
        return self.socket.fileno()

    def _close_sockets(self) -> None:
        for s in (self.tx_socket, self.socket):
            if s is not None:
                s.close()

    def shutdown(self) -> None:
        super().shutdown()
        self._close_sockets()
