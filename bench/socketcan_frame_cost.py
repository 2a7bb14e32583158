#!/usr/bin/env python3
"""What one CAN frame costs on SocketCAN (a vcan): the raw socket path against python-can.

Per frame, each iteration timed alone, sender and receiver in this process on two sockets of the
same vcan:

- ``raw``: ``sock.send`` of a preallocated ``struct can_frame`` + ``recv_into`` on the other
  socket (the path of :class:`drivers.frameports.RawFramePort`, frame by frame);
- ``python-can``: ``Bus.send(Message)`` + ``Bus.recv(0.01)`` on two ``socketcan`` buses;
- with ``--transports``, the same raw path on the other buses the daemon runs on, measured in the
  same run: ``udp_can`` (SocketCAN's frames as UDP multicast on loopback: needs 224.0.0.0/4 routed
  to lo, so run it in a private network namespace) and ``pair`` (an AF_UNIX datagram socket pair,
  the in-process soft plant's bus); and a cycle's burst on each (seven frames sent, then seven
  received: the RPDOs and the SYNC of a bus of six drives), so the ratio of each to vcan shows
  whether a soft-plant transport costs what SocketCAN would on the same kernel.

Needs SocketCAN and a vcan (``--channel``, default vcan0, up); where this kernel has none, run it
in the Linux guest: ``python tools/vcan_guest.py -- python bench/socketcan_frame_cost.py``.  Prints
medians and p99 in us and the ratio python-can / raw; a benchmark, never fails on a time.

    bench/socketcan_frame_cost.py [--channel vcan0] [--frames N] [--transports vcan,udp_can,pair] [--json FILE]

In the guest, with udp_can in a namespace of its own (the guest has no network interface, but the
rule stays: multicast only in a namespace made for it)::

    python tools/vcan_guest.py -- unshare -n sh -c 'ip link set lo up && ip route add 224.0.0.0/4
        dev lo && ip link add dev vcan0 type vcan && ip link set vcan0 up &&
        python bench/socketcan_frame_cost.py --transports vcan,udp_can,pair'
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import can  # noqa: E402
import numpy as np  # noqa: E402


def stats(ns: list[int]) -> dict:
    us = np.asarray(ns, dtype=float) / 1e3
    return {"n": int(us.size), "p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


def vcan_sockets(channel: str):
    """(tx, rx): two CAN_RAW sockets bound to ``channel``."""
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    tx.bind((channel,))
    rx.bind((channel,))
    return (tx, rx), (tx, rx)


def udp_can_sockets(channel: str):
    """(tx, rx): the sending socket of one udp_can bus and the receiving socket of another."""
    from drivers.udpcan import UdpCanBus

    a, b = UdpCanBus(channel="frame-cost"), UdpCanBus(channel="frame-cost")
    return (a.raw_frame_sockets()[0], b.raw_frame_sockets()[1]), (a, b)


def pair_sockets(channel: str):
    """(tx, rx): the two ends of the in-process soft plant's AF_UNIX pair."""
    from drivers.pairbus import bus_pair

    a, b = bus_pair()
    return (a.socket, b.socket), (a, b)


TRANSPORTS = {"vcan": vcan_sockets, "udp_can": udp_can_sockets, "pair": pair_sockets}


def _close(owners) -> None:
    for o in owners:
        (o.close if isinstance(o, socket.socket) else o.shutdown)()


def raw_frames(channel: str, n: int, transport: str = "vcan", burst: int = 1) -> dict:
    """Per iteration: ``burst`` sends of a preallocated ``struct can_frame``, then ``burst``
    ``recv_into`` on the other socket (each iteration timed alone)."""
    (tx, rx), owners = TRANSPORTS[transport](channel)
    frame = bytearray(struct.pack("=IB3x8s", 0x181, 6, bytes(8)))
    buf = bytearray(16)
    ns = []
    clock = time.perf_counter_ns
    send, recv_into = tx.send, rx.recv_into
    try:
        for k in range(n + 100):
            t0 = clock()
            for _ in range(burst):
                send(frame)
            for _ in range(burst):
                recv_into(buf, 16)
            t1 = clock()
            if k >= 100:
                ns.append(t1 - t0)
    finally:
        _close(owners)
    return stats(ns)


def python_can_frames(channel: str, n: int) -> dict:
    tx = can.Bus(interface="socketcan", channel=channel)
    rx = can.Bus(interface="socketcan", channel=channel)
    msg = can.Message(arbitration_id=0x181, data=bytes(6), is_extended_id=False)
    ns = []
    clock = time.perf_counter_ns
    try:
        for k in range(n + 100):
            t0 = clock()
            tx.send(msg)
            got = rx.recv(0.01)
            t1 = clock()
            assert got is not None and got.arbitration_id == 0x181
            if k >= 100:
                ns.append(t1 - t0)
    finally:
        tx.shutdown()
        rx.shutdown()
    return stats(ns)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--transports", default="vcan",
                   help="comma-separated, of " + ", ".join(TRANSPORTS) + " (default: vcan)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args()
    names = [t for t in args.transports.split(",") if t]
    unknown = sorted(set(names) - set(TRANSPORTS))
    if unknown:
        p.error(f"--transports: unknown {', '.join(unknown)} (expected some of {', '.join(TRANSPORTS)})")
    out = {"channel": args.channel, "kernel": os.uname().release, "transports": {}}
    for name in names:
        out["transports"][name] = {"frame": raw_frames(args.channel, args.frames, name),
                                   "burst7": raw_frames(args.channel, args.frames // 7 + 1, name, 7)}
    if "vcan" in names:
        out["raw"] = out["transports"]["vcan"]["frame"]
        out["python_can"] = python_can_frames(args.channel, args.frames)
        out["ratio_python_can_over_raw_p50"] = out["python_can"]["p50_us"] / out["raw"]["p50_us"]
    print(f"kernel {out['kernel']}, raw socket send + recv_into, us:")
    for name, t in out["transports"].items():
        for what, label in (("frame", "one frame"), ("burst7", "7 sent, 7 received")):
            s = t[what]
            ratio = ""
            if "vcan" in names and name != "vcan":
                ratio = f"  ({s['p50_us'] / out['transports']['vcan'][what]['p50_us']:.2f} x vcan)"
            print(f"  {name:<8} {label:<19} p50 {s['p50_us']:8.1f}  p99 {s['p99_us']:8.1f}  "
                  f"max {s['max_us']:9.1f}  ({s['n']}){ratio}")
    if "vcan" in names:
        s = out["python_can"]
        print(f"  python-can on {args.channel}, one frame  p50 {s['p50_us']:8.1f}  p99 {s['p99_us']:8.1f}  "
              f"max {s['max_us']:9.1f}  ({s['n']})")
        print(f"python-can / raw socket, per frame (p50): {out['ratio_python_can_over_raw_p50']:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
