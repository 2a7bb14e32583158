"""The drive bank: the per-SYNC work of every simulated drive, one numba call per bus.

:class:`DriveBank` holds the cyclic state of all the plant's drives in preallocated arrays (layout:
:mod:`sim_plant.drive_kernels`) and answers every SYNC with
:func:`sim_plant.drive_kernels.sync_drives`: the RPDOs latched and decoded, the CiA 402 state
machine, the monitors, the position in counts, the TPDOs (and the EMCYs of what happened) packed
straight into the plant's raw batch rows (``sim_plant.rawbatch.RawBatch``) or, on a python-can
bus, into the bank's rows and sent as messages by each drive's ``_send``.  The injected faults
that act at a SYNC are columns of the arrays: a drop counter or rate (drawn in the kernel from the
fault's generator, a ``random.Random`` whose state is copied into the bank), the held reading of a
frozen encoder, the mute flag.  :meth:`DriveBank.forces`
gives the force and brake of every drive for the dynamics step.

:class:`BankDrive` is :class:`sim_plant.drives.SimDrive` with those attributes stored in the bank's
arrays (descriptors), so everything else of the drive stays the Python of ``SimDrive``: SDO (its
reads of 0x6041, 0x6064, ... see the arrays), NMT, heartbeat, EMCY injection, the faults of
``sim_plant.faults``.  At NMT start a drive's PDO mappings become the bank's tables: per RPDO the
byte offset, size, sign and target column of each object it maps (``drive_kernels.RPDO_TARGET``;
the others it keeps as received: an SDO upload reads them), per TPDO the live object of each entry
(``drive_kernels.TPDO_OBJECT``) or, for an object the drive holds as written (``O_STORED``, e.g.
0x60FE:01), its dictionary value and the RPDO data that last carried it.  Objects are keyed as the
master keys them (:func:`drivers.settings.object_key`: the index, or ``index << 8 | sub``).
The parameter row the kernel reads at every SYNC (0x605A, 0x607D:01/02, 0x6065, 0x6098, 0x607C,
0x6502) and the stored objects' dictionary values are read again whenever the drive's parameters
change (SDO download, NMT reset); an object the EDS lacks reads 0.

The receive side of a raw bus (``recvmmsg``, RPDOs stored and SYNCs answered in the kernel) is
:class:`sim_plant.rawreceiver.RawReceiver`; :func:`step_context` is the context of the kernel that
applies the bank's forces and steps the compiled dynamics.
"""

from __future__ import annotations

import socket
import struct
from types import SimpleNamespace

import can
import numpy as np

from drivers import batchio
from drivers.canframe import CANFD_BRS, CANFD_FDF
from drivers.cia402 import State
from drivers.settings import object_index, object_key, object_label
from sim_plant import drive_kernels as K, kernels
from sim_plant.drives import NMT_OPERATIONAL, SimDrive
from sim_plant.rawreceiver import RawReceiver

_STATES = (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
           State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
           State.FAULT_REACTION_ACTIVE, State.FAULT)
_CODE = {id(s): k for k, s in enumerate(_STATES)}
#: SimDrive.get arguments of the parameter columns (sim_plant.drive_kernels.P_*)
_PARAMS = ((0x605A, 0), (0x607D, 1), (0x607D, 2), (0x6065, 0), (0x6098, 0), (0x607C, 0), (0x6502, 0))


class _Int:
    __slots__ = ("col",)

    def __init__(self, col: int):
        self.col = col

    def __get__(self, obj, owner=None):
        return self if obj is None else int(obj._ist[self.col])

    def __set__(self, obj, value) -> None:
        obj._ist[self.col] = value


class _Bool(_Int):
    __slots__ = ()

    def __get__(self, obj, owner=None):
        return self if obj is None else bool(obj._ist[self.col])


class _Float(_Int):
    __slots__ = ()

    def __get__(self, obj, owner=None):
        return self if obj is None else float(obj._fst[self.col])

    def __set__(self, obj, value) -> None:
        obj._fst[self.col] = value


class _Held:
    """The frozen encoder's held reading: None, or the counts in C_FROZEN_COUNTS."""

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return int(obj._ist[K.C_FROZEN_COUNTS]) if obj._ist[K.C_FROZEN] else None

    def __set__(self, obj, value) -> None:
        obj._ist[K.C_FROZEN] = value is not None
        obj._ist[K.C_FROZEN_COUNTS] = 0 if value is None else value


