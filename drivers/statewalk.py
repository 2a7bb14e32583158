"""CiA 402 state walks and homing on the current position, outside the daemon's cycle (blocking).

:class:`StateWalker` runs mini cycles (SYNC, feedback, RPDOs: a callable the master provides) and
picks each drive's controlword from :func:`drivers.cia402.transition` until the chosen drives
report the target state.  The controlword tables and statusword masks are :mod:`drivers.cia402`'s.
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from drivers.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_HOMING_START,
    SW_HOMING_ATTAINED,
    SW_HOMING_ERROR,
    TARGETS,
    State,
    decode_statusword,
    transition,
)
from drivers.configuration import MODE_CST, MODE_HOMING
from drivers.errors import DriveError, DriveTimeoutError
from drivers.settings import DriveSettings


class StateWalker:
    """State walks of ``drives``.

    :param mini_cycle: one SYNC / feedback / RPDO round with these controlwords (zero force);
        returns the feedback (``statusword``, ``fresh``).
    :param last_cw: the controlwords last sent (read: the first round repeats them).
    :param write_object: ``(drive, index, subindex, value)`` by SDO.
    """

    def __init__(self, drives: Sequence[DriveSettings], mini_cycle: Callable[[np.ndarray], object],
                 last_cw: np.ndarray, write_object: Callable[[int, int, int, int], None]):
        self.drives = tuple(drives)
        self.n = len(drives)
        self.mini_cycle = mini_cycle
        self.last_cw = last_cw
        self.write_object = write_object

    def run_to(self, target: State, drives: Sequence[int] | None, timeout_s: float) -> list[State]:
        """Drive the chosen drives (None: all) to ``target``; the others hold their state (or go
        to SWITCH ON DISABLED from a state that is no target).  Returns every drive's state.

        :raises DriveTimeoutError: naming the first drive that did not get there and its state.
        """
        chosen = set(range(self.n) if drives is None else drives)
        deadline = time.monotonic() + timeout_s
        cw = self.last_cw.astype(np.uint16)     # first cycle: repeat what was last sent
        fb = self.mini_cycle(cw)
        while True:
            states = [decode_statusword(int(s)) for s in fb.statusword]
            if all(states[i] is target for i in chosen) and all(fb.fresh[i] for i in chosen):
                return states
            if time.monotonic() > deadline:
                i = next(i for i in sorted(chosen) if states[i] is not target or not fb.fresh[i])
                d = self.drives[i]
                why = "" if fb.fresh[i] else " (no TPDO this cycle)"
                raise DriveTimeoutError(d.node_id, f"drive {d.name} stuck in {states[i]} on the way to "
                                        f"{target} after {timeout_s:g} s{why}", state=states[i])
            for i in range(self.n):
                s = states[i]
                aim = target if i in chosen else (s if s in TARGETS else State.SWITCH_ON_DISABLED)
                c = transition(s, aim)
                if c & CW_FAULT_RESET and self.last_cw[i] & CW_FAULT_RESET:
                    c = CW_DISABLE_VOLTAGE       # bit 7 low once: the reset acts on the edge
                cw[i] = c
            fb = self.mini_cycle(cw)

    def home_on_current_position(self, positions_m: Sequence[float], drives: Sequence[int] | None,
                                 method: int, timeout_s: float) -> None:
        """Homing method 35/37 on drives in OPERATION ENABLED: 0x607C = ``positions_m[i]`` in counts,
        0x6098 = method, 0x6060 = 6 by SDO, controlword bit 4 up until statusword bit 12 (homing
        attained), then back to mode 10.

        :raises ValueError: a method other than 35 or 37.
        :raises DriveError: on statusword bit 13 (homing error); DriveTimeoutError on no answer.
        """
        if method not in (35, 37):
            raise ValueError(f"homing on the current position is method 35 or 37, got {method}")
        chosen = list(range(self.n) if drives is None else drives)
        for i in chosen:
            self.write_object(i, 0x607C, 0, self.drives[i].counts(positions_m[i]))
            self.write_object(i, 0x6098, 0, method)
            self.write_object(i, 0x6060, 0, MODE_HOMING)
        hold = np.full(self.n, CW_ENABLE_OPERATION, dtype=np.uint16)
        self.mini_cycle(hold)                    # bit 4 low first: homing starts on its rising edge
        start = hold.copy()
        start[chosen] |= CW_HOMING_START
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                fb = self.mini_cycle(start)
                sw = fb.statusword
                for i in chosen:
                    if fb.fresh[i] and sw[i] & SW_HOMING_ERROR:
                        raise DriveError(self.drives[i].node_id, f"homing method {method} failed "
                                         f"(statusword 0x{int(sw[i]):04X})")
                if all(fb.fresh[i] and sw[i] & SW_HOMING_ATTAINED for i in chosen):
                    break
                if time.monotonic() > deadline:
                    i = next(i for i in chosen if not sw[i] & SW_HOMING_ATTAINED)
                    st = decode_statusword(int(sw[i]))
                    raise DriveTimeoutError(self.drives[i].node_id, f"homing not attained in "
                                            f"{timeout_s:g} s (state {st}, statusword "
                                            f"0x{int(sw[i]):04X})", state=st)
        finally:
            self.mini_cycle(hold)
            for i in chosen:
                self.write_object(i, 0x6060, 0, MODE_CST)
