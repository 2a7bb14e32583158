"""The parts of drivers.master on their own: events, configuration, state walks (no bus)."""

from __future__ import annotations

import numpy as np
import pytest
from test_can_support import network

from drivers.cia402 import State
from drivers.configuration import (
    MODE_CST,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_NODE,
    Configurator,
    configuration,
)
from drivers.errors import DriveError, DriveTimeoutError
from drivers.events import DriveEvents
from drivers.statewalk import StateWalker


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_events_heartbeat_consumer_producer_emcy_and_nmt():
    net = network(2)
    clock = Clock()
    ev = DriveEvents(net.drives, clock, master_heartbeat_ms=20)
    assert ev.heartbeat_due(0.0) and not ev.heartbeat_due(0.019) and ev.heartbeat_due(0.02)
    ev.on_heartbeat(0, b"\x00")
    assert ev.booted == [True, False] and ev.poll() == ()          # boot-up before start: no event
    ev.arm()
    assert ev.nmt_state == ["OPERATIONAL"] * 2
    clock.t = 0.1
    ev.on_heartbeat(0, b"\x05")
    assert ev.poll() == ()
    clock.t = 0.2                                                  # drive 2 silent > 150 ms
    (lost,) = ev.poll()
    assert lost.kind == "heartbeat_lost" and lost.drive == 1 and "no heartbeat for 0.200 s" in lost.message
    assert ev.poll() == ()                                         # reported once
    ev.on_heartbeat(1, b"\x7f")
    ev.on_emcy(0, b"\x11\x86\x80\x01\x02\x03\x04\x05")
    ev.on_emcy(0, b"\x00\x00\x00")
    ev.on_heartbeat(1, b"\x00")
    kinds = [(e.kind, e.drive) for e in ev.poll()]
    assert kinds == [("nmt_state", 1), ("emcy", 0), ("emcy_reset", 0), ("boot_up", 1)]
    assert ev.nmt_state == ["OPERATIONAL", "BOOT-UP"]


def test_events_emcy_text_names_drive_code_and_register():
    ev = DriveEvents(network(1).drives, Clock(), 20)
    ev.on_emcy(0, b"\x11\x86\x80\x00\x00\x00\x00\x00")
    (e,) = ev.poll()
    assert e.code == 0x8611 and e.register == 0x80 and e.data == bytes(5)
    assert e.message == ("drive q1 (node 1): EMCY 0x8611 (following error [error register 0x80: "
                         "manufacturer])")


def test_configuration_is_pure_and_complete():
    import canopen

    from drivers.master import DEFAULT_EDS
    net = network(1)
    d = net.drives[0]
    cfg = configuration(d, net, canopen.import_od(DEFAULT_EDS, d.node_id))
    assert cfg[0] == (0x6060, 0, MODE_CST, "modes of operation: CST")
    assert (0x1800, 1, 0x181, "PDO on") in cfg and (0x1A00, 0, 2, "mapping: count") in cfg
    assert (0x1A01, 1, 0x60FD0020, "mapping: digital inputs") in cfg
    assert (0x1016, 1, 127 << 16 | d.master_timeout_ms, "consumer heartbeat of the master") in cfg


class FakeLink:
    def __init__(self, events, boots=(0,)):
        self.events, self.boots, self.sent = events, boots, []

    def nmt(self, command, drive=None):
        self.sent.append(command)

    def _drain(self):
        return 0

    def _wait_drive(self, i, timeout):
        if i in self.boots:
            self.events.on_heartbeat(i, b"\x00")


class FakeSdo:
    """Device type 0x1000 and supported drive modes 0x6502 (homing and CST) of a CiA 402 drive."""

    od = (0x1000, 0x6502)

    def __init__(self, device_type=0x00020192):
        self.values = {0x1000: device_type, 0x6502: 0x220}

    def read(self, index, sub=0):
        return self.values[index]