class _StateField:
    def __get__(self, obj, owner=None):
        return self if obj is None else _STATES[obj._ist[K.C_STATE]]

    def __set__(self, obj, value) -> None:
        obj._ist[K.C_STATE] = _CODE[id(value)]


class _ParamCache(dict):
    """``SimDrive._param_cache`` that has the bank read the drive's parameter row again when
    cleared (the drive's parameters changed)."""

    def __init__(self, drive: "BankDrive"):
        super().__init__()
        self._drive = drive

    def clear(self) -> None:
        super().clear()
        self._drive._bank.read_params(self._drive)


class BankDrive(SimDrive):
    """A :class:`SimDrive` whose cyclic state lives in row ``index`` of ``bank``'s arrays."""

    state = _StateField()
    mode = _Int(K.C_MODE)
    controlword = _Int(K.C_CW)
    target_torque = _Int(K.C_TT)
    _applied_permille = _Int(K.C_APPLIED)
    _raw_counts = _Int(K.C_RAW)
    _prev_counts = _Int(K.C_PREV)
    _velocity = _Int(K.C_VEL)
    _shift = _Int(K.C_SHIFT)
    homed = _Bool(K.C_HOMED)
    _homing = _Int(K.C_HOMING)
    _hold_counts = _Int(K.C_HOLD)
    error_code = _Int(K.C_ERRC)
    error_register = _Int(K.C_ERRR)
    inputs = _Int(K.C_INPUTS)
    _sync_count = _Int(K.C_SYNC)
    nmt_state = _Int(K.C_NMT)
    switch_dead = _Bool(K.C_SWDEAD)
    _max_permille = _Int(K.C_MAXP)
    muted = _Bool(K.C_MUTE)
    _drop_count = _Int(K.C_DROP)
    _frozen_counts = _Held()
    _sat_s = _Float(K.F_SAT)
    _counts_per_m = _Float(K.F_CPM)
    _rated_n = _Float(K.F_RATED)
    _drop_rate = _Float(K.F_DROP_RATE)

    def __init__(self, settings, eds, send, fd: bool = False, *, bank: "DriveBank", index: int):
        self._bank, self._i = bank, index
        self._ist, self._fst = bank.ist[index], bank.fst[index]
        self._rx, self._rp = bank.rx[index], bank.rpdo[index]
        # memoryviews: on_rpdo's reads and writes of single values without numpy scalars
        self._rx_view = [memoryview(r) for r in self._rx]
        self._rp_view = [memoryview(r) for r in self._rp]
        self._ist_view = memoryview(self._ist)
        #: COB-ID -> the bank's RPDO (slot) it is stored in
        self._rpdo_slot: dict[int, int] = {}
        #: object key -> (slot, offset, struct format) of each RPDO object the drive only stores
        self._rpdo_stored: dict[int, tuple[int, int, str]] = {}
        #: (TPDO, object, key) of each stored object a TPDO sends (its dictionary value in the table)
        self._tpdo_stored: list[tuple[int, int, int]] = []
        self._ist[K.C_NODE] = settings.node_id
        self._ist[K.C_SWMASK], self._ist[K.C_SWINV] = settings.home_switch_mask, settings.home_switch_invert
        bank.direction[index] = settings.direction
        super().__init__(settings, eds, send, fd=fd)
        bank.read_params(self)

    @property
    def _param_cache(self):
        return self.__dict__["_param_cache_dict"]

    @_param_cache.setter
    def _param_cache(self, value) -> None:
        cache = _ParamCache(self)
        dict.update(cache, value)
        self.__dict__["_param_cache_dict"] = cache

    def drop_tpdos(self, count: int = 0, rate: float = 0.0, rng=None) -> None:
        super().drop_tpdos(count, rate, rng)
        if rng is not None:                     # the kernel draws from a copy of its state
            self._bank.mt[self._i] = rng.getstate()[1]

    # ---------------------------------------------------------------- PDO layouts into the bank
    def _reset_application(self) -> None:
        super()._reset_application()
        rp = self._rp
        rp[:, K.RP_PLEN] = rp[:, K.RP_LLEN] = -1
        rp[:, K.RP_SEEN] = 0                    # the dictionary's values again
        self._ist[K.C_RSEQ] = self._ist[K.C_NLATCHED] = 0
        self._bank_pdos()

    def _compile_pdos(self) -> None:
        super()._compile_pdos()
        self._bank_pdos()

    def _bank_pdos(self) -> None:
        """The bank's RPDO and TPDO tables from the mappings (``DriveObjects._compile_pdos``); an
        RPDO mapped before and now keeps what it received (its COB-ID's data)."""
        rp, rx = self._rp, self._rx
        old = {cob: (rp[j].copy(), rx[j].copy()) for cob, j in self._rpdo_slot.items()}
        rp[:] = 0
        rp[:, K.RP_COB] = rp[:, K.RP_PLEN] = rp[:, K.RP_LLEN] = -1
        self._rpdo_slot, self._rpdo_stored = {}, {}
        for j, (cob, objs) in enumerate(self._rpdo.items()):
            if cob in old:
                rp[j], rx[j] = old[cob]
                rp[j, K.RP_SEEN] = 0            # the stored objects: the dictionary's until applied
            rp[j, K.RP_COB] = cob
            at, n = 0, 0
            for index, f in objs:
                size = struct.calcsize("<" + f)
                target = K.RPDO_TARGET.get(index, -1)
                if target >= 0:
                    rp[j, K.RP_OBJ + 4 * n:K.RP_OBJ + 4 * n + 4] = (at, size, f.islower(), target)
                    n += 1
                else:                           # kept as received, for an SDO upload
                    self._rpdo_stored[index] = (j, at, f)
                at += size
            rp[j, K.RP_SIZE], rp[j, K.RP_NOBJ] = at, n
            self._rpdo_slot[cob] = j
        self._ist[K.C_NRPDO] = len(self._rpdo)
        self._bank.routes_changed = True
        tp = self._bank.tpdo[self._i]
        tp[:] = 0
        self._tpdo_stored = []
        for j, (cob, every, objs, length) in enumerate(self._tpdo):
            for key, _ in objs:
                if not self.sendable(*object_index(key)):     # an EDS default (downloads are refused)
                    raise ValueError(f"drive {self.node_id}: TPDO {j + 1} maps {object_label(key)}, which "
                                     "the simulated drive does not send (not mappable)")
            fd = self.fd
            tp[j, :K.T_OBJ] = (1, every, cob, length, (CANFD_FDF | CANFD_BRS) if fd else 0,
                               1 if fd else 0, len(objs))
            at = 0
            for o, (key, f) in enumerate(objs):
                size = struct.calcsize("<" + f)
                col = K.T_OBJ + K.T_PER * o
                if key in K.TPDO_OBJECT:
                    tp[j, col:col + 3] = (K.TPDO_OBJECT[key], at, size)
                else:                                   # held as written: the dictionary's, or an RPDO's
                    src = self._rpdo_stored.get(key)
                    tp[j, col:col + K.T_PER] = (K.O_STORED, at, size, 0,
                                                -1 if src is None else src[0] << 8 | src[1])
                    self._tpdo_stored.append((j, o, key))
                at += size
        self.stored_values()

    def stored_values(self) -> None:
        """The dictionary values of the stored objects the TPDOs send, into the bank's table (at
        a mapping, and whenever the drive's parameters change)."""
        tp = self._bank.tpdo[self._i]
        for j, o, key in self._tpdo_stored:
            index, sub = object_index(key)
            var = self._var(index, sub)
            tp[j, K.T_OBJ + K.T_PER * o + 3] = int.from_bytes(var.encode_raw(self.get(index, sub)), "little")

    def _on_read(self, index: int, subindex: int, od, **kw):
        """An object an RPDO maps and the drive does not act on: the value last received (the
        dictionary's until an RPDO with it was applied)."""
        stored = self._rpdo_stored.get(object_key(index, subindex))
        if stored is not None and self._rp[stored[0], K.RP_SEEN]:
            j, at, f = stored
            return struct.unpack_from("<" + f, self._rx[j], K.RX_LATCHED + at)[0]
        return super()._on_read(index, subindex, od, **kw)

    # ---------------------------------------------------------------- RPDOs in the bank's rows
    def on_rpdo(self, cob: int, data: bytes) -> None:
        """An RPDO handed to Python (a python-can bus): stored as the kernel's receiver stores it."""
        j = self._rpdo_slot.get(cob)
        ist = self._ist_view
        if j is not None and ist[K.C_NMT] == NMT_OPERATIONAL:
            n = min(len(data), K.RX_LATCHED)
            self._rx_view[j][:n] = data[:n]
            rp = self._rp_view[j]
            if rp[K.RP_PLEN] < 0:
                seq = ist[K.C_RSEQ]
                rp[K.RP_PSEQ] = seq
                ist[K.C_RSEQ] = seq + 1
            rp[K.RP_PLEN] = n


