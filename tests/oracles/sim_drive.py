"""Oracle: a simulated drive's SYNC in Python, the reference the drive bank's kernel
(``sim_plant.drive_kernels.sync_drives``) is held to frame by frame (tests/test_drive_bank.py).

:class:`OracleDrive` is the plant's ``BankDrive`` with its own RPDO storage (dicts by COB-ID,
latched by swapping them), its own PDO codecs (``struct`` from the mappings that
``DriveObjects._compile_pdos`` reads) and the per-SYNC rule written out in Python: the latched
RPDOs applied, the 402 state machine's SYNC steps, the monitors, the position (a frozen encoder's
held reading), the TPDOs (dropped by count, or by rate drawn from the fault's own ``random.Random``,
which the kernel's MT19937 copies), each frame sent with the drive's ``_send`` (a muted drive's is a no-op).  It shares
the drive's state (the bank's arrays, through ``BankDrive``'s attributes) and its non-SYNC Python
(SDO, NMT, EMCY, ``_apply_controlword``, ``_fault``), not the kernel.

:func:`install` makes the plants built from then on use it: their drives are ``OracleDrive``,
every RPDO goes to Python (the raw receivers store none) and every SYNC to :func:`sync_bus`.
"""

from __future__ import annotations

import struct

from drivers.master import CopyableMessage
from drivers.settings import object_index
from sim_plant import drives as D, plant as plant_module
from sim_plant.drivebank import BankDrive, DriveBank
from sim_plant.rawreceiver import RawReceiver

#: RPDO objects the drive acts on: 1 controlword, 2 target torque, 3 modes of operation (anything
#: else: 0, held as received)
RPDO_KIND = {0x6040: 1, 0x6071: 2, 0x6060: 3}


