"""The batched raw path over udp_can, against the simulated drives: only inside a private network
namespace (tests/test_batchio.py::test_batched_path_over_udp_can_in_a_private_network_namespace
runs this file there; collected anywhere else, every test here skips)."""

from __future__ import annotations

import itertools
import os
import time
from dataclasses import replace

import can
import numpy as np

from nshelp import WAIT_S, only_in_namespace

pytestmark = only_in_namespace("tests/test_batchio.py::test_batched_path_over_udp_can_in_a_private_network_namespace")

_names = itertools.count()


def _run(batched: bool, cycles: int = 300):
    """Master and SimPlant on one udp_can bus in one process (lockstep), an intruder sending
    extended, remote, foreign, heartbeat-like and error frames; every cycle's feedback."""
    from test_can_support import Carriages, network

    from drivers.cyclic import CyclicCodec
    from drivers.master import Master
    from drivers.udpcan import UdpCanBus
    from sim_plant.plant import SimPlant

    channel = f"batchio-test-{os.getpid()}-{next(_names)}"
    net = network(6)
    net = replace(net, buses=(replace(net.buses[0], interface="udp_can", channel=channel),))
    dyn = Carriages(6, dt=1.0 / net.cycle_rate_hz)
    plant = SimPlant(dyn, net)
    old = CyclicCodec.BATCHED
    CyclicCodec.BATCHED = batched
    try:
        m = Master(net, pump=plant.process_pending, clock=lambda: dyn.t)
    finally:
        CyclicCodec.BATCHED = old
    intruder = UdpCanBus(channel=channel)
    rows = []
    try:
        assert m.raw_path == {"can0": True} and m.codec.batched == [batched]
        plant.start()
        m.start()
        m.enable()
        m.home_on_current_position([0.05 * i for i in range(6)])
        cw = np.full(6, 0x0F, dtype=np.uint16)
        bogus = [can.Message(arbitration_id=0x181, data=b"\x00\x00\x99\x99\x99\x00", is_extended_id=True),
                 can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=6, is_extended_id=False),
                 can.Message(arbitration_id=0x183 | 0x40, data=b"\x00" * 6, is_extended_id=False),
                 can.Message(arbitration_id=0x040, data=bytes(8), is_error_frame=True, is_extended_id=False),
                 can.Message(arbitration_id=0x182, data=b"\x37\x02", is_extended_id=False)]   # too short
        for k in range(cycles):
            if k % 10 == 0:
                intruder.send(bogus[(k // 10) % len(bogus)])
            syncs = plant.syncs
            m.send_sync()
            deadline = time.monotonic() + WAIT_S
            while plant.syncs == syncs and time.monotonic() < deadline:
                plant.process_pending()
            fb = m.collect_feedback(time.monotonic() + WAIT_S)
            rows.append(np.r_[fb.statusword, fb.position_m, fb.digital_inputs, fb.home_switch, fb.fresh,
                              fb.missed])
            m.send_commands(cw, 40.0 * np.sin(np.arange(6) + k * 0.05))
        end = (m.stale_frames, m.codec.error_frames, [str(s) for s in m.states()])
        m.disable()
        return np.array(rows), end, m.bad_frames
    finally:
        m.close()
        plant.close()
        intruder.shutdown()


def test_batched_and_per_frame_give_the_same_feedback_against_the_simulated_drives():
    batched, b_end, b_bad = _run(batched=True)
    per_frame, p_end, p_bad = _run(batched=False)
    assert batched[:, 24:30].all()                               # fresh, every cycle
    assert np.ptp(batched[:, 6:12], axis=0).min() > 1e-5         # the carriages moved
    assert np.array_equal(batched, per_frame)
    assert b_end == p_end and b_end[0] == 0 and b_end[1] > 0     # no stale TPDO; error frames counted
    assert b_end[2] == ["OPERATION ENABLED"] * 6
    # the short TPDO may be taken for the cycle's own or arrive after it: bad either way, the same
    assert b_bad == p_bad
