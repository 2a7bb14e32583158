"""Opening python-can buses from :class:`BusSettings`, wrapping python-can errors once, recording.

:class:`CanPort` is the only place python-can errors become :class:`BusError`; it also feeds an
optional recorder (python-can's ``can.Logger``: ``.blf``, ``.asc``, ``.log`` (candump) by suffix)
with every frame sent and received. Recording writes to a file from the caller's thread, so it
costs cycle time: it is a debugging aid, off by default.
"""

from __future__ import annotations

import errno
import socket
import time
from typing import Any

import can

from drivers.errors import BusError, BusUnavailableError
from drivers.settings import BusSettings
from drivers.udpcan import UdpCanBus

#: IPv4 group for udp_multicast (a private network namespace routes 224.0.0.0/4 to lo)
UDP_MULTICAST_GROUP = "239.74.163.2"


def _check_socketcan(settings: BusSettings) -> None:
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        raise BusUnavailableError(settings.name, "this Python has no AF_CAN: SocketCAN is unavailable")
    try:
        s = socket.socket(af_can, socket.SOCK_RAW, getattr(socket, "CAN_RAW", 1))
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            raise BusUnavailableError(
                settings.name, f"this kernel has no SocketCAN (AF_CAN not supported: {exc.strerror}); "
                f"interface 'socketcan' channel {settings.channel!r} needs a kernel with the can "
                "modules (and vcan for a virtual channel)") from None
        raise BusError(settings.name, f"cannot open a CAN socket: {exc.strerror}") from exc
    s.close()
    if not hasattr(socket, "if_nametoindex"):
        return
    try:
        socket.if_nametoindex(settings.channel)
    except OSError:
        raise BusUnavailableError(settings.name, f"no network interface {settings.channel!r} "
                                  f"(see `ip link show {settings.channel}`)") from None


def open_bus(settings: BusSettings, *, receive_own_messages: bool = False) -> can.BusABC:
    """A python-can bus for ``settings``.

    ``udp_can`` (:mod:`drivers.udpcan`) is opened directly, installed entry point or not.

    :raises BusUnavailableError: if the interface cannot work here (no SocketCAN in the kernel,
        missing network interface, missing python-can backend, udp_can without a loopback route).
    :raises BusError: for any other python-can error while opening.
    """
    kwargs: dict[str, Any] = {"interface": settings.interface, "channel": settings.channel}
    if settings.interface == "socketcan":
        _check_socketcan(settings)
        kwargs["fd"] = settings.fd
    elif settings.interface == "virtual":
        kwargs["receive_own_messages"] = receive_own_messages
    elif settings.interface == "udp_can":
        kwargs["fd"] = settings.fd
    elif settings.interface == "udp_multicast":
        kwargs["fd"] = True
        if settings.channel in ("", "default", "ipv4"):
            kwargs["channel"] = UDP_MULTICAST_GROUP
    else:
        kwargs["bitrate"] = settings.bitrate
        if settings.fd:
            kwargs.update(fd=True, data_bitrate=settings.data_bitrate)
    try:
        if settings.interface == "udp_can":      # no need for the entry point to be installed
            return UdpCanBus(**{k: v for k, v in kwargs.items() if k != "interface"},
                             receive_own_messages=receive_own_messages)
        return can.Bus(**kwargs)
    except can.CanInitializationError as exc:
        if settings.interface == "udp_can":
            raise BusUnavailableError(settings.name, str(exc)) from None
        raise BusError(settings.name, f"cannot open {settings.interface}:{settings.channel}: {exc}") from exc
    except can.CanInterfaceNotImplementedError as exc:
        raise BusUnavailableError(settings.name, f"interface {settings.interface!r}: {exc}") from None
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(settings.name, f"cannot open {settings.interface}:{settings.channel}: {exc}") from exc


class CanPort:
    """One open bus: send and receive with python-can errors wrapped, optional recording."""

    def __init__(self, settings: BusSettings, bus: can.BusABC | None = None,
                 record: str | None = None):
        self.settings = settings
        self.name = settings.name
        self.bus = bus if bus is not None else open_bus(settings)
        path = record if record is not None else settings.record
        self.recorder: can.Listener | None = None
        if path:
            try:
                self.recorder = can.Logger(path)
            except (OSError, ValueError) as exc:
                self.bus.shutdown()
                raise BusError(self.name, f"cannot record to {path}: {exc}") from exc
        self._closed = False

    def send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            raise BusError(self.name, f"send 0x{msg.arbitration_id:03X} failed: {exc}") from exc
        if self.recorder is not None:
            msg.timestamp = time.time()
            msg.channel = self.name
            self.recorder(msg)

    def recv(self, timeout: float | None) -> can.Message | None:
        try:
            msg = self.bus.recv(timeout)
        except can.CanError as exc:
            raise BusError(self.name, f"receive failed: {exc}") from exc
        if msg is not None and self.recorder is not None:
            msg.channel = self.name
            self.recorder(msg)
        return msg

    def close(self) -> None:
        """Shut the bus and the recorder; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self.recorder is not None:
            self.recorder.stop()
        self.bus.shutdown()

    def __enter__(self) -> "CanPort":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
