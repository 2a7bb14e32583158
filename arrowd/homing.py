"""Coordinated homing of coupled carriages, from any pose of the workspace (docs/CANOPEN.md
"Homing a parallel robot", docs/real-cell.md "First homing").

All carriages translate together along x: a pure x translation of the platform moves every
carriage by the same amount s whatever the pose, which is unknown until the offsets are.  The
reference is q_d = q_start + s, one scalar motion:

1. ``clear``: if a home switch is already on, move -x (at the approach speed) until all are off,
   then one backoff further (at the search speed);
2. ``search``: +x at the approach speed until every switch has risen once (coarse edges);
3. ``backoff``: back to ``backoff_m`` before the first rising edge;
4. ``latch``: +x at the latch speed across the edges; to an edge more than a backoff beyond the
   last one latched the carriages first move on (at the approach speed, to rest ``backoff_m``
   before it).  At each axis's rising edge the offset is captured as switch position - mean of
   the raw positions of the two samples around the edge (error at most latch speed * dt / 2);
5. ``settle``: decelerate to rest; then ``done``.

Where the search may go is the robot's geometry (:mod:`arrowd.homing_geometry`, from the model,
the workspace and the rail travel): over the workspace's (y, z, theta), carriage i's switch edge lies at
a platform x within a window, and two axes' edges lie within a window of each other.  The switches
at the start, and each edge found, narrow where the platform is and where every edge still missing
can come.  The clear and the search stop with a :class:`HomingError` naming the axis when its
switch has not changed where the geometry says it must (a dead switch, or one not at
``robot.home_switch_m``), or when going on could take the platform out of the workspace's x range or
a carriage past its rail travel (no safe search exists from there).  ``homing.range_m`` (travel to a
phase's first edge) and ``homing.max_travel_m`` (after it), when set, are tighter caps.  The edges of
the fast search are coarse; the offsets come from the latch pass only.

Pure: no I/O, no clock; ``step`` is called once per cycle with the raw positions and the switches.
"""

from __future__ import annotations

import math

import numpy as np

