"""Simulated CiA 402 linear-motor drives built from ``config/arrow-drive.eds``: all but the SYNC.

Each :class:`SimDrive` is a CANopen slave: its object dictionary, SDO server and PDO mapping are
:class:`sim_plant.drive_objects.DriveObjects` (canopen's ``LocalNode``); NMT (boot-up,
start/stop/pre-operational/reset), the heartbeat producer and the consumer of the master's
heartbeat (0x1016, reaction 0x6007), EMCY, the CiA 402 state machine of a controlword written by
SDO, cyclic synchronous torque (mode 10) and homing on the current position (mode 6, methods
35/37) are written here, driven by frames handed in by :class:`sim_plant.plant.SimPlant` (no
threads).  What a drive does at a SYNC (the RPDOs latched and applied, the monitors, the position,
the TPDOs) is the drive bank's kernel (:mod:`sim_plant.drive_kernels`, on the state of
:class:`sim_plant.drivebank.BankDrive`: this class with its cyclic attributes in the bank's arrays).

Timing: an RPDO received between two SYNCs is latched at the next SYNC and applied then; TPDOs sample
the state at the SYNC. A drive that is not in OPERATION ENABLED in mode 10 holds its carriage with
its brake (:attr:`SimDrive.braked`). Faults: over-current (force saturated at 0x6072 for
``OVERCURRENT_TIME_S``), following error (carriage pushed more than 0x6065 off the held position
in homing mode), software position limit (0x607D, once homed), lost master heartbeat (0x1016:01,
then 0x6007: none, fault, disable voltage or quick stop).  Injected faults (``sim_plant.faults``):
:meth:`SimDrive.inject_emcy`, ``heartbeat_silent``, :meth:`SimDrive.drop_tpdos`,
:meth:`SimDrive.freeze_position`, :meth:`SimDrive.jump_position`, :meth:`SimDrive.silence_sdo`, :meth:`SimDrive.mute`
(its bus off), ``switch_dead``; :meth:`SimDrive.clear_faults` undoes them.
"""

from __future__ import annotations

import logging
import math
import struct
from typing import Callable

import can

from drivers.cia402 import State
from drivers.settings import DriveSettings
from sim_plant.drive_objects import DriveObjects

log = logging.getLogger(__name__)

_SW = {
    State.NOT_READY_TO_SWITCH_ON: 0x00, State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x31, State.SWITCHED_ON: 0x33, State.OPERATION_ENABLED: 0x37,
    State.QUICK_STOP_ACTIVE: 0x17, State.FAULT_REACTION_ACTIVE: 0x1F, State.FAULT: 0x08,
}

NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F

# the states as module constants: an Enum class attribute's lookup is several times a global's
_NRTSO, _SOD, _RTSO, _SO = (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED,
                            State.READY_TO_SWITCH_ON, State.SWITCHED_ON)
_OE, _QS, _FRA, _FAULT = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE,
                          State.FAULT)

EMCY_OVER_CURRENT = 0x2310
EMCY_HEARTBEAT = 0x8130
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_POSITION_LIMIT = 0x8612

ER_GENERIC, ER_CURRENT, ER_COMMUNICATION, ER_PROFILE = 0x01, 0x02, 0x10, 0x20


def _drop(msg) -> None:
    """What a muted drive sends with."""


