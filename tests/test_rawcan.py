"""The raw-frame cyclic path (drivers.cyclic, drivers.canframe) in process, without SocketCAN.

The raw path runs here on a pair of UDP sockets on 127.0.0.1 (unicast, host namespace: nothing
leaves the machine), each carrying SocketCAN structs exactly as a raw CAN socket reads them:
``PairBus`` is a python-can bus with ``raw_frame_sockets`` like :class:`drivers.udpcan.UdpCanBus`.
"""

from __future__ import annotations

import select
import socket
import struct
import time

import can
import numpy as np
import pytest
from test_can_support import Carriages, network

from drivers import canframe as cf
from drivers.frameports import PythonCanFramePort, RawFramePort
from drivers.master import Master
from sim_plant.plant import SimPlant


class PairBus(can.BusABC):
    """One end of a UDP socket pair on 127.0.0.1 carrying SocketCAN structs; filters recorded."""

    def __init__(self, sock: socket.socket, **kwargs):
        self.socket = sock
        self.filters_set: list[bytes] = []
        self._buf = bytearray(cf.CANFD_MTU)
        super().__init__(channel="pair", **kwargs)

    @staticmethod
    def pair() -> tuple["PairBus", "PairBus"]:
        a, b = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
        for s in (a, b):
            s.bind(("127.0.0.1", 0))
        a.connect(b.getsockname())
        b.connect(a.getsockname())
        return PairBus(a), PairBus(b)

    def raw_frame_sockets(self):
        return self.socket, self.socket

    def set_can_filter_bytes(self, data: bytes) -> None:
        self.filters_set.append(data)

    def send(self, msg, timeout=None):
        self.socket.send(cf.pack_message(msg))

    def _recv_internal(self, timeout):
        if timeout is None or timeout > 0:
            if not select.select([self.socket], [], [], timeout)[0]:
                return None, False
        try:
            n = self.socket.recv_into(self._buf, cf.CANFD_MTU, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None, False
        return cf.unpack_message(self._buf, n, time.time()), False

    def shutdown(self):
        super().shutdown()
        self.socket.close()


# ---------------------------------------------------------------------- frame layout
MESSAGES = [
    can.Message(arbitration_id=0x181, data=b"\x37\x02\x10\x27\x00\x00", is_extended_id=False),
    can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=True),
    can.Message(arbitration_id=0x1ABCDEF0 & cf.CAN_EFF_MASK, data=bytes(8), is_extended_id=True),
    can.Message(arbitration_id=0x281, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(arbitration_id=0x201, data=bytes(range(12)), is_fd=True, bitrate_switch=True,
                is_extended_id=False),
    can.Message(arbitration_id=0x201, data=bytes(range(64)), is_fd=True, error_state_indicator=True,
                is_extended_id=False),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: f"{m.arbitration_id:x}{'-fd' if m.is_fd else ''}")
def test_frame_layout_is_python_cans_socketcan_layout(msg):
    from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame

    mine, theirs = cf.pack_message(msg), build_can_frame(msg)
    assert len(mine) == (cf.CANFD_MTU if msg.is_fd else cf.CAN_MTU) == len(theirs)
    assert mine[:7] == theirs[:7] and mine[8:8 + len(msg.data)] == theirs[8:8 + len(msg.data)]  # byte 7: len8_dlc
    assert dissect_can_frame(mine)[0::2] == dissect_can_frame(theirs)[0::2]
    back = cf.unpack_message(mine, len(mine))
    assert back.equals(msg, timestamp_delta=None, check_direction=False)


def test_flags_and_header_fields():
    err = can.Message(arbitration_id=0x004, data=bytes(8), is_error_frame=True, is_extended_id=False)
    cid, length = cf.HEADER.unpack_from(cf.pack_message(err))
    assert cid == cf.CAN_ERR_FLAG | 0x004 and length == 8
    assert cf.unpack_message(cf.pack_message(err), 16).is_error_frame
    fd = cf.pack_message(MESSAGES[5])
    assert cf.FD_HEADER.unpack_from(fd) == (0x201, 12, cf.CANFD_FDF | cf.CANFD_BRS)
    with pytest.raises(ValueError, match="at most 8 bytes"):
        cf.pack_message(can.Message(arbitration_id=1, data=bytes(12), is_fd=False))
    with pytest.raises(ValueError, match="16 or 72 bytes"):
        cf.unpack_message(bytes(20), 20)


def test_kernel_filter_bytes_match_one_data_frame_id():
    data = cf.filter_bytes(cf.exact_filters([0x701, 0x181, 0x181]))
    assert data == struct.pack("=IIII", 0x181, 0xC00007FF, 0x701, 0xC00007FF)
    pairs = cf.parse_filter_bytes(data)
    assert cf.passes(pairs, 0x181) and cf.passes(pairs, 0x701)
    assert not cf.passes(pairs, 0x182)
    assert not cf.passes(pairs, cf.CAN_EFF_FLAG | 0x181)        # extended, same low bits
    assert not cf.passes(pairs, cf.CAN_RTR_FLAG | 0x181)        # remote request
    assert not cf.passes(pairs, 0x10000181 | cf.CAN_EFF_FLAG)
    with pytest.raises(ValueError, match="not an 11-bit"):
        cf.exact_filters([0x800])
    # python-can's filter dicts pack as its socketcan interface packs them
    from can.interfaces.socketcan.utils import pack_filters
    dicts = [{"can_id": 0x181, "can_mask": 0x7FF, "extended": False},
             {"can_id": 0x12345, "can_mask": 0x1FFFFFFF, "extended": True}, {"can_id": 0x80, "can_mask": 0x780}]
    assert cf.filter_bytes(cf.filter_pairs(dicts)) == pack_filters(dicts)


# ---------------------------------------------------------------------- frame ports
def test_master_picks_the_raw_port_where_the_bus_has_one():
    net = network(2)
    a, b = PairBus.pair()
    m = Master(net, buses={"can0": a})
    try:
        assert m.raw_path == {"can0": True}
        assert isinstance(m.codec.lanes[0].port, RawFramePort)
        # the master's kernel filters: its drives' TPDOs, EMCY, heartbeats and SDO replies, exactly
        want = sorted({0x181, 0x182, 0x281, 0x282, 0x081, 0x082, 0x701, 0x702, 0x581, 0x582})
        assert a.filters_set == [cf.filter_bytes([(c, cf.EXACT_SFF_MASK) for c in want])]
    finally:
        m.close()
        b.shutdown()
    v = Master(network(2))
    try:
        assert v.raw_path == {"can0": False}
        assert isinstance(v.codec.lanes[0].port, PythonCanFramePort)
    finally:
        v.close()


def test_a_recorded_bus_takes_the_python_can_path(tmp_path):
    a, b = PairBus.pair()
    m = Master(network(1), buses={"can0": a}, record={"can0": str(tmp_path / "rec.log")})
    try:
        assert m.raw_path == {"can0": False}
    finally:
        m.close()
        b.shutdown()


def _frame(cid: int, data: bytes = b"", fd: bool = False) -> bytes:
    if fd:
        return cf.CANFD_FRAME.pack(cid, len(data), cf.CANFD_FDF | cf.CANFD_BRS, data)
    return cf.CAN_FRAME.pack(cid, len(data), data)


def test_codec_on_raw_frames_decodes_only_its_tpdos():
    """SYNC and RPDOs go out as can_frame structs; TPDOs in; extended, remote and error frames
    with a TPDO's low bits are never decoded; short TPDOs are bad frames, late ones stale."""
    a, drives = PairBus.pair()
    m = Master(network(2), buses={"can0": a})
    peer = drives.socket
    try:
        m.send_sync()
        m.send_commands(np.array([0x0F, 0x06], dtype=np.uint16), np.array([10.0, -5.0]))
        hb, sync, r1, r2 = [peer.recv(72) for _ in range(4)]
        assert hb == _frame(0x77F, b"\x05")                         # the first SYNC: heartbeat due
        assert sync == _frame(0x080)
        assert r1 == _frame(0x201, struct.pack("<Hh", 0x0F, 50))     # 10 N at 200 N rated: 50 per mille
        assert r2 == _frame(0x202, struct.pack("<Hh", 0x06, -25))
        sw_pos = struct.Struct("<Hi")
        for cid, data in [(0x181 | cf.CAN_EFF_FLAG, sw_pos.pack(0x0237, 999)),      # extended
                          (0x181 | cf.CAN_RTR_FLAG, b""),                           # remote
                          (0x181 | cf.CAN_ERR_FLAG, sw_pos.pack(0x0237, 998)),      # error frame
                          (0x183, sw_pos.pack(0x0237, 997)),                        # not ours
                          (0x181, sw_pos.pack(0x0237, 12345)), (0x281, struct.pack("<I", 4)),
                          (0x182, b"\x37\x02"),                                     # too short
                          (0x282, struct.pack("<I", 0))]:
            peer.send(_frame(cid, data))
        deadline = time.monotonic() + 10.0
        fb = m.collect_feedback(time.monotonic() + 0.5)
        while not fb.fresh[0] and time.monotonic() < deadline:   # pragma: no cover (loaded host)
            fb = m.collect_feedback(time.monotonic() + 0.5)
        assert fb.fresh.tolist() == [True, False]
        assert fb.statusword[0] == 0x0237 and fb.position_m[0] == pytest.approx(12345 / 1e7)
        assert fb.home_switch.tolist() == [True, False]
        assert m.bad_frames == 1 and m.codec.error_frames == 1 and m.stale_frames == 0
        assert fb.missed.tolist() == [0, 1]
        # a TPDO after its cycle: stale at the next SYNC, never fresh
        peer.send(_frame(0x182, sw_pos.pack(0x0237, 777)))
        deadline = time.monotonic() + 10.0
        while m.stale_frames == 0 and time.monotonic() < deadline:
            m.send_sync()
        assert m.stale_frames == 1 and not m.feedback.fresh.any()
    finally:
        m.close()
        drives.shutdown()


def test_codec_fd_frames_are_canfd_structs():
    from dataclasses import replace
    net = network(1)
    net = replace(net, buses=(replace(net.buses[0], fd=True),))
    a, drives = PairBus.pair()
    m = Master(net, buses={"can0": a})
    try:
        m.codec.send_sync()
        m.send_commands(np.array([0x0F], dtype=np.uint16), np.array([20.0]))
        assert drives.socket.recv(72) == _frame(0x080)                    # SYNC stays classic
        assert drives.socket.recv(72) == _frame(0x201, struct.pack("<Hh", 0x0F, 100) + bytes(0), fd=True)
        drives.socket.send(_frame(0x181, struct.Struct("<Hi").pack(0x0237, -5) + bytes(6), fd=True))
        drives.socket.send(_frame(0x281, struct.pack("<I", 0), fd=True))
        fb = m.collect_feedback(time.monotonic() + 10.0)
        assert fb.fresh[0] and fb.position_m[0] == pytest.approx(-5e-7)
    finally:
        m.close()
        drives.shutdown()


# ---------------------------------------------------------------------- against the simulated drives
def _lockstep_run(raw: bool, cycles: int = 300) -> tuple[np.ndarray, tuple]:
    """Boot, enable, home and push the carriages with the simulated drives; every cycle's feedback."""
    net = network(6)
    if raw:
        mine, theirs = PairBus.pair()
        buses_m, buses_p = {"can0": mine}, {"can0": theirs}
    else:
        ch = net.buses[0].channel
        buses_m = {"can0": can.Bus(interface="virtual", channel=ch)}
        buses_p = {"can0": can.Bus(interface="virtual", channel=ch)}
    dyn = Carriages(6, dt=1.0 / net.cycle_rate_hz)
    plant = SimPlant(dyn, net, buses=buses_p)
    m = Master(net, buses=buses_m, pump=plant.process_pending, clock=lambda: dyn.t)
    rows = []
    try:
        assert m.raw_path == {"can0": raw}
        plant.start()
        m.start()
        m.enable()
        m.home_on_current_position([0.1 * i for i in range(6)])
        cw = np.full(6, 0x0F, dtype=np.uint16)
        for k in range(cycles):
            m.send_sync()
            plant.process_pending()
            fb = m.collect_feedback(time.monotonic() + 10.0)
            rows.append(np.r_[fb.statusword, fb.position_m, fb.digital_inputs, fb.home_switch, fb.fresh,
                              fb.missed])
            m.send_commands(cw, 30.0 * np.sin(np.arange(6) + k * 0.05))
        m.disable()
        return np.array(rows), (m.stale_frames, m.bad_frames, [str(s) for s in m.states()])
    finally:
        m.close()
        plant.close()


def test_raw_codec_gives_the_python_can_run_frame_by_frame():
    """The same lockstep scenario through the raw codec and through python-can virtual buses:
    identical feedback in every cycle (and every TPDO of every cycle fresh)."""
    ref, ref_end = _lockstep_run(raw=False)
    raw, raw_end = _lockstep_run(raw=True)
    assert ref[:, 24:30].all()                               # fresh, every cycle
    assert np.ptp(ref[:, 6:12], axis=0).min() > 1e-5         # the carriages moved
    assert ref[:, 18:24].any() and not ref[:, 18:24].all()   # a home switch changed
    assert np.array_equal(ref, raw)
    assert ref_end == raw_end == (0, 0, ["SWITCH ON DISABLED"] * 6)
