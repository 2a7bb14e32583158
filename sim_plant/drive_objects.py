"""A simulated drive's object dictionary, SDO server and PDO mapping (the base of
:class:`sim_plant.drives.SimDrive`).

canopen's ``LocalNode`` holds the dictionary built from the EDS and answers SDO requests;
:class:`DriveObjects` checks each download (range, mappable objects, the PDO's length), keeps the
decoded parameters the per-SYNC work reads, serves the live objects (0x6041, 0x6064, ...) from the
drive's state and reads the PDO mappings at NMT start (COB-ID, transmission type, the objects and
their formats, each object keyed as the master keys it, :func:`drivers.settings.object_key`; the
drive bank compiles them into its tables, :mod:`sim_plant.drivebank`).  A TPDO may map an object
the drive holds live (``_live``) or one it holds as written (a PDO-mappable object it does not act
on, e.g. the digital outputs 0x60FE:01, sent as the dictionary or the last RPDO has it); the
objects it acts on but does not send (:data:`ACTED_ON`) are refused at the mapping's download with
the abort a real drive gives (0x06040041, not mappable).  The mode of operation 0x6060 is the
drive's mode (0x6061) whether an SDO download or an RPDO sets it (:meth:`SimDrive._request_mode`,
the kernel's ``request_mode``); an SDO upload of it reads the mode in force.  The state those
callbacks act on (controlword, mode, ...) is the CiA 402 side, :class:`SimDrive`.
"""

from __future__ import annotations

import struct
from typing import Callable

import can
import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo.exceptions import SdoAbortedError

from drivers.busload import fd_length
from drivers.settings import DriveSettings, object_key

#: struct format of each data type a PDO may map
_FMT = {0x1: "?", 0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I", 0x8: "f"}
#: PDO-mappable objects the drive acts on and a TPDO does not send (it sends what the drive made of
#: them: 0x6061 the mode in force, 0x6077 the force applied): modes of operation, target torque,
#: max torque
ACTED_ON = (0x6060, 0x6071, 0x6072)


class _Net:
    def __init__(self, send: Callable[[can.Message], None]):
        self._send = send

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))

    def check(self) -> None:
        pass


