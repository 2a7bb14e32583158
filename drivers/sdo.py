"""SDO client: canopen's :class:`SdoClient` protocol, fed by the master's own receive loop.

canopen's client blocks on a queue that a Notifier thread fills. The master has no Notifier: while
the client waits, :meth:`PumpedSdoClient.read_response` calls ``wait(timeout)``, which lets a
lockstep plant answer in the same thread and reads the bus (every frame goes to the master's
dispatcher, the SDO reply to :meth:`on_response`). The same code serves a real bus.
"""

from __future__ import annotations

import queue
import struct
import time
from typing import Callable

import can
from canopen.objectdictionary import ObjectDictionary, ODArray, ODVariable
from canopen.sdo.client import SdoClient
from canopen.sdo.constants import RESPONSE_ABORTED
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from drivers.errors import DriveError, DriveTimeoutError, SdoAbortError


class _PortNetwork:
    """What canopen's SDO client needs of a network: ``send_message``."""

    def __init__(self, send: Callable[[can.Message], None]):
        self._send = send

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))

    def check(self) -> None:
        pass


class PumpedSdoClient(SdoClient):
    MAX_RETRIES = 1

    def __init__(self, node_id: int, od: ObjectDictionary, send: Callable[[can.Message], None],
                 wait: Callable[[float], None], timeout_s: float):
        super().__init__(0x600 + node_id, 0x580 + node_id, od)
        self.node_id = node_id
        self.network = _PortNetwork(send)  # type: ignore[assignment]
        self._wait = wait
        self.RESPONSE_TIMEOUT = timeout_s

    def read_response(self) -> bytes:
        deadline = time.monotonic() + self.RESPONSE_TIMEOUT
        last_look = False
        while True:
            try:
                response = self.responses.get_nowait()
                break
            except queue.Empty:
                pass
            if last_look:
                raise SdoCommunicationError("No SDO response received")
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                # one more look before giving up: a process descheduled past the deadline (a loaded
                # machine) still finds a reply that came, or that a lockstep plant gives at once
                last_look, remaining = True, 0.0
            self._wait(remaining)
        (command,) = struct.unpack_from("B", response)
        if command == RESPONSE_ABORTED:
            (code,) = struct.unpack_from("<L", response, 4)
            raise SdoAbortedError(code)
        return response


def od_entry(od: ObjectDictionary, index: int, subindex: int) -> ODVariable | None:
    """The EDS's variable ``index:subindex``, or None when the drive lacks it (an array's entry
    past its highest sub-index, which canopen would make up from sub-index 1, too)."""
    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, ODVariable):
        return obj if subindex == 0 else None
    if isinstance(obj, ODArray) and subindex not in obj.subindices and 0 in obj.subindices:
        highest = obj.subindices[0].default
        if highest is not None and subindex > highest:
            return None
    try:
        return obj[subindex]
    except KeyError:
        return None


def od_variable(od: ObjectDictionary, node_id: int, index: int, subindex: int) -> ODVariable:
    """The EDS entry of ``index:subindex`` (:func:`od_entry`); a missing one is a
    :class:`DriveError`."""
    var = od_entry(od, index, subindex)
    if var is None:
        raise DriveError(node_id, f"object 0x{index:04X}:{subindex:02X} is not in the drive's EDS")
    return var


class SdoAccess:
    """Typed SDO read/write of one drive with errors that name the drive and the object."""

    def __init__(self, client: PumpedSdoClient, od: ObjectDictionary):
        self.client = client
        self.od = od
        self.node_id = client.node_id

    def read(self, index: int, subindex: int = 0) -> int | float | str:
        var = od_variable(self.od, self.node_id, index, subindex)
        try:
            data = self.client.upload(index, subindex)
        except SdoAbortedError as exc:
            raise SdoAbortError(self.node_id, index, subindex, exc.code, "reading", var.name) from None
        except SdoCommunicationError as exc:
            raise DriveTimeoutError(self.node_id, f"no SDO reply reading 0x{index:04X}:{subindex:02X} "
                                    f"({var.name}) within {self.client.RESPONSE_TIMEOUT:g} s: {exc}",
                                    state="SDO") from None
        return var.decode_raw(data)

    def write(self, index: int, subindex: int, value: int | float | str) -> None:
        var = od_variable(self.od, self.node_id, index, subindex)
        try:
            data = var.encode_raw(value)
        except (struct.error, ValueError, TypeError) as exc:
            raise DriveError(self.node_id, f"value {value!r} does not fit 0x{index:04X}:{subindex:02X} "
                             f"({var.name}): {exc}") from None
        try:
            self.client.download(index, subindex, data)
        except SdoAbortedError as exc:
            raise SdoAbortError(self.node_id, index, subindex, exc.code, "writing", var.name) from None
        except SdoCommunicationError as exc:
            raise DriveTimeoutError(self.node_id, f"no SDO reply writing 0x{index:04X}:{subindex:02X} "
                                    f"({var.name}) within {self.client.RESPONSE_TIMEOUT:g} s: {exc}",
                                    state="SDO") from None
