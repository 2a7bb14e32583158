"""The vocabulary of the pipe between the supervisor and the cycle: every event topic and reply
code in use is a member of its enum (arrowd.loop.messages)."""

import pickle
import re

from arrowd.loop.messages import Event
from arrowd.server import DEFAULT_TOPICS
from arrowd.states import EventTopic, ReplyCode

from conftest import ROOT

#: ``emit("topic", ...)`` / ``Event("topic", ...)`` with a literal topic or a member
#: (``EventTopic.STATE``, ``T.STATE``), and ``{"code": "..."}``
EMIT = re.compile(r"""(?:\bemit|\bEvent)\(\s*(?:["']([a-z_]+)["']|(?:EventTopic|T)\.([A-Z_]+))""")
CODE = re.compile(r"""["']code["']\s*:\s*(?:["']([a-z_]+)["']|ReplyCode\.([A-Z_]+))""")


def _sources():
    return [p for d in ("arrowd", "sim_plant") for p in (ROOT / d).rglob("*.py")]


def test_every_topic_emitted_or_notified_is_an_event_topic():
    found = [m.groups() for p in _sources() for m in EMIT.finditer(p.read_text())]
    emitted = {text if text else EventTopic[member].value for text, member in found}
    assert {"state", "fault", "homed", "home_move", "trajectory_done"} <= emitted
    assert emitted <= set(EventTopic), emitted - set(EventTopic)
    assert set(DEFAULT_TOPICS) <= set(EventTopic), set(DEFAULT_TOPICS) - set(EventTopic)


def test_every_reply_code_of_the_cycle_is_a_reply_code():
    found = [m.groups() for p in (ROOT / "arrowd" / "loop").rglob("*.py")
             for m in CODE.finditer(p.read_text())]
    codes = {text if text else ReplyCode[member].value for text, member in found}
    assert codes and codes <= set(ReplyCode), codes - set(ReplyCode)


def test_a_topic_is_its_string_across_the_pipe():
    ev = pickle.loads(pickle.dumps(Event(EventTopic.HOME_MOVE, {"pose": [0.0] * 4})))
    assert ev.topic is EventTopic.HOME_MOVE and ev.topic == "home_move"
    assert EventTopic("trajectory_done") is EventTopic.TRAJECTORY_DONE
    assert {EventTopic.TELEMETRY: 1}["telemetry"] == 1          # the server's topics are strings


def test_the_drives_events_map_to_fault_kinds():
    """The drivers' event kinds (strings: drivers/ imports no arrowd) become FaultKind members at
    the arrowd side, so a hardware event's kind is a fault kind."""
    from arrowd.canopen_hw import EVENT_FAULTS
    from arrowd.states import FaultKind

    assert EVENT_FAULTS and all(v is None or isinstance(v, FaultKind) for v in EVENT_FAULTS.values())
    assert {FaultKind.HEARTBEAT_LOST, FaultKind.EMCY, FaultKind.DRIVE_FAULT} <= set(EVENT_FAULTS.values())
