"""Coordinated homing of coupled carriages (docs/CANOPEN.md "Homing a parallel robot").

All carriages translate together along +x (a pure x translation of the platform moves every
carriage by the same amount s), so the reference is q_d = q_start + s, one scalar motion:

1. ``clear``: if a home switch is already on, move -x (at the approach speed) until all are off,
   then one backoff further;
2. ``search``: +x until every switch has risen once: at the approach speed until the first rises,
   then at the search speed;
3. ``backoff``: back to ``backoff_m`` before the first rising edge;
4. ``latch``: +x at the latch speed; at each axis's rising edge the offset is captured as
   switch position - mean of the raw positions of the two samples around the edge
   (error at most latch speed * dt / 2);
5. ``settle``: decelerate to rest; then ``done``.

Travel limits: the first switch edge of the clear and of the search must come within ``range_m``
of the start (1 m: more than ARROW's workspace is long in x, so homing works from any start) and
every other switch within ``max_travel_m`` of that first edge (a rigid robot's switches change within
a few mm of each other).  The approach speed (50 mm/s) is what makes the range usable within
``timeout_s``: 1 m at the search speed of 5 mm/s would take 200 s.  The edges of a fast search are
coarse; the offsets come from the latch pass only.

Pure: no I/O, no clock; ``step`` is called once per cycle with the raw positions and the switches.
"""

from __future__ import annotations

import math

import numpy as np

from arrowd.config.daemon import HomingConfig
from arrowd.states import HomingPhase as P

#: the phases step() compares each cycle, as module globals (a global's lookup is cheaper than a
#: member's on its class)
(_CLEAR, _CLEAR_BACKOFF, _SEARCH, _BACKOFF, _LATCH, _SETTLE, _DONE, _ABORT) = (
    P.CLEAR, P.CLEAR_BACKOFF, P.SEARCH, P.BACKOFF, P.LATCH, P.SETTLE, P.DONE, P.ABORT)

#: progress (0..1) of the phases without a measure of their own
_PROGRESS = {P.IDLE: 0.0, P.CLEAR: 0.03, P.CLEAR_BACKOFF: 0.07, P.BACKOFF: 0.5, P.SETTLE: 0.95,
             P.DONE: 1.0, P.ABORT: 1.0, P.ABORTED: 1.0}


class HomingError(Exception):
    def __init__(self, message: str, drive: int | None = None):
        super().__init__(message)
        self.drive = drive


