"""An independent master: canopen's BaseNode402 drives one simulated drive (its own Notifier thread,
SYNC producer and PDO classes), with the plant running in real time in a thread."""

import threading

import canopen
import pytest
from test_can_support import Carriages, network

from drivers.master import DEFAULT_EDS
from sim_plant.plant import SimPlant


def test_base_node_402_reaches_operation_enabled():
    net = network(n=1)
    ch = net.buses[0].channel
    dyn = Carriages(1)
    plant = SimPlant(dyn, net, lockstep=False)
    stop = threading.Event()
    thread = threading.Thread(target=plant.run_forever, args=(stop,), daemon=True)
    network_ = canopen.Network()
    network_.connect(interface="virtual", channel=ch)
    try:
        node = canopen.BaseNode402(1, DEFAULT_EDS)
        network_.add_node(node)
        thread.start()
        node.nmt.state = "RESET"
        node.nmt.wait_for_bootup(2)
        assert node.sdo[0x1000].raw == 0x00020192
        node.sdo[0x6060].raw = 10
        node.setup_402_state_machine(read_pdos=True)     # finds 0x6041 in TPDO1, 0x6040 in RPDO1
        node.nmt.state = "OPERATIONAL"
        network_.sync.start(0.005)
        node.rpdo[1].start(0.005)        # a synchronous RPDO (type 1) is sent periodically by canopen
        node.state = "SWITCH ON DISABLED"
        for target in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"):
            node.state = target
        assert node.state == "OPERATION ENABLED"
        # by SDO
        assert node.sdo[0x6041].raw & 0x6F == 0x27
        pos_sdo = node.sdo[0x6064].raw
        assert pos_sdo == pytest.approx((dyn.q[0] + 0.01) * 1e7, abs=2)
        # by PDO (TPDO1 on SYNC)
        node.tpdo[1].wait_for_reception(1.0)
        assert node.tpdo[1]["Statusword"].raw & 0x6F == 0x27
        assert node.tpdo[1]["Position actual value"].raw == pytest.approx(pos_sdo, abs=2)
        assert node.sdo[0x6061].raw == 10
    finally:
        network_.sync.stop()
        node.rpdo[1].stop()
        stop.set()
        thread.join(2)
        network_.disconnect()
        plant.close()