class SimDrive(DriveObjects):
    """One simulated drive. ``settings`` gives its node-ID and physics (encoder resolution, sign).

    ``send`` is where its frames go (a python-can bus's ``send``, a raw bus's batch): boot-up,
    heartbeat, SDO responses, EMCYs, and on a python-can bus the bank's TPDOs.
    """

    OVERCURRENT_TIME_S = 0.5      # seconds of saturation at 0x6072 before an over-current fault

    def __init__(self, settings: DriveSettings, eds: str, send: Callable[[can.Message], None],
                 fd: bool = False):
        super().__init__(settings, eds, send, fd=fd)
        self.nmt_state = NMT_BOOT
        # injected faults (sim_plant.faults): they survive an NMT reset, as a broken part would
        self.heartbeat_silent = False
        self.sdo_silent = False
        self.sdo_unanswered = False        # an SDO request went unanswered (sdo_silent)
        self._sdo_answers_left = 0         # answers before sdo_silent holds (silence_sdo)
        self.switch_dead = False
        self.muted = False
        self._drop_count = 0           # SYNCs whose TPDOs are dropped, from the next one on
        self._drop_rate = 0.0          # or the probability of each SYNC's, drawn from
        self._drop_rng = None          # this generator (a random.Random)
        self._frozen_counts: int | None = None
        self._shift_at_freeze = 0
        self._jumped = 0               # counts added by encoder jumps
        self._reset_application()

    # ------------------------------------------------------------------ live values
    @property
    def statusword(self) -> int:
        state = self.state
        if state is not self._sw_state:                # Enum hashing is slow: one lookup per change
            self._sw_state, self._sw_base = state, _SW[state] | 0x0200
        sw = self._sw_base
        if self.mode == 6 and state is _OE:
            if self._homing == 1:
                sw |= 0x1400                 # homing attained, target reached
            elif self._homing == -1:
                sw |= 0x2000                 # homing error
        return sw

    @property
    def position_counts(self) -> int:
        return self._raw_counts + self._shift

    @property
    def braked(self) -> bool:
        return not (self.state is _OE and self.mode == 10)

    @property
    def force_n(self) -> float:
        """The force the drive applies to its carriage along the joint axis, N."""
        return self._applied_permille * self._rated_n * 1e-3 * self.settings.direction

    def _reset_application(self) -> None:
        self.state = State.SWITCH_ON_DISABLED
        self.mode = int(self.get(0x6060))
        self.controlword = 0
        self.controlword_sdo = 0
        self.target_torque = 0
        self._applied_permille = 0
        self._raw_counts = 0
        self._prev_counts = 0
        self._velocity = 0
        self._shift = 0
        self.homed = False
        self._homing = 0
        self._hold_counts = 0
        self._sat_s = 0.0
        self.error_code = 0
        self.error_register = 0
        self.inputs = 0
        self._sw_state, self._sw_base = None, 0
        self._sync_count = 0
        self._rpdo: dict[int, tuple] = {}
        self._tpdo: list[tuple] = []
        self._counts_per_m = self.settings.counts_per_m * self.settings.direction
        if self.on_pdo_change is not None:
            self.on_pdo_change()
        self._rated_n = float(self.get(0x6076)) * 1e-3
        self._max_permille = int(self.get(0x6072))
        self._master_id, self._master_timeout_s = 0, 0.0
        self._master_seen = None
        self._hb_period_s = int(self.get(0x1017)) * 1e-3
        self._hb_next = 0.0
        self._live = {
            0x6041: lambda: self.statusword, 0x6064: lambda: self.position_counts,
            0x606C: lambda: self._velocity, 0x6077: lambda: self._applied_permille,
            0x60FD: lambda: self.inputs, 0x6061: lambda: self.mode, 0x1001: lambda: self.error_register,
            0x603F: lambda: self.error_code, 0x6040: lambda: self.controlword,
        }

    # ------------------------------------------------------------------ NMT
    def boot(self, now: float) -> None:
        """Power-on or NMT reset: boot-up message, PRE-OPERATIONAL."""
        if self.sdo_unanswered:          # the master gave up the configuration it was waiting in
            log.info("node %d: reset with its SDO request unanswered: PRE-OPERATIONAL",
                     self.node_id)
            self.sdo_unanswered = False
        self.nmt_state = NMT_PRE_OPERATIONAL
        self._send(can.Message(arbitration_id=0x700 + self.node_id, data=b"\x00", is_extended_id=False))
        self._hb_next = now + self._hb_period_s

    def on_nmt(self, data: bytes, now: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        if cmd == 0x01 and self.nmt_state in (NMT_PRE_OPERATIONAL, NMT_STOPPED):
            self._compile_pdos()
            self.nmt_state = NMT_OPERATIONAL
        elif cmd == 0x02:
            self.nmt_state = NMT_STOPPED
        elif cmd == 0x80:
            self.nmt_state = NMT_PRE_OPERATIONAL
        elif cmd == 0x81:
            self.node.data_store.clear()
            self._param_cache.clear()
            self._reset_application()
            self.boot(now)
        elif cmd == 0x82:
            for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.node.data_store[index]
            self._param_cache.clear()
            self._master_id, self._master_timeout_s = 0, 0.0
            self._hb_period_s = int(self.get(0x1017)) * 1e-3
            self.boot(now)

    # ------------------------------------------------------------------ frames
    def on_sdo(self, data: bytes) -> None:
        if self.nmt_state not in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            return
        if self.sdo_silent:
            if self._sdo_answers_left <= 0:
                if not self.sdo_unanswered:
                    # said once: the master now waits for this answer (a test's sign that the
                    # daemon is inside the drives' boot or configuration, held by this fault)
                    log.info("node %d: an SDO request left unanswered (sdo_silent)", self.node_id)
                    self.sdo_unanswered = True
                return
            self._sdo_answers_left -= 1
        self.node.sdo.on_request(0x600 + self.node_id, data, 0.0)

    def handles_rpdo(self, cob: int) -> bool:
        return cob in self._rpdo

    def rpdo_cobs(self) -> list[int]:
        """The COB-IDs of the RPDOs mapped at the last NMT start."""
        return list(self._rpdo)

    def next_deadline(self) -> float:
        """When :meth:`tick` next has work (heartbeat due, master heartbeat timeout), or inf."""
        if self.nmt_state == NMT_BOOT:
            return math.inf
        t = self._hb_next if self._hb_period_s > 0 else math.inf
        if self._master_timeout_s > 0 and self._master_seen is not None:
            t = min(t, self._master_seen + self._master_timeout_s)
        return t

    def on_master_heartbeat(self, now: float) -> None:
        self._master_seen = now

    # ------------------------------------------------------------------ injected faults
    def inject_emcy(self, code: int) -> None:
        """A drive fault: FAULT, with its EMCY (the error register from the code's class)."""
        register = {0x2: ER_CURRENT, 0x3: 0x04, 0x4: 0x08, 0x8: ER_COMMUNICATION}.get(code >> 12, 0)
        self._fault(code, register)

    def drop_tpdos(self, count: int = 0, rate: float = 0.0, rng=None) -> None:
        """Leave the next ``count`` SYNCs unanswered, or each SYNC with probability ``rate`` drawn
        from ``rng`` (a ``random.Random``: a run is reproducible from its seed)."""
        self._drop_count, self._drop_rate, self._drop_rng = int(count), float(rate), rng

    def silence_sdo(self, after: int = 0) -> None:
        """SDO requests go unanswered from now on, after ``after`` more answers."""
        self.sdo_silent = True
        self._sdo_answers_left = int(after)

    def freeze_position(self) -> None:
        """The encoder reads its present value from now on."""
        self._frozen_counts = self._raw_counts + self._shift
        self._shift_at_freeze = self._shift

    def jump_position(self, metres: float) -> None:
        """The encoder reading jumps by ``metres`` (in the drive's direction of the joint axis)."""
        counts = int(round(metres * self._counts_per_m))
        self._shift += counts
        self._jumped += counts
        if self._frozen_counts is not None:
            self._frozen_counts += counts

    def mute(self, muted: bool = True) -> None:
        """Nothing this drive sends reaches the bus (its bus is off), or again from now on."""
        self.muted = muted
        if muted:
            if not hasattr(self, "_unmuted"):
                self._unmuted = self._send
            self._send = self.node.sdo.network._send = _drop
        elif hasattr(self, "_unmuted"):
            self._send = self.node.sdo.network._send = self._unmuted
            del self._unmuted

    def clear_faults(self) -> None:
        """Every injected fault of this drive undone (a latched FAULT stays until its reset)."""
        self.heartbeat_silent = self.sdo_silent = self.switch_dead = False
        if self._frozen_counts is not None:
            self._shift = self._shift_at_freeze + self._jumped
        self._shift -= self._jumped
        self._jumped = 0
        self._drop_count, self._drop_rate, self._drop_rng = 0, 0.0, None
        self._frozen_counts = None

    def tick(self, now: float) -> None:
        """Heartbeat producer and the watch on the master's heartbeat."""
        if self.nmt_state == NMT_BOOT:
            return
        if self._hb_period_s > 0 and now >= self._hb_next:
            self._hb_next = max(self._hb_next + self._hb_period_s, now)
            if not self.heartbeat_silent:
                self._send(can.Message(arbitration_id=0x700 + self.node_id, data=bytes([self.nmt_state]),
                                       is_extended_id=False))
        if self._master_timeout_s > 0 and self._master_seen is not None \
                and now - self._master_seen > self._master_timeout_s:
            self._master_seen = None               # re-armed by the next heartbeat
            self.error_register |= ER_COMMUNICATION | ER_GENERIC
            self._emcy(EMCY_HEARTBEAT)
            option = int(self.get(0x6007))
            if option == 1:
                self._fault(EMCY_HEARTBEAT, ER_COMMUNICATION, emcy=False)
            elif option == 2 and self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                self.state = State.SWITCH_ON_DISABLED
            elif option == 3:
                if self.state is State.OPERATION_ENABLED:
                    self.state = State.QUICK_STOP_ACTIVE
                elif self.state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
                    self.state = State.SWITCH_ON_DISABLED

    # ------------------------------------------------------------------ CiA 402
    def _request_mode(self, mode: int) -> bool:
        """Modes of operation 0x6060 = ``mode`` by SDO: a mode the drive announces in 0x6502 (6
        homing, bit 5; 10 CST, bit 9) becomes its mode, a new one with the homing reset and the
        position held where it is; any other is refused (False: the download's abort), the mode
        kept.  An RPDO's 0x6060 is the same rule in the SYNC's kernel
        (``sim_plant.drive_kernels.request_mode``), held to this one by tests/test_drive_bank.py."""
        modes = int(self.get(0x6502))
        if not (mode == 6 and modes >> 5 & 1 or mode == 10 and modes >> 9 & 1):
            return False
        if mode != self.mode:
            self.mode = mode
            self._homing = 0
            self._hold_counts = self.position_counts
        return True

    def _apply_controlword(self, cw: int) -> None:
        edge_reset = bool(cw & 0x80) and not self.controlword & 0x80
        edge_homing = bool(cw & 0x10) and not self.controlword & 0x10
        self.controlword = cw
        s = self.state
        if s is _FAULT:
            if edge_reset:
                self.state = _SOD
                self.error_code = 0
                self.error_register = 0
                self._sat_s = 0.0
                self._emcy(0x0000)
            return
        if s in (_FRA, _NRTSO):
            return
        if cw & 0x02 == 0:                                   # disable voltage
            self.state = _SOD
        elif cw & 0x06 == 0x02:                              # quick stop
            if s is _OE:
                self.state = _QS if self.get(0x605A) != 0 else _SOD
            elif s in (_RTSO, _SO):
                self.state = _SOD
        elif cw & 0x87 == 0x06:                              # shutdown
            if s in (_SOD, _SO, _OE):
                self.state = _RTSO
        elif cw & 0x8F == 0x07:                              # switch on / disable operation
            if s in (_RTSO, _OE):
                self.state = _SO
        elif cw & 0x8F == 0x0F:                              # enable operation
            if s is _RTSO:
                self.state = _SO
            elif s is _SO:
                self.state = _OE
                self._hold_counts = self.position_counts
            elif s is _QS and 5 <= self.get(0x605A) <= 8:
                self.state = _OE
        if self.state is _OE and self.mode == 6 and edge_homing:
            method = int(self.get(0x6098))
            if method in (35, 37):
                self._shift = int(self.get(0x607C)) - self._raw_counts
                self._hold_counts = self.position_counts
                self.homed = True
                self._homing = 1
            else:
                self._homing = -1

    def _fault(self, code: int, register: int, emcy: bool = True) -> None:
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.state = State.FAULT_REACTION_ACTIVE
        self._applied_permille = 0
        self.error_code = code
        self.error_register |= register | ER_GENERIC
        if emcy:
            self._emcy(code)

    def _emcy(self, code: int) -> None:
        data = struct.pack("<HB5x", code, self.error_register if code else 0)
        self._send(can.Message(arbitration_id=0x080 + self.node_id, data=data, is_extended_id=False))