def test_configurator_boot_names_the_silent_drives():
    net = network(3)
    ev = DriveEvents(net.drives, Clock(), 20)
    link = FakeLink(ev, boots=(0,))
    c = Configurator(net, [None] * 3, [FakeSdo()] * 3, ev, link)
    with pytest.raises(DriveTimeoutError, match=r"no boot-up within 0.05 s .* from q2 \(node 2\), q3 \(node 3\)"):
        c.boot(reset=True, timeout_s=0.05)
    assert link.sent == [NMT_RESET_NODE]
    link.boots = (0, 1, 2)
    c.boot(reset=True, timeout_s=5.0)
    assert ev.nmt_state == ["PRE-OPERATIONAL"] * 3
    c.boot(reset=False, timeout_s=5.0)
    assert link.sent[-1] == NMT_PRE_OPERATIONAL
    with pytest.raises(DriveError, match="node 1: device type 0x00020191 is not a CiA 402 drive"):
        Configurator(net, [None] * 3, [FakeSdo(0x20191)] * 3, ev, link).boot(reset=False, timeout_s=1.0)


class FakeDrives:
    """Statuswords that follow the controlwords like a CiA 402 drive, one transition a round."""

    NEXT = {  # (state statusword, controlword) -> next statusword
        (0x0240, 0x06): 0x0231, (0x0231, 0x07): 0x0233, (0x0231, 0x0F): 0x0233, (0x0233, 0x0F): 0x0237,
        (0x0237, 0x00): 0x0240, (0x0237, 0x02): 0x0217, (0x0208, 0x80): 0x0240,
    }

    def __init__(self, sw, stuck=()):
        self.statusword = np.array(sw, dtype=np.uint16)
        self.fresh = np.ones(len(sw), dtype=bool)
        self.stuck = set(stuck)
        self.sent: list[list[int]] = []

    def __call__(self, cw):
        self.sent.append([int(c) for c in cw])
        for i, c in enumerate(cw):
            if i not in self.stuck:
                self.statusword[i] = self.NEXT.get((int(self.statusword[i]), int(c)), self.statusword[i])
        return self


def test_state_walk_to_operation_enabled_and_back():
    fake = FakeDrives([0x0240, 0x0208])                    # switch on disabled, fault
    last = np.zeros(2, dtype=np.int64)
    w = StateWalker(network(2).drives, fake, last, lambda *a: None)
    states = w.run_to(State.OPERATION_ENABLED, None, timeout_s=5.0)
    assert states == [State.OPERATION_ENABLED] * 2
    assert fake.sent[1] == [0x06, 0x80]                    # shutdown; fault reset
    assert w.run_to(State.SWITCH_ON_DISABLED, [1], timeout_s=5.0)[1] is State.SWITCH_ON_DISABLED


def test_state_walk_timeout_names_the_drive():
    fake = FakeDrives([0x0240, 0x0240], stuck={1})
    w = StateWalker(network(2).drives, fake, np.zeros(2, dtype=np.int64), lambda *a: None)
    with pytest.raises(DriveTimeoutError, match="drive q2 stuck in SWITCH ON DISABLED on the way to "
                                                "OPERATION ENABLED after 0.02 s") as exc:
        w.run_to(State.OPERATION_ENABLED, None, timeout_s=0.02)
    assert exc.value.node_id == 2 and exc.value.state is State.SWITCH_ON_DISABLED


def test_homing_method_must_home_on_the_current_position():
    writes = []
    w = StateWalker(network(1).drives, FakeDrives([0x0237]), np.zeros(1, dtype=np.int64),
                    lambda *a: writes.append(a))
    with pytest.raises(ValueError, match="method 35 or 37, got 1"):
        w.home_on_current_position([0.0], None, 1, 1.0)
    assert writes == []


def test_a_heartbeat_waiting_behind_the_tpdos_is_not_lost():
    """The cycle reads only until its TPDOs are in; a heartbeat queued behind them must be seen
    before a deadline counts (at start-up the first cycle's TPDOs come before the heartbeats)."""
    import can

    from drivers.master import Master

    net = network(2)
    clock = Clock()
    master_bus = can.Bus(interface="virtual", channel=net.buses[0].channel)
    drive_bus = can.Bus(interface="virtual", channel=net.buses[0].channel)
    m = Master(net, buses={"can0": master_bus}, clock=clock)
    try:
        m.events.arm()
        clock.t = 0.1
        for node in (1, 2):                     # both drives' heartbeats, not read yet
            drive_bus.send(can.Message(arbitration_id=0x700 + node, data=b"\x05", is_extended_id=False))
        clock.t = 0.2                           # past the 150 ms timeout from the arming
        assert [e.kind for e in m.poll_events()] == []
        clock.t = 0.4                           # now they really are silent
        assert [e.kind for e in m.poll_events()] == ["heartbeat_lost", "heartbeat_lost"]
    finally:
        m.close()
        drive_bus.shutdown()