class DriveBank:
    """The arrays of ``n`` drives and the SYNC of each bus's drives.

    :param ports: per bus, the global indices of its drives in the bus's order.
    """

    def __init__(self, n: int, ports: list[list[int]]):
        self.ist = np.zeros((n, K.N_INT), dtype=np.int64)
        self.fst = np.zeros((n, K.N_FLOAT))
        self.par = np.zeros((n, K.N_PAR), dtype=np.int64)
        self.rx = np.zeros((n, K.MAX_RPDO, 2 * K.RX_LATCHED), dtype=np.uint8)
        self.rpdo = np.zeros((n, K.MAX_RPDO, K.RP_COLS), dtype=np.int64)
        self.rpdo[:, :, K.RP_COB] = self.rpdo[:, :, K.RP_PLEN] = self.rpdo[:, :, K.RP_LLEN] = -1
        self.tpdo = np.zeros((n, K.MAX_TPDO, K.T_COLS), dtype=np.int64)
        self.mt = np.zeros((n, K.MT_WORDS), dtype=np.int64)
        self.direction = np.ones(n)
        self.drives: list[BankDrive | None] = [None] * n
        self._port_drives = [np.asarray(p, dtype=np.int64) for p in ports]
        #: each drive alone (a python-can bus's SYNC: each drive's frames sent by its ``_send``)
        self._one = [np.array([i], dtype=np.int64) for i in range(n)]
        # frames of a python-can bus: the bank's own rows (one drive's TPDOs and EMCYs fit)
        rows = 64
        self._rows = np.zeros((rows, K.CANFD_MTU), dtype=np.uint8)
        self._iovecs = np.zeros(rows, dtype=batchio.IOVEC)
        self._iov = self._iovecs["iov_len"]
        self._cnt = np.zeros(2, dtype=np.int64)
        self._st = np.zeros(batchio.ST_SIZE, dtype=np.int64)
        #: sync_port's contexts: per bus (its batch's rows; rebuilt for another batch), per drive
        #: alone (the bank's rows, a python-can bus), and the arrays they address
        self._port_ctx: dict[int, tuple[object, np.ndarray]] = {}
        self._drive_ctx = [self._context(d, self._rows, self._iovecs, -1, 0) for d in self._one]
        self._meas = np.zeros(n)
        self._switches = np.zeros(n, dtype=bool)
        #: a drive's RPDO layout or a bus's COB-ID table changed: the receivers' tables are rebuilt
        self.routes_changed = True
        warm_up()

    def _context(self, drives: np.ndarray, rows: np.ndarray, iovecs: np.ndarray, fd: int,
                 hdr_address: int) -> np.ndarray:
        """:func:`sim_plant.drive_kernels.sync_port`'s context: the bank's arrays, ``drives``, the
        frames' rows and iovecs (flushed with ``sendmmsg`` on ``fd`` when full, ``fd`` < 0: never).
        The arrays must outlive it (the bank's, a batch's)."""
        ctx = np.zeros(K.X_SIZE, dtype=np.int64)
        arrays = {K.X_IST: self.ist, K.X_FST: self.fst, K.X_PAR: self.par, K.X_RX: self.rx,
                  K.X_RPDO: self.rpdo, K.X_TPDO: self.tpdo, K.X_MT: self.mt, K.X_DRIVES: drives,
                  K.X_TX_ROWS: rows, K.X_TX_IOV: iovecs, K.X_CNT: self._cnt, K.X_ST: self._st}
        for slot, a in arrays.items():
            if not a.flags.c_contiguous:
                raise ValueError(f"the SYNC kernel's array {slot} is not contiguous")
            ctx[slot] = a.ctypes.data
        ctx[K.X_TX_FD], ctx[K.X_TX_HDR] = fd, hdr_address
        ctx[K.X_NB], ctx[K.X_ND], ctx[K.X_TXR] = self.ist.shape[0], drives.size, rows.shape[0]
        return ctx

    def attach(self, drive: BankDrive) -> None:
        self.drives[drive._i] = drive

    def read_params(self, drive: BankDrive) -> None:
        """``drive``'s parameter row (after its parameters changed: SDO download, NMT reset).

        An object the drive's EDS lacks reads 0 (:meth:`DriveObjects.get`: a drive without homing
        has no homing objects)."""
        self.par[drive._i] = [int(drive.get(index, sub)) for index, sub in _PARAMS]
        drive.stored_values()

    def sample(self, dyn):
        """(measured positions, home switches, all finite) of ``dyn`` as float and bool arrays."""
        sample = getattr(dyn, "sample_arrays", None)
        if sample is not None:
            return sample()
        s = getattr(dyn, "sample", None)
        if s is not None:
            m, sw, ok = s()
        else:
            m = dyn.measured_positions()
            sw, ok = dyn.home_switches(), bool(np.isfinite(m).all())
        self._meas[:] = m
        self._switches[:] = sw
        return self._meas, self._switches, ok

    def sync(self, k: int, dt: float, measured, switches, batch) -> None:
        """The SYNC of bus ``k``: frames into ``batch`` (a raw bus's ``RawBatch``) or, with
        ``batch`` None (python-can), each drive's sent by its ``_send``."""
        cnt, st = self._cnt, self._st
        if batch is not None:
            held = self._port_ctx.get(k)
            if held is None or held[0] is not batch:
                held = self._port_ctx[k] = (batch, self._context(
                    self._port_drives[k], batch.rows, batch._iov, batch._sock.fileno(),
                    batch._hdr_address))
            cnt[0] = batch.count
            r = K.sync_port(held[1], measured, switches, dt, BankDrive.OVERCURRENT_TIME_S)
            batch.count = int(cnt[0])
            if r < 0:
                batch.failed(int(cnt[1]), int(st[batchio.ST_ERRNO]))
            return
        rows, iov = self._rows, self._iov
        for i in self._port_drives[k]:
            cnt[0] = 0
            K.sync_port(self._drive_ctx[i], measured, switches, dt, BankDrive.OVERCURRENT_TIME_S)
            if not cnt[0]:
                continue
            send = self.drives[i]._send
            for j in range(int(cnt[0])):
                r = rows[j]
                cid, n, flags = int(r[0]) | int(r[1]) << 8 | int(r[2]) << 16 | int(r[3]) << 24, int(r[4]), int(r[5])
                fd = iov[j] == K.CANFD_MTU
                send(can.Message(arbitration_id=cid, data=bytes(r[8:8 + n]), is_extended_id=False,
                                 is_fd=bool(fd), bitrate_switch=bool(fd and flags & CANFD_BRS)))

    def forces(self, force: np.ndarray, brakes: np.ndarray) -> None:
        """Every drive's ``force_n`` and ``braked`` into ``force`` and ``brakes``."""
        K.forces(self.ist, self.fst, self.direction, force, brakes)


