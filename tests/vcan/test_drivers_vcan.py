"""The CANopen master (drivers/) against arrow-sim as two processes on a vcan (vcan2: vcan0 is the
two-process cell's, tests/vcan/test_cell_vcan.py), over SocketCAN."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from vcanhelp import HERE_CONFIG, arrow_sim, vcan_interface

pytestmark = pytest.mark.vcan

#: config/vcan.yaml with start-up timeouts wide enough for the guest
CONFIG = HERE_CONFIG / "cell.yaml"
#: lockstep cycles with the drives enabled (the guest runs some 30 of them a second)
CYCLES = 300
#: upper bound for one SYNC's answer (the plant is another process of a slow machine)
ANSWER_S = 10.0


def _master(config=CONFIG, channel="vcan2", **net_changes):
    from arrowd.config import load_config
    from arrowd.config.bus import network_settings
    from drivers import Master

    net = network_settings(load_config(config))
    net = replace(net, buses=tuple(replace(b, channel=channel) for b in net.buses), **net_changes)
    holder = []
    m = Master(net, clock=lambda: holder[0].cycles / net.cycle_rate_hz)
    holder.append(m)
    return m


def test_master_boots_configures_enables_and_cycles_arrow_sim_on_a_vcan():
    from drivers import State

    with vcan_interface("vcan2", 16):
        sim = arrow_sim(CONFIG, "vcan2", wait=False)
        try:
            with _master() as m:
                sim.wait_for("drives on socketcan")
                assert m.raw_path == {"arrow0": True}          # the cycle's raw socket path
                assert m.codec.batched == [True]
                m.start()                                      # boot, SDO writes read back, NMT start
                assert m.nmt_state == ["OPERATIONAL"] * 6
                # the configuration read back by SDO over the vcan
                for i in range(6):
                    assert m.read_object(i, 0x6060) == 10                  # CST
                    assert m.read_object(i, 0x1006) == 200                 # SYNC period, us
                    assert m.read_object(i, 0x1017) == 50                  # heartbeat, ms
                    assert m.read_object(i, 0x1A00, 1) == 0x60410010       # TPDO1: statusword ...
                    assert m.read_object(i, 0x1A00, 2) == 0x60640020       # ... and position
                m.enable()
                assert m.states() == [State.OPERATION_ENABLED] * 6
                cw = np.full(6, 0x0F, dtype=np.uint16)
                fresh = 0
                start = m.feedback.position_m.copy()
                for _ in range(CYCLES):
                    m.send_sync()
                    fb = m.collect_feedback(time.monotonic() + ANSWER_S)
                    fresh += int(fb.fresh.sum())
                    m.send_commands(cw, np.full(6, 20.0))             # 20 N on every carriage
                events = [e.kind for e in m.poll_events()]
                moved = m.feedback.position_m - start
                m.disable()
                assert m.states() == [State.SWITCH_ON_DISABLED] * 6
                assert fresh == 6 * CYCLES                            # every TPDO of every cycle
                assert m.bad_frames == 0
                assert events == []
                # 20 N for 60 ms of plant time moved every carriage (the plant's sign per drive)
                assert np.all(np.abs(moved) > 1e-6), moved
        finally:
            sim.stop()
