"""The batched raw path (drivers.batchio) against the per-frame path (drivers.cyclic), frame by frame.

Both codecs read and write SocketCAN structs on connected ``AF_UNIX`` datagram socket pairs in the
host namespace (nothing leaves the process; a datagram is queued at the peer when ``send``
returns, so a cycle's frames are all there before ``collect`` and no test waits on the clock).  The
same frames go to a batched and a per-frame codec; every array of their feedback, every counter and
every frame handed to ``on_frame`` must agree after every cycle, and the bytes they send must be
identical; and both are held to the plain reference of tests/oracles/drivers_cyclic.py.  Over
udp_can in a private network namespace against the simulated drives: tests/test_batchio_ns.py (run
by the last test here).
"""

from __future__ import annotations

import ctypes
import errno
import os
import random
import socket
import struct
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from drivers import batchio as bio, canframe as cf
from drivers.cyclic import K_BUS_ERROR, K_EMCY, K_HEARTBEAT, K_SDO, CyclicCodec
from drivers.errors import BusError
from drivers.frameports import RawFramePort
from drivers.settings import DriveSettings, PdoSettings

from nshelp import run_in_namespace
from oracles.drivers_cyclic import ReferenceCodec, datagram_fields

pytestmark = pytest.mark.skipif(bio.layout_supported() is not None, reason=str(bio.layout_supported()))


# ---------------------------------------------------------------------- layouts
def test_struct_layouts_match_ctypes():
    assert (ctypes.sizeof(bio.Iovec), ctypes.sizeof(bio.Msghdr), ctypes.sizeof(bio.Mmsghdr)) == (16, 56, 64)
    assert bio.IOVEC.itemsize == 16 and bio.MMSGHDR.itemsize == 64
    assert [bio.IOVEC.fields[f][1] for f in ("iov_base", "iov_len")] == [bio.Iovec.iov_base.offset,
                                                                          bio.Iovec.iov_len.offset]
    for name, _ in bio.Msghdr._fields_:
        assert bio.MMSGHDR.fields[name][1] == getattr(bio.Msghdr, name).offset, name
    assert bio.MMSGHDR.fields["msg_len"][1] == bio.Mmsghdr.msg_len.offset == 56
    assert bio.MSG_LEN_WORD * 4 == 56 and bio.MMSGHDR_WORDS * 4 == 64
    # field widths as ctypes has them
    widths = {n: ctypes.sizeof(t) for n, t in bio.Msghdr._fields_}
    for name, width in widths.items():
        assert bio.MMSGHDR.fields[name][0].itemsize == width, name
    # a header written through the numpy layout reads back through ctypes
    h = np.zeros(1, dtype=bio.MMSGHDR)
    h["msg_iov"], h["msg_iovlen"], h["msg_flags"], h["msg_len"] = 0x1234_5678_9ABC, 1, -3, 72
    c = bio.Mmsghdr.from_buffer(h)
    assert (c.msg_hdr.msg_iov, c.msg_hdr.msg_iovlen, c.msg_hdr.msg_flags, c.msg_len) == (0x1234_5678_9ABC, 1, -3, 72)


def test_kernels_are_compiled_once_and_never_in_a_cycle():
    bio.warm_up()
    for kernel in bio.SIGNATURES:
        assert len(kernel.signatures) == 1 and kernel._can_compile is False, kernel


# ---------------------------------------------------------------------- rigs
DRIVES = (
    DriveSettings(name="q1", node_id=1, bus="b0", counts_per_m=1e7, rated_force_n=200.0, max_force_n=650.0,
                  tpdos=(PdoSettings(1, (0x6041, 0x6064)), PdoSettings(2, (0x606C, 0x6077)),
                         PdoSettings(3, (0x60FD,)))),
    DriveSettings(name="q2", node_id=2, bus="b0", counts_per_m=2e6, direction=-1, rated_force_n=300.0,
                  max_force_n=600.0, rpdos=(PdoSettings(1, (0x6071, 0x6040)),),
                  tpdos=(PdoSettings(1, (0x6064, 0x6041)), PdoSettings(2, (0x60FD,), every=2))),
    DriveSettings(name="q3", node_id=3, bus="b1", counts_per_m=1e6, rated_force_n=150.0, max_force_n=900.0,
                  rpdos=(PdoSettings(1, (0x6040,)), PdoSettings(2, (0x6071,))),
                  tpdos=(PdoSettings(1, (0x6041, 0x6064)),)),
    DriveSettings(name="q4", node_id=4, bus="b1", counts_per_m=1e7, rated_force_n=200.0, max_force_n=400.0,
                  tpdos=(PdoSettings(1, (0x6041, 0x6064, 0x606C)), PdoSettings(3, (0x60FD, 0x6077)))),
)
#: bus b0 carries classic frames, b1 CAN FD
FD = (False, True)


