"""What is on a bus: every node that answers, with its NMT state and identity (``arrowd scan``).

:func:`scan_bus` uses canopen's :class:`~canopen.network.NodeScanner` (its SDO search of 0x1000 on
every node-ID, and the node-IDs of every heartbeat, SDO reply, PDO and EMCY it hears) and canopen's
SDO client (:class:`drivers.sdo.PumpedSdoClient`, so that a soft plant in the same thread answers)
to read, per node found: 0x1000 device type, 0x1018 identity, 0x1008 device name and, for a CiA 402
device, 0x6502 supported modes.  The NMT state comes from the node's heartbeat, else from a node
guarding request (a remote frame on 0x700 + node-ID); a node with neither is shown as answering SDO
only.  Nothing is written to any node: the scan sends the SDO uploads and guarding requests only.

Pure of arrowd: a python-can bus in (with ``pump``, a callable that lets an in-process plant answer),
:class:`FoundNode` out.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import can
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from drivers.events import NMT_STATES
from drivers.sdo import PumpedSdoClient

#: 0x6502 bits (CiA 402) -> the modes' short names
MODE_BITS = {0: "pp", 1: "vl", 2: "pv", 3: "tq", 5: "hm", 6: "ip", 7: "csp", 8: "csv", 9: "cst"}


@dataclass
class FoundNode:
    node_id: int
    nmt_state: str                    #: from the heartbeat or node guarding, else "answers SDO"
    device_type: int | None = None    #: 0x1000
    vendor_id: int | None = None      #: 0x1018:01
    product_code: int | None = None   #: 0x1018:02
    revision: int | None = None       #: 0x1018:03
    serial: int | None = None         #: 0x1018:04
    name: str | None = None           #: 0x1008
    modes: int | None = None          #: 0x6502 (CiA 402 devices)

    @property
    def is_drive(self) -> bool:
        """A CiA 402 device (0x1000's low word is 402)."""
        return self.device_type is not None and self.device_type & 0xFFFF == 402

    def mode_names(self) -> str:
        if self.modes is None:
            return "-"
        return ",".join(name for bit, name in MODE_BITS.items() if self.modes >> bit & 1) or f"0x{self.modes:08X}"


class _Listener:
    """Every frame read during the scan goes here: canopen's network (its scanner), the SDO client
    of the node being read, and the NMT states heard."""

    def __init__(self, network: canopen.Network):
        self.network = network
        self.sdo: PumpedSdoClient | None = None
        self.states: dict[int, str] = {}

    def on_frame(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        if msg.is_error_frame or msg.is_extended_id:
            return
        self.network.notify(cid, msg.data, msg.timestamp)
        if 0x701 <= cid <= 0x77F and msg.data and not msg.is_remote_frame:
            state = msg.data[0] & 0x7F       # a boot-up message: the node went PRE-OPERATIONAL
            self.states[cid - 0x700] = ("PRE-OPERATIONAL (boot-up heard)" if state == 0
                                        else NMT_STATES.get(state, f"0x{state:02X}"))
        elif self.sdo is not None and cid == 0x580 + self.sdo.node_id:
            self.sdo.on_response(cid, bytes(msg.data), msg.timestamp)


def scan_bus(bus: can.BusABC, *, pump: Callable[[], object] | None = None, listen_s: float = 0.3,
             sdo_timeout_s: float = 0.3, limit: int = 127, master_node_id: int | None = None) -> list[FoundNode]:
    """Every node that answers on ``bus``, in node-ID order.

    :param pump: called whenever the scan waits (an in-process soft plant's ``process_pending``).
    :param listen_s: how long to gather answers to the search (and heartbeats) before reading:
        windows of it, until one brings no new node.
    :param sdo_timeout_s: per SDO reply.
    :param master_node_id: a node-ID to leave out (this master's own, whose heartbeat may be heard).
    """
    network = canopen.Network()
    network.bus = bus                      # no Notifier thread: the frames are fed by wait()
    listener = _Listener(network)

    def wait(timeout: float) -> None:
        if pump is not None:
            pump()
        msg = bus.recv(min(max(timeout, 0.0), 0.005))
        while msg is not None:
            listener.on_frame(msg)
            if pump is not None:
                pump()
            msg = bus.recv(0.0)

    def listen(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            wait(end - time.monotonic())

    network.scanner.search(limit)
    heard = -1
    while len(network.scanner.nodes) != heard:      # until a whole window brings no new node
        heard = len(network.scanner.nodes)
        listen(listen_s)
    found = sorted(n for n in network.scanner.nodes if n != master_node_id)
    for n in [n for n in found if n not in listener.states]:     # node guarding where no heartbeat
        bus.send(can.Message(arbitration_id=0x700 + n, is_remote_frame=True, is_extended_id=False, dlc=1))
    if any(n not in listener.states for n in found):
        listen(min(listen_s, 0.1))
    out = []
    for n in found:
        client = PumpedSdoClient(n, ObjectDictionary(), bus.send, wait, sdo_timeout_s)
        listener.sdo = client
        node = FoundNode(n, listener.states.get(n, "answers SDO (no heartbeat, no node guarding)"))
        node.device_type = _u32(client, 0x1000, 0)
        for sub, attr in ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial")):
            setattr(node, attr, _u32(client, 0x1018, sub))
        raw = _upload(client, 0x1008, 0)
        node.name = raw.rstrip(b"\0").decode("latin-1") if raw is not None else None
        if node.is_drive:
            node.modes = _u32(client, 0x6502, 0)
        listener.sdo = None
        out.append(node)
    return out


def _upload(client: PumpedSdoClient, index: int, sub: int) -> bytes | None:
    try:
        return client.upload(index, sub)
    except (SdoAbortedError, SdoCommunicationError):
        return None


def _u32(client: PumpedSdoClient, index: int, sub: int) -> int | None:
    raw = _upload(client, index, sub)
    if raw is None or not raw:
        return None
    return struct.unpack("<I", bytes(raw[:4]).ljust(4, b"\0"))[0]


def table(nodes: Sequence[FoundNode], matches: dict[int, str] | None = None) -> str:
    """The scan as ``arrowd scan`` prints it, one row per node (``matches``: node-ID -> what the
    configuration says of it)."""
    head = ("node", "NMT state", "device type", "vendor-ID", "product", "revision", "serial", "name",
            "modes", "configuration")
    def hexa(v: int | None) -> str:
        return "-" if v is None else f"0x{v:08X}"

    rows = [(str(n.node_id), n.nmt_state, hexa(n.device_type), hexa(n.vendor_id), hexa(n.product_code),
             hexa(n.revision), hexa(n.serial), n.name or "-", n.mode_names(),
             (matches or {}).get(n.node_id, "-")) for n in nodes]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [head, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
