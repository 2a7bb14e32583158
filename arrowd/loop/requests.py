"""The cycle's request phase: one queued request per cycle, checked against the state and applied.

Requests come from the supervisor (or a test) through ``Cycle.submit``; each gets a
:class:`~arrowd.loop.messages.Reply` in ``Cycle.replies``.  The handlers are a plain table, method
name -> function; a refusal is a :class:`~arrowd.errors.StateRefused` (or a ``TrajectoryError``)
and becomes a reply with ``ok`` False and the reason.
"""

from __future__ import annotations

import logging

import numpy as np

from arrowd.errors import KinematicsError, StateRefused, TrajectoryError
from arrowd.loop.messages import Reply
from arrowd.states import (
    BUSY,
    LATCHED,
    DaemonState as S,
    EventTopic,
    FaultKind,
    ReferenceMode,
    ReplyCode,
    motion_refusal,
)

log = logging.getLogger(__name__)


class RequestHandlers:
    """The requests one :class:`arrowd.loop.cycle.Cycle` takes; ``table`` maps a method to its handler."""

    def __init__(self, cycle):
        self.cycle = cycle
        self.table = {
            "enable": self.enable, "disable": self.disable, "home": self.home, "run": self.run,
            "stop": self.stop, "abort_homing": self.abort_homing, "estop": self.estop,
            "reset": self.reset, "set_controller": self.set_controller,
            "estimates": self.estimates, "refuse_run": self.refuse_run,
        }
        self.table.update(cycle.hw.extra_requests())     # the soft plant's inject: only with it

    def take_one(self) -> None:
        c = self.cycle
        req = c.requests.popleft()
        handler = self.table.get(req.method)
        if handler is None:
            c.replies.append(Reply(req.id, False, {"code": ReplyCode.UNKNOWN,
                                                   "message": f"unknown request {req.method!r}"}))
            return
        try:
            result = handler(**req.params)
        except StateRefused as exc:
            c.replies.append(Reply(req.id, False, {"code": ReplyCode.REFUSED, "message": str(exc)}))
        except (TrajectoryError, KinematicsError) as exc:
            c.replies.append(Reply(req.id, False, {"code": ReplyCode.TRAJECTORY, "message": str(exc),
                                                   "data": getattr(exc, "data", None)}))
        else:
            c.replies.append(Reply(req.id, True, result))

    # ------------------------------------------------------------------ handlers
    def enable(self):
        c = self.cycle
        if c.state == S.READY:
            return {"state": c.state}
        if c.state != S.DISABLED:
            raise StateRefused(f"refused in state {c.state} (needs disabled)")
        if not c.homed:
            raise StateRefused("not homed: use home, which enables the drives and homes")
        c.enable_drives(then=ReferenceMode.HOLD)
        return {"state": c.state}

    def disable(self):
        c = self.cycle
        if c.state in BUSY:
            raise StateRefused(f"refused while {c.state}: stop first")
        if c.state in LATCHED:
            raise StateRefused(f"refused in state {c.state}: reset first")
        c.reference.clear()
        c.hw.deactivate()
        c.set_state(S.DISABLED)
        return {"state": c.state}

    def home(self):
        c = self.cycle
        if c.state not in (S.DISABLED, S.READY):
            raise StateRefused(f"cannot home in state {c.state}")
        c.set_state(S.HOMING)
        c.begin_homing()
        return {"state": c.state}

    def run(self, trajectory, state: str = S.RUNNING):
        """Start ``trajectory``; ``state`` homing: the supervisor's move to X0 that ends homing."""
        c = self.cycle
        if state == S.HOMING:
            if not (c.state == S.HOMING and c.reference.mode is ReferenceMode.HOLD and c.homed):
                raise StateRefused(f"no homing move expected in state {c.state}")
        else:
            why = motion_refusal(c.state, c.homed)
            if why is not None:
                raise StateRefused(why)
        blk, j, _ = trajectory.locate(0)
        err = float(np.max(np.abs(np.asarray(blk.q[j]) - c.q)))
        tol = c.cfg.safety.start_tolerance_m
        if err > tol:
            exc = TrajectoryError(f"sample 0 is {err * 1e3:.3f} mm (joint space) from the current pose; "
                                  f"the first sample must be within {tol * 1e3:.3f} mm (use approach)")
            exc.data = {"index": 0, "limit": "start_pose"}
            raise exc
        c.start_trajectory(trajectory, S(state))
        return {"state": c.state, "samples": len(trajectory), "row_index": c.publisher.row_index(c.cycles)}

    def stop(self):
        c = self.cycle
        ref = c.reference
        if c.state == S.RUNNING or (c.state == S.HOMING and ref.mode in (ReferenceMode.TRAJECTORY,
                                                                         ReferenceMode.HOMING)):
            ref.stop()
        elif c.state == S.HOMING and ref.mode is ReferenceMode.HOLD and c.homed:
            c.search_after_move = False
            c.set_state(S.READY)          # homed, waiting for the move to X0: stay here
        return {"state": c.state}

    def abort_homing(self, message: str):
        """The supervisor could not plan or send the move to X0 that ends homing."""
        c = self.cycle
        if c.state == S.HOMING:
            c.enter_fault(c.fault_of(FaultKind.HOMING_FAILED, message))
        return {"state": c.state}

    def refuse_run(self, message: str):
        """The supervisor's ahead-check refused a sample of the running trajectory: controlled stop
        (the refused block never reaches the ring, so the stop stays on the checked path)."""
        c = self.cycle
        if c.reference.moving:
            c.enter_fault(c.fault_of(FaultKind.TRAJECTORY, message))
        return {"state": c.state}

    def estop(self):
        c = self.cycle
        c.hw.quick_stop()
        c.reference.clear()
        if c.state != S.ESTOP:
            c.emit(EventTopic.FAULT, {"kind": FaultKind.ESTOP, "drive": None,
                             "message": "emergency stop requested", "values": {}})
        c.set_state(S.ESTOP)
        return {"state": c.state}

    def reset(self):
        c = self.cycle
        if c.state not in (*LATCHED, S.DISABLED):
            raise StateRefused(f"nothing to reset in state {c.state}")
        c.fault = None
        c.reference.clear()
        c.hw.reset_faults()
        c.safety.reset()
        for ctrl in c.controllers.values():      # the estimates start again from their initial values
            ctrl.reset(c.q, c.qdot)
        c.set_state(S.DISABLED)
        return {"state": c.state}

    def set_controller(self, name: str):
        c = self.cycle
        if name not in c.controllers:
            raise StateRefused(f"unknown controller {name!r} ({', '.join(c.controllers)})")
        if c.state in BUSY:
            raise StateRefused(f"cannot change the controller while {c.state}")
        c.controller_name = name
        c.controllers[name].reset(c.q, c.qdot)
        return {"controller": name}

    def estimates(self):
        return {k: np.asarray(v).tolist() for k, v in self.cycle.controller.estimates().items()}
