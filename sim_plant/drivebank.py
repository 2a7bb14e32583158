"""The compiled drive bank: the per-SYNC work of every simulated drive in one numba call per bus.

:class:`DriveBank` holds the cyclic state of all the plant's drives in preallocated arrays (layout:
:mod:`sim_plant.drive_kernels`) and answers a SYNC with :func:`sim_plant.drive_kernels.sync_drives`:
latch, RPDO decode, CiA 402 state machine, monitors, position in counts, TPDOs (and the EMCYs of
what happened) packed straight into the plant's raw batch rows (``sim_plant.rawbatch.RawBatch``) or,
on a python-can bus, into the bank's rows and sent as messages.  :meth:`DriveBank.forces` gives the
force and brake of every drive for the dynamics step.

:class:`BankDrive` is :class:`sim_plant.drives.SimDrive` with those attributes stored in the bank's
arrays (descriptors), so everything else of the drive stays the Python of ``SimDrive``: SDO (its
reads of 0x6041, 0x6064, ... see the arrays), NMT, heartbeat, EMCY injection, the faults of
``sim_plant.faults``.

The Python path.  A bus's SYNC runs ``SimDrive.on_sync`` for each of its drives (on the same
arrays; ``DriveBank.python_syncs`` counts them) whenever one of its drives is, at that SYNC, in a
state the kernel does not model (:meth:`BankDrive.in_bank` false, :meth:`DriveBank.can_sync`):

- ``tpdo_drop`` active (a count of SYNCs left, or a rate): the kernel has no drop counter, and
  a rate draws from the drive's Python ``random.Random``, whose sequence it cannot reproduce;
- ``position_freeze`` active: the kernel has no column for the held reading;
- muted (``SimDrive.mute``) or its ``send`` replaced otherwise: the kernel writes the frames into
  the bus's batch, which a muted drive's frames must not reach;
- an RPDO layout the kernel does not decode: more than one RPDO, or the controlword mapped other
  than once as UNSIGNED16 or the target torque other than once as INTEGER16 (the kernel keeps one
  RPDO per drive with one offset for each);
- a TPDO layout the kernel does not pack: more than ``MAX_TPDO`` TPDOs, more than ``MAX_OBJ``
  objects in one, or an object other than those of ``drive_kernels.TPDO_OBJECT``
  (``SimDrive._live``);
- a parameter of the kernel's parameter row (0x605A, 0x607D:01/02, 0x6065, 0x6098, 0x607C) it
  cannot read (missing from the EDS): ``SimDrive.on_sync`` raises, or not, as it always did.

The whole bus goes to Python, not the one drive: the kernel answers a bus's SYNC in one call,
and the frames keep the drives' order.  The frames and the state are the same either way
(tests/test_drive_bank.py holds the two to identical frames).  The ``bus_off`` fault mutes its
bus's drives, but a port that is off answers no SYNC at all (the plant drops its frames before
any drive sees them).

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
from sim_plant import drive_kernels as K, kernels
from sim_plant.drives import NMT_OPERATIONAL, SimDrive
from sim_plant.rawreceiver import RawReceiver

_STATES = (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
           State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
           State.FAULT_REACTION_ACTIVE, State.FAULT)
_CODE = {id(s): k for k, s in enumerate(_STATES)}
#: SimDrive.get arguments of the parameter columns (sim_plant.drive_kernels.P_*)
_PARAMS = ((0x605A, 0), (0x607D, 1), (0x607D, 2), (0x6065, 0), (0x6098, 0), (0x607C, 0))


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


class _StateField:
    def __get__(self, obj, owner=None):
        return self if obj is None else _STATES[obj._ist[K.C_STATE]]

    def __set__(self, obj, value) -> None:
        obj._ist[K.C_STATE] = _CODE[id(value)]


class _ParamCache(dict):
    """``SimDrive._param_cache`` that tells the bank its parameter row is stale when cleared."""

    def __init__(self, bank: "DriveBank", i: int):
        super().__init__()
        self._bank, self._i = bank, i

    def clear(self) -> None:
        super().clear()
        self._bank.stale.add(self._i)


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
    _sat_s = _Float(K.F_SAT)
    _counts_per_m = _Float(K.F_CPM)
    _rated_n = _Float(K.F_RATED)

    def __init__(self, settings, eds, send, fd: bool = False, *, bank: "DriveBank", index: int):
        self._bank, self._i = bank, index
        self._ist, self._fst = bank.ist[index], bank.fst[index]
        self._rxview = memoryview(bank.rx[index])
        self._bank_sender = send
        self._bank_rx = False
        self._bank_tx = False
        self._rpdo_cob = -1
        self._ist[K.C_NODE] = settings.node_id
        bank.direction[index] = settings.direction
        super().__init__(settings, eds, send, fd=fd)

    # ---------------------------------------------------------------- what makes it a Python drive
    @property
    def _send(self):
        return self.__dict__["_send_fn"]

    @_send.setter
    def _send(self, fn) -> None:
        self.__dict__["_send_fn"] = fn
        self._bank.check(self)

    @property
    def _faulty(self) -> bool:
        return self.__dict__.get("_faulty_flag", False)

    @_faulty.setter
    def _faulty(self, value: bool) -> None:
        self.__dict__["_faulty_flag"] = value
        self._bank.check(self)

    @property
    def _param_cache(self):
        return self.__dict__["_param_cache_dict"]

    @_param_cache.setter
    def _param_cache(self, value) -> None:
        cache = _ParamCache(self._bank, self._i)
        cache.update(value)
        self.__dict__["_param_cache_dict"] = cache
        self._bank.stale.add(self._i)

    def in_bank(self) -> bool:
        """True when the kernel can do this drive's SYNC."""
        d = self.__dict__
        return (self._bank_rx and self._bank_tx and d.get("_send_fn") is self._bank_sender
                and not (d.get("_frozen_counts") is not None or d.get("_drop_count", 0) > 0
                         or d.get("_drop_rate", 0.0) > 0.0)
                and self._i not in self._bank.unreadable)

    def clear_faults(self) -> None:
        super().clear_faults()
        self._bank.check(self)

    # ---------------------------------------------------------------- PDO layouts into the bank
    def _reset_application(self) -> None:
        super()._reset_application()
        self._ist[K.C_PLEN] = self._ist[K.C_LLEN] = -1
        self._bank_pdos()

    def _compile_pdos(self) -> None:
        super()._compile_pdos()
        self._bank_pdos()

    def _bank_pdos(self) -> None:
        ist = self._ist
        ist[K.C_RSIZE], ist[K.C_RCW], ist[K.C_RTT] = 0, -1, -1
        self._rpdo_cob = -1
        self._bank_rx = len(self._rpdo) <= 1
        for cob, (st, size, kinds) in self._rpdo.items():
            fmt = st.format.lstrip("<")
            at = 0
            for kind, f in zip(kinds, fmt):
                if kind == 1 and ist[K.C_RCW] < 0 and f == "H":
                    ist[K.C_RCW] = at
                elif kind == 2 and ist[K.C_RTT] < 0 and f == "h":
                    ist[K.C_RTT] = at
                elif kind:                                    # twice, or another type: Python
                    self._bank_rx = False
                at += struct.calcsize("<" + f)
            ist[K.C_RSIZE] = size
            self._rpdo_cob = cob
        self._bank.routes_changed = True
        tp = self._bank.tpdo[self._i]
        tp[:] = 0
        self._bank_tx = len(self._tpdo) <= K.MAX_TPDO
        for j, (every, pack_into, buf, objs, msg) in enumerate(self._tpdo[:K.MAX_TPDO]):
            fmt = pack_into.__self__.format.lstrip("<")
            codes = [K.TPDO_OBJECT.get(index, 0) for index in objs]
            if len(objs) > K.MAX_OBJ or len(fmt) != len(objs) or not all(codes):
                self._bank_tx = False          # SimDrive packs it (or fails as it always did)
                continue
            tp[j, :K.T_OBJ] = (1, every, msg.arbitration_id, len(buf),
                               (CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0)) if msg.is_fd else 0,
                               1 if msg.is_fd else 0, len(objs))
            at = 0
            for o, (code, f) in enumerate(zip(codes, fmt)):
                size = struct.calcsize("<" + f)
                tp[j, K.T_OBJ + 3 * o:K.T_OBJ + 3 * o + 3] = (code, at, size)
                at += size
        self._bank.check(self)

    # ---------------------------------------------------------------- RPDOs in the bank's rows
    def on_rpdo(self, cob: int, data: bytes) -> None:
        if not self._bank_rx:
            return super().on_rpdo(cob, data)
        if self.nmt_state == NMT_OPERATIONAL and cob == self._rpdo_cob:
            n = len(data)
            self._rxview[:n] = data
            self._ist[K.C_PLEN] = n

    def latch(self) -> None:
        if not self._bank_rx:
            return super().latch()
        ist = self._ist
        n = ist[K.C_PLEN]
        if n >= 0:
            self._rxview[K.RX_LATCHED:K.RX_LATCHED + n] = self._rxview[:n]
            ist[K.C_LLEN], ist[K.C_PLEN] = n, -1

    def on_sync(self, now: float, dt: float, measured_m: float, home_switch: bool) -> None:
        if not self._bank_rx:
            return super().on_sync(now, dt, measured_m, home_switch)
        n = int(self._ist[K.C_LLEN])
        if n >= 0:
            self._latched = {self._rpdo_cob: bytes(self._rxview[K.RX_LATCHED:K.RX_LATCHED + n])}
        super().on_sync(now, dt, float(measured_m), bool(home_switch))
        if not self._latched:
            self._ist[K.C_LLEN] = -1
        self._bank.check(self)             # a tpdo_drop count may have run out


