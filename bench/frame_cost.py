#!/usr/bin/env python3
"""What a CAN frame and one cycle's frames cost on each transport of this machine.

Per frame (one process, sender and receiver; each iteration timed alone):

- ``udp_can raw``: :class:`drivers.frameports.RawFramePort` ``send`` (``sock.send`` of a preallocated
  ``struct can_frame``) + ``recv`` (``sock.recv_into``) on two ``udp_can`` buses: the cycle's path;
- ``udp_can python-can``: ``UdpCanBus.send(Message)`` + ``recv()``;
- ``udp_multicast``: python-can's own multicast interface (msgpack), ``send`` + ``recv``;
- ``virtual``: python-can's in-process bus, ``send`` + ``recv`` of a ``CopyableMessage``.

Per cycle (the master's side only): :class:`drivers.cyclic.CyclicCodec` ``send_sync`` + 6 RPDOs out
(``send_commands``) + ``collect`` of 6 or 12 TPDOs that a peer bus queued beforehand (the peer's
sends and reads are not timed).

Batched vs per frame (the cycle's own calls, each timed alone, >= 20000 cycles, interleaved in
blocks so both see the same machine): :class:`drivers.cyclic.CyclicCodec` on a raw ``udp_can`` bus
frame by frame (``batched=False``: one ``send``/``recv_into`` per frame) vs batched
(:mod:`drivers.batchio`: the syscalls made inside the numba kernels) vs batched with the syscalls
made through ctypes from Python (numba packs/decodes only): ``drain`` (empty queue, as
``Master.send_sync`` calls it every cycle), ``send_sync``, ``send_commands`` (6 RPDOs),
``collect`` (6 TPDOs already queued by a peer bus).

Kernel filter: receiving one wanted frame queued behind 10 frames of other COB-IDs, with the
``udp_can`` socket filter vs none (the receiver reads and drops them in Python).

Multicast only inside a private network namespace: run outside one, the script re-executes itself
in ``unshare -n`` with 224.0.0.0/4 routed to lo (:mod:`sim_plant.netns`).  A benchmark: prints
medians and p99 in us, never fails on a time.

    bench/frame_cost.py [--frames N] [--cycles N] [--batch-cycles N] [--only batched] [--json FILE]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import select
import struct
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import can  # noqa: E402
import numba  # noqa: E402
import numpy as np  # noqa: E402

from drivers.batchio import entry as ctx_views  # noqa: E402
from drivers.bus import CanPort  # noqa: E402
from drivers.cyclic import CyclicCodec  # noqa: E402
from drivers.frameports import CopyableMessage, PythonCanFramePort, RawFramePort  # noqa: E402
from drivers.settings import BusSettings, DriveSettings, PdoSettings  # noqa: E402
from drivers.udpcan import UdpCanBus  # noqa: E402
from sim_plant import netns  # noqa: E402

GROUP = "239.74.163.9"
TPDO = (0x6041, 0x6064)


def stats(ns: list[int]) -> dict:
    a = np.asarray(ns, dtype=float) / 1000.0
    return {"median_us": round(float(np.median(a)), 2), "p99_us": round(float(np.percentile(a, 99)), 2),
            "n": len(a)}


def transports():
    """(name, master-side bus, peer bus) per transport, opened fresh."""
    yield "udp_can", UdpCanBus(channel=GROUP), UdpCanBus(channel=GROUP)
    from can.interfaces.udp_multicast import UdpMulticastBus
    yield "udp_multicast", UdpMulticastBus(channel=GROUP, fd=True), UdpMulticastBus(channel=GROUP, fd=True)
    yield "virtual", can.Bus(interface="virtual", channel="bench"), can.Bus(interface="virtual", channel="bench")


def per_frame(n: int) -> dict:
    out = {}
    pc = time.perf_counter_ns
    for name, a, b in transports():
        try:
            runs = {}
            if name == "udp_can":
                tx = RawFramePort("a", *a.raw_frame_sockets(), a.set_can_filter_bytes)
                rx = RawFramePort("b", *b.raw_frame_sockets(), b.set_can_filter_bytes)
                frame = tx.frame(0x181, 6, False)[0]
                samples = []
                for k in range(n + 500):
                    t0 = pc()
                    tx.send(frame)
                    got = rx.recv(1.0)
                    t1 = pc()
                    assert got is not None and got[0] == 0x181
                    if k >= 500:
                        samples.append(t1 - t0)
                runs["udp_can raw"] = stats(samples)
            msg = CopyableMessage(arbitration_id=0x181, data=bytearray(6), is_extended_id=False)
            samples = []
            for k in range(n + 500):
                t0 = pc()
                a.send(msg)
                got = b.recv(1.0)
                t1 = pc()
                assert got is not None and got.arbitration_id == 0x181
                if k >= 500:
                    samples.append(t1 - t0)
            runs[f"{name} python-can" if name == "udp_can" else name] = stats(samples)
            out.update(runs)
        finally:
            a.shutdown()
            b.shutdown()
    return out


def _drives(n_tpdo: int) -> tuple[DriveSettings, ...]:
    tp = (PdoSettings(1, TPDO),) if n_tpdo == 1 else (PdoSettings(1, TPDO), PdoSettings(2, (0x60FD,)))
    return tuple(DriveSettings(name=f"q{i + 1}", node_id=i + 1, bus="b", counts_per_m=1e7,
                               rated_force_n=200.0, max_force_n=650.0, tpdos=tp) for i in range(6))


def per_cycle(cycles: int) -> dict:
    out = {}
    pc = time.perf_counter_ns
    for n_tpdo in (1, 2):
        drives = _drives(n_tpdo)
        for name, a, b in transports():
            try:
                if name == "udp_can":
                    port = RawFramePort("a", *a.raw_frame_sockets(), a.set_can_filter_bytes)
                    label = "udp_can raw"
                else:
                    port = PythonCanFramePort(CanPort(BusSettings("a", interface=name), a))
                    label = name
                codec = CyclicCodec(drives, [port], [0] * 6, [False], lambda *args: None)
                if codec.batched[0]:
                    label += " batched"
                # the peer's TPDOs, prebuilt
                frames = []
                for i, d in enumerate(drives):
                    frames.append((d.tpdo_cob_id(1), struct.pack("<Hi", 0x0237, 1000 * i)))
                    if n_tpdo == 2:
                        frames.append((d.tpdo_cob_id(2), struct.pack("<I", 4)))
                msgs = [CopyableMessage(arbitration_id=c, data=bytearray(p), is_extended_id=False)
                        for c, p in frames]
                cw = np.full(6, 0x0F, dtype=np.uint16)
                force = np.linspace(-20.0, 20.0, 6)
                samples = []
                for k in range(cycles + 200):
                    t0 = pc()
                    codec.send_sync()
                    t1 = pc()
                    for m in msgs:
                        b.send(m)
                    t2 = pc()
                    codec.send_commands(cw, force)
                    fb = codec.collect(time.monotonic() + 1.0)
                    t3 = pc()
                    assert fb.fresh.all()
                    while b.recv(0.0) is not None:       # the peer drains SYNC + RPDOs
                        pass
                    if k >= 200:
                        samples.append((t1 - t0) + (t3 - t2))
                out[f"{label}, 7 out + {6 * n_tpdo} TPDOs in"] = stats(samples)
            finally:
                a.shutdown()
                b.shutdown()
    return out


class PyCtypesBatch:
    """The batched path with the system calls made from Python through ctypes (libc's
    ``sendmmsg``/``recvmmsg``, errno by ``ctypes.get_errno``), numba only packing and decoding:
    the alternative measured against :mod:`drivers.batchio`'s syscalls-in-the-kernel."""

    def __init__(self, codec: CyclicCodec):
        from drivers.batchio import kernels as bio
        self.codec, self.b = codec, codec._batch
        libc = ctypes.CDLL(None, use_errno=True)
        self._sendmmsg = libc.sendmmsg
        self._sendmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
        self._sendmmsg.restype = ctypes.c_int
        self._recvmmsg = libc.recvmmsg
        self._recvmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
        self._recvmmsg.restype = ctypes.c_int
        self.get_errno = ctypes.get_errno
        self.tx_fd = self.b._tx[0].fileno()
        self.rx_fd = self.b._rx[0].fileno()
        self.tx_addr = self.b.tx_hdr.ctypes.data
        self.rx_addr = self.b.rx_hdr.ctypes.data
        self.n_rpdo = int(self.b.lane_first[1])
        self.pack, self.decode = _py_kernels(bio)

    def send_commands(self, cw, force):
        self.pack(self.b.ctx, cw, force)
        sent = 0
        while sent < self.n_rpdo:
            r = self._sendmmsg(self.tx_fd, self.tx_addr + 64 * sent, self.n_rpdo - sent, 0x40)
            if r < 0:
                raise OSError(self.get_errno(), "sendmmsg")
            sent += r

    def collect(self, deadline_s):
        b = self.b
        ls = b.lane_state
        while ls[0, 0] > 0 or ls[0, 1] > 0:
            r = self._recvmmsg(self.rx_fd, self.rx_addr, min(max(ls[0, 0], ls[0, 1]), len(b.rx)), 0x40, None)
            if r < 0:
                e = self.get_errno()
                if e != 11:
                    raise OSError(e, "recvmmsg")
                remaining = deadline_s - time.monotonic()
                if remaining <= 0 or not select.select([b._rx[0]], (), (), remaining)[0]:
                    break
                continue
            self.decode(b.ctx, r, self.codec.cycles)
        return self.codec.feedback


