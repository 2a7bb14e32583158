"""The vocabulary (arrowd.states), the pipe messages and the pacer's report of skipped deadlines."""

import pickle
import time

import pytest

from arrowd.loop.messages import Event, Exit, Reply, Request, Shutdown, Up
from arrowd.loop.pacing import LockstepPacer, RealTimePacer
from arrowd.states import (
    CONTROLLER_NAMES,
    LATCHED,
    DaemonState,
    FaultKind,
    FaultReaction,
    motion_refusal,
)


def test_states_compare_equal_to_their_names_and_serialise_as_strings():
    import json

    assert DaemonState.READY == "ready" and DaemonState("fault") is DaemonState.FAULT
    assert json.dumps({"state": DaemonState.RUNNING}) == '{"state": "running"}'


@pytest.mark.parametrize("kind,reaction", [
    ("following_error", FaultReaction.CONTROLLED_STOP), ("joint_limit", FaultReaction.CONTROLLED_STOP),
    ("overruns", FaultReaction.CONTROLLED_STOP), ("non_finite", FaultReaction.QUICK_STOP),
    ("feedback_missing", FaultReaction.QUICK_STOP), ("emcy", FaultReaction.QUICK_STOP),
    ("heartbeat_lost", FaultReaction.QUICK_STOP), ("cycle_process_died", FaultReaction.QUICK_STOP),
    ("encoder_inconsistent", FaultReaction.QUICK_STOP)])
def test_each_fault_kind_has_its_reaction(kind, reaction):
    assert FaultKind(kind).reaction is reaction


def test_an_unknown_fault_kind_is_an_error_not_a_default():
    with pytest.raises(ValueError):
        FaultKind("typo_fault")


@pytest.mark.parametrize("state,homed,why", [
    ("ready", True, None),
    ("ready", False, "not homed"),
    ("running", True, "a trajectory is running: stop it first or wait until it ends"),
    ("disabled", True, "refused in state disabled (needs ready)"),
    ("homing", True, "refused in state homing (needs ready)"),
    ("fault", True, "a fault is latched (fault): reset first"),
    ("estop", False, "a fault is latched (estop): reset first"),
])
def test_motion_refusal_is_one_rule(state, homed, why):
    assert motion_refusal(state, homed) == why
    assert (state in LATCHED) == (why is not None and why.startswith("a fault"))


def test_controller_names_are_the_registry():
    from arrowd.control import CONTROLLERS

    assert tuple(CONTROLLERS) == CONTROLLER_NAMES


def test_pipe_messages_survive_pickling():
    for msg in (Request(3, "run", {"state": "homing"}), Reply(3, False, {"code": "refused"}),
                Event("state", {"state": DaemonState.READY}), Up({"pid": 1}), Exit({"cycles": 9}),
                Shutdown()):
        assert pickle.loads(pickle.dumps(msg)) == msg


def test_the_pacer_reports_how_many_deadlines_an_overrun_skipped():
    """Lower bounds only: a busy machine can make the work later, never earlier."""
    period = 0.05
    p = RealTimePacer(period, spin_s=0.0)
    p.start()
    p.wait()
    t = time.monotonic() + 3.5 * period     # work past at least three deadlines
    while time.monotonic() < t:
        time.sleep(1e-3)
    missed = p.finish()
    assert missed >= 3 and p.skipped == missed
    assert LockstepPacer(1e-3).finish() == 0
