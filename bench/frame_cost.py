#!/usr/bin/env python3
"""What a CAN frame and one cycle's frames cost on each transport of this machine.

Per frame (one process, sender and receiver; each iteration timed alone):

- ``udp_can raw``: :class:`drivers.cyclic.RawFramePort` ``send`` (``sock.send`` of a preallocated
  ``struct can_frame``) + ``recv`` (``sock.recv_into``) on two ``udp_can`` buses: the cycle's path;
- ``udp_can python-can``: ``UdpCanBus.send(Message)`` + ``recv()``;
- ``udp_multicast``: python-can's own multicast interface (msgpack), ``send`` + ``recv``;
- ``virtual``: python-can's in-process bus, ``send`` + ``recv`` of a ``CopyableMessage``.

Per cycle (the master's side only): :class:`drivers.cyclic.CyclicCodec` ``send_sync`` + 6 RPDOs out
(``send_commands``) + ``collect`` of 6 or 12 TPDOs that a peer bus queued beforehand (the peer's
sends and reads are not timed).

Kernel filter: receiving one wanted frame queued behind 10 frames of other COB-IDs, with the
``udp_can`` socket filter vs none (the receiver reads and drops them in Python).

Multicast only inside a private network namespace: run outside one, the script re-executes itself
in ``unshare -n`` with 224.0.0.0/4 routed to lo (:mod:`sim_plant.netns`).  A benchmark: prints
medians and p99 in us, never fails on a time.

    bench/frame_cost.py [--frames N] [--cycles N] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import can  # noqa: E402
import numpy as np  # noqa: E402

from drivers.bus import CanPort  # noqa: E402
from drivers.cyclic import CopyableMessage, CyclicCodec, PythonCanFramePort, RawFramePort  # noqa: E402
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
    import struct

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
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if not netns.inside_private_namespace():
        reason = netns.problem()
        if reason:
            print(f"frame_cost: needs a private network namespace for multicast: {reason}", file=sys.stderr)
            return 2
        return __import__("subprocess").call(netns.command([sys.executable, *sys.argv]))
    result = {"per_frame": per_frame(args.frames), "per_cycle": per_cycle(args.cycles),
              "kernel_filter": kernel_filter(args.cycles)}
    for section, rows in result.items():
        print(f"{section.replace('_', ' '):54s}   median     p99  (us)")
        for k, v in rows.items():
            print(f"  {k:54s} {v['median_us']:8.2f} {v['p99_us']:8.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
