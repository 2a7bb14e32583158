"""udp_can on multicast: only inside a private network namespace.

tests/test_udpcan.py::test_udp_can_in_a_private_network_namespace runs this file there (``unshare
-n``, lo up, 224.0.0.0/4 routed to lo); collected anywhere else, every test here skips.  No test
waits for "nothing arrives": a marker frame sent after the frames that must be dropped shows they
were (the kernel keeps datagram order).
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from dataclasses import replace

import can
import numpy as np
import pytest

from drivers import canframe as cf

from conftest import ROOT
from nshelp import WAIT_S, only_in_namespace

pytestmark = only_in_namespace("tests/test_udpcan.py::test_udp_can_in_a_private_network_namespace")

_names = itertools.count()


@pytest.fixture
def channel():
    return f"udpcan-test-{os.getpid()}-{next(_names)}"


@pytest.fixture
def plugin(monkeypatch):
    """udp_can as python-can sees an installed plugin (the entry point of pyproject.toml)."""
    import can.interfaces
    import can.util
    monkeypatch.setitem(can.interfaces.BACKENDS, "udp_can", ("drivers.udpcan", "UdpCanBus"))
    monkeypatch.setattr(can.util, "VALID_INTERFACES", can.util.VALID_INTERFACES | {"udp_can"})


@pytest.fixture
def buses():
    opened: list = []
    yield opened
    for b in opened:
        b.shutdown()


def msg(cid, data=b"\x01", **kw):
    return can.Message(arbitration_id=cid, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


def test_python_can_bus_like_vcan(plugin, channel, buses):
    a = can.Bus(interface="udp_can", channel=channel)
    b = can.Bus(interface="udp_can", channel=channel)
    c = can.Bus(interface="udp_can", channel=channel, receive_own_messages=True)
    other = can.Bus(interface="udp_can", channel=channel + "-x")
    buses += [a, b, c, other]
    assert type(a).__name__ == "UdpCanBus"
    a.send(msg(0x181, b"\x11\x22"))
    a.send(msg(0x7FF, b"marker"))
    for rx in (b, c):
        got = rx.recv(WAIT_S)
        assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x181, b"\x11\x22", False)
        assert rx.recv(WAIT_S).arbitration_id == 0x7FF
    assert a.recv(0.0) is None                       # own frames: not received back
    c.send(msg(0x123))
    assert c.recv(WAIT_S).arbitration_id == 0x123    # receive_own_messages
    assert b.recv(WAIT_S).arbitration_id == 0x123
    assert b.recv(0.0) is None and other.recv(0.0) is None       # no duplicates; other channel apart
    t0 = time.monotonic()
    assert b.recv(0.02) is None and time.monotonic() - t0 >= 0.02


def test_classic_and_fd(plugin, channel, buses):
    classic = can.Bus(interface="udp_can", channel=channel)
    fd = can.Bus(interface="udp_can", channel=channel, fd=True)
    fd2 = can.Bus(interface="udp_can", channel=channel, fd=True)
    buses += [classic, fd, fd2]
    fd.send(msg(0x201, bytes(range(48)), is_fd=True, bitrate_switch=True))
    fd.send(msg(0x202, b"\x05"))
    got = fd2.recv(WAIT_S)
    assert got.is_fd and got.bitrate_switch and bytes(got.data) == bytes(range(48))
    assert fd2.recv(WAIT_S).arbitration_id == 0x202
    assert classic.recv(WAIT_S).arbitration_id == 0x202          # the FD frame never reached it
    with pytest.raises(can.CanOperationError, match="without fd"):
        classic.send(msg(0x201, bytes(12), is_fd=True))


def test_can_filters_have_python_cans_semantics_in_the_kernel(plugin, channel, buses):
    filters = [{"can_id": 0x181, "can_mask": 0x7FF, "extended": False},
               {"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True},
               {"can_id": 0x700, "can_mask": 0x780}]
    rx = can.Bus(interface="udp_can", channel=channel, can_filters=filters)
    tx = can.Bus(interface="udp_can", channel=channel)
    ref = can.Bus(interface="virtual", channel=channel, can_filters=filters)   # python-can's own check
    buses += [rx, tx, ref]
    frames = [msg(0x181), msg(0x181, is_extended_id=True), msg(0x182), msg(0x18FF1234, is_extended_id=True),
              msg(0x08FF1234, is_extended_id=True), msg(0x705), msg(0x705, is_extended_id=True),
              msg(0x77F), msg(0x281)]
    for f in frames:
        tx.send(f)
    marker = msg(0x181, b"end")
    tx.send(marker)
    want = [(f.arbitration_id, f.is_extended_id) for f in frames if ref._matches_filters(f)] + [(0x181, False)]
    got = []
    while len(got) < len(want):
        m = rx.recv(WAIT_S)
        assert m is not None, f"got {got}, want {want}"
        got.append((m.arbitration_id, m.is_extended_id))
    assert got == want and rx.recv(0.0) is None
    assert want[:-1] == [(0x181, False), (0x18FF1234, True), (0x705, False), (0x705, True), (0x77F, False)]


def test_kernel_filter_keeps_other_frames_off_the_socket(buses, channel):
    from drivers.udpcan import UdpCanBus
    rx = UdpCanBus(channel=channel)
    tx = UdpCanBus(channel=channel)
    buses += [rx, tx]
    rx.set_can_filter_bytes(cf.filter_bytes(cf.exact_filters([0x181])))
    for f in (msg(0x182), msg(0x181, is_extended_id=True), msg(0x181, is_remote_frame=True, data=None)):
        for _ in range(200):
            tx.send(f)
    tx.send(msg(0x181, b"\x42"))
    buf = bytearray(72)
    sock = rx.raw_frame_sockets()[1]
    import select
    assert select.select([sock], [], [], WAIT_S)[0]
    n = sock.recv_into(buf)                               # the first datagram queued is the marker
    assert n == 16 and bytes(buf[:16]) == cf.CAN_FRAME.pack(0x181, 1, b"\x42")
    assert rx.recv(0.0) is None
    # error frames pass (CAN_RAW_ERR_FILTER as python-can's socketcan sets it) unless ignored
    quiet = UdpCanBus(channel=channel, ignore_rx_error_frames=True)
    buses.append(quiet)
    quiet.set_can_filter_bytes(cf.filter_bytes(cf.exact_filters([0x181])))
    tx.send(can.Message(arbitration_id=0x004, data=bytes(8), is_error_frame=True))
    tx.send(msg(0x181, b"\x43"))
    assert rx.recv(WAIT_S).is_error_frame
    got = quiet.recv(WAIT_S)
    assert not got.is_error_frame and bytes(got.data) == b"\x43"


def test_master_raw_path_over_udp_can_against_the_simulated_drives(channel, monkeypatch):
    """Master and SimPlant on udp_can in one process (lockstep): the cycle on the raw sockets,
    every TPDO fresh; an intruder's frames with another COB-ID, an extended or a remote frame
    with a TPDO's low bits never reach the codec; an error frame does, and is never decoded.
    (Frame by frame, so that the spy on ``recv_datagram`` sees every frame read; the batched path,
    tests/test_batchio_ns.py.)"""
    from drivers.cyclic import CyclicCodec
    from drivers.master import Master
    monkeypatch.setattr(CyclicCodec, "BATCHED", False)
    from test_can_support import Carriages, network

    from drivers.udpcan import UdpCanBus
    from sim_plant.plant import SimPlant

    net = network(6)
    net = replace(net, buses=(replace(net.buses[0], interface="udp_can", channel=channel),))
    dyn = Carriages(6, dt=1.0 / net.cycle_rate_hz)
    plant = SimPlant(dyn, net)
    m = Master(net, pump=plant.process_pending, clock=lambda: dyn.t)
    intruder = UdpCanBus(channel=channel)
    seen: list[int] = []
    import drivers.frameports as frameports

    receive = frameports.recv_datagram

    def spy(sock, buf, timeout):
        k = receive(sock, buf, timeout)
        if k is not None:
            seen.append(cf.HEADER.unpack_from(buf)[0])
        return k

    try:
        assert m.raw_path == {"can0": True}
        plant.start()
        m.start()
        m.enable()
        monkeypatch.setattr(frameports, "recv_datagram", spy)
        cw = np.full(6, 0x0F, dtype=np.uint16)
        bogus = [msg(0x181, b"\x00\x00\x99\x99\x99\x00", is_extended_id=True),
                 msg(0x181, data=None, is_remote_frame=True), msg(0x183, b"\x00" * 6), msg(0x7E5, b"\x05"),
                 can.Message(arbitration_id=0x040, data=bytes(8), is_error_frame=True, is_extended_id=False)]
        for k in range(200):
            intruder.send(bogus[k % len(bogus)])
            syncs = plant.syncs
            m.send_sync()
            deadline = time.monotonic() + WAIT_S
            while plant.syncs == syncs and time.monotonic() < deadline:
                plant.process_pending()
            fb = m.collect_feedback(time.monotonic() + WAIT_S)
            assert fb.fresh.all(), f"cycle {k}: no feedback from {np.flatnonzero(~fb.fresh) + 1}"
            m.send_commands(cw, np.zeros(6))
        assert np.all(np.abs(m.feedback.position_m) < 1.0)
        assert all(c & cf.CAN_FLAGS == 0 or c & cf.CAN_ERR_FLAG for c in seen)
        ours = set(m.codec.lanes[0].handlers)
        assert {c for c in seen if not c & cf.CAN_ERR_FLAG} <= ours
        assert m.codec.error_frames == sum(1 for c in seen if c & cf.CAN_ERR_FLAG) > 0
        assert m.bad_frames == 0
        m.disable()
    finally:
        m.close()
        plant.close()
        intruder.shutdown()


def test_arrow_sim_process_canopen_and_master_share_one_udp_can_bus(plugin, channel):
    """arrow-sim in its own process; a canopen user reads an object by SDO; the master runs the cycle."""
    import canopen

    from arrowd.config import load_config
    from arrowd.config.bus import network_settings
    from drivers.master import DEFAULT_EDS, Master

    sim = subprocess.Popen([sys.executable, "-m", "sim_plant.cli", "--config", "config/arrow.yaml",
                            "--interface", "udp_can", "--channel", channel, "--lockstep"],
                           cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        line = sim.stderr.readline()
        assert "udp_can" in line, line
        network = canopen.Network()
        network.connect(interface="udp_can", channel=channel)
        try:
            node = network.add_node(1, DEFAULT_EDS)
            assert node.sdo[0x1000].raw == 0x00020192
        finally:
            network.disconnect()
        net = network_settings(load_config(ROOT / "config" / "arrow.yaml"))
        net = replace(net, buses=tuple(replace(b, interface="udp_can", channel=channel) for b in net.buses))
        holder: list = []
        period = 1.0 / net.cycle_rate_hz
        m = Master(net, clock=lambda: holder[0].cycles * period)
        holder.append(m)
        try:
            assert all(m.raw_path.values())
            m.start()
            m.enable()
            cw = np.full(6, 0x0F, dtype=np.uint16)
            fresh, n = 0, 300
            for _ in range(n):
                m.send_sync()
                fb = m.collect_feedback(time.monotonic() + WAIT_S)
                fresh += int(fb.fresh.sum())
                m.send_commands(cw, np.zeros(6))
            assert fresh == 6 * n
            m.disable()
            print(json.dumps({"states": [str(s) for s in m.states()]}))
        finally:
            m.close()
    finally:
        sim.terminate()
        sim.wait(10)