def step_context(bank: DriveBank, force: np.ndarray, brakes: np.ndarray, jammed: np.ndarray, dyn) -> np.ndarray:
    """:func:`sim_plant.drive_kernels.forces_step`'s context: the bank's arrays, the plant's force,
    brake and jam arrays and the compiled dynamics' state (``RobotPlant._S``, ``_P``), by address.
    The arrays must outlive it (the plant's and the dynamics' own)."""
    ctx = np.zeros(K.Y_SIZE, dtype=np.int64)
    arrays = {K.Y_IST: bank.ist, K.Y_FST: bank.fst, K.Y_DIRECTION: bank.direction, K.Y_FORCE: force,
              K.Y_BRAKES: brakes, K.Y_JAMMED: jammed, K.Y_S: dyn._S, K.Y_P: dyn._P}
    dtypes = {K.Y_FORCE: np.float64, K.Y_BRAKES: np.bool_, K.Y_JAMMED: np.bool_}
    for slot, a in arrays.items():
        want = dtypes.get(slot, a.dtype)
        if not a.flags.c_contiguous or a.dtype != want:
            raise ValueError(f"the step kernel's array {slot} is {a.dtype} (contiguous: "
                             f"{a.flags.c_contiguous}); it needs a contiguous {np.dtype(want)}")
        ctx[slot] = a.ctypes.data
    ctx[K.Y_NB], ctx[K.Y_NJ], ctx[K.Y_NS], ctx[K.Y_NP] = bank.ist.shape[0], dyn.n, dyn._S.size, dyn._P.size
    return ctx


