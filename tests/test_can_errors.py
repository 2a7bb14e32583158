"""CAN bus faults: SocketCAN error frames decoded (drivers.canerror), dispatched to the master as its
bus's events (never as an EMCY or a TPDO), and a ``bus_error`` fault of the cycle naming the bus; a
bus whose socket fails while cycling is a fault too, not a traceback.  Frames built by hand; the
cycle runs on the in-process pair bus (the vcan tier repeats this on SocketCAN)."""

from __future__ import annotations

import struct

import can
import pytest

from drivers import canerror as ce, canframe as cf
from drivers.canerror import decode_error_frame

from cyclehelp import enable_and_hold, plant_cycle, run_until


def data(**bytes_at) -> bytes:
    d = bytearray(8)
    for k, v in bytes_at.items():
        d[int(k[1:])] = v
    return bytes(d)


def test_bus_off_is_a_fault():
    e = decode_error_frame(cf.CAN_ERR_FLAG | ce.CAN_ERR_BUSOFF, bytes(8))
    assert (e.severity, e.what, e.classes) == ("fault", "bus-off", 0x040)


@pytest.mark.parametrize("status, severity, what", [
    (ce.CAN_ERR_CRTL_TX_PASSIVE, "fault", "transmit error passive"),
    (ce.CAN_ERR_CRTL_RX_PASSIVE, "fault", "receive error passive"),
    (ce.CAN_ERR_CRTL_RX_OVERFLOW, "fault", "receive buffer overflow"),
    (ce.CAN_ERR_CRTL_TX_WARNING, "warning", "transmit error warning"),
    (ce.CAN_ERR_CRTL_ACTIVE, "warning", "back to error active"),
    (0x00, "fault", "controller problem (unspecified)"),
])
def test_controller_problems_by_status_byte(status, severity, what):
    e = decode_error_frame(cf.CAN_ERR_FLAG | ce.CAN_ERR_CRTL, data(d1=status))
    assert (e.severity, e.what) == (severity, what)


def test_error_passive_with_counters():
    e = decode_error_frame(cf.CAN_ERR_FLAG | ce.CAN_ERR_CRTL | ce.CAN_ERR_CNT,
                           data(d1=ce.CAN_ERR_CRTL_TX_PASSIVE | ce.CAN_ERR_CRTL_RX_WARNING, d6=135, d7=97))
    assert e.severity == "fault"
    assert e.what == "transmit error passive, receive error warning, error counters tx 135 rx 97"
    assert (e.tx_errors, e.rx_errors) == (135, 97)


def test_lost_arbitration_is_ignored_and_protocol_errors_are_warnings():
    assert decode_error_frame(cf.CAN_ERR_FLAG | ce.CAN_ERR_LOSTARB, data(d0=5)).severity == "ignore"
    e = decode_error_frame(cf.CAN_ERR_FLAG | ce.CAN_ERR_PROT | ce.CAN_ERR_BUSERROR, data(d2=0x04, d3=0x0A))
    assert (e.severity, e.what) == ("warning", "protocol violation, bus error")
    # lost arbitration with a real problem: the problem counts
    assert decode_error_frame(cf.CAN_ERR_FLAG | ce.CAN_ERR_LOSTARB | ce.CAN_ERR_BUSOFF, b"").severity == "fault"
    # the kernel filter the master sets passes every class but lost arbitration
    assert ce.ERROR_MASK & ce.CAN_ERR_LOSTARB == 0 and ce.ERROR_MASK & ce.CAN_ERR_BUSOFF


def test_a_short_error_frame_reads_as_zeros():
    e = decode_error_frame(cf.CAN_ERR_FLAG | ce.CAN_ERR_CRTL, b"\x00\x10")
    assert e.what == "receive error passive"


def _plant_send(hw, msg: can.Message) -> None:
    """A frame onto the bus from the plant's end (as another node or the controller would)."""
    hw.plant.ports[0].bus.send(msg)


def test_error_frame_on_the_bus_is_a_bus_error_fault_naming_the_bus_not_an_emcy():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    # a warning (error counters past 96) is logged, the robot keeps holding
    _plant_send(hw, can.Message(arbitration_id=ce.CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                                data=data(d1=ce.CAN_ERR_CRTL_RX_WARNING)))
    for _ in range(20):
        cyc.step()
    assert cyc.state == "ready" and cyc.fault is None
    # an error frame whose identifier holds an EMCY's COB-ID (0x081 = bus-off | tx timeout):
    # decoded as the bus's error, not as drive 1's EMCY
    _plant_send(hw, can.Message(arbitration_id=ce.CAN_ERR_BUSOFF | ce.CAN_ERR_TX_TIMEOUT | 0x080,
                                is_error_frame=True, is_extended_id=False, data=bytes(8)))
    run_until(cyc, lambda c: c.state == "fault", 20)
    f = cyc.fault
    assert f.kind == "bus_error" and f.drive is None
    assert f.values == {"bus": "arrow0"}
    assert f.message.startswith("bus 'arrow0' (arrow0): ") and "bus-off" in f.message
    assert "EMCY" not in f.message
    assert hw.request.value == "quick_stop"          # bus_error's reaction
    assert hw.master.codec.error_frames == 2


def test_an_extended_frame_with_a_tpdos_low_bits_never_reaches_the_cycle():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    q = cyc.q.copy()
    for _ in range(5):
        _plant_send(hw, can.Message(arbitration_id=0x00000181, is_extended_id=True,
                                    data=struct.pack("<Hi", 0x0237, 10_000_000)))   # 1 m, "enabled"
        cyc.step()
    assert cyc.state == "ready" and cyc.fault is None
    assert abs(cyc.q[0] - q[0]) < 1e-4               # not the 1 m the bogus frame carried


def test_a_bus_whose_socket_fails_while_cycling_is_a_bus_error_fault():
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    hw.master._ports[0].bus.socket.close()   # the master's end of the in-process bus: every call fails (EBADF)
    run_until(cyc, lambda c: c.state == "fault", 20)
    f = cyc.fault
    assert f.kind == "bus_error" and f.values == {"bus": "arrow0"}
    assert f.message.startswith("bus 'arrow0': ") and "failed" in f.message
    for _ in range(20):                              # the cycle goes on, one event only
        cyc.step()
    assert cyc.state == "fault" and cyc.fault is f