_PY_KERNELS = None


def _py_kernels(bio):
    """numba pack-only and decode-only kernels (one bus) from drivers.batchio's compiled pieces."""
    global _PY_KERNELS
    if _PY_KERNELS is not None:
        return _PY_KERNELS

    @numba.njit(cache=True)
    def pack(ctx, controlword, force):
        n, r = ctx[bio.C_N], ctx[bio.C_R]
        frames, rtab = ctx_views._u8(ctx, bio.A_TX_FRAMES, r * 72), ctx_views._i64x2(ctx, bio.A_RTAB, r, bio.R_COLS)
        ppn, maxp = ctx_views._f64(ctx, bio.A_PPN, n), ctx_views._f64(ctx, bio.A_MAXP, n)
        last_cw, torque = ctx_views._i64(ctx, bio.A_LAST_CW, n), ctx_views._i64(ctx, bio.A_TORQUE, n)
        for i in range(n):
            torque[i] = np.int64(bio.torque_permille(force[i], ppn[i], maxp[i]))
            last_cw[i] = controlword[i]
        for q in range(r):
            i = rtab[q, 0]
            for j in range(rtab[q, 2]):
                v = last_cw[i] if rtab[q, 3 + 2 * j] == 0 else torque[i]
                bio.put16(frames, rtab[q, 1] + rtab[q, 3 + 2 * j + 1], v)

    @numba.njit(cache=True)
    def decode(ctx, r, cycle):
        n, K, E = ctx[bio.C_N], ctx[bio.C_K], ctx[bio.C_E]
        rx = numba.carray(bio._ptr(ctx[bio.A_RX]), (K, 72), np.uint8)
        hdr = ctx_views._u32(ctx, bio.A_RX_HDR, K * 16)
        lut, etab = ctx_views._i64x2(ctx, bio.A_LUT, 1, 0x800), ctx_views._i64x2(ctx, bio.A_ETAB, E, bio.E_COLS)
        seen, ls = ctx_views._i64(ctx, bio.A_SEEN, ctx[bio.C_S]), ctx_views._i64x2(ctx, bio.A_LANE_STATE, 1, 2)
        st, statusword = ctx_views._i64(ctx, bio.A_ST, bio.ST_SIZE), ctx_views._u16(ctx, bio.A_STATUSWORD, n)
        counts, torque = ctx_views._i64x2(ctx, bio.A_COUNTS, 2, n), ctx_views._i16(ctx, bio.A_TORQUE_FB, n)
        inputs, fresh = ctx_views._u32(ctx, bio.A_INPUTS, n), ctx_views._bool(ctx, bio.A_FRESH, n)
        for k in range(r):
            cid, length = bio.frame_fields(rx, hdr, k)
            if cid < 0x800:
                entry = lut[0, cid]
                if entry >= 0:
                    if not bio.decode(rx[k], length, entry, etab, statusword, counts, torque, inputs):
                        st[1] += 1
                        continue
                    slot = etab[entry, 2]
                    if slot >= 0 and seen[slot] != cycle:
                        seen[slot] = cycle
                        ls[0, 0] -= 1
                    i = etab[entry, 0]
                    if etab[entry, 1] and not fresh[i]:
                        fresh[i] = True
                        ls[0, 1] -= 1
            elif cid & 0x20000000:
                st[2] += 1
        if ls[0, 0] <= 0 and ls[0, 1] <= 0:
            bio.finish_feedback(counts, ctx_views._f64(ctx, bio.A_M_PER_COUNT, n), ctx_views._f64(ctx, bio.A_POSITION_M, n),
                                ctx_views._f64(ctx, bio.A_VELOCITY_M_S, n), ctx[bio.C_HAS_VELOCITY] != 0, inputs,
                                ctx_views._bool(ctx, bio.A_HOME_SWITCH, n), ctx[bio.C_HAS_INPUTS] != 0, fresh,
                                ctx_views._i64(ctx, bio.A_MISSED, n), ctx_views._u32(ctx, bio.A_HOME_BITS, 2 * n))

    _PY_KERNELS = pack, decode
    return _PY_KERNELS


