"""Why a drive faulted: its error code (0x603F) and error register (0x1001), read without blocking.

When a drive's statusword shows FAULT the cycle must go on (the other drives, the heartbeat), so
the two objects are read by SDO expedited uploads that never wait: :meth:`FaultInquiries.start`
sends the request for 0x603F, and each :meth:`FaultInquiries.poll` (once per cycle, from
:meth:`drivers.master.Master.poll_events`) takes the reply the master's receive loop queued, sends
the request for 0x1001, and when both are in (or ``TIMEOUT_S`` passed) returns a ``drive_fault``
:class:`~drivers.events.DriveEvent` with ``code`` and ``register`` and logs it at ERROR.
"""

from __future__ import annotations

import logging
import queue
import struct
from typing import Callable, Sequence

import can

from drivers.errors import abort_meaning
from drivers.events import ERROR_REGISTER_BITS, DriveEvent, emcy_meaning
from drivers.settings import DriveSettings

log = logging.getLogger(__name__)

#: the objects read, in order: (index, subindex, name)
OBJECTS = ((0x603F, 0, "error code"), (0x1001, 0, "error register"))
_UPLOAD_REQUEST = 0x40      #: SDO client command: initiate upload
_UPLOAD_RESPONSE = 0x40     #: server command & 0xE0: initiate upload response
_ABORT = 0x80


def fault_text(code: int | None, register: int | None) -> str:
    """``0x603F error code 0x2310 (continuous over-current ...), 0x1001 error register 0x03
    (generic, current)``; an object that could not be read says so."""
    parts = []
    if code is None:
        parts.append("0x603F error code not read")
    else:
        parts.append(f"0x603F error code 0x{code:04X} ({emcy_meaning(code)})")
    if register is None:
        parts.append("0x1001 error register not read")
    else:
        bits = [name for b, name in enumerate(ERROR_REGISTER_BITS) if register >> b & 1]
        parts.append(f"0x1001 error register 0x{register:02X} ({', '.join(bits) or 'none'})")
    return ", ".join(parts)


class _Inquiry:
    __slots__ = ("drive", "step", "values", "deadline", "notes")

    def __init__(self, drive: int, deadline: float):
        self.drive = drive
        self.step = 0
        self.values: list[int | None] = [None, None]
        self.deadline = deadline
        self.notes: list[str] = []


class FaultInquiries:
    """The pending reads of faulted drives.

    :param responses: per drive, the queue its SDO replies land in (canopen's ``SdoClient.responses``).
    :param send: per drive, sends a frame on its bus.
    :param clock: seconds (the master's clock: simulated time in lockstep).
    """

    TIMEOUT_S = 0.1      # seconds per inquiry (both objects)

    def __init__(self, drives: Sequence[DriveSettings], responses: Sequence[queue.Queue],
                 send: Sequence[Callable[[can.Message], None]], clock: Callable[[], float]):
        self.drives = tuple(drives)
        self.responses = responses
        self.send = send
        self.clock = clock
        self.pending: dict[int, _Inquiry] = {}

    def start(self, i: int) -> None:
        """Begin reading drive ``i``'s 0x603F and 0x1001 (a second start while one runs is ignored)."""
        if i in self.pending:
            return
        q = self.responses[i]
        while True:                          # a stale reply must not pass for this one's
            try:
                q.get_nowait()
            except queue.Empty:
                break
        self.pending[i] = inq = _Inquiry(i, self.clock() + self.TIMEOUT_S)
        self._request(inq)

    def _request(self, inq: _Inquiry) -> None:
        index, sub, _ = OBJECTS[inq.step]
        node = self.drives[inq.drive].node_id
        self.send[inq.drive](can.Message(arbitration_id=0x600 + node, is_extended_id=False,
                                         data=struct.pack("<BHB4x", _UPLOAD_REQUEST, index, sub)))

    def poll(self) -> list[DriveEvent]:
        """Take the replies in; the events of the inquiries that finished."""
        done = []
        now = self.clock()
        for i, inq in list(self.pending.items()):
            while inq.step < len(OBJECTS):
                try:
                    data = self.responses[i].get_nowait()
                except queue.Empty:
                    break
                self._on_reply(inq, bytes(data))
                if inq.step < len(OBJECTS):
                    self._request(inq)
            if inq.step >= len(OBJECTS) or now >= inq.deadline:
                if inq.step < len(OBJECTS):
                    inq.notes.append(f"no SDO reply within {self.TIMEOUT_S:g} s")
                del self.pending[i]
                done.append(self._event(inq))
        return done

    def _on_reply(self, inq: _Inquiry, data: bytes) -> None:
        index, sub, name = OBJECTS[inq.step]
        if len(data) < 8 or struct.unpack_from("<HB", data, 1) != (index, sub):
            return                                        # not the reply to this request
        cmd = data[0]
        if cmd == _ABORT:
            code = struct.unpack_from("<L", data, 4)[0]
            inq.notes.append(f"reading 0x{index:04X}:{sub:02X} ({name}): SDO abort 0x{code:08X} "
                             f"({abort_meaning(code)})")
        elif cmd & 0xE0 == _UPLOAD_RESPONSE and cmd & 0x02:          # expedited
            size = 4 - (cmd >> 2 & 3) if cmd & 0x01 else 4
            inq.values[inq.step] = int.from_bytes(data[4:4 + size], "little")
        else:
            inq.notes.append(f"reading 0x{index:04X}:{sub:02X} ({name}): unexpected reply 0x{cmd:02X}")
        inq.step += 1

    def _event(self, inq: _Inquiry) -> DriveEvent:
        d = self.drives[inq.drive]
        code, register = inq.values
        text = f"drive fault: {fault_text(code, register)}" + "".join(f"; {n}" for n in inq.notes)
        log.error("node %d (%s): %s", d.node_id, d.name, text)
        return DriveEvent("drive_fault", inq.drive, d.node_id, f"drive {d.name} (node {d.node_id}): {text}",
                          code=code or 0, register=register or 0)