class OracleDrive(BankDrive):
    """A ``BankDrive`` whose SYNC is :meth:`latch` + :meth:`on_sync` in Python."""

    def _reset_application(self) -> None:
        self._pending: dict[int, bytes] = {}
        self._latched: dict[int, bytes] = {}
        super()._reset_application()
        self._codecs()

    def _compile_pdos(self) -> None:
        super()._compile_pdos()
        self._codecs()

    def _codecs(self) -> None:
        """The RPDO unpackers by COB-ID and the TPDO packers with their preallocated frames."""
        self._rpdo_st = {}
        for cob, objs in self._rpdo.items():
            st = struct.Struct("<" + "".join(f for _, f in objs))
            self._rpdo_st[cob] = (st, st.size, tuple(RPDO_KIND.get(i, 0) for i, _ in objs),
                                  tuple(i for i, _ in objs))
        #: the objects held as received: the value of the last RPDO applied with each, by key
        self._held: dict[int, object] = {}
        self._tpdo_py = []
        for cob, every, objs, length in self._tpdo:
            st = struct.Struct("<" + "".join(f for _, f in objs))
            msg = CopyableMessage(arbitration_id=cob, data=bytearray(length), is_extended_id=False,
                                  is_fd=self.fd, bitrate_switch=self.fd)
            self._tpdo_py.append((every, st.pack_into, msg.data, tuple(i for i, _ in objs), msg))
        for held in (self._pending, self._latched):       # an RPDO no longer mapped: dropped
            for cob in [c for c in held if c not in self._rpdo]:
                del held[cob]

    def on_rpdo(self, cob: int, data: bytes) -> None:
        if self.nmt_state == D.NMT_OPERATIONAL and cob in self._rpdo:
            self._pending[cob] = bytes(data)

    def latch(self) -> None:
        """At SYNC: the RPDOs received since the last SYNC become the ones to apply."""
        if self._pending:
            self._latched.clear()
            self._latched, self._pending = self._pending, self._latched

    def on_sync(self, dt: float, measured_m: float, home_switch: bool) -> None:
        """Apply the latched RPDOs, run the state machine and monitoring, send the TPDOs."""
        if self.nmt_state != D.NMT_OPERATIONAL:
            return
        latched = self._latched
        if latched:
            for cob, data in latched.items():
                st, size, kinds, keys = self._rpdo_st[cob]
                if len(data) < size:
                    continue
                for kind, key, value in zip(kinds, keys, st.unpack_from(data)):
                    if kind == 1:
                        self._apply_controlword(value)
                    elif kind == 2:
                        self.target_torque = value
                    elif kind == 3:
                        self._request_mode(value)
                    else:
                        self._held[key] = value
            latched.clear()
        state = self.state
        if state is D._FRA:
            self.state = state = D._FAULT
        elif state is D._QS and self.get(0x605A) in (1, 2):
            self.state = state = D._SOD
        shift = self._shift
        prev = self._raw_counts + shift
        self._prev_counts = prev
        raw = self._raw_counts = int(round(measured_m * self._counts_per_m))
        frozen = self._frozen_counts
        if frozen is not None:
            self._shift = shift = frozen - raw          # the encoder reads what it read
        pos = raw + shift
        self._velocity = int(round((pos - prev) / dt)) if dt > 0 else 0
        self.inputs = 0x4 if home_switch and not self.switch_dead else 0
        if state is not D._FAULT:
            self._monitor()
            state = self.state
        if state is D._OE and self.mode == 10:
            target = int(self.target_torque)
            mx = self._max_permille
            tq = mx if target > mx else (-mx if target < -mx else target)
            self._sat_s = self._sat_s + dt if (target if target >= 0 else -target) >= mx else 0.0
            if self._sat_s > self.OVERCURRENT_TIME_S:
                self._fault(D.EMCY_OVER_CURRENT, D.ER_CURRENT)
                tq = 0
            self._applied_permille = tq if self.state is D._OE else 0
        else:
            self._applied_permille = 0
            self._sat_s = 0.0
        self._sync_count = count = self._sync_count + 1
        if self._drop_this_sync():
            return
        for every, pack_into, buf, objs, msg in self._tpdo_py:
            if every != 1 and count % every:
                continue
            pack_into(buf, 0, *[self._live[i]() if i in self._live else self._stored(i) for i in objs])
            self._send(msg)

    def _stored(self, key: int):
        """A TPDO's object held as written: the last RPDO's value, else the dictionary's."""
        if key in self._held:
            return self._held[key]
        return self.get(*object_index(key))

    def _drop_this_sync(self) -> bool:
        if self._drop_count > 0:
            self._drop_count -= 1
            return True
        if self._drop_rate > 0.0:
            return self._drop_rng.random() < self._drop_rate
        return False

    def _monitor(self) -> None:
        if self.state is not D._OE:
            return
        pos = self._raw_counts + self._shift
        if self.homed:
            lo, hi = int(self.get(0x607D, 1)), int(self.get(0x607D, 2))
            if lo < hi and not lo <= pos <= hi:
                self._fault(D.EMCY_POSITION_LIMIT, D.ER_PROFILE)
                return
        if self.mode == 6 and abs(pos - self._hold_counts) > int(self.get(0x6065)):
            self._fault(D.EMCY_FOLLOWING_ERROR, D.ER_PROFILE)


def sync_bus(bank: DriveBank, k: int, dt: float, measured, switches, batch) -> None:
    """``DriveBank.sync`` in Python: every drive of bus ``k`` latches, then each answers."""
    drives = [bank.drives[i] for i in bank._port_drives[k]]
    for d in drives:
        d.latch()
    for d in drives:
        d.on_sync(dt, float(measured[d._i]), bool(switches[d._i]))


def _no_rpdos(self, table: dict, drives: list) -> None:
    self.lut[:] = -1                  # every RPDO to Python (OracleDrive.on_rpdo)


def install(monkeypatch) -> None:
    """The plants built from now on run the oracle's SYNC (and receive their RPDOs in Python)."""
    monkeypatch.setattr(plant_module, "BankDrive", OracleDrive)
    monkeypatch.setattr(DriveBank, "sync", sync_bus)
    monkeypatch.setattr(RawReceiver, "route", _no_rpdos)
    monkeypatch.setattr(RawReceiver, "sync_ready", lambda self: False)
