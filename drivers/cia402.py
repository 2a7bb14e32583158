"""CiA 402 device control: states, statusword decoding, controlword commands.

The state machine lives in the drive; the master only reads the statusword (0x6041) and writes the
controlword (0x6040). :func:`transition` is pure: from the state the drive reports and the state we
want, the controlword to send now. Calling it every cycle walks the drive there one transition at a
time.
"""

from __future__ import annotations

from enum import Enum


class State(Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"

    def __str__(self) -> str:
        return self.value


#: statusword (mask, value) per state (CiA 402 / docs/CANOPEN.md)
STATUSWORD_PATTERNS: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

# statusword bits
SW_READY_TO_SWITCH_ON = 0x0001
SW_SWITCHED_ON = 0x0002
SW_OPERATION_ENABLED = 0x0004
SW_FAULT = 0x0008
SW_VOLTAGE_ENABLED = 0x0010
SW_QUICK_STOP = 0x0020          # 0 = quick stop active
SW_SWITCH_ON_DISABLED = 0x0040
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800
SW_HOMING_ATTAINED = 0x1000     # mode 6 (homing)
SW_HOMING_ERROR = 0x2000        # mode 6

# controlword commands (0x6040)
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07             # also "disable operation" from OPERATION ENABLED
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80           # acts on the rising edge of bit 7
CW_HOMING_START = 0x10          # mode 6: bit 4 rising edge starts homing

#: the states :func:`transition` can aim for
TARGETS = (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
           State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)


def decode_statusword(statusword: int) -> State:
    """The 402 state a statusword reports (unknown bit patterns read as NOT READY TO SWITCH ON)."""
    for mask, value, state in STATUSWORD_PATTERNS:
        if statusword & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON


_S = State
_HOLD = {
    _S.SWITCH_ON_DISABLED: CW_DISABLE_VOLTAGE,
    _S.READY_TO_SWITCH_ON: CW_SHUTDOWN,
    _S.SWITCHED_ON: CW_SWITCH_ON,
    _S.OPERATION_ENABLED: CW_ENABLE_OPERATION,
    _S.QUICK_STOP_ACTIVE: CW_QUICK_STOP,
}

#: (state, target) -> controlword; pairs not listed fall back to the rules in transition()
_TABLE: dict[tuple[State, State], int] = {
    (_S.SWITCH_ON_DISABLED, _S.READY_TO_SWITCH_ON): CW_SHUTDOWN,       # 2
    (_S.SWITCH_ON_DISABLED, _S.SWITCHED_ON): CW_SHUTDOWN,              # 2
    (_S.SWITCH_ON_DISABLED, _S.OPERATION_ENABLED): CW_SHUTDOWN,        # 2
    (_S.SWITCH_ON_DISABLED, _S.QUICK_STOP_ACTIVE): CW_DISABLE_VOLTAGE,  # cannot get there: stay
    (_S.READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED): CW_DISABLE_VOLTAGE,  # 7
    (_S.READY_TO_SWITCH_ON, _S.SWITCHED_ON): CW_SWITCH_ON,               # 3
    (_S.READY_TO_SWITCH_ON, _S.OPERATION_ENABLED): CW_ENABLE_OPERATION,  # 3 then 4
    (_S.READY_TO_SWITCH_ON, _S.QUICK_STOP_ACTIVE): CW_QUICK_STOP,        # 7 (to SWITCH ON DISABLED)
    (_S.SWITCHED_ON, _S.SWITCH_ON_DISABLED): CW_DISABLE_VOLTAGE,         # 10
    (_S.SWITCHED_ON, _S.READY_TO_SWITCH_ON): CW_SHUTDOWN,                # 6
    (_S.SWITCHED_ON, _S.OPERATION_ENABLED): CW_ENABLE_OPERATION,         # 4
    (_S.SWITCHED_ON, _S.QUICK_STOP_ACTIVE): CW_QUICK_STOP,               # 10 (to SWITCH ON DISABLED)
    (_S.OPERATION_ENABLED, _S.SWITCH_ON_DISABLED): CW_DISABLE_VOLTAGE,   # 9
    (_S.OPERATION_ENABLED, _S.READY_TO_SWITCH_ON): CW_SHUTDOWN,          # 8
    (_S.OPERATION_ENABLED, _S.SWITCHED_ON): CW_SWITCH_ON,                # 5
    (_S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE): CW_QUICK_STOP,         # 11
    (_S.QUICK_STOP_ACTIVE, _S.SWITCH_ON_DISABLED): CW_DISABLE_VOLTAGE,   # 12
    (_S.QUICK_STOP_ACTIVE, _S.READY_TO_SWITCH_ON): CW_DISABLE_VOLTAGE,   # 12, then up
    (_S.QUICK_STOP_ACTIVE, _S.SWITCHED_ON): CW_DISABLE_VOLTAGE,          # 12, then up
    (_S.QUICK_STOP_ACTIVE, _S.OPERATION_ENABLED): CW_DISABLE_VOLTAGE,    # 12, then up (16 is optional)
}


def transition(state: State, target: State) -> int:
    """The controlword that moves a drive in ``state`` one step toward ``target``.

    In FAULT the answer is fault reset (0x80): the drive acts on its rising edge, so a caller that
    sent 0x80 last cycle must send a controlword without bit 7 once before repeating it
    (:class:`drivers.master.Master` does). NOT READY TO SWITCH ON and FAULT REACTION ACTIVE pass by
    themselves; the answer there is disable voltage.

    :raises ValueError: if ``target`` is not one of :data:`TARGETS`.
    """
    if target not in _HOLD:
        raise ValueError(f"cannot aim a drive at {target}; targets are {', '.join(map(str, TARGETS))}")
    if state is target:
        return _HOLD[target]
    if state is State.FAULT:
        return CW_FAULT_RESET
    if state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
        return CW_DISABLE_VOLTAGE
    return _TABLE[(state, target)]