def batched_vs_per_frame(cycles: int, block: int = 500) -> dict:
    """One cycle's calls on a raw udp_can bus: per frame vs batched (syscalls in numba) vs batched
    (syscalls through ctypes from Python), interleaved in blocks of ``block`` cycles."""
    drives = _drives(1)
    pc = time.perf_counter_ns
    variants = {}
    opened = []
    try:
        for k, label in enumerate(("per frame", "batched (syscalls in numba)", "batched (syscalls via ctypes)")):
            group = f"239.74.163.{20 + k}"
            a, b = UdpCanBus(channel=group), UdpCanBus(channel=group)
            opened += [a, b]
            port = RawFramePort("a", *a.raw_frame_sockets(), a.set_can_filter_bytes)
            codec = CyclicCodec(drives, [port], [0] * 6, [False], lambda *args: None, batched=k > 0)
            assert codec.batched == [k > 0]
            peer = b.raw_frame_sockets()[0]
            tpdos = [struct.pack("=IB3x8s", d.tpdo_cob_id(1), 6, struct.pack("<Hi", 0x0237, 1000 * i))
                     for i, d in enumerate(drives)]
            ops = {"send_commands": codec.send_commands, "collect": codec.collect}
            if k == 2:
                alt = PyCtypesBatch(codec)
                ops = {"send_commands": alt.send_commands, "collect": alt.collect}
            variants[label] = (codec, ops, peer, b, tpdos, {n: [] for n in ("drain", "send_sync", "send_commands",
                                                                            "collect", "cycle")})
        cw = np.full(6, 0x0F, dtype=np.uint16)
        force = np.linspace(-20.0, 20.0, 6)
        done = 0
        while done < cycles + block:
            for codec, ops, peer, b, tpdos, samples in variants.values():
                drain, sync, commands, collect = codec.drain, codec.send_sync, ops["send_commands"], ops["collect"]
                send, recv = peer.send, b.raw_frame_sockets()[1]
                for _ in range(block):
                    t0 = pc()
                    drain()
                    t1 = pc()
                    sync()
                    t2 = pc()
                    for f in tpdos:
                        send(f)
                    t3 = pc()
                    commands(cw, force)
                    t4 = pc()
                    fb = collect(time.monotonic() + 1.0)
                    t5 = pc()
                    assert fb.fresh.all()
                    try:
                        while True:                          # the peer drains SYNC + RPDOs
                            recv.recv(72, 0x40)
                    except BlockingIOError:
                        pass
                    if done >= block:                        # the first block: warm-up
                        samples["drain"].append(t1 - t0)
                        samples["send_sync"].append(t2 - t1)
                        samples["send_commands"].append(t4 - t3)
                        samples["collect"].append(t5 - t4)
                        samples["cycle"].append((t2 - t0) + (t5 - t3))
            done += block
        out = {}
        # the system calls alone (ctypes, prebuilt frames): what no user-space batching removes
        codec, ops, peer, b, tpdos, _ = variants["batched (syscalls via ctypes)"]
        alt = ops["send_commands"].__self__
        floor = {"sendmmsg of the 6 RPDOs": [], "recvmmsg of 6 queued TPDOs": []}
        rx_peer = b.raw_frame_sockets()[1]
        for _ in range(cycles // 2):
            t0 = pc()
            alt._sendmmsg(alt.tx_fd, alt.tx_addr, alt.n_rpdo, 0x40)
            t1 = pc()
            for f in tpdos:
                peer.send(f)
            t2 = pc()
            got = alt._recvmmsg(alt.rx_fd, alt.rx_addr, 6, 0x40, None)
            t3 = pc()
            assert got == 6
            try:
                while True:
                    rx_peer.recv(72, 0x40)
            except BlockingIOError:
                pass
            floor["sendmmsg of the 6 RPDOs"].append(t1 - t0)
            floor["recvmmsg of 6 queued TPDOs"].append(t3 - t2)
        for label, (codec, _ops, _peer, _b, _tpdos, samples) in variants.items():
            assert codec.stale_frames == codec.bad_frames == 0
            for name, ns in samples.items():
                if label.endswith("ctypes)") and name in ("drain", "send_sync"):
                    continue                                 # the same calls as "syscalls in numba"
                out[f"{label}: {name}"] = stats(ns)
        for name, ns in floor.items():
            out[f"syscall alone (ctypes): {name}"] = stats(ns)
        return out
    finally:
        for bus in opened:
            bus.shutdown()


def kernel_filter(n: int, foreign: int = 10) -> dict:
    """Receiving one wanted frame queued behind ``foreign`` frames of other COB-IDs: with the
    socket filter (they never reach the socket) vs none (the receiver reads and drops them)."""
    from drivers import canframe as cf

    out = {}
    pc = time.perf_counter_ns
    for label, filtered in (("socket filter (BPF)", True), ("no filter, dropped in Python", False)):
        a, b = UdpCanBus(channel=GROUP), UdpCanBus(channel=GROUP)
        try:
            if filtered:
                b.set_can_filter_bytes(cf.filter_bytes(cf.exact_filters([0x181])))
            tx = RawFramePort("a", *a.raw_frame_sockets(), a.set_can_filter_bytes)
            rx = RawFramePort("b", *b.raw_frame_sockets(), b.set_can_filter_bytes)
            others = [tx.frame(0x190 + k, 6, False)[0] for k in range(foreign)]
            wanted = tx.frame(0x181, 6, False)[0]
            samples = []
            for k in range(n + 200):
                for f in others:
                    tx.send(f)
                tx.send(wanted)
                t0 = pc()
                while True:
                    got = rx.recv(1.0)
                    if got is not None and got[0] == 0x181:
                        break
                t1 = pc()
                if k >= 200:
                    samples.append(t1 - t0)
            out[f"{label}, 1 wanted behind {foreign} others"] = stats(samples)
        finally:
            a.shutdown()
            b.shutdown()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--batch-cycles", type=int, default=20000)
    ap.add_argument("--only", choices=("batched",), default=None, help="run only this section")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if not netns.inside_private_namespace():
        reason = netns.problem()
        if reason:
            print(f"frame_cost: needs a private network namespace for multicast: {reason}", file=sys.stderr)
            return 2
        return __import__("subprocess").call(netns.command([sys.executable, *sys.argv]))
    if args.only == "batched":
        result = {"batched_vs_per_frame": batched_vs_per_frame(args.batch_cycles)}
    else:
        result = {"per_frame": per_frame(args.frames), "per_cycle": per_cycle(args.cycles),
                  "batched_vs_per_frame": batched_vs_per_frame(args.batch_cycles),
                  "kernel_filter": kernel_filter(args.cycles)}
    for section, rows in result.items():
        print(f"{section.replace('_', ' '):60s}   median     p99  (us)")
        for k, v in rows.items():
            print(f"  {k:60s} {v['median_us']:8.2f} {v['p99_us']:8.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
