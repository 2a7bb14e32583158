"""SocketCAN error frames (``linux/can/error.h``): what a controller reports about its bus.

A SocketCAN error frame has CAN_ERR_FLAG in its ``can_id``; the low bits of the identifier are the
error classes, the eight data bytes their details (``data[1]`` the controller's state, ``data[2]``
and ``data[3]`` a protocol violation, ``data[4]`` the transceiver, ``data[6]``/``data[7]`` the error
counters).  The kernel delivers them to a raw socket only for the classes in its
``CAN_RAW_ERR_FILTER`` mask (:data:`ERROR_MASK`: every class but lost arbitration, which is how CAN
works, not a problem).

:func:`decode_error_frame` turns one into a :class:`BusErrorFrame` with a severity:

- ``fault``: the bus cannot be trusted: bus-off, error passive, a controller overflow (frames lost),
  a transmit timeout, no acknowledgement (nobody else on the bus), a transceiver problem;
- ``warning``: error counters past the warning level, protocol violations (bit, stuff, form, CRC),
  a controller back to error active or restarted after bus-off.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.canframe import CAN_EFF_MASK, CAN_ERR_FLAG

# error classes (can_id & CAN_ERR_MASK)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
CAN_ERR_MASK = 0x1FFFFFFF

# data[1]: controller problems
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

#: CAN_RAW_ERR_FILTER of the master's sockets: every error class but lost arbitration
ERROR_MASK = CAN_ERR_MASK & ~CAN_ERR_LOSTARB

_CLASSES = (
    (CAN_ERR_BUSOFF, "bus-off", "fault"),
    (CAN_ERR_TX_TIMEOUT, "transmit timeout", "fault"),
    (CAN_ERR_ACK, "no acknowledgement on transmission", "fault"),
    (CAN_ERR_TRX, "transceiver problem", "fault"),
    (CAN_ERR_PROT, "protocol violation", "warning"),
    (CAN_ERR_BUSERROR, "bus error", "warning"),
    (CAN_ERR_RESTARTED, "controller restarted", "warning"),
)
_CONTROLLER = (
    (CAN_ERR_CRTL_TX_PASSIVE, "transmit error passive", "fault"),
    (CAN_ERR_CRTL_RX_PASSIVE, "receive error passive", "fault"),
    (CAN_ERR_CRTL_RX_OVERFLOW, "receive buffer overflow", "fault"),
    (CAN_ERR_CRTL_TX_OVERFLOW, "transmit buffer overflow", "fault"),
    (CAN_ERR_CRTL_TX_WARNING, "transmit error warning", "warning"),
    (CAN_ERR_CRTL_RX_WARNING, "receive error warning", "warning"),
    (CAN_ERR_CRTL_ACTIVE, "back to error active", "warning"),
)
_RANK = {"ignore": 0, "warning": 1, "fault": 2}


@dataclass(frozen=True)
class BusErrorFrame:
    """One decoded error frame: ``severity`` fault | warning | ignore, ``what`` in words."""

    severity: str
    what: str
    classes: int            #: the error classes (identifier bits)
    tx_errors: int | None   #: transmit error counter (data[6], with CAN_ERR_CNT)
    rx_errors: int | None   #: receive error counter (data[7])


def is_error_frame(can_id: int) -> bool:
    return bool(can_id & CAN_ERR_FLAG)


def decode_error_frame(can_id: int, data: bytes) -> BusErrorFrame:
    """The meaning of an error frame (``can_id`` with CAN_ERR_FLAG, ``data`` up to 8 bytes; a
    shorter frame reads as zeros).  Lost arbitration alone is ``ignore``."""
    classes = can_id & CAN_EFF_MASK
    d = bytes(data[:8]).ljust(8, b"\0")
    parts, severity = [], "ignore"

    def add(text: str, sev: str) -> None:
        nonlocal severity
        parts.append(text)
        if _RANK[sev] > _RANK[severity]:
            severity = sev

    for bit, text, sev in _CLASSES:
        if classes & bit:
            add(text, sev)
    if classes & CAN_ERR_CRTL:
        found = False
        for bit, text, sev in _CONTROLLER:
            if d[1] & bit:
                add(text, sev)
                found = True
        if not found:
            add("controller problem (unspecified)", "fault")
    counters = None, None
    if classes & CAN_ERR_CNT:
        counters = d[6], d[7]
        parts.append(f"error counters tx {d[6]} rx {d[7]}")
    if not parts:
        parts.append("lost arbitration" if classes & CAN_ERR_LOSTARB else f"error classes 0x{classes:03X}")
    return BusErrorFrame(severity, ", ".join(parts), classes, *counters)


__all__ = ["BusErrorFrame", "decode_error_frame", "is_error_frame", "ERROR_MASK"] + [
    n for n in dir() if n.startswith("CAN_ERR_")]
