"""The event switch: what the cycle reports (:class:`arrowd.loop.messages.Event`) turned into the
supervisor's state, its clients' notifications, the run's recording and stream, and the homing's
last move; and the notifications the supervisor makes itself (progress, telemetry)."""

from __future__ import annotations

import logging
import threading

import numpy as np

from arrowd.states import BUSY, LATCHED, DaemonState as S, EventTopic as T, FaultKind, FaultReaction
from arrowd.trajectory.plan import move_to_plan

log = logging.getLogger("arrowd")

TELEMETRY_EVERY = 50          #: publish every 50th telemetry row (100 Hz at 5 kHz) to subscribers


class EventSwitch:
    """The supervisor's handling of the cycle's events (a part of
    :class:`arrowd.supervisor.Supervisor`: it sets ``state``, ``fault`` and the records, and ends
    the run's stream, :meth:`_end_streams`)."""

    def _on_event(self, topic: str, payload: dict) -> None:
        if self._streams and self._run_ended(topic, payload):
            self._end_streams()
        if topic == T.STATE:
            with self._state_cv:
                self.state = S(payload["state"])
                self._state_cv.notify_all()
            self.notifier.status(f"state {self.state}")
            if self.server is not None:
                self.server.notify(T.STATE, payload)
            if payload["state"] == S.DISABLED and payload.get("previous") in LATCHED:
                self.fault = None
        elif topic == T.FAULT:
            self.fault = {k: payload.get(k) for k in ("kind", "drive", "message")}
            log.error("FAULT %s (drive %s): %s", payload.get("kind"), payload.get("drive"),
                      payload.get("message"))
            result, flight = self.writer.on_fault(self.fault, payload.get("row_index"))
            if result is not None:
                self.last_record = result.to_json()
                log.info("recording flushed on fault: %s (%d rows)", result.path, result.rows)
            if flight is not None:
                self.last_flight_record = str(flight)
            self._run_record = None
            if self.server is not None:
                self.server.notify(T.FAULT, self.fault)
        elif topic == T.TRAJECTORY_DONE:
            rec = self._run_record
            if rec is not None and self.writer.recording:
                result = self.writer.stop(until_index=payload.get("row_index"))
                self.last_record = result.to_json()
                self._run_record = None
            if self.server is not None:
                self.server.notify(T.PROGRESS, {"done": True, **payload})
        elif topic == T.HOME_MOVE:
            threading.Thread(target=self._home_move, args=(payload,), name="arrowd-home-move",
                             daemon=True).start()
        elif topic == T.HOMED:
            log.info("homed: offsets %s", np.round(payload["offsets_m"], 7).tolist())
            if self.server is not None:
                self.server.notify(T.PROGRESS, {"homed": True, **payload})

    def _home_move(self, payload: dict) -> None:
        """A homing move to X0, planned here for the cycle (its ``home_move`` event): the first step
        for a robot already homed (from its known offsets), the last after a switch search (from
        where the switches left the robot)."""
        try:
            plan = move_to_plan(payload["pose"], self.model.home_pose, payload["duration_s"],
                                self.dt)
            self._start_stream(plan, {"state": S.HOMING})
        except Exception as exc:  # noqa: BLE001 - homing must not hang silently
            if self.state != S.HOMING:
                return                          # stopped meanwhile: nothing to finish
            log.error("the move to the home pose failed: %s", exc)
            try:
                self._request("abort_homing", {"message": f"cannot move to the home pose: {exc}"})
            except Exception:  # noqa: BLE001
                log.exception("abort_homing")

    @staticmethod
    def _run_ended(topic: str, payload: dict) -> bool:
        """Does this event end the running trajectory (its producer may stop)?"""
        if topic == T.TRAJECTORY_DONE:
            return True
        if topic == T.STATE:
            return payload["state"] not in (*BUSY, S.FAULT)
        if topic == T.FAULT:
            try:
                return FaultKind(payload.get("kind")).reaction is FaultReaction.QUICK_STOP
            except ValueError:
                return True
        return False

    def _cycle_died(self) -> None:
        """The cycle process is gone: the fault it would have reported, and the fault state."""
        info = self._exit_info or {}
        message = info.get("error") or f"the cycle process exited (code {self._process.exitcode})"
        died = FaultKind.CYCLE_PROCESS_DIED
        if self.state != S.FAULT or not self.fault or self.fault.get("kind") != died:
            self._on_event(T.FAULT, {"kind": str(FaultKind.CYCLE_PROCESS_DIED), "drive": None,
                                     "message": message})
            self._on_event(T.STATE, {"state": str(S.FAULT), "previous": self.state})

    # ------------------------------------------------------------------ the supervisor's own
    def _on_rows(self, rows: np.ndarray, first: int) -> None:
        if self.live is not None:                  # the live channels (arrowd.live)
            self.live.follow_recording(self.writer.stream)
            self.live.on_rows(rows, first)
        if self.server is None:
            return
        L = self.layout
        start = (-first) % TELEMETRY_EVERY
        for row in rows[start::TELEMETRY_EVERY]:
            self.server.notify(T.TELEMETRY, {"t": float(row[L["t"]][0]), "q": row[L["q"]].tolist(),
                                             "qd": row[L["qd"]].tolist(),
                                             "f": row[L["f"]].tolist()})

    def _progress_loop(self) -> None:
        while not self._stopping.wait(0.2):
            if self.server is not None and self.state in BUSY:
                snap = self.status_block.snapshot()
                self.server.notify(T.PROGRESS, {"state": self.state, "done": snap["progress_done"],
                                                "total": snap["progress_total"]})
