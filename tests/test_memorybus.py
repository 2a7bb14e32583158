"""The in-process bus in memory (drivers.memorybus, drivers.pairbus.memory_bus_pair) against the
AF_UNIX datagram socket pair it stands in for: the same mmsghdr arrays through the compiled
``sendmmsg``/``recvmmsg`` of both must come back with the same bytes, lengths, flags and control
messages; the refusals are a CAN_RAW socket's; python-can's bus on it round-trips frames."""

from __future__ import annotations

import errno
import socket
import struct
import time

import can
import numpy as np
import pytest

from drivers import batchio as bio, canframe as cf, syscalls as sc
from drivers.memorybus import MEMORY_TAG, memory_end_pair
from drivers.pairbus import PairBus, memory_bus_pair

pytestmark = pytest.mark.skipif(bio.layout_supported() is not None, reason=str(bio.layout_supported()))


class Headers:
    """``n`` mmsghdrs, each with ``iovs`` iovecs of the given lengths over one 72-byte row and a
    control buffer of ``controllen`` bytes (0: none)."""

    def __init__(self, n: int, iov_lens=(cf.CANFD_MTU,), controllen: int = sc.CONTROLLEN):
        self.rows = np.zeros((n, cf.CANFD_MTU), dtype=np.uint8)
        self.iov = np.zeros((n, len(iov_lens)), dtype=bio.IOVEC)
        self.ctl = np.zeros((n, 8), dtype=np.int64)
        self.hdr = np.zeros(n, dtype=bio.MMSGHDR)
        self.controllen = controllen
        for k in range(n):
            at = 0
            for v, length in enumerate(iov_lens):
                self.iov[k, v] = (self.rows[k].ctypes.data + at, length)
                at += length
        self.hdr["msg_iov"] = self.iov.ctypes.data + np.arange(n, dtype=np.uint64) * 16 * len(iov_lens)
        self.hdr["msg_iovlen"] = len(iov_lens)
        if controllen:
            self.hdr["msg_control"] = self.ctl.ctypes.data + np.arange(n, dtype=np.uint64) * 64
        self.reset()

    def reset(self):
        self.rows[:] = 0xEE
        self.ctl[:] = 0
        self.hdr["msg_controllen"] = self.controllen
        self.hdr["msg_flags"] = 0
        self.hdr["msg_len"] = 0

    @property
    def address(self) -> int:
        return self.hdr.ctypes.data

    def outcome(self, count: int) -> list:
        """Per message: (msg_len, msg_flags, msg_controllen, row bytes, cmsg len/level/type)."""
        return [(int(h["msg_len"]), int(h["msg_flags"]), int(h["msg_controllen"]), self.rows[k].tobytes(),
                 tuple(self.ctl[k, :2].tolist()) if h["msg_controllen"] else None)
                for k, h in enumerate(self.hdr[:count])]

    def stamps_ns(self, count: int) -> list[int]:
        return [int(self.ctl[k, 2]) * 1_000_000_000 + int(self.ctl[k, 3]) for k in range(count)]


def frames() -> list[bytes]:
    out = []
    for k in range(7):
        data = bytes(range(k, k + 8))
        out.append(cf.CAN_FRAME.pack(0x181 + k, 8 - k % 3, data))
        out.append(cf.CANFD_FRAME.pack(0x281 + k, 12 + k, cf.CANFD_FDF | cf.CANFD_BRS, bytes(range(64))))
    return out


def load(h: Headers, datagrams: list[bytes]) -> None:
    for k, d in enumerate(datagrams):
        h.rows[k, :len(d)] = np.frombuffer(d, np.uint8)
        first = min(len(d), 8)                            # gathered from two iovecs
        h.iov[k, 0] = (h.rows[k].ctypes.data, first)
        h.iov[k, 1] = (h.rows[k].ctypes.data + first, len(d) - first)


def both_pairs():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    m, n = memory_end_pair("test")
    return (a, b), (m, n)