from arrowd.config.daemon import HomingConfig
from arrowd.homing_geometry import SearchGeometry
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
    """The sequence of the module's text.  ``geometry``
    (:func:`arrowd.homing_geometry.search_geometry`) bounds the clear and the search; without it
    only ``homing.range_m``, ``homing.max_travel_m`` (when set) and ``homing.timeout_s`` do."""

    def __init__(self, cfg: HomingConfig, switch_positions_m: np.ndarray, dt: float,
                 geometry: SearchGeometry | None = None):
        self.cfg = cfg
        self.switch_m = np.asarray(switch_positions_m, dtype=float)
        self.n = self.switch_m.size
        self.dt = dt
        self.geometry = geometry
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
        self._transit = False                  #: the latch pass moving on to its next edge
        self._latch_end = math.inf             #: s past which the next edge is missing
        self._phase_s0 = 0.0                   #: s where the clear or the search began
        # what the switches have said (with a geometry): the platform's x at s = 0 is within
        # [_xs_lo, _xs_hi], axis i's edge within s in [_win_lo[i], _win_hi[i]]
        self._xs_lo = self._xs_hi = 0.0
        self._win_lo = np.full(self.n, -math.inf)
        self._win_hi = np.full(self.n, math.inf)
        self._seen = np.zeros(self.n, dtype=bool)   #: axes whose edge narrowed the windows
        self._limit = math.inf                 #: s the clear (below) or the search (above) must not pass
        self._limit_axis = 0
        self._limit_region = False             #: the limit is the platform's x range, not a window
        self._error: HomingError | None = None  #: found at the start, raised by the first step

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
        """Begin at rest at ``q_raw``; a start no safe search exists from is raised by the first
        :meth:`step` (as a failure of the sequence, in the cycle's reference phase)."""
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
        self._transit = False
        self._phase_s0 = 0.0
        self._seen[:] = False
        self._error = None
        self.phase = P.CLEAR if switches.any() else P.SEARCH
        if self.geometry is not None:
            self._error = self._begin_windows(switches)
        self._set_limit(switches)
        self._update_reference()

    def abort(self) -> None:
        """Decelerate to rest and stop (``stop`` during homing): ``aborted`` once the carriages are
        at rest too (:meth:`_carriages_at_rest`)."""
        if self.phase not in (P.DONE, P.IDLE):
            self.phase = P.ABORT
            self._rest_t0 = None

    # ------------------------------------------------------------------ where the edges can be
    def _begin_windows(self, on: np.ndarray) -> HomingError | None:
        """The platform's x at the start from the switches (an axis on: beyond the lowest x its edge
        has; off: below the highest), and each edge's window of s; the error when they disagree."""
        g = self.geometry
        lo, hi = g.x_lo, g.x_hi
        i_on = j_off = None
        if on.any():
            i_on = int(np.flatnonzero(on)[np.argmax(g.edge_lo[on])])
            lo = max(lo, float(g.edge_lo[i_on]))
        if not on.all():
            j_off = int(np.flatnonzero(~on)[np.argmin(g.edge_hi[~on])])
            hi = min(hi, float(g.edge_hi[j_off]))
        self._xs_lo, self._xs_hi = lo, hi
        np.subtract(g.edge_lo, hi, out=self._win_lo)
        np.subtract(g.edge_hi, lo, out=self._win_hi)
        if lo <= hi:
            return None
        if i_on is not None and j_off is not None and lo == g.edge_lo[i_on] and hi == g.edge_hi[j_off]:
            why = (f"axis {i_on + 1}'s switch is on, which it is only with the platform at x above "
                   f"{lo:.3f} m, and axis {j_off + 1}'s off, only below {hi:.3f} m")
        elif i_on is not None and lo == g.edge_lo[i_on]:
            why = (f"axis {i_on + 1}'s switch is on, which it is only with the platform at x above "
                   f"{lo:.3f} m, beyond {g.x_hi_why}")
        else:
            j = j_off if j_off is not None else 0
            why = (f"axis {j + 1}'s switch is off, which it is only with the platform at x below "
                   f"{hi:.3f} m, beyond {g.x_lo_why}")
        axis = i_on if i_on is not None else j_off
        return HomingError(f"axis {axis + 1}: no safe search: the home switches fit no pose of the "
                           f"workspace ({why}): a faulty switch, or the platform outside the "
                           f"workspace", axis + 1)

    def _learn(self, edges: np.ndarray) -> None:
        """Axes ``edges`` changed at this s: where the platform is and where every other edge can
        be, narrowed."""
        g, s = self.geometry, self.s
        for j in np.flatnonzero(edges):
            self._xs_lo = max(self._xs_lo, float(g.edge_lo[j]) - s)
            self._xs_hi = min(self._xs_hi, float(g.edge_hi[j]) - s)
            np.maximum(self._win_lo, g.gap_lo[:, j] + s, out=self._win_lo)
            np.minimum(self._win_hi, g.gap_hi[:, j] + s, out=self._win_hi)
        np.maximum(self._win_lo, g.edge_lo - self._xs_hi, out=self._win_lo)
        np.minimum(self._win_hi, g.edge_hi - self._xs_lo, out=self._win_hi)
        self._seen |= edges

    def _set_limit(self, switches: np.ndarray) -> None:
        """The s the clear (every switch still on must fall above it) or the search (every switch
        not yet risen must rise below it) must not pass, and whose it is.  The platform's x range
        bounds it too where no switch still on (clear) or off (search) already keeps the platform
        inside it (a switch off means the platform is below the highest x its edge has)."""
        g = self.geometry
        self._limit_region = False
        self._limit = -math.inf if self.phase is _CLEAR else math.inf
        if g is None:
            return
        brake = self.cfg.approach_speed_m_s ** 2 / (2.0 * self.cfg.accel_m_s2)
        if self.phase is _CLEAR:
            on = np.flatnonzero(switches)
            if on.size == 0:
                self._limit = -math.inf
                return
            k = int(on[np.argmax(self._win_lo[on])])
            self._limit, self._limit_axis = float(self._win_lo[k]), k
            if float(np.max(g.edge_lo[on])) < g.x_lo + brake:
                region = g.x_lo + brake - self._xs_lo
                if region > self._limit:
                    self._limit, self._limit_region = region, True
                    self._limit_axis = int(on[np.argmin(g.edge_lo[on])])
        elif self.phase is _SEARCH:
            off = np.flatnonzero(~np.isfinite(self._edge_s))
            if off.size == 0:
                self._limit = math.inf
                return
            k = int(off[np.argmin(self._win_hi[off])])
            self._limit, self._limit_axis = float(self._win_hi[k]), k
            if float(np.min(g.edge_hi[off])) > g.x_hi - brake:
                region = g.x_hi - brake - self._xs_hi
                if region < self._limit:
                    self._limit, self._limit_region = region, True
                    self._limit_axis = int(off[np.argmax(g.edge_hi[off])])

    def _limit_error(self, switches: np.ndarray) -> HomingError:
        """The failure of a clear or a search that reached its limit (:meth:`_set_limit`)."""
        g, i = self.geometry, self._limit_axis
        clear = self.phase is _CLEAR
        travel = abs(self.s - self._phase_s0) * 1e3
        if self._limit_region:
            bound, why = (g.x_lo, g.x_lo_why) if clear else (g.x_hi, g.x_hi_why)
            return HomingError(f"axis {i + 1}: no safe search further in {'-x' if clear else '+x'} "
                               f"after {travel:.1f} mm: its home switch may "
                               f"{'fall' if clear else 'rise'} only with the platform past x = "
                               f"{bound:.3f} m ({why})", i + 1)
        seen = [k + 1 for k in np.flatnonzero(self._seen)]
        basis = f"the edges of axes {seen}" if seen else "the switches at the start"
        where = (f"past where {basis} put its edge for any pose of the workspace "
                 f"(robot.home_switch_m)")
        if clear:
            return HomingError(f"axis {i + 1}: home switch still on after {travel:.1f} mm of travel in "
                               f"-x, {where}: a switch stuck on, or not where the configuration says", i + 1)
        missing = [k + 1 for k in range(self.n) if not np.isfinite(self._edge_s[k])]
        return HomingError(f"axis {i + 1}: no home switch found within {travel:.1f} mm of travel in +x, "
                           f"{where}: a dead switch, or one not where the configuration says (axes "
                           f"without a switch: {missing})", i + 1)

    # ------------------------------------------------------------------ motion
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
        """The configured cap the clear or the search has travelled past, as words for its error
        ("" when none): ``range_m`` until the phase's first switch edge, ``max_travel_m`` after it
        (each only when set)."""
        cfg = self.cfg
        if from_first_edge is None:
            return (f"{cfg.range_m * 1e3:.1f} mm of travel (homing.range_m)"
                    if cfg.range_m is not None and from_start > cfg.range_m else "")
        return (f"{cfg.max_travel_m * 1e3:.1f} mm of travel past the first switch's edge "
                f"(homing.max_travel_m)"
                if cfg.max_travel_m is not None and from_first_edge > cfg.max_travel_m else "")

    def _next_latch(self, back: bool = False) -> None:
        """The latch pass's next edge: the lowest coarse edge not latched.  The carriages move on
        to rest a backoff before it first when that is more than a backoff ahead, or, ``back``, when
        its switch rose on the way there (its coarse edge was late)."""
        unlatched = ~np.isfinite(self.offsets_m)
        nxt = float(np.min(self._edge_s[unlatched]))
        backoff = self.cfg.backoff_m
        self._latch_end = nxt + 2.0 * backoff + 0.001
        self._target_s = nxt - backoff
        self._transit = back or self._target_s > self.s + backoff

    def _update_reference(self) -> None:
        np.add(self.q_start, self.s, out=self.q_d)
        self.qdot_d.fill(self.v)
        self.qddot_d.fill(self.a)

    def step(self, q_raw: np.ndarray, switches: np.ndarray) -> None:
        """Advance one cycle.  Raises HomingError (naming the axis) on failure.

        Between switch edges (nearly every cycle) this is scalar work: the switches are compared
        with the last cycle's as bytes, the edges found and latched are counted, s is compared with
        the clear's or the search's limit."""
        cfg = self.cfg
        self._t += self.dt
        if self._error is not None:
            err, self._error = self._error, None
            raise err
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
            if changed and self.geometry is not None:
                self._learn(prev != switches)
                self._set_limit(switches)
            if any_on:
                if self._first_s is None and changed and (prev & ~switches).any():
                    self._first_s = self.s          # the first switch fell: the others follow
                self._ramp(-cfg.approach_speed_m_s)
                what = self._over_travel(-self.s, None if self._first_s is None else self._first_s - self.s)
                if what:
                    i = int(np.argmax(switches))
                    raise HomingError(f"axis {i + 1}: home switch still on after {what} in -x", i + 1)
                if self.s < self._limit:
                    raise self._limit_error(switches)
            else:
                self._target_s = self.s - cfg.backoff_m
                self.phase = _CLEAR_BACKOFF
        elif ph is _CLEAR_BACKOFF:
            if self._toward(self._target_s, cfg.search_speed_m_s):
                self.phase = _SEARCH
                self._phase_s0 = self.s
                self._set_limit(switches)
        elif ph is _SEARCH:
            if changed:
                new = switches & ~prev & ~np.isfinite(self._edge_s)
                if new.any():
                    self._edge_s[new] = self.s
                    found = np.isfinite(self._edge_s)
                    self._n_found = int(np.count_nonzero(found))
                    self._min_edge = float(np.min(self._edge_s[found]))
                    self._max_edge = float(np.max(self._edge_s[found]))
                if self.geometry is not None:
                    self._learn(prev != switches)
                    self._set_limit(switches)
            if self._n_found == self.n:
                self._target_s = self._min_edge - cfg.backoff_m
                self.phase = _BACKOFF
            else:
                first = self._n_found > 0
                self._ramp(cfg.approach_speed_m_s)
                what = self._over_travel(self.s, self.s - self._min_edge if first else None)
                if what:
                    missing = [i + 1 for i in range(self.n) if not np.isfinite(self._edge_s[i])]
                    raise HomingError(f"axis {missing[0]}: no home switch found within {what} (axes "
                                      f"without a switch: {missing})", missing[0])
                if self.s > self._limit:
                    raise self._limit_error(switches)
        elif ph is _BACKOFF:
            if self._toward(self._target_s, cfg.approach_speed_m_s) and not any_on:
                self.phase = _LATCH
                self._next_latch()
        elif ph is _LATCH:
            if changed:
                new = switches & ~prev & ~np.isfinite(self.offsets_m)
                if new.any():
                    if self._transit:               # its coarse edge was late: back before this one
                        self._edge_s[new] = np.minimum(self._edge_s[new], self.s)
                        self._next_latch(back=True)
                    else:
                        mid = 0.5 * (q_raw + self._prev_q)
                        self.offsets_m[new] = self.switch_m[new] - mid[new]
                        self._n_latched = int(np.count_nonzero(np.isfinite(self.offsets_m)))
                        if self._n_latched < self.n:
                            self._next_latch()
            if self._n_latched == self.n:
                self.phase = _SETTLE
            elif self._transit:
                if self._toward(self._target_s, cfg.approach_speed_m_s):
                    self._transit = False
            else:
                self._ramp(cfg.latch_speed_m_s)
                if self.s > self._latch_end:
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