class DriveBank:
    """The arrays of ``n`` drives and the compiled SYNC of each bus's drives.

    :param ports: per bus, the global indices of its drives in the bus's order.
    """

    def __init__(self, n: int, ports: list[list[int]]):
        self.ist = np.zeros((n, K.N_INT), dtype=np.int64)
        self.fst = np.zeros((n, K.N_FLOAT))
        self.par = np.zeros((n, K.N_PAR), dtype=np.int64)
        self.rx = np.zeros((n, 2 * K.RX_LATCHED), dtype=np.uint8)
        self.tpdo = np.zeros((n, K.MAX_TPDO, K.T_COLS), dtype=np.int64)
        self.direction = np.ones(n)
        self.ist[:, K.C_PLEN] = self.ist[:, K.C_LLEN] = -1
        self.drives: list[BankDrive | None] = [None] * n
        self._port_drives = [np.asarray(p, dtype=np.int64) for p in ports]
        self._port_sets = [frozenset(p) for p in ports]
        #: drives the kernel does not do now / whose parameter row must be read again / that
        #: could not be read (a parameter missing from the EDS)
        self.python: set[int] = set(range(n))
        self.stale: set[int] = set(range(n))
        self.unreadable: set[int] = set()
        # frames of a python-can bus: the bank's own rows (every drive's TPDOs and EMCYs fit)
        rows = max(8, n * (K.MAX_TPDO + 3))
        self._rows = np.zeros((rows, K.CANFD_MTU), dtype=np.uint8)
        self._iov = np.zeros(rows, dtype=batchio.IOVEC)["iov_len"]
        self._cnt = np.zeros(2, dtype=np.int64)
        self._st = np.zeros(batchio.ST_SIZE, dtype=np.int64)
        self._meas = np.zeros(n)
        self._switches = np.zeros(n, dtype=bool)
        #: SYNCs of a bus answered by the kernel / by SimDrive.on_sync (a drive it does not do)
        self.compiled_syncs = 0
        self.python_syncs = 0
        #: a drive's RPDO layout or a bus's COB-ID table changed: the receivers' tables are rebuilt
        self.routes_changed = True
        warm_up()

    def attach(self, drive: BankDrive) -> None:
        self.drives[drive._i] = drive
        self.check(drive)

    def check(self, drive: BankDrive) -> None:
        """Whether ``drive`` is done by the kernel, after something it depends on changed."""
        if self.drives[drive._i] is not drive:
            return
        if drive.in_bank():
            self.python.discard(drive._i)
        else:
            self.python.add(drive._i)

    def _refresh(self) -> None:
        """Read the parameter rows whose drive's parameters changed (SDO download, NMT reset)."""
        stale, self.stale = self.stale, set()
        for i in stale:
            d = self.drives[i]
            if d is None:
                continue
            try:
                self.par[i] = [int(d.get(index, sub)) for index, sub in _PARAMS]
            except (KeyError, TypeError, ValueError):
                self.unreadable.add(i)       # SimDrive.on_sync raises (or not) as it always did
            else:
                self.unreadable.discard(i)
            self.check(d)

    def can_sync(self, k: int) -> bool:
        """True when the kernel can answer this SYNC for every drive of bus ``k``."""
        if self.stale:
            self._refresh()
        return not self.python or self.python.isdisjoint(self._port_sets[k])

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

    def sync(self, k: int, dt: float, measured, switches, batch, send) -> None:
        """The SYNC of bus ``k``: frames into ``batch`` (a raw bus's ``RawBatch``) or, with
        ``batch`` None, sent one by one with ``send`` (python-can)."""
        cnt, st = self._cnt, self._st
        if batch is not None:
            cnt[0] = batch.count
            r = K.sync_drives(self._port_drives[k], self.ist, self.fst, self.par, self.rx, self.tpdo,
                              dt, BankDrive.OVERCURRENT_TIME_S, measured, switches, batch.rows, batch._iov_len, cnt,
                              batch._sock.fileno(), batch._hdr_address, st)
            batch.count = int(cnt[0])
            if r < 0:
                batch.failed(int(cnt[1]), int(st[batchio.ST_ERRNO]))
            return
        cnt[0] = 0
        K.sync_drives(self._port_drives[k], self.ist, self.fst, self.par, self.rx, self.tpdo, dt,
                      BankDrive.OVERCURRENT_TIME_S, measured, switches, self._rows, self._iov, cnt, -1, 0, st)
        rows = self._rows
        for j in range(int(cnt[0])):
            r = rows[j]
            cid, n, flags = int(r[0]) | int(r[1]) << 8 | int(r[2]) << 16 | int(r[3]) << 24, int(r[4]), int(r[5])
            fd = self._iov[j] == K.CANFD_MTU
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
    rx = np.zeros((1, 2 * K.RX_LATCHED), dtype=np.uint8)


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
                  np.zeros((1, 2 * K.RX_LATCHED), dtype=np.uint8),
                  np.zeros((1, K.MAX_TPDO, K.T_COLS), dtype=np.int64), 2e-4, 0.5, np.zeros(1),
                  np.zeros(1, dtype=bool), rows, iov, np.zeros(2, dtype=np.int64), -1, 0,
                  np.zeros(batchio.ST_SIZE, dtype=np.int64))
    K.forces(ist, fst, np.ones(1), np.zeros(1), np.zeros(1, dtype=bool))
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
                               rx=_WarmBank.rx, tpdo=np.zeros((1, K.MAX_TPDO, K.T_COLS), dtype=np.int64))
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
