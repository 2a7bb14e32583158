"""The daemon's vocabulary: its states, the reference modes of the cycle, the homing phases, the
fault kinds with their reactions, the event topics and the cycle's refusal codes, and the one rule
that says whether a motion may start now.  Standard library only: the socket server and arrowctl
use it too.

Every name is a :class:`enum.StrEnum`: it compares equal to its string (``DaemonState.READY ==
"ready"``), so JSON, logs, the status block and the pipe between the two processes carry plain
strings, and a typo in code is an ``AttributeError`` instead of a silent mismatch.
"""

from __future__ import annotations

from enum import Enum, StrEnum

#: the controllers by name, in the order the status block numbers them; the registry
#: (``arrowd.control.CONTROLLERS``) holds one class per name.  Here, without numpy, for arrowctl.
CONTROLLER_NAMES = ("pd", "l1", "extended_l1", "extended_l1_friction")


class DaemonState(StrEnum):
    """``init -> configured -> disabled -> homing -> ready -> running -> ready``; any -> ``fault``
    (latched, cause recorded) -> ``disabled`` after ``reset``; ``estop`` from anywhere."""

    INIT = "init"
    CONFIGURED = "configured"
    DISABLED = "disabled"
    HOMING = "homing"
    READY = "ready"
    RUNNING = "running"
    FAULT = "fault"
    ESTOP = "estop"
    #: the start-up waits for drives that have not booted (``buses.boot_wait_s``), serving the
    #: socket; then ``init`` again and on as above (last: the status block numbers the states)
    AWAITING_DRIVES = "awaiting_drives"


#: states in which a fault is latched (reset first)
LATCHED = (DaemonState.FAULT, DaemonState.ESTOP)
#: states in which the robot follows a motion the daemon started
BUSY = (DaemonState.HOMING, DaemonState.RUNNING)


class ReferenceMode(StrEnum):
    """Where the cycle's reference (q_d, qdot_d, qddot_d, Y_d, R) comes from."""

    NONE = "none"              #: no reference: the drives are not commanded to move
    HOLD = "hold"              #: a fixed pose (or joint position), at rest
    TRAJECTORY = "trajectory"  #: a precomputed trajectory, one sample per cycle
    STOPPING = "stopping"      #: the rest of the trajectory on a time scale falling to 0
    HOMING = "homing"          #: the coordinated homing motion


class HomingPhase(StrEnum):
    """Phases of :class:`arrowd.homing.CoordinatedHoming` (its docstring describes each)."""

    IDLE = "idle"
    CLEAR = "clear"
    CLEAR_BACKOFF = "clear_backoff"
    SEARCH = "search"
    BACKOFF = "backoff"
    LATCH = "latch"
    SETTLE = "settle"
    DONE = "done"
    ABORT = "abort"            #: decelerating after a stop request
    ABORTED = "aborted"        #: at rest after a stop request


class FaultReaction(Enum):
    """What the cycle does when a fault latches."""

    CONTROLLED_STOP = "controlled_stop"  #: the drives still work: decelerate along the path, hold
    QUICK_STOP = "quick_stop"            #: the drives or the measurement cannot be trusted: CiA 402 quick stop


class FaultKind(StrEnum):
    """Every fault the cycle or the supervisor can latch; :attr:`reaction` says how the cycle reacts."""

    JOINT_LIMIT = "joint_limit"
    FOLLOWING_ERROR = "following_error"
    ENCODER_INCONSISTENT = "encoder_inconsistent"   #: a joint reading no pose explains (arrowd.safety)
    FORCE_SATURATION = "force_saturation"
    NON_FINITE = "non_finite"
    OVERRUNS = "overruns"
    TRAJECTORY = "trajectory"
    REFERENCE_UNDERRUN = "reference_underrun"   #: a streamed trajectory's block was not ready in time
    HOMING_FAILED = "homing_failed"
    FEEDBACK_MISSING = "feedback_missing"
    HEARTBEAT_LOST = "heartbeat_lost"
    EMCY = "emcy"
    DRIVE_FAULT = "drive_fault"
    DRIVE_REBOOTED = "drive_rebooted"   #: a configured drive's boot-up while running (reset re-commissions it)
    BUS_ERROR = "bus_error"
    CYCLE_EXCEPTION = "cycle_exception"
    CYCLE_PROCESS_DIED = "cycle_process_died"
    ESTOP = "estop"

    @property
    def reaction(self) -> FaultReaction:
        return _REACTIONS[self]


