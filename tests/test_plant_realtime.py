"""The real-time plant loop: SYNC steps the dynamics in whole periods, timers wake a silent bus,
frames go through the plant's receive/send seam."""

import struct
import threading

import can
import numpy as np
from test_can_support import Carriages, network

from sim_plant.plant import SimPlant


def _operational(plant):
    for d in plant.drives:
        d.boot(0.0)
        d.on_nmt(bytes([0x01, 0]), 0.0)
    assert all(d.nmt_state == 0x05 for d in plant.drives)


def test_a_sync_steps_the_dynamics_to_its_time_in_whole_periods():
    net = network(n=2)
    dyn = Carriages(2)
    sent = []
    with SimPlant(dyn, net, lockstep=False) as plant:
        for d in plant.drives:
            d._send = sent.append
        plant._started = True
        _operational(plant)
        plant._frame(0, 0x080, b"", 0.01049)             # SYNC at 10.49 ms: 52 whole periods
        assert round(dyn.t / dyn.dt) == 52 and plant.syncs == 1
        tpdo = [m for m in sent if m.arbitration_id == 0x181][-1]
        sw, pos = struct.unpack("<Hi", tpdo.data)
        assert pos == round(dyn.measured_positions()[0] * 1e7)       # sampled after catching up
        # the TPDOs went out first; the period after this SYNC is integrated next, with the forces
        # latched at it (run_forever and process_pending step what is due)
        assert plant._steps_due == 1
        plant._step(plant._steps_due)
        plant._steps_due = 0
        assert round(dyn.t / dyn.dt) == 53
        plant._frame(0, 0x080, b"", 0.01051)             # 0.02 ms later: ahead of the clock, no step
        assert round(dyn.t / dyn.dt) == 53
        plant._steps_due = 0
        # an RPDO is latched at the next SYNC, which applies it after stepping with the old force
        plant._frame(0, 0x201, struct.pack("<Hh", 0x06, 0), 0.0106)
        assert plant.drives[0].controlword == 0
        plant._frame(0, 0x080, b"", 0.0108)             # 54 periods: one caught up
        assert round(dyn.t / dyn.dt) == 54 and plant.drives[0].controlword == 0x06


def test_lockstep_sync_steps_exactly_one_period():
    net = network(n=1)
    dyn = Carriages(1)
    with SimPlant(dyn, net, lockstep=True) as plant:
        _operational(plant)
        for _ in range(3):
            plant._frame(0, 0x080, b"", 5.0)             # lockstep ignores the wall clock
            plant._step()
        assert round(dyn.t / dyn.dt) == 3


def _recv_until(bus, pred, timeout=5.0):
    """Frames from ``bus`` until one satisfies ``pred`` (that one last); fails after ``timeout`` of silence."""
    out = []
    while True:
        m = bus.recv(timeout)
        assert m is not None, f"no frame; got {[hex(f.arbitration_id) for f in out]}"
        out.append(m)
        if pred(m):
            return out


def test_run_forever_wakes_for_timers_on_a_silent_bus_and_advances_the_plant():
    net = network(n=2)
    ch = net.buses[0].channel
    dyn = Carriages(2)
    plant = SimPlant(dyn, net, lockstep=False)
    spy = can.Bus(interface="virtual", channel=ch)
    master = can.Bus(interface="virtual", channel=ch)
    stop = threading.Event()
    th = threading.Thread(target=plant.run_forever, args=(stop,), daemon=True)

    def sdo_write(nid, index, sub, value, size):
        cmd = {2: 0x2B, 4: 0x23}[size]                    # expedited download of 2 or 4 bytes
        master.send(can.Message(arbitration_id=0x600 + nid, is_extended_id=False,
                                data=struct.pack("<BHBI", cmd, index, sub, value)))
        reply = _recv_until(master, lambda m: m.arbitration_id == 0x580 + nid)[-1]
        assert reply.data[0] == 0x60

    try:
        th.start()
        boot = {m.arbitration_id for m in (spy.recv(2.0), spy.recv(2.0))}
        assert boot == {0x701, 0x702}
        for nid in (1, 2):
            sdo_write(nid, 0x1017, 0, 20, 2)              # heartbeat every 20 ms
            sdo_write(nid, 0x1016, 1, 127 << 16 | 60, 4)  # the master's heartbeat within 60 ms
        master.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))
        # nothing more from the master: only the drives' timers wake the blocked receive
        beats = _recv_until(spy, lambda m: m.arbitration_id == 0x082)
        hb = [m for m in beats if m.arbitration_id in (0x701, 0x702)]
        emcy = [m for m in beats if m.arbitration_id in (0x081, 0x082)]
        assert hb and all(bytes(m.data) == b"\x7f" for m in hb)
        assert [struct.unpack_from("<H", m.data)[0] for m in emcy] == [0x8130, 0x8130]
        assert dyn.t > 0.0 and abs(dyn.t / dyn.dt - round(dyn.t / dyn.dt)) < 1e-6
        # NMT start and a SYNC reach the plant through the same blocking receive
        master.send(can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False))
        master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        got = {m.arbitration_id for m in _recv_until(spy, lambda m: m.arbitration_id == 0x182)}
        assert 0x181 in got and plant.syncs == 1
    finally:
        stop.set()
        th.join(5)
        assert not th.is_alive()
        for b in (spy, master):
            b.shutdown()
        plant.close()
    assert np.isfinite(dyn.q).all()


def test_the_batched_real_time_loop_latches_a_burst_of_rpdos_at_its_sync_and_answers_it():
    """On a raw bus with the compiled drive bank, ``run_forever`` in real time waits until the bus
    is readable and takes everything queued in one pass (``SimPlant._batched_pass``): the
    RPDOs a master sends just before its SYNC are latched at that SYNC, each drive's TPDO answers
    it, and the bank's kernel did the SYNC (not the per-drive Python path)."""
    from drivers.pairbus import bus_pair

    net = network(n=2)
    master, plant_end = bus_pair("rt-batched", fd=False)
    dyn = Carriages(2)
    plant = SimPlant(dyn, net, lockstep=False, buses={"can0": plant_end})
    assert plant._receivers[0] is not None           # the raw receive side of the bank
    one_by_one = []
    plant._receive = lambda *a: one_by_one.append(a)  # the frame-by-frame reader is never used
    stop = threading.Event()
    th = threading.Thread(target=plant.run_forever, args=(stop,), daemon=True)
    try:
        th.start()
        boot = _recv_until(master, lambda m: m.arbitration_id == 0x702)
        assert {m.arbitration_id for m in boot} >= {0x701, 0x702}
        master.send(can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False))
        for nid in (1, 2):                               # controlword "shutdown", torque 0; then SYNC
            master.send(can.Message(arbitration_id=0x200 + nid, data=struct.pack("<Hh", 0x06, 0),
                                    is_extended_id=False))
        master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        got = []
        while not {0x181, 0x182} <= {m.arbitration_id for m in got}:
            got += _recv_until(master, lambda m: m.arbitration_id in (0x181, 0x182))
        assert plant.syncs == 1
        assert [d.controlword for d in plant.drives] == [0x06, 0x06]
        assert one_by_one == []
    finally:
        stop.set()
        th.join(5.0)
        plant.close()
        master.shutdown()
    assert not th.is_alive()