class CoordinatedHoming:
    def __init__(self, cfg: HomingConfig, switch_positions_m: np.ndarray, dt: float):
        self.cfg = cfg
        self.switch_m = np.asarray(switch_positions_m, dtype=float)
        self.n = self.switch_m.size
        self.dt = dt
        self.phase = P.IDLE
        self.s = self.v = self.a = 0.0
        self.q_start = np.zeros(self.n)
        self.q_d = np.zeros(self.n)
        self.qdot_d = np.zeros(self.n)
        self.qddot_d = np.zeros(self.n)
        self.offsets_m = np.full(self.n, np.nan)
        self._edge_s = np.full(self.n, np.nan)
        self._prev_q = np.zeros(self.n)
        self._t = 0.0
        self._target_s = 0.0
        self._first_s: float | None = None     #: s at the clear phase's first falling switch
        self._rest_t0: float | None = None     #: when ABORT's reference came to rest
        self._window_t0 = 0.0
        self._window_q = np.zeros(self.n)
        # the last cycle's switches as bytes (compared per cycle; an array again only on an edge)
        self._prev_bytes = bytes(self.n)
        self._none_on = bytes(self.n)
        self._n_found = 0                      #: axes whose switch rose in the search
        self._min_edge = self._max_edge = math.nan
        self._n_latched = 0                    #: axes whose offset the latch pass captured

    def write_into(self, q_d: np.ndarray, qdot_d: np.ndarray, qddot_d: np.ndarray) -> None:
        """Keep the reference (q_d, qdot_d, qddot_d) in these arrays (a reference's own buffers,
        so no copy per cycle) instead of its own."""
        self.q_d, self.qdot_d, self.qddot_d = q_d, qdot_d, qddot_d

    @property
    def done(self) -> bool:
        return self.phase == P.DONE

    @property
    def progress(self) -> float:
        ph = self.phase
        if ph is P.SEARCH:
            return 0.1 + 0.4 * float(np.mean(np.isfinite(self._edge_s)))
        if ph is P.LATCH:
            return 0.55 + 0.4 * float(np.mean(np.isfinite(self.offsets_m)))
        return _PROGRESS[ph]

    def start(self, q_raw: np.ndarray, switches: np.ndarray) -> None:
        self.q_start[:] = q_raw
        self.s = self.v = self.a = 0.0
        self._t = 0.0
        self.offsets_m[:] = np.nan
        self._edge_s[:] = np.nan
        switches = np.asarray(switches, dtype=bool)
        self._prev_bytes = switches.tobytes()
        self._prev_q[:] = q_raw
        self._first_s = None
        self._n_found = self._n_latched = 0
        self._min_edge = self._max_edge = math.nan
        self.phase = P.CLEAR if switches.any() else P.SEARCH
        self._update_reference()

    def abort(self) -> None:
        """Decelerate to rest and stop (``stop`` during homing): ``aborted`` once the carriages are
        at rest too (:meth:`_carriages_at_rest`)."""
        if self.phase not in (P.DONE, P.IDLE):
            self.phase = P.ABORT
            self._rest_t0 = None

    def _ramp(self, v_target: float) -> None:
        dv = self.cfg.accel_m_s2 * self.dt
        v_new = min(max(v_target, self.v - dv), self.v + dv)
        self.a = (v_new - self.v) / self.dt
        self.s += 0.5 * (self.v + v_new) * self.dt
        self.v = v_new

    def _toward(self, target: float, v_max: float) -> bool:
        """Trapezoidal approach of s to target; True once there at rest.

        The sampled braking curve can end in a cycle of three steps around the target (|s - target|
        of a dt^2 / 2 to a dt^2, |v| about a dt); it stops on the target once within a dt^2 of it
        below 1.5 a dt (a step of at most 40 nm at a = 1 m/s^2, dt = 200 us).  A window of a dt^2 / 2
        below a dt missed that cycle by rounding: homing crept on for some 60000 cycles."""
        rem = target - self.s
        if abs(rem) < 1e-9 and abs(self.v) < 1e-9:
            self.v = self.a = 0.0
            return True
        a, dt = self.cfg.accel_m_s2, self.dt
        v_cmd = math.copysign(min(v_max, math.sqrt(2.0 * a * abs(rem))), rem)
        self._ramp(v_cmd)
        if abs(target - self.s) <= a * dt ** 2 and abs(self.v) <= 1.5 * a * dt:
            self.s, self.v, self.a = target, 0.0, 0.0
            return True
        return False

    #: a stop during homing is over when the carriages, not only the reference, are at rest: each
    #: moved less than REST_M within REST_WINDOW_S (0.2 mm/s), or MAX_REST_WAIT_S after the reference
    #: stopped (the drives are disabled then, the brakes hold what is left)
    REST_M = 2e-6
    REST_WINDOW_S = 0.01
    MAX_REST_WAIT_S = 1.0

    def _carriages_at_rest(self, q_raw: np.ndarray) -> bool:
        """Called each cycle of ABORT once its reference is at rest; True when the carriages are."""
        if self._rest_t0 is None:
            self._rest_t0 = self._t
            self._window_t0 = self._t
            self._window_q[:] = q_raw
            return False
        if self._t - self._rest_t0 >= self.MAX_REST_WAIT_S:
            return True
        if float(np.max(np.abs(q_raw - self._window_q))) > self.REST_M:
            self._window_t0 = self._t
            self._window_q[:] = q_raw
            return False
        return self._t - self._window_t0 >= self.REST_WINDOW_S

    def _over_travel(self, from_start: float, from_first_edge: float | None) -> str:
        """The limit the clear or the search has travelled past, as words for its error ("" when
        none): ``range_m`` until the phase's first switch edge, ``max_travel_m`` after it."""
        cfg = self.cfg
        if from_first_edge is None:
            return (f"{cfg.range_m * 1e3:.1f} mm of travel (homing.range_m)"
                    if from_start > cfg.range_m else "")
        return (f"{cfg.max_travel_m * 1e3:.1f} mm of travel past the first switch's edge"
                if from_first_edge > cfg.max_travel_m else "")

    def _update_reference(self) -> None:
        np.add(self.q_start, self.s, out=self.q_d)
        self.qdot_d.fill(self.v)
        self.qddot_d.fill(self.a)

    def step(self, q_raw: np.ndarray, switches: np.ndarray) -> None:
        """Advance one cycle.  Raises HomingError (naming the axis) on failure.

        Between switch edges (nearly every cycle) this is scalar work: the switches are compared
        with the last cycle's as bytes, the edges found and latched are counted."""
        cfg = self.cfg
        self._t += self.dt
        if self._t > cfg.timeout_s and self.phase not in (_DONE, _ABORT):
            missing = [i + 1 for i in range(self.n) if not np.isfinite(self.offsets_m[i])]
            raise HomingError(f"homing timed out after {cfg.timeout_s:.1f} s in phase {self.phase}; "
                              f"axes without a latched switch: {missing}", missing[0] if missing else None)
        switches = np.asarray(switches, dtype=bool)
        now = switches.tobytes()
        changed = now != self._prev_bytes
        any_on = now != self._none_on
        prev = np.frombuffer(self._prev_bytes, dtype=bool) if changed else None
        ph = self.phase
        if ph is _CLEAR:
            if any_on:
                if self._first_s is None and changed and (prev & ~switches).any():
                    self._first_s = self.s          # the first switch fell: the others follow soon
                self._ramp(-cfg.approach_speed_m_s)
                what = self._over_travel(-self.s, None if self._first_s is None else self._first_s - self.s)
                if what:
                    i = int(np.argmax(switches))
                    raise HomingError(f"axis {i + 1}: home switch still on after {what} in -x", i + 1)
            else:
                self._target_s = self.s - cfg.backoff_m
                self.phase = _CLEAR_BACKOFF
        elif ph is _CLEAR_BACKOFF:
            if self._toward(self._target_s, cfg.search_speed_m_s):
                self.phase = _SEARCH
        elif ph is _SEARCH:
            if changed:
                new = switches & ~prev & ~np.isfinite(self._edge_s)
                if new.any():
                    self._edge_s[new] = self.s
                    found = np.isfinite(self._edge_s)
                    self._n_found = int(np.count_nonzero(found))
                    self._min_edge = float(np.min(self._edge_s[found]))
                    self._max_edge = float(np.max(self._edge_s[found]))
            if self._n_found == self.n:
                self._target_s = self._min_edge - cfg.backoff_m
                self.phase = _BACKOFF
            else:
                first = self._n_found > 0
                self._ramp(cfg.search_speed_m_s if first else cfg.approach_speed_m_s)
                what = self._over_travel(self.s, self.s - self._min_edge if first else None)
                if what:
                    missing = [i + 1 for i in range(self.n) if not np.isfinite(self._edge_s[i])]
                    raise HomingError(f"axis {missing[0]}: no home switch found within {what} (axes "
                                      f"without a switch: {missing})", missing[0])
        elif ph is _BACKOFF:
            if self._toward(self._target_s, cfg.search_speed_m_s) and not any_on:
                self.phase = _LATCH
        elif ph is _LATCH:
            if changed:
                new = switches & ~prev & ~np.isfinite(self.offsets_m)
                if new.any():
                    mid = 0.5 * (q_raw + self._prev_q)
                    self.offsets_m[new] = self.switch_m[new] - mid[new]
                    self._n_latched = int(np.count_nonzero(np.isfinite(self.offsets_m)))
            if self._n_latched == self.n:
                self.phase = _SETTLE
            else:
                self._ramp(cfg.latch_speed_m_s)
                if self.s > self._max_edge + 2.0 * cfg.backoff_m + 0.001:
                    missing = [i + 1 for i in range(self.n) if not np.isfinite(self.offsets_m[i])]
                    raise HomingError(f"axis {missing[0]}: home switch did not rise again during the "
                                      f"slow latch pass (axes: {missing})", missing[0])
        if self.phase in (_SETTLE, _ABORT):
            self._ramp(0.0)
            if self.v == 0.0:
                self.a = 0.0
                if self.phase == _SETTLE:
                    self.phase = _DONE
                elif self._carriages_at_rest(q_raw):
                    self.phase = P.ABORTED
        self._prev_bytes = now
        self._prev_q[:] = q_raw
        self._update_reference()
