"""A stop signal whose handler runs inside an object's finalizer (``__del__``, as llvmlite's while
numba compiles) is noted, not raised there (Python would print such an exception and lose it),
and the start's next stage boundary abandons the start."""

from __future__ import annotations

import gc
import logging
import signal
import sys

import pytest

from arrowd.daemon import StoppedEarly, StopSignals as DaemonSignals
from arrowd.loop.process import StartAbandoned, StopSignals
from arrowd.signalsafe import in_finalizer


class Finalized:
    """Calls ``handler(signum, frame)`` from its ``__del__``, as a signal arriving there would."""

    def __init__(self, handler):
        self.handler = handler
        self.raised: list[BaseException] = []

    def __del__(self):
        try:
            self.handler(signal.SIGTERM, sys._getframe())
        except BaseException as exc:  # noqa: BLE001 - what Python would print and drop
            self.raised.append(exc)


def frame_of_del() -> object:
    seen = []
    obj = Finalized(lambda _sig, frame: seen.append(frame))
    del obj
    gc.collect()
    return seen[0]


def test_in_finalizer_sees_a_del_among_the_callers():
    assert in_finalizer(frame_of_del())
    assert not in_finalizer(sys._getframe())
    assert not in_finalizer(None)


def test_the_cycle_abandons_its_start_at_the_next_stage_for_a_signal_in_a_finalizer():
    stop = StopSignals()
    raised = []
    obj = Finalized(stop)
    obj.raised = raised
    del obj
    gc.collect()
    assert raised == []                       # nothing raised inside the finalizer to be lost
    assert stop.requested and not stop.starting
    with pytest.raises(StartAbandoned):
        stop.go_on()
    stop.go_on()                              # once


def test_the_cycle_abandons_its_start_at_once_for_a_signal_elsewhere():
    stop = StopSignals()
    stop.go_on()                              # no signal: the start goes on
    with pytest.raises(StartAbandoned):
        stop(signal.SIGTERM, sys._getframe())
    stop.go_on()                              # raised already: not twice
    stop(signal.SIGTERM, sys._getframe())     # the second, during the clean-up: no raise
    assert stop.quick


def test_the_daemon_notes_an_early_stop_in_a_finalizer_and_raises_it_elsewhere():


    signals = DaemonSignals(logging.getLogger("test"))
    obj = Finalized(signals)
    raised = obj.raised
    del obj
    gc.collect()
    assert raised == [] and signals.early     # noted for main() to raise once the supervisor is built
    with pytest.raises(StoppedEarly):
        DaemonSignals(logging.getLogger("test"))(signal.SIGTERM, sys._getframe())
