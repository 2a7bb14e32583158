"""The soft plant as a process of its own (``arrow-sim``): :meth:`StandaloneLoop.run_forever`.

Its only wait is one blocking receive on the first bus (frame by frame), or, in real time on a raw
bus with the drive bank, a wait until that bus is readable and then everything queued in one pass;
either way with a timeout up to the drives' next timer, so the process sleeps between frames.
A mixin of :class:`sim_plant.plant.SimPlant`: the loop uses the plant's frame handling
(``_receive``, ``_frame``, ``_drain``), its steps and its drives' timers.
"""

from __future__ import annotations

import math
import select
import threading
import time

from drivers.memorybus import MemoryEnd


class StandaloneLoop:
    """The stand-alone loop of a :class:`sim_plant.plant.SimPlant`."""

    #: longest single wait of :meth:`run_forever`, s (how soon it sees ``stop``)
    STOP_POLL_S = 0.05
    #: real time: the longest the dynamics may lag the wall clock between SYNCs, s
    CATCH_UP_S = 0.002

    def _next_deadline(self, now: float) -> float:
        """Plant time of the drives' next timer (heartbeat due, master heartbeat timeout)."""
        t = min((d.next_deadline() for d in self.drives), default=math.inf)
        return t if t > now else now

    def _keep_time(self) -> float:
        """The stand-alone loop's clock work before it waits: plant time now; in real time the
        dynamics caught up when no SYNC came for ``CATCH_UP_S``; the drives' timers ticked when due."""
        now = self.t
        realtime = not self.lockstep
        if realtime and now - self.dynamics.t > self.CATCH_UP_S:
            self._advance(now)                # no SYNC for a while: the robot moves on regardless
        if now >= self._deadline:
            if realtime:
                self._advance(now)
            self._tick(now)
            self._deadline = self._next_deadline(now)
        return now

    def run_forever(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """The stand-alone plant: block on the first bus until a frame or the drives' next timer,
        handle it (and what waits on the other buses), step in lockstep, tick the drives when a
        timer is due (:meth:`_frame_pass`; in real time on raw buses with the drive bank,
        :meth:`_batched_pass`). Returns when ``stop`` is set or after ``duration_s``.

        :raises ValueError: a bus is in memory (:mod:`drivers.memorybus`: for one thread, where
            the plant is stepped by :meth:`process_pending`; nothing could wake this loop)."""
        for p in self.ports:
            if isinstance(getattr(p.bus, "socket", None), MemoryEnd):
                raise ValueError(f"bus {p.name!r} is in memory, for one thread: its plant runs by "
                                 "process_pending in the master's thread, not in a loop of its own")
        if not self._started:
            self.start()
        handle = (self._batched_pass() if not self.lockstep and self._receivers and self._receivers[0] is not None
                  else self._frame_pass())
        mono = time.monotonic
        end = math.inf if duration_s is None else mono() + duration_s
        stopped = stop.is_set if stop is not None else (lambda: False)
        self._deadline = 0.0
        while True:
            wall = mono()
            if wall >= end or stopped():
                return
            if self._power_on_files:      # drives powered off until a file exists (power_off)
                self._power_on_due()
            handle(self._keep_time(), end - wall)

    def _frame_pass(self):
        """One wait of :meth:`run_forever`, frame by frame: a blocking receive on the first bus,
        the frame handled (and what waits on the other buses), the steps due integrated."""
        lockstep = self.lockstep
        frame, receive = self._frame, self._receive
        others = range(1, len(self.ports))

        def handle(now: float, left: float) -> None:
            # lockstep: plant time stands still between SYNCs, so only the stop poll bounds the wait;
            # real time: the dynamics never lag the clock by more than CATCH_UP_S (a first SYNC after
            # a quiet bus would otherwise wait for a long catch-up before its TPDOs)
            wait = self.STOP_POLL_S if lockstep else min(self._deadline - now, self.CATCH_UP_S)
            f = receive(0, min(wait, left))
            if f is None:
                return
            now = self.t
            frame(0, f[0], f[1], now)
            # the next frame of the first bus is the next blocking receive (no empty poll per frame)
            for k in others:
                while (f := receive(k, 0.0)) is not None:
                    frame(k, f[0], f[1], now)
            if self._steps_due:
                self._step(self._steps_due)
                self._steps_due = 0

        return handle

    def _batched_pass(self):
        """One wait of :meth:`run_forever` in real time on raw buses with the drive bank: until the
        first bus is readable, then everything queued on every bus in one pass (:meth:`_drain`: one
        ``recvmmsg`` per bus, the RPDOs stored by the bank's kernel, the SYNC answered at once, all
        TPDOs in one ``sendmmsg``), then the steps due.  The master sends its RPDOs and the SYNC
        together, so one wake-up answers a cycle."""
        wait_readable = select.select
        readable = [self._raw[0].rx_socket.fileno()]
        none: list = []

        def handle(now: float, left: float) -> None:
            wait = min(self._deadline - now, self.CATCH_UP_S, left)
            if not wait_readable(readable, none, none, max(wait, 0.0))[0]:
                return
            self._drain(self.t)
            if self._steps_due:
                self._step(self._steps_due)
                self._steps_due = 0

        return handle