class DriveObjects:
    """The dictionary side of one drive: ``settings`` its node-ID, ``eds`` the dictionary, ``send``
    where its SDO responses go, ``fd`` whether its PDOs are CAN FD frames."""

    #: called (no arguments) whenever the RPDO COB-IDs change (NMT start, reset): the plant's routing
    on_pdo_change: Callable[[], None] | None = None

    def __init__(self, settings: DriveSettings, eds: str, send: Callable[[can.Message], None],
                 fd: bool = False):
        self.settings = settings
        self.node_id = nid = settings.node_id
        self._send = send
        self.fd = fd
        self.node = canopen.LocalNode(nid, canopen.import_od(eds, nid))
        # canopen's NmtSlave would start a python-can periodic thread for 0x1017: NMT is ours
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.sdo.network = _Net(send)  # type: ignore[assignment]
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.od = self.node.object_dictionary
        #: decoded parameter values by (index, sub), read on every SYNC (0x607D, 0x6065, 0x605A):
        #: emptied whenever the data store changes (SDO download, NMT reset)
        self._param_cache: dict[tuple[int, int], object] = {}
        set_data = self.node.set_data

        def set_data_and_forget(*args, **kwargs):
            try:
                set_data(*args, **kwargs)
            finally:
                self._param_cache.clear()
        self.node.set_data = set_data_and_forget  # type: ignore[method-assign]

    # ------------------------------------------------------------------ object dictionary
    def _var(self, index: int, sub: int) -> ODVariable:
        obj = self.od[index]
        return obj if isinstance(obj, ODVariable) else obj[sub]

    def get(self, index: int, sub: int = 0):
        """A parameter's current value (written by SDO or the EDS default; 0 for an object this
        drive's EDS lacks, e.g. the homing objects of a drive without homing)."""
        key = (index, sub)
        try:
            return self._param_cache[key]
        except KeyError:
            pass
        try:
            var = self._var(index, sub)
        except KeyError:
            self._param_cache[key] = 0
            return 0
        raw = self.node.data_store.get(index, {}).get(sub)
        if raw is None:
            value = var.default if var.default is not None else 0
        else:
            value = var.decode_raw(raw)
        self._param_cache[key] = value
        return value

    def sendable(self, index: int, sub: int) -> bool:
        """A TPDO of this drive may carry ``index:sub``: held live, or held as written."""
        if sub == 0 and index in self._live:
            return True
        try:
            var = self._var(index, sub)
        except KeyError:
            return False
        return var.pdo_mappable and var.readable and index not in ACTED_ON

    def _on_read(self, index: int, subindex: int, od: ODVariable, **_: object):
        if index == 0x6060:                     # the mode in force, however it was set
            return self.mode
        live = self._live.get(index)
        return live() if live is not None else None

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes, **_: object) -> None:
        if od.data_type in _FMT and len(data) == struct.calcsize("<" + _FMT[od.data_type]):
            value = od.decode_raw(data)
            if od.max is not None and value > od.max:
                raise SdoAbortedError(0x06090031)
            if od.min is not None and value < od.min:
                raise SdoAbortedError(0x06090032)
        else:
            return
        if 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            if subindex == 0:
                bits = sum(self.get(index, k) & 0xFF for k in range(1, value + 1))
                if bits > (512 if self.fd else 64):
                    raise SdoAbortedError(0x06040042)
            elif value:
                obj_index, obj_sub = value >> 16, value >> 8 & 0xFF
                try:
                    var = self._var(obj_index, obj_sub)
                except KeyError:
                    raise SdoAbortedError(0x06020000) from None
                if (not var.pdo_mappable or len(var) != value & 0xFF
                        or (index >= 0x1A00 and not self.sendable(obj_index, obj_sub))):
                    raise SdoAbortedError(0x06040041)
        elif index == 0x6040:
            self.controlword_sdo = value
            self._apply_controlword(value)
        elif index == 0x6071:
            self.target_torque = value
        elif index == 0x6060:
            if not self._request_mode(value):
                raise SdoAbortedError(0x06090030)      # a mode the drive does not announce (0x6502)
        elif index == 0x1016 and subindex == 1:
            self._master_id, self._master_timeout_s = value >> 16 & 0x7F, (value & 0xFFFF) * 1e-3
        elif index == 0x1017:
            self._hb_period_s = value * 1e-3

    # ------------------------------------------------------------------ PDO mapping
    def _compile_pdos(self) -> None:
        """At NMT start: the RPDOs by COB-ID (``{cob: ((key, format), ...)}``) and the TPDOs
        (``[(cob, transmission type, ((key, format), ...), data length)]``), as mapped now (``key``:
        :func:`drivers.settings.object_key`)."""
        self._rpdo, self._tpdo = {}, []
        self._rated_n = float(self.get(0x6076)) * 1e-3
        self._max_permille = int(self.get(0x6072))
        for n in range(4):
            if 0x1400 + n in self.od:
                cob = int(self.get(0x1400 + n, 1))
                if not cob & 0x80000000:
                    self._rpdo[cob & 0x7FF] = self._mapping(0x1600 + n)
            if 0x1800 + n in self.od:
                cob = int(self.get(0x1800 + n, 1))
                if not cob & 0x80000000:
                    objs = self._mapping(0x1A00 + n)
                    size = struct.calcsize("<" + "".join(f for _, f in objs))
                    if self.fd:
                        size = fd_length(size)
                    self._tpdo.append((cob & 0x7FF, int(self.get(0x1800 + n, 2)), objs, size))
        if self.on_pdo_change is not None:
            self.on_pdo_change()

    def _mapping(self, index: int) -> tuple[tuple[int, str], ...]:
        out = []
        for k in range(1, int(self.get(index, 0)) + 1):
            entry = int(self.get(index, k))
            var = self._var(entry >> 16, entry >> 8 & 0xFF)
            out.append((object_key(entry >> 16, entry >> 8 & 0xFF), _FMT[var.data_type]))
        return tuple(out)