_CS, _QS = FaultReaction.CONTROLLED_STOP, FaultReaction.QUICK_STOP
_REACTIONS = {
    FaultKind.JOINT_LIMIT: _CS,
    FaultKind.FOLLOWING_ERROR: _CS,
    FaultKind.ENCODER_INCONSISTENT: _QS,  # a controlled stop would steer on the bad reading (docs/faults.md)
    FaultKind.FORCE_SATURATION: _CS,
    FaultKind.NON_FINITE: _QS,            # the measurement or the controller is broken
    FaultKind.OVERRUNS: _CS,
    FaultKind.TRAJECTORY: _CS,
    FaultKind.REFERENCE_UNDERRUN: _CS,    # along the path still in the ring (longer than any stop)
    FaultKind.HOMING_FAILED: _CS,
    FaultKind.FEEDBACK_MISSING: _QS,
    FaultKind.HEARTBEAT_LOST: _QS,
    FaultKind.EMCY: _QS,
    FaultKind.DRIVE_FAULT: _QS,
    FaultKind.DRIVE_REBOOTED: _QS,        # the others stop; the rebooted one ignores its RPDOs
    FaultKind.BUS_ERROR: _QS,             # bus-off, error passive, link down: the frames cannot be trusted
    FaultKind.CYCLE_EXCEPTION: _QS,
    FaultKind.CYCLE_PROCESS_DIED: _QS,
    FaultKind.ESTOP: _QS,
}
assert set(_REACTIONS) == set(FaultKind)


def motion_refusal(state: str, homed: bool) -> str | None:
    """Why a motion (``move_to``, ``run``) may not start now, or None when it may.

    The one rule, used by the supervisor before it prepares a trajectory and by the cycle when the
    trajectory arrives; a latched fault is named so that the caller can report it as such.
    """
    if state in LATCHED:
        return f"a fault is latched ({state}): reset first"
    if not homed:
        return "not homed"
    if state == DaemonState.RUNNING:
        return "a trajectory is running: stop it first or wait until it ends"
    if state != DaemonState.READY:
        return f"refused in state {state} (needs ready)"
    return None


class EventTopic(StrEnum):
    """The topic of an event: what the cycle emits to the supervisor (:class:`Event`) and what the
    supervisor notifies its clients of (``arrowd.server``'s topics).  A member compares equal to
    its string, so a topic sent or received as a string is the same topic."""

    STATE = "state"                      #: cycle -> supervisor -> clients: ``{state, previous}``
    FAULT = "fault"                      #: cycle -> supervisor -> clients: the latched fault
    HOMED = "homed"                      #: cycle -> supervisor: the homing's offsets found
    HOME_MOVE = "home_move"              #: cycle -> supervisor: plan the move to the home pose
    TRAJECTORY_DONE = "trajectory_done"  #: cycle -> supervisor: a trajectory ended (or stopped)
    PROGRESS = "progress"                #: supervisor -> clients: homing's and a run's progress
    TELEMETRY = "telemetry"              #: supervisor -> clients: decimated telemetry rows
    #: cycle -> supervisor, during the start: ``{drives: [{name, node, bus}]}`` still awaited
    AWAITING_DRIVES = "awaiting_drives"


class ReplyCode(StrEnum):
    """Why the cycle refused a request (``Reply.result["code"]``)."""

    REFUSED = "refused"                  #: not in this state
    TRAJECTORY = "trajectory"            #: the trajectory is refused (``data`` names the sample)
    UNKNOWN = "unknown"                  #: no such request
