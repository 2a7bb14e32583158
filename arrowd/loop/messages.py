"""The messages between the supervisor and the cycle process (pickled over one pipe).

Supervisor -> cycle: :class:`Request`, :class:`Shutdown`.  Cycle -> supervisor: :class:`Up` once
running, :class:`Event` (state changes, faults, progress), :class:`Reply` to each request,
:class:`Exit` last.  Inside the cycle the same :class:`Request`, :class:`Reply` and :class:`Event`
objects queue in ``Cycle.requests``, ``.replies`` and ``.events``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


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


class ReplyCode(StrEnum):
    """Why the cycle refused a request (``Reply.result["code"]``)."""

    REFUSED = "refused"                  #: not in this state
    TRAJECTORY = "trajectory"            #: the trajectory is refused (``data`` names the sample)
    UNKNOWN = "unknown"                  #: no such request


@dataclass
class Request:
    id: int
    method: str
    params: dict = field(default_factory=dict)


@dataclass
class Reply:
    id: int
    ok: bool
    #: the result, or on refusal ``{"code": ReplyCode, "message", "data"?}``
    result: Any


@dataclass
class Event:
    topic: EventTopic                    #: one of the cycle's (STATE .. TRAJECTORY_DONE above)
    payload: dict


@dataclass
class Up:
    info: dict


@dataclass
class Exit:
    info: dict


@dataclass
class Shutdown:
    pass