def unix_pair():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    return a, b


def memory_pair():
    from drivers.memorybus import memory_end_pair
    return memory_end_pair("test")


class Rig:
    """One codec on socket pairs (``memory``: on the rings of drivers.memorybus), one per bus;
    ``peers[k]`` is the drives' end of bus ``k``."""

    def __init__(self, drives=DRIVES, fds=(False, True), batched=True, receive_timestamps=True,
                 memory=False):
        self.buses = sorted({d.bus for d in drives})
        self.memory = memory
        self.socks, self.peers = zip(*((memory_pair() if memory else unix_pair()) for _ in self.buses))
        ports = [RawFramePort(name, s, s, lambda data: None) for name, s in zip(self.buses, self.socks)]
        self.events: list[tuple] = []
        self.codec = CyclicCodec(drives, ports, [self.buses.index(d.bus) for d in drives], list(fds)[:len(ports)],
                                 lambda kind, i, cid, data, ts: self.events.append((kind, i, cid, bytes(data))),
                                 batched=batched, receive_timestamps=receive_timestamps)
        assert self.codec.batched == [batched] * len(ports)

    def sent(self, k: int) -> list[bytes]:
        out = []
        buf = bytearray(200)
        while True:
            try:
                n = self.peers[k].recv_into(buf, 200, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return out
            out.append(bytes(buf[:n]))

    def close(self):
        for s in self.socks + self.peers:
            s.close()


def frame(cid: int, data: bytes = b"", fd: bool = False, length: int | None = None) -> bytes:
    n = len(data) if length is None else length
    if fd:
        return cf.CANFD_FRAME.pack(cid, n, cf.CANFD_FDF | cf.CANFD_BRS, data)
    return cf.CAN_FRAME.pack(cid, n, data)


def state(rig: Rig) -> dict:
    c, fb = rig.codec, rig.codec.feedback
    return {"statusword": fb.statusword.tolist(), "position_m": fb.position_m.tolist(),
            "velocity_m_s": [repr(v) for v in fb.velocity_m_s], "torque": fb.torque_permille.tolist(),
            "inputs": fb.digital_inputs.tolist(), "home": fb.home_switch.tolist(), "fresh": fb.fresh.tolist(),
            "missed": fb.missed.tolist(), "stale": c.stale_frames, "bad": c.bad_frames, "error": c.error_frames,
            "cycles": c.cycles, "last_cw": c.last_cw.tolist(), "torque_cmd": c._torque.tolist(),
            "events": list(rig.events)}


FORMATS = {0x6041: "H", 0x6064: "i", 0x606C: "i", 0x6077: "h", 0x60FD: "I"}


def random_value(rng: random.Random, obj: int) -> int:
    bits = {0x6041: 16, 0x6064: -32, 0x606C: -32, 0x6077: -16, 0x60FD: 32}[obj]
    return rng.randrange(1 << bits) if bits > 0 else rng.randrange(-(1 << (-bits - 1)), 1 << (-bits - 1))


def frame_pool(rng: random.Random) -> tuple[list, list]:
    """(the TPDOs of every drive, every other frame a cycle may see) as (bus, datagram)."""
    tpdos, noise = [], []
    for d in DRIVES:
        k = DRIVES_BUS[d.bus]
        fd = FD[k]
        for t in d.tpdos:
            data = struct.pack("<" + "".join(FORMATS[o] for o in t.objects),
                               *(random_value(rng, o) for o in t.objects))
            cid = d.tpdo_cob_id(t.number)
            padded = data + bytes(cf.CANFD_MAX_DLEN - len(data)) if fd and rng.random() < 0.3 else data
            tpdos.append((k, frame(cid, padded, fd)))
            head = data[:8].ljust(8, b"\0")
            noise += [(k, frame(cid | cf.CAN_EFF_FLAG, data, fd)),            # extended, a TPDO's low bits
                      (k, frame(cid | cf.CAN_RTR_FLAG, b"", False, 6)),       # remote request
                      (k, frame(cid | cf.CAN_ERR_FLAG, head)),                # error frame
                      (k, frame(cid, data[:-1], fd)),                         # too short: bad
                      (k, frame(cid, head, False, 60))]                       # len beyond the datagram
        noise += [(k, frame(0x700 + d.node_id, bytes([rng.choice((0, 4, 5, 0x7F))]))),        # heartbeat
                  (k, frame(0x080 + d.node_id, bytes(rng.randrange(256) for _ in range(8)))),  # EMCY
                  (k, frame(0x580 + d.node_id, bytes(rng.randrange(256) for _ in range(8)))),  # SDO reply
                  (k, frame(0x0C0 + d.node_id, b"\x01")),                                    # nobody's
                  (k, bytes(10))]                                                              # short datagram
    return tpdos, noise


DRIVES_BUS = {"b0": 0, "b1": 1}


def cycle_frames(rng: random.Random) -> tuple[list, list]:
    """(frames before collect, late frames after it) for one cycle."""
    tpdos, noise = frame_pool(rng)
    before = [p for p in tpdos if rng.random() < 0.9]                # some TPDOs missing
    before += rng.sample(noise + tpdos, rng.randrange(0, 12))        # noise, duplicates, others
    rng.shuffle(before)
    late = rng.sample(tpdos, rng.randrange(0, 3))                    # stale at the next SYNC
    return before, late


def test_batched_codec_gives_the_per_frame_codec_frame_by_frame():
    """Random cycles on two buses (classic and FD): TPDOs missing, duplicated, too short, late;
    extended, remote, error frames with a TPDO's low bits; heartbeats, EMCY, SDO replies, foreign
    and short datagrams; random forces with NaN, +-Inf and saturation.  Same bytes out, same
    feedback, counters and events, after every cycle."""
    rng_frames, rng_force = random.Random(7), np.random.default_rng(3)
    batched, per_frame = Rig(batched=True), Rig(batched=False)
    try:
        specials = [np.nan, np.inf, -np.inf, 1e9, -1e9, 0.5, -0.5, 1.5, 2.5, -2.5, 0.0, -0.0]
        for k in range(400):
            before, late = cycle_frames(rng_frames)
            cw = rng_force.integers(0, 1 << 16, 4).astype(np.uint16)
            force = rng_force.normal(0.0, 400.0, 4)
            special = rng_force.random(4) < 0.3
            force[special] = rng_force.choice(specials, int(special.sum()))
            if k % 7 == 3:                                     # non-uint16 / non-float64 inputs
                cw, force = cw.astype(np.int64), [float(f) for f in force]
            for rig in (batched, per_frame):
                rig.codec.drain()
                rig.codec.send_sync()
                for bus, f in before:
                    rig.peers[bus].send(f)
                rig.codec.send_commands(cw, force)
                rig.codec.collect(time.monotonic())            # everything is queued already
                for bus, f in late:
                    rig.peers[bus].send(f)
            assert state(batched) == state(per_frame), f"cycle {k}"
            assert batched.sent(0) == per_frame.sent(0) and batched.sent(1) == per_frame.sent(1), f"cycle {k}"
        s = state(batched)
        assert s["stale"] > 0 and s["bad"] > 0 and s["error"] > 0
        assert {e[0] for e in s["events"]} == {K_HEARTBEAT, K_EMCY, K_SDO, K_BUS_ERROR}
        assert 0 < sum(s["fresh"])
    finally:
        batched.close()
        per_frame.close()


def reference_state(ref: ReferenceCodec) -> dict:
    """``state`` of the reference codec (tests/oracles/drivers_cyclic.py)."""
    return {"statusword": ref.statusword.tolist(), "position_m": ref.position_m.tolist(),
            "velocity_m_s": [repr(v) for v in ref.velocity_m_s], "torque": ref.torque_permille.tolist(),
            "inputs": ref.digital_inputs.tolist(), "home": ref.home_switch.tolist(),
            "fresh": ref.fresh.tolist(), "missed": ref.missed.tolist(), "stale": ref.stale,
            "bad": ref.bad, "error": ref.error, "cycles": ref.cycles, "last_cw": ref.last_cw.tolist(),
            "torque_cmd": ref.torque.tolist(), "events": list(ref.events)}


def rpdo_data(datagrams: list[bytes], cob_ids) -> dict:
    """The data of the RPDOs among datagrams sent on one bus, by COB-ID."""
    return {cid: data for cid, data in map(datagram_fields, datagrams) if cid in cob_ids}


@pytest.mark.parametrize("batched", [False, True])
def test_both_paths_are_the_reference_decode_frame_by_frame(batched):
    """The random cycles of the test above through the codec (frame by frame, or batched) and
    through the plain reference of tests/oracles/drivers_cyclic.py (struct, numpy): the same
    feedback, counters, events and RPDO bytes after every cycle."""
    rng_frames, rng_force = random.Random(17), np.random.default_rng(13)
    rig = Rig(batched=batched)
    ref = ReferenceCodec(DRIVES, [DRIVES_BUS[d.bus] for d in DRIVES], FD)
    cob_ids = {cid for cid, *_ in ref.rpdos}
    try:
        specials = [np.nan, np.inf, -np.inf, 1e9, -1e9, 0.5, -0.5, 1.5, 2.5, -2.5, 0.0, -0.0]
        for k in range(300):
            before, late = cycle_frames(rng_frames)
            cw = rng_force.integers(0, 1 << 16, 4).astype(np.uint16)
            force = rng_force.normal(0.0, 400.0, 4)
            special = rng_force.random(4) < 0.3
            force[special] = rng_force.choice(specials, int(special.sum()))
            rig.codec.drain()
            rig.codec.send_sync()
            ref.drain()
            ref.sync()
            for bus, f in before:
                rig.peers[bus].send(f)
                ref.queues[bus].append(f)
            rig.codec.send_commands(cw, force)
            expected = ref.commands(cw, force)
            rig.codec.collect(time.monotonic())            # everything is queued already
            ref.collect()
            for bus, f in late:
                rig.peers[bus].send(f)
                ref.queues[bus].append(f)
            assert state(rig) == reference_state(ref), f"cycle {k}"
            sent = {**rpdo_data(rig.sent(0), cob_ids), **rpdo_data(rig.sent(1), cob_ids)}
            assert sent == expected, f"cycle {k}"
        s = reference_state(ref)
        assert s["stale"] > 0 and s["bad"] > 0 and s["error"] > 0 and 0 < sum(s["fresh"])
        assert {e[0] for e in s["events"]} == {K_HEARTBEAT, K_EMCY, K_SDO, K_BUS_ERROR}
    finally:
        rig.close()


def per_bus(st: dict) -> dict:
    """``state`` with its events in order per bus (a drive's bus, a bus error's own): the frames
    left queued at a cycle's end are handled by the next collect bus by bus, not all before it."""
    out = dict(st)
    events: dict = {}
    for e in st["events"]:
        bus = e[1] if e[0] == K_BUS_ERROR else DRIVES_BUS[DRIVES[e[1]].bus]
        events.setdefault(bus, []).append(e)
    out["events"] = events
    return out


def _end_cycle_against_three_calls(stamped: bool) -> None:
    rng_frames, rng_force = random.Random(11), np.random.default_rng(5)
    one, three = Rig(batched=True, receive_timestamps=stamped), Rig(batched=True)
    assert one.codec._batch.stamped is stamped
    try:
        for k in range(300):
            before, late = cycle_frames(rng_frames)
            _, noise = frame_pool(rng_frames)
            late += rng_frames.sample(noise, rng_frames.randrange(0, 6))
            cw = rng_force.integers(0, 1 << 16, 4).astype(np.uint16)
            force = rng_force.normal(0.0, 400.0, 4)
            for rig in (one, three):
                for bus, f in before:
                    rig.peers[bus].send(f)
                rig.codec.collect(time.monotonic())
            assert per_bus(state(one)) == per_bus(state(three)), f"cycle {k}"
            for rig in (one, three):
                for bus, f in late:
                    rig.peers[bus].send(f)
                if rig is one:
                    rig.codec.end_cycle(cw, force)
                else:
                    rig.codec.send_commands(cw, force)
                    rig.codec.drain()
                    rig.codec.send_sync()
            if not stamped:
                assert state(one) == state(three), f"cycle {k}"
            assert one.sent(0) == three.sent(0) and one.sent(1) == three.sent(1), f"cycle {k}"
        s = state(one)
        assert s["stale"] > 0 and {e[0] for e in s["events"]} == {K_HEARTBEAT, K_EMCY, K_SDO, K_BUS_ERROR}
        one.socks[1].close()
        with pytest.raises(BusError, match=r"bus 'b1': sendmmsg of the RPDOs from 0x203 failed: \[Errno 9\]"):
            one.codec.end_cycle(np.zeros(4, np.uint16), np.zeros(4))
    finally:
        one.close()
        three.close()


def test_end_cycle_sends_rpdos_and_sync_at_once_and_the_next_collect_tells_stale_tpdos_by_time():
    """With receive timestamps the cycle's end (``end_cycle``) is one sendmmsg per bus, its RPDOs
    and then its SYNC, and drains nothing: what is queued by then (late TPDOs, heartbeats, EMCYs,
    SDO replies, error frames) is the next collect's, a TPDO the kernel received before its bus's
    SYNC stale.  Against the three calls (RPDOs, drain, SYNC) on random cycles: the same bytes out
    in the same order, and after each collect the same feedback, counters and events (fails when
    a late TPDO is taken as fresh)."""
    _end_cycle_against_three_calls(stamped=True)


def test_end_cycle_without_timestamps_is_the_commands_the_drain_and_the_sync_in_one_call():
    """Without receive timestamps, one compiled call of the three (the frames for Python handed
    over between): the same bytes, feedback, counters and events as the three, after every cycle."""
    _end_cycle_against_three_calls(stamped=False)


def test_the_batched_codec_on_memory_rings_is_the_codec_on_a_socket_pair():
    """The in-process bus (drivers.memorybus) under the batched codec: random cycles as above
    (TPDOs missing, late, duplicated, noise), collect then end_cycle with receive timestamps and
    the three calls without: after every collect the same feedback, counters and events as on
    AF_UNIX socket pairs, the same bytes out (fails when a ring's stamp or order differs)."""
    rng_frames, rng_force = random.Random(13), np.random.default_rng(8)
    pairs = [(Rig(batched=True, memory=True, receive_timestamps=stamped), Rig(batched=True, receive_timestamps=stamped))
             for stamped in (True, False)]
    assert [r.codec._batch.stamped for pair in pairs for r in pair] == [True, True, False, False]
    try:
        for k in range(300):
            before, late = cycle_frames(rng_frames)
            _, noise = frame_pool(rng_frames)
            late += rng_frames.sample(noise, rng_frames.randrange(0, 6))
            # CAN frames only: a ring refuses a shorter datagram, as a CAN socket does
            before, late = ([(b, f) for b, f in fs if len(f) in (cf.CAN_MTU, cf.CANFD_MTU)] for fs in (before, late))
            cw = rng_force.integers(0, 1 << 16, 4).astype(np.uint16)
            force = rng_force.normal(0.0, 400.0, 4)
            for mem, sock in pairs:
                for rig in (mem, sock):
                    for bus, f in before:
                        rig.peers[bus].send(f)
                    rig.codec.collect(time.monotonic())
                    for bus, f in late:
                        rig.peers[bus].send(f)
                    rig.codec.end_cycle(cw, force)
                assert state(mem) == state(sock), f"cycle {k}"
                assert mem.sent(0) == sock.sent(0) and mem.sent(1) == sock.sent(1), f"cycle {k}"
        for mem, _ in pairs:
            s = state(mem)
            assert s["stale"] > 0 and {e[0] for e in s["events"]} == {K_HEARTBEAT, K_EMCY, K_SDO, K_BUS_ERROR}
    finally:
        for pair in pairs:
            for rig in pair:
                rig.close()


def test_a_tpdo_received_before_the_sync_is_stale_with_no_drain():
    """The kernel's receive time decides: a TPDO queued before end_cycle's SYNC is stale at the
    next collect (counted, never fresh), the same TPDO sent after it is fresh."""
    rig = Rig(batched=True)
    try:
        d = DRIVES[0]
        tpdo = frame(d.tpdo_cob_id(1), struct.pack("<Hi", 0x0237, 1234))
        rig.codec.end_cycle(np.zeros(4, np.uint16), np.zeros(4))
        rig.peers[0].send(tpdo)                             # late: before the next SYNC
        rig.codec.end_cycle(np.zeros(4, np.uint16), np.zeros(4))
        rig.codec.collect(time.monotonic())
        assert not rig.codec.feedback.fresh[0] and rig.codec.stale_frames == 1
        rig.codec.end_cycle(np.zeros(4, np.uint16), np.zeros(4))
        rig.peers[0].send(tpdo)                             # the answer to this SYNC
        rig.codec.collect(time.monotonic())
        assert rig.codec.feedback.fresh[0] and rig.codec.stale_frames == 1
        assert rig.codec.feedback.position_m[0] == pytest.approx(1234 / d.counts_per_m)
    finally:
        rig.close()


def test_rpdo_bytes_are_the_per_frame_packers():
    """Random forces incl. NaN, +-Inf and saturation, every mapping order, classic and FD rows."""
    batched, per_frame = Rig(batched=True), Rig(batched=False)
    rng = np.random.default_rng(11)
    try:
        for _ in range(300):
            force = rng.normal(0.0, 300.0, 4) * rng.choice([0.01, 1.0, 10.0])
            force[rng.random(4) < 0.2] = np.nan
            force[rng.random(4) < 0.1] = np.inf
            force[rng.random(4) < 0.1] = -np.inf
            force[rng.random(4) < 0.1] = np.round(force[0]) + 0.5            # ties: rint
            cw = rng.integers(0, 1 << 16, 4).astype(np.uint16)
            for rig in (batched, per_frame):
                rig.codec.send_commands(cw, force)
            out = [batched.sent(0), batched.sent(1)]
            assert out == [per_frame.sent(0), per_frame.sent(1)]
            assert [len(f) for f in out[0]] == [16, 16] and [len(f) for f in out[1]] == [72, 72, 72]
        assert batched.codec._torque.tolist() == per_frame.codec._torque.tolist()
        # what a frame holds, by hand: q2 maps (0x6071, 0x6040)
        batched.codec.send_commands(np.array([0x0F, 0x06, 0x07, 0x0F], np.uint16), np.array([np.nan, 1e6, -1e6, 10.0]))
        b0, b1 = batched.sent(0), batched.sent(1)
        assert b0[0] == frame(0x201, struct.pack("<Hh", 0x0F, 0))
        assert b0[1] == frame(0x202, struct.pack("<hH", -2000, 0x06))      # direction -1, clipped to 2000
        assert b1[0] == frame(0x203, struct.pack("<H", 0x07), fd=True)
        assert b1[1] == frame(0x303, struct.pack("<h", -6000), fd=True)
        assert b1[2] == frame(0x204, struct.pack("<Hh", 0x0F, 50), fd=True)
    finally:
        batched.close()
        per_frame.close()


def test_flagged_frames_with_a_tpdos_low_bits_are_never_decoded():
    rig = Rig(batched=True)
    try:
        c = rig.codec
        c.send_sync()
        peer = rig.peers[0]
        bogus = struct.pack("<HiI", 0xFFFF, 123456, 7)
        for flag in (cf.CAN_EFF_FLAG, cf.CAN_RTR_FLAG, cf.CAN_ERR_FLAG, cf.CAN_EFF_FLAG | cf.CAN_RTR_FLAG,
                     cf.CAN_ERR_FLAG | cf.CAN_EFF_FLAG):
            peer.send(frame(0x181 | flag, bogus[:8]))
        peer.send(frame(0x181 | cf.CAN_EFF_FLAG | (1 << 20), bogus[:8]))
        fb = c.collect(time.monotonic())
        assert not fb.fresh.any() and fb.statusword[0] == 0 and c._counts[0, 0] == 0
        assert c.error_frames == 2 and c.bad_frames == 0
        # the two error frames go on to the master as its bus's error frames, never as a TPDO
        assert [e[:3] for e in rig.events] == [(K_BUS_ERROR, 0, 0x181 | cf.CAN_ERR_FLAG),
                                               (K_BUS_ERROR, 0, 0x181 | cf.CAN_ERR_FLAG | cf.CAN_EFF_FLAG)]
    finally:
        rig.close()


def test_heartbeats_emcy_and_sdo_replies_reach_on_frame_in_order():
    rig = Rig(batched=True)
    try:
        c = rig.codec
        c.send_sync()
        sent = [(0, frame(0x701, b"\x05")), (0, frame(0x082, bytes(range(8)))),
                (0, frame(0x181, struct.pack("<Hi", 0x237, 5))),
                (1, frame(0x583, b"\x60\x00\x10\x00\x00\x00\x00\x00")), (1, frame(0x704, b"\x7f")),
                (0, frame(0x702, b"\x00"))]
        for bus, f in sent:
            rig.peers[bus].send(f)
        c.collect(time.monotonic())
        assert rig.events == [(K_HEARTBEAT, 0, 0x701, b"\x05"), (K_EMCY, 1, 0x082, bytes(range(8))),
                              (K_HEARTBEAT, 1, 0x702, b"\x00"), (K_SDO, 2, 0x583, b"\x60\x00\x10\x00\x00\x00\x00\x00"),
                              (K_HEARTBEAT, 3, 0x704, b"\x7f")]
        # outside the cycle too (drain), more than one receive batch of them
        rig.events.clear()
        for j in range(3 * bio.RX_ROWS):
            rig.peers[0].send(frame(0x701, bytes([j % 256])))
        assert c.drain() == 3 * bio.RX_ROWS
        assert [e[3][0] for e in rig.events] == [j % 256 for j in range(3 * bio.RX_ROWS)]
    finally:
        rig.close()


def test_stale_tpdos_are_counted_and_never_fresh():
    rig = Rig(batched=True)
    try:
        c = rig.codec
        c.send_sync()
        c.collect(time.monotonic())
        rig.peers[0].send(frame(0x181, struct.pack("<Hi", 0x237, 1000)))         # after its cycle
        rig.peers[1].send(frame(0x283, b"\x01"))                                  # not a TPDO of q3
        rig.peers[1].send(frame(0x183, struct.pack("<Hi", 0x237, -7), fd=True))
        assert c.drain() == 3
        assert c.stale_frames == 2 and not c.feedback.fresh.any()
        assert c._counts[0].tolist()[:3] == [1000, 0, -7]       # decoded, as the per-frame path does
        c.send_sync()
        assert not c.feedback.fresh.any()
    finally:
        rig.close()


def test_collect_waits_for_the_tpdos_until_they_are_in():
    """The ppoll path: the TPDOs arrive while collect waits (the deadline is never reached)."""
    one = (DRIVES[0],)
    rig = Rig(one, fds=(False,), batched=True)
    try:
        c = rig.codec
        c.send_sync()
        frames = [frame(0x181, struct.pack("<Hi", 0x237, 42)), frame(0x281, struct.pack("<ih", 43, -5)),
                  frame(0x381, struct.pack("<I", 4))]

        def later():
            time.sleep(0.01)
            for f in frames:
                rig.peers[0].send(f)

        t = threading.Thread(target=later)
        t.start()
        fb = c.collect(time.monotonic() + 30.0)
        t.join()
        assert fb.fresh.tolist() == [True] and fb.position_m[0] == pytest.approx(42e-7)
        assert fb.velocity_m_s[0] == pytest.approx(43e-7)
        assert fb.home_switch[0] and fb.torque_permille[0] == -5
        # nothing comes: back at the deadline, the drive missing
        c.send_sync()
        fb = c.collect(time.monotonic() + 0.001)
        assert fb.fresh.tolist() == [False] and fb.missed.tolist() == [1]
    finally:
        rig.close()


def test_a_failing_socket_is_a_bus_error_with_the_errno():
    rig = Rig(batched=True)
    try:
        c = rig.codec
        rig.socks[1].close()
        for call in (c.send_sync, lambda: c.send_commands(np.zeros(4, np.uint16), np.zeros(4)),
                     lambda: c.collect(time.monotonic()), c.drain):
            with pytest.raises(BusError, match=r"bus 'b[01]'.*\[Errno 9\] Bad file descriptor") as exc:
                call()
            assert isinstance(exc.value.__cause__, OSError) and exc.value.__cause__.errno == errno.EBADF
        # the peer gone: ECONNREFUSED on the unix pair, named with the first RPDO not sent
        rig2 = Rig(batched=True)
        rig2.peers[0].close()
        with pytest.raises(BusError, match=r"bus 'b0': sendmmsg of the RPDOs from 0x201 failed: \[Errno 111\]"):
            rig2.codec.send_commands(np.zeros(4, np.uint16), np.zeros(4))
        rig2.close()
    finally:
        rig.close()


def test_a_bus_without_a_raw_socket_stays_frame_by_frame():
    """Mixed: one raw bus batched, one python-can bus per frame; the results as all per frame."""
    import can

    from drivers.bus import CanPort
    from drivers.frameports import PythonCanFramePort
    from drivers.settings import BusSettings
    drives = tuple(replace(d, bus="b0") for d in DRIVES[:2]) + tuple(replace(d, bus="v") for d in DRIVES[2:])
    runs = []
    for batched in (True, False):
        a, peer = unix_pair()
        ch = f"batchio-mixed-{batched}-{os.getpid()}"
        vbus = can.Bus(interface="virtual", channel=ch)
        vpeer = can.Bus(interface="virtual", channel=ch)
        ports = [RawFramePort("b0", a, a, lambda d: None), PythonCanFramePort(CanPort(BusSettings("v"), vbus))]
        events = []
        c = CyclicCodec(drives, ports, [0, 0, 1, 1], [False, False], lambda *e, events=events: events.append(e[:4]),
                        batched=batched)
        assert c.batched == [batched, False]
        rows = []
        for k in range(20):
            c.drain()
            c.send_sync()
            peer.send(frame(0x181, struct.pack("<Hi", 0x237, k)))
            peer.send(frame(0x702, b"\x05"))
            peer.send(frame(0x281, struct.pack("<ih", 2 * k, -k)))
            peer.send(frame(0x381, struct.pack("<I", 4 * (k % 2))))
            if k % 3:
                peer.send(frame(0x182, struct.pack("<iH", -k, 0x233)))
            vpeer.send(can.Message(arbitration_id=0x183, data=struct.pack("<Hi", 0x237, 3 * k), is_extended_id=False))
            vpeer.send(can.Message(arbitration_id=0x184, data=struct.pack("<Hii", 0x237, 4 * k, k),
                                   is_extended_id=False))
            vpeer.send(can.Message(arbitration_id=0x384, data=struct.pack("<Ih", 4, 9), is_extended_id=False))
            c.send_commands(np.full(4, 0x0F, np.uint16), np.linspace(-50, 50, 4) * k)
            fb = c.collect(time.monotonic() + 30.0 if k % 3 else time.monotonic())
            rows.append((fb.position_m.tolist(), fb.fresh.tolist(), fb.missed.tolist(), fb.home_switch.tolist(),
                         c.stale_frames, c.last_cw.tolist(), c._torque.tolist()))
            while vpeer.recv(0.0) is not None:
                pass
        out = []
        while True:
            try:
                out.append(peer.recv(80, socket.MSG_DONTWAIT))
            except BlockingIOError:
                break
        runs.append((rows, events, out))
        a.close()
        peer.close()
        vbus.shutdown()
        vpeer.shutdown()
    assert runs[0] == runs[1]
    assert runs[0][0][-1][1] == [True, True, True, True]


def test_the_lockstep_plant_over_udp_sockets_batched_and_per_frame():
    """tests/test_rawcan.py's lockstep scenario with the simulated drives: batched and per frame
    give the python-can (virtual) run exactly."""
    from test_rawcan import _lockstep_run

    ref, ref_end = _lockstep_run(raw=False, cycles=150)
    batched, batched_end = _lockstep_run(raw=True, cycles=150)
    old = CyclicCodec.BATCHED
    CyclicCodec.BATCHED = False
    try:
        per_frame, per_frame_end = _lockstep_run(raw=True, cycles=150)
    finally:
        CyclicCodec.BATCHED = old
    assert np.array_equal(ref, batched) and np.array_equal(ref, per_frame)
    assert ref_end == batched_end == per_frame_end


def test_batched_path_over_udp_can_in_a_private_network_namespace():
    """Runs tests/test_batchio_ns.py inside ``unshare -n`` with 224.0.0.0/4 routed to lo."""
    run_in_namespace("test_batchio_ns.py")
