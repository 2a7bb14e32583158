"""The simulated drives and the master, frame by frame, on a python-can ``virtual`` bus (lockstep)."""

import struct

import numpy as np
import pytest
from test_can_support import Rig, network

from drivers import DriveTimeoutError, SdoAbortError, State
from sim_plant.drives import SimDrive

OE, QS, SOD, FAULT = State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED, State.FAULT


@pytest.fixture
def rig():
    r = Rig(start=False)
    yield r
    r.close()


def test_boot_configuration_and_start_frames(rig):
    rig.frames()
    rig.master.start()
    frames = rig.frames()
    ids = [(m.arbitration_id, bytes(m.data)) for m in frames]
    # NMT reset node for each of the six, each answers with a boot-up
    for nid in range(1, 7):
        assert (0x000, bytes([0x81, nid])) in ids
        assert (0x700 + nid, b"\x00") in ids
        assert (0x000, bytes([0x01, nid])) in ids
    # every configuration object written (expedited download) and read back (upload) on node 3
    n_objects = len(rig.master.configuration(2))
    downloads = [m for m in frames if m.arbitration_id == 0x603 and m.data[0] & 0xE0 == 0x20]
    uploads = [m for m in frames if m.arbitration_id == 0x603 and m.data[0] == 0x40]
    assert len(downloads) == n_objects
    assert len(uploads) == n_objects + 2          # + device type 0x1000 and supported modes 0x6502 at boot
    boot_reads = [struct.unpack_from("<HB", m.data, 1) for m in uploads[:2]]
    assert boot_reads == [(0x1000, 0), (0x6502, 0)]
    # the CST mode is the first write, then TPDO1 mapping: statusword + position
    assert bytes(downloads[0].data[:5]) == bytes([0x2F, 0x60, 0x60, 0x00, 10])
    mapped = [struct.unpack_from("<I", m.data, 4)[0] for m in downloads
              if struct.unpack_from("<H", m.data, 1)[0] == 0x1A00 and m.data[3] in (1, 2)]
    assert mapped == [0x60410010, 0x60640020]
    drive = rig.plant.drives[2]
    assert drive.get(0x1006) == 200 and drive.get(0x6072) == 3250 and drive.get(0x6076) == 200000
    assert drive.get(0x1016, 1) == (127 << 16) | 100
    assert drive.nmt_state == 0x05


def test_state_machine_up_and_back(rig):
    rig.master.start()
    fb = rig.cycle([0] * 6)
    assert rig.master.states() == [SOD] * 6 and fb.fresh.all()
    walk = []
    for cw in (0x06, 0x07, 0x0F):
        rig.cycle([cw] * 6)
        rig.cycle([cw] * 6)              # the RPDO of cycle k acts at SYNC k+1
        walk.append(rig.master.states()[0])
    assert walk == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, OE]
    assert not rig.dyn.last_brakes.any()
    rig.master.disable()
    assert rig.master.states() == [SOD] * 6
    rig.cycle([0] * 6)
    assert rig.dyn.last_brakes.all()


def test_force_and_position_units(rig):
    rig.master.start()
    rig.master.enable()
    force = np.array([10.0, -20.0, 0.0, 5.0, 600.0, -1000.0])
    frames = rig.frames()
    rig.cycle([0x0F] * 6, force)
    rpdo = [m for m in rig.frames() if m.arbitration_id == 0x201][0]
    assert struct.unpack("<Hh", rpdo.data) == (0x0F, 50)          # 10 N = 50 per mille of 200 N
    rig.cycle([0x0F] * 6, force)
    rig.cycle([0x0F] * 6, force)
    np.testing.assert_allclose(rig.dyn.last_force, [10, -20, 0, 5, 600, -650])   # 0x6072 clips
    # the TPDO samples at SYNC, before the plant steps: at most one step of motion behind
    np.testing.assert_allclose(rig.master.feedback.position_m, rig.dyn.measured_positions(), atol=1e-5)
    assert frames  # the bus carried the enable sequence


def test_quick_stop_holds_the_carriage(rig):
    rig.master.start()
    rig.master.enable()
    rig.master.quick_stop([1])
    states = rig.master.states()
    assert states[1] is QS and states[0] is OE
    rig.cycle([0x0F, 0x02, 0x0F, 0x0F, 0x0F, 0x0F], np.full(6, 50.0))
    rig.cycle([0x0F, 0x02, 0x0F, 0x0F, 0x0F, 0x0F], np.full(6, 50.0))
    assert rig.dyn.last_brakes.tolist() == [False, True, False, False, False, False]
    assert rig.dyn.last_force[1] == 0.0
    rig.master.enable()                     # via disable voltage, then up again
    assert rig.master.states() == [OE] * 6