@pytest.mark.parametrize("iov_lens,controllen", [((72,), 32), ((8, 64), 32), ((16,), 32), ((10,), 32),
                                                 ((4, 4, 64), 16), ((72,), 0)])
@pytest.mark.parametrize("stamped", [True, False])
def test_frames_come_out_of_the_rings_as_out_of_an_af_unix_socket_pair(iov_lens, controllen, stamped):
    """Frames gathered from two iovecs, sent by one sendmmsg, read back by recvmmsg calls of three
    at most into iovecs of other lengths (a 72-byte row, split, 16 or 10 bytes: truncated) with a
    control buffer of 32, 16 (too small) or no bytes: msg_len, msg_flags (MSG_TRUNC, MSG_CTRUNC),
    msg_controllen, the bytes and the SCM_TIMESTAMPNS header are the socket's, every stamp between
    the send and the receive."""
    datagrams = frames()
    results = []
    for tx, rx in both_pairs():
        if stamped:
            rx.setsockopt(sc.SOL_SOCKET, sc.SO_TIMESTAMPNS, 1)
        assert rx.getsockopt(sc.SOL_SOCKET, sc.SO_TIMESTAMPNS) == int(stamped)
        out = Headers(len(datagrams), (8, 64), 0)
        load(out, datagrams)
        before = time.time_ns()
        assert bio.sendmmsg_fd(tx.fileno(), out.address, len(datagrams)) == len(datagrams)
        assert out.hdr["msg_len"].tolist() == [len(d) for d in datagrams]
        got, stamps = [], []
        h = Headers(3, iov_lens, controllen)
        while True:
            h.reset()
            r = bio.recvmmsg_fd(rx.fileno(), h.address, 3)
            if r == -errno.EAGAIN:
                break
            assert r > 0
            got += h.outcome(r)
            if stamped and controllen >= sc.CONTROLLEN:
                stamps += h.stamps_ns(r)
        after = time.time_ns()
        assert len(got) == len(datagrams)
        assert all(before <= t <= after for t in stamps)
        results.append(got)
        for s in (tx, rx):
            s.close()
    assert results[0] == results[1]
    if stamped and controllen >= sc.CONTROLLEN:
        assert results[1][0][4] == (sc.CONTROLLEN, sc.SOL_SOCKET | sc.SO_TIMESTAMPNS << 32)


def test_the_batched_kernels_know_a_memory_handle_from_a_descriptor():
    (a, b), (m, n) = both_pairs()
    assert a.fileno() < MEMORY_TAG <= m.fileno() and m.fileno() != n.fileno()
    n.close()
    assert n.fileno() == -1
    for s in (a, b, m):
        s.close()


def test_a_ring_refuses_what_a_can_socket_refuses():
    """A datagram that is no CAN frame (EINVAL), a full ring (EAGAIN; sendmmsg returns the frames
    queued before), a closed end (EBADF), a send to a closed end (ECONNREFUSED)."""
    m, n = memory_end_pair("test", frames=4)
    with pytest.raises(OSError) as e:
        m.send(bytes(10))
    assert e.value.errno == errno.EINVAL
    h = Headers(6, (cf.CAN_MTU,), 0)
    assert bio.sendmmsg_fd(m.fileno(), h.address, 6) == 4          # four fit
    assert bio.sendmmsg_fd(m.fileno(), h.address, 1) == -errno.EAGAIN
    with pytest.raises(BlockingIOError):
        m.send(bytes(16))
    assert n.recv_into(bytearray(72)) == 16
    assert m.send(bytes(16)) == 16                                   # room again
    n.close()
    with pytest.raises(ConnectionRefusedError):
        m.send(bytes(16))
    assert bio.recvmmsg_fd(n._handle, h.address, 1) == -errno.EBADF  # the old handle of a closed end
    with pytest.raises(OSError) as e:
        n.recv_into(bytearray(72))
    assert e.value.errno == errno.EBADF
    m.close()


