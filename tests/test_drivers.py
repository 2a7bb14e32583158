"""drivers/: the pure parts (402 transitions, statusword decoding, errors, settings)."""

import socket

import pytest

from drivers import DriveSettings, PdoSettings, SdoAbortError, State, decode_statusword, transition
from drivers.bus import open_bus
from drivers.errors import BusUnavailableError
from drivers.settings import BusSettings

S = State

TRANSITIONS = [  # (state, target, controlword)
    (S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED, 0x06),
    (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED, 0x0F),
    (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, 0x07),
    (S.SWITCHED_ON, S.OPERATION_ENABLED, 0x0F),
    (S.OPERATION_ENABLED, S.OPERATION_ENABLED, 0x0F),
    (S.OPERATION_ENABLED, S.SWITCHED_ON, 0x07),
    (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON, 0x06),
    (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, 0x00),
    (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, 0x02),
    (S.QUICK_STOP_ACTIVE, S.QUICK_STOP_ACTIVE, 0x02),
    (S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, 0x00),
    (S.FAULT, S.OPERATION_ENABLED, 0x80),
    (S.FAULT, S.SWITCH_ON_DISABLED, 0x80),
    (S.FAULT_REACTION_ACTIVE, S.OPERATION_ENABLED, 0x00),
    (S.NOT_READY_TO_SWITCH_ON, S.OPERATION_ENABLED, 0x00),
    (S.SWITCHED_ON, S.SWITCH_ON_DISABLED, 0x00),
    (S.SWITCH_ON_DISABLED, S.SWITCH_ON_DISABLED, 0x00),
]


@pytest.mark.parametrize("state,target,cw", TRANSITIONS)
def test_transition_table(state, target, cw):
    assert transition(state, target) == cw


def test_transition_refuses_fault_as_target():
    with pytest.raises(ValueError, match="cannot aim a drive at FAULT"):
        transition(S.SWITCHED_ON, S.FAULT)


@pytest.mark.parametrize("sw,state", [(0x0000, S.NOT_READY_TO_SWITCH_ON), (0x0240, S.SWITCH_ON_DISABLED),
                                      (0x0231, S.READY_TO_SWITCH_ON), (0x0233, S.SWITCHED_ON),
                                      (0x0237, S.OPERATION_ENABLED), (0x1637, S.OPERATION_ENABLED),
                                      (0x0217, S.QUICK_STOP_ACTIVE), (0x021F, S.FAULT_REACTION_ACTIVE),
                                      (0x0208, S.FAULT), (0x0228, S.FAULT)])
def test_decode_statusword(sw, state):
    assert decode_statusword(sw) is state


def test_sdo_abort_message_names_node_object_and_meaning():
    e = SdoAbortError(3, 0x6072, 0, 0x06090030, "writing", "Max torque")
    assert str(e) == ("node 3: SDO abort 0x06090030 (Value range of parameter exceeded) "
                      "writing 0x6072:00 (Max torque)")
    assert e.node_id == 3 and e.code == 0x06090030


def test_settings_refuse_bad_mappings():
    with pytest.raises(ValueError, match="must map 0x6041 and 0x6064"):
        DriveSettings("q1", 1, "b", tpdos=(PdoSettings(1, (0x6041,)),))
    with pytest.raises(ValueError, match="not mappable"):
        PdoSettings(1, (0x1234,))
    with pytest.raises(ValueError, match="node_id must be 1..127, got 0"):
        DriveSettings("q1", 0, "b")


def test_unit_conversions():
    d = DriveSettings("q1", 1, "b", counts_per_m=1e7, direction=-1, rated_force_n=200.0, max_force_n=650.0)
    assert d.counts(0.0123) == -123000
    assert d.max_torque_permille == 3250
    assert d.permille_per_n == 5.0
    assert d.tpdo_cob_id(1) == 0x181 and d.rpdo_cob_id(1) == 0x201 and d.tpdo_cob_id(2) == 0x281


def test_socketcan_without_kernel_support_is_a_clear_error():
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        pytest.skip("this kernel has SocketCAN")
    except OSError:
        pass
    with pytest.raises(BusUnavailableError, match="this kernel has no SocketCAN"):
        open_bus(BusSettings("cell", interface="socketcan", channel="can0"))
