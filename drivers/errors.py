"""The error tree of the CANopen master.

::

    CanopenError
     +-- BusError                        a python-can error, wrapped once (names the bus)
     |    +-- BusUnavailableError        the interface cannot exist here (e.g. no SocketCAN in the kernel)
     +-- DriveError(node_id)             something a drive did or did not do (names the node)
          +-- DriveTimeoutError (TimeoutError)   no boot-up / no SDO reply / stuck in a 402 state
          +-- SdoAbortError               the drive aborted an SDO transfer (object, code, meaning)
          +-- ConfigurationMismatchError  a value read back differs from the value written
          +-- CommissioningError          the drive is not the configured one (0x1018) or lacks CST (0x6502)
          +-- DriveFaultError             the drive is in FAULT, sent an EMCY, or went silent

Values out of range in the settings are ``ValueError`` (arrowd's config layer reports them with
file and line before they reach here).
"""

from __future__ import annotations

from canopen.sdo.exceptions import SdoAbortedError as _CanopenAbort


class CanopenError(Exception):
    """Base of every error the drivers raise on purpose."""


class BusError(CanopenError):
    """A CAN bus could not be opened or a frame could not be sent; ``bus`` names the bus."""

    def __init__(self, bus: str, message: str):
        super().__init__(f"bus {bus!r}: {message}")
        self.bus = bus


class BusUnavailableError(BusError):
    """The configured interface cannot work on this machine (the message says why)."""


class DriveError(CanopenError):
    """An error of one drive; ``node_id`` is its CANopen node-ID (None: several drives)."""

    def __init__(self, node_id: int | None, message: str):
        prefix = f"node {node_id}: " if node_id is not None else ""
        super().__init__(prefix + message)
        self.node_id = node_id


class DriveTimeoutError(DriveError, TimeoutError):
    """A drive did not answer or did not reach a state in time; ``state`` is where it got stuck."""

    def __init__(self, node_id: int | None, message: str, state: object = None):
        super().__init__(node_id, message)
        self.state = state


def abort_meaning(code: int) -> str:
    """The CiA 301 meaning of an SDO abort code (canopen's table), or ``unknown abort code``."""
    return _CanopenAbort.CODES.get(code, "unknown abort code")


class SdoAbortError(DriveError):
    """``node 3: SDO abort 0x06090030 (Value range of parameter exceeded) writing 0x6072:00``."""

    def __init__(self, node_id: int, index: int, subindex: int, code: int, action: str,
                 name: str = "", detail: str = ""):
        what = f"0x{index:04X}:{subindex:02X}" + (f" ({name})" if name else "") + (f" {detail}" if detail else "")
        super().__init__(node_id, f"SDO abort 0x{code:08X} ({abort_meaning(code)}) {action} {what}")
        self.index = index
        self.subindex = subindex
        self.code = code


class ConfigurationMismatchError(DriveError):
    """A configuration object read back differs from what was written."""


class CommissioningError(DriveError):
    """The drive on the bus is not the one the configuration names (identity 0x1018), does not
    announce cyclic synchronous torque (0x6502), or a vendor parameter file does not fit it."""


class DriveFaultError(DriveError):
    """A drive is in FAULT, reported an EMCY or stopped its heartbeat."""