def test_over_current_fault_emcy_and_reset(rig, monkeypatch):
    monkeypatch.setattr(SimDrive, "OVERCURRENT_TIME_S", 0.002)
    rig.master.start()
    rig.master.enable()
    force = np.zeros(6)
    force[3] = 2000.0                        # saturates drive 4
    for _ in range(20):
        rig.cycle([0x0F] * 6, force)
    assert rig.master.states()[3] is FAULT
    events = rig.master.poll_events()
    emcy = [e for e in events if e.kind == "emcy"]
    assert len(emcy) == 1 and emcy[0].node_id == 4 and emcy[0].code == 0x2310
    assert emcy[0].register == 0x03
    assert "over-current" in emcy[0].message and "current" in emcy[0].message
    with pytest.raises(DriveTimeoutError, match="stuck in FAULT"):
        rig.master.run_to(OE, drives=[3], timeout_s=0.0)
    rig.master.enable()                      # fault reset (rising edge of bit 7), then up
    assert rig.master.states() == [OE] * 6
    assert [e.kind for e in rig.master.poll_events()] == ["emcy_reset"]


def test_master_heartbeat_loss_quick_stops_the_drives(rig):
    rig.master.start()
    rig.master.enable()
    for _ in range(10):
        rig.cycle([0x0F] * 6)
    # the master goes silent: the plant runs on (its clock is the simulated time) without SYNCs
    for _ in range(600):                     # 600 steps of 200 us = 120 ms > 100 ms (0x1016)
        rig.plant._step()
        rig.plant.process_pending()
    drives = rig.plant.drives
    assert all(d.state is QS for d in drives)
    assert all(d.braked for d in drives)
    rig.master._drain()
    emcy = [e for e in rig.master.poll_events() if e.kind == "emcy"]
    assert sorted(e.node_id for e in emcy) == [1, 2, 3, 4, 5, 6]
    assert all(e.code == 0x8130 and "heartbeat" in e.message for e in emcy)


def test_drive_heartbeat_loss_is_an_event(rig):
    rig.master.start()
    rig.master.enable()
    rig.plant.drives[4]._hb_period_s = 0.0          # drive 5 stops its heartbeat
    events = []
    for _ in range(1000):                            # 200 ms of cycles
        rig.cycle([0x0F] * 6)
        events += rig.master.poll_events()
    lost = [e for e in events if e.kind == "heartbeat_lost"]
    assert [e.node_id for e in lost] == [5]
    assert "no heartbeat" in lost[0].message and "q5" in lost[0].message


def test_sdo_abort_names_drive_object_and_meaning(rig):
    rig.master.start()
    with pytest.raises(SdoAbortError) as err:
        rig.master.write_object(2, 0x6072, 0, 6000)     # above the EDS HighLimit 5000
    assert str(err.value) == ("node 3: SDO abort 0x06090031 (Value of parameter written too high) "
                              "writing 0x6072:00 (Max torque)")
    with pytest.raises(SdoAbortError, match=r"0x06010002 \(Attempt to write a read only object\) "
                                            r"writing 0x6041:00 \(Statusword\)"):
        rig.master.write_object(0, 0x6041, 0, 0)


def test_homing_on_current_position_and_home_switch(rig):
    rig.master.start()
    rig.master.enable()
    rig.cycle([0x0F] * 6)
    true_q = rig.dyn.q.copy()
    rig.master.home_on_current_position(true_q)
    for _ in range(3):
        rig.cycle([0x0F] * 6)
    np.testing.assert_allclose(rig.master.feedback.position_m, true_q, atol=2e-7)
    assert rig.master.read_object(0, 0x6061) == 10
    # the home switch (0x60FD bit 2) in TPDO2 and by SDO
    assert rig.master.feedback.home_switch.tolist() == (true_q > 0).tolist()
    assert rig.master.read_home_switch(5) is True and rig.master.read_home_switch(0) is False


def test_boot_timeout_names_the_silent_drive():
    r = Rig(net=network(n=2), start=False)
    try:
        r.plant.drives[1].boot = lambda now: None     # node 2 never sends its boot-up
        r.master.BOOT_TIMEOUT_S = 0.05
        with pytest.raises(DriveTimeoutError, match=r"no boot-up within 0.05 s .* from q2 \(node 2\)"):
            r.master.start()
    finally:
        r.close()


def test_every_tpdo_of_a_sync_is_that_cycles_feedback(rig):
    """The digital-input TPDO of the last drive is sent after its position TPDO; the cycle must
    still see it at the same SYNC (a home switch a cycle late shifts homing by v dt)."""
    rig.dyn.switch_m[:] = 10.0                        # every switch off
    rig.master.start()
    rig.master.enable()
    rig.cycle([0x0F] * 6)
    assert not rig.master.feedback.home_switch.any()
    rig.dyn.switch_m[:] = -10.0                       # every switch on from now on
    fb = rig.cycle([0x0F] * 6)                        # this SYNC samples the switches
    assert fb.home_switch.tolist() == [True] * 6
    assert rig.master.stale_frames == 0