def test_a_ring_keeps_order_past_its_end():
    """More frames than the ring holds, in and out in turns: every frame once, in order."""
    m, n = memory_end_pair("test", frames=5)
    buf = bytearray(72)
    sent = received = 0
    for burst in [3, 5, 2, 4, 5, 1] * 4:
        for _ in range(burst):
            m.send(cf.CAN_FRAME.pack(sent % 0x800, 4, struct.pack("<I", sent) + bytes(4)))
            sent += 1
        while n.wait_readable(0.0):
            assert n.recv_into(buf) == 16
            assert struct.unpack_from("<I", buf, 8)[0] == received
            received += 1
    assert sent == received == 80


def test_a_wait_on_an_empty_end_sleeps_its_timeout_out():
    """One thread: nothing can arrive while it waits, so the wait is the caller's timeout, in Python
    and in the kernels' ppoll; a frame waiting is readable at once; an endless wait is refused."""
    m, n = memory_end_pair("test")
    for wait in (lambda s: n.wait_readable(s),
                 lambda s: bio.wait_readable(n.fileno(), s, np.zeros(4, np.int64)) == 1):
        t0 = time.monotonic()
        assert wait(0.03) is False
        assert time.monotonic() - t0 >= 0.03
        m.send(bytes(16))
        t0 = time.monotonic()
        assert wait(10.0) is True
        assert time.monotonic() - t0 < 5.0                # at once (bound generous for a busy host)
        n.recv_into(bytearray(72))
    with pytest.raises(ValueError, match="endless wait"):
        n.wait_readable(None)


def test_python_can_on_a_memory_pair():
    """python-can's Message through PairBus on memory ends: classic and FD frames both ways (never
    back to the sender), the bus's filters, recv's timeout; no descriptor to select on."""
    a, b = memory_bus_pair("mem")
    try:
        a.send(can.Message(arbitration_id=0x201, data=b"\x01\x02\x03", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x181, data=bytes(range(20)), is_fd=True, bitrate_switch=True,
                           is_extended_id=False))
        got = b.recv(0.0)
        assert (got.arbitration_id, bytes(got.data), got.is_fd) == (0x201, b"\x01\x02\x03", False)
        got = a.recv(0.0)
        assert (got.arbitration_id, bytes(got.data), got.is_fd, got.bitrate_switch) == (
            0x181, bytes(range(20)), True, True)
        assert a.recv(0.0) is None and b.recv(0.01) is None
        b.set_filters([{"can_id": 0x700, "can_mask": 0x780}])
        for cid in (0x181, 0x701, 0x202, 0x705):
            a.send(can.Message(arbitration_id=cid, data=b"\x05", is_extended_id=False))
        assert [b.recv(0.0).arbitration_id for _ in range(2)] == [0x701, 0x705]
        assert b.recv(0.0) is None
        with pytest.raises(NotImplementedError, match="memory bus"):
            a.fileno()
        assert isinstance(a, PairBus)
    finally:
        a.shutdown()
        b.shutdown()


def test_a_plant_on_a_memory_bus_refuses_a_loop_of_its_own():
    """The stand-alone plant loop waits on its bus for frames from another thread, which a memory
    bus cannot bring: refused with the bus's name, before anything starts."""
    from arrowd.config import load_config
    from sim_plant.plant import plant_from_config

    cfg = load_config("config/sim.yaml")
    from arrowd.canopen_hw import pair_buses
    from arrowd.config.bus import network_settings

    master, plant_buses = pair_buses(network_settings(cfg))
    plant = plant_from_config(cfg, buses=plant_buses)
    try:
        with pytest.raises(ValueError, match=r"bus '\w+' is in memory, for one thread"):
            plant.run_forever(duration_s=0.1)
    finally:
        plant.close()
        for bus in master.values():
            bus.shutdown()