_warm = False


class _WarmBatch:
    """The raw batch :func:`warm_up`'s receiver answers a SYNC into (``sim_plant.rawbatch.RawBatch``'s
    fields; nothing is queued for no drive)."""

    def __init__(self, sock):
        self._sock = sock
        self.rows = np.zeros((4, K.CANFD_MTU), dtype=np.uint8)
        self._iov = np.zeros(4, dtype=batchio.IOVEC)
        self._hdr = np.zeros(4, dtype=batchio.MMSGHDR)
        self._st = np.zeros(batchio.ST_SIZE, dtype=np.int64)
        self.count = 0


class _WarmBank:
    ist = np.zeros((1, K.N_INT), dtype=np.int64)
    rx = np.zeros((1, K.MAX_RPDO, 2 * K.RX_LATCHED), dtype=np.uint8)
    rpdo = np.zeros((1, K.MAX_RPDO, K.RP_COLS), dtype=np.int64)


def warm_up() -> None:
    """Compile (or load from numba's cache) the bank's kernels for their one signature each."""
    global _warm
    if _warm:
        return
    ist = np.zeros((1, K.N_INT), dtype=np.int64)
    fst = np.zeros((1, K.N_FLOAT))
    rows = np.zeros((4, K.CANFD_MTU), dtype=np.uint8)
    iov = np.zeros(4, dtype=batchio.IOVEC)["iov_len"]
    K.sync_drives(np.zeros(0, dtype=np.int64), ist, fst, np.zeros((1, K.N_PAR), dtype=np.int64),
                  _WarmBank.rx, _WarmBank.rpdo, np.zeros((1, K.MAX_TPDO, K.T_COLS), dtype=np.int64),
                  np.zeros((1, K.MT_WORDS), dtype=np.int64), 2e-4, 0.5, np.zeros(1),
                  np.zeros(1, dtype=bool), rows, iov, np.zeros(2, dtype=np.int64), -1, 0,
                  np.zeros(batchio.ST_SIZE, dtype=np.int64))
    K.forces(ist, fst, np.ones(1), np.zeros(1), np.zeros(1, dtype=bool))
    K.sync_port(np.zeros(K.X_SIZE, dtype=np.int64), np.zeros(1), np.zeros(1, dtype=bool), 2e-4, 0.5)
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        rcv = RawReceiver("warm-up", a)
        b.send(bytes(K.CAN_MTU))
        while rcv.drain(_WarmBank, False) == K.DRAIN_OTHER:
            pass
        # drain_port: a SYNC answered in the kernel, for no drive, on a one-joint dynamics' arrays
        lay = kernels.layout(1)
        S, P = np.zeros(lay["S"]["S_size"].stop), np.zeros(lay["P"]["P_size"].stop)
        dyn = SimpleNamespace(n=1, dt=2e-4, q=S[lay["S"]["q"]], _S=S, _P=P, _meas=S[lay["S"]["meas"]],
                              home_switch_m=np.zeros(1))
        bank = SimpleNamespace(ist=ist, fst=fst, par=np.zeros((1, K.N_PAR), dtype=np.int64),
                               rx=_WarmBank.rx, rpdo=_WarmBank.rpdo, mt=np.zeros((1, K.MT_WORDS), dtype=np.int64), tpdo=np.zeros((1, K.MAX_TPDO, K.T_COLS), dtype=np.int64))
        rcv.attach_sync(bank, np.zeros(0, dtype=np.int64), _WarmBatch(b), dyn)
        b.send(K.SYNC_COB_ID.to_bytes(4, "little") + bytes(K.CAN_MTU - 4))
        rcv.drain_syncing(bank, False, True, 1)
        if rcv.synced() != 1:
            raise RuntimeError("drive bank warm-up: the SYNC was not answered in the kernel")
        bank.direction = np.ones(1)
        ctx = step_context(bank, np.zeros(1), np.ones(1, dtype=bool), np.zeros(1, dtype=bool), dyn)
        K.forces_step(ctx, True, 0)              # compiled; no step of the dummy state
    finally:
        a.close()
        b.close()
    _warm = True
