"""The messages between the supervisor and the cycle process (pickled over one pipe).

Supervisor -> cycle: :class:`Request`, :class:`Shutdown`.  Cycle -> supervisor: :class:`Up` once
running, :class:`Event` (state changes, faults, progress), :class:`Reply` to each request,
:class:`Exit` last.  Inside the cycle the same :class:`Request`, :class:`Reply` and :class:`Event`
objects queue in ``Cycle.requests``, ``.replies`` and ``.events``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from arrowd.states import EventTopic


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
