#!/usr/bin/env python3
"""What one CAN frame costs on SocketCAN (a vcan): the raw socket path against python-can.

Per frame, each iteration timed alone, sender and receiver in this process on two sockets of the
same vcan:

- ``raw``: ``sock.send`` of a preallocated ``struct can_frame`` + ``recv_into`` on the other
  socket (the path of :class:`drivers.cyclic.RawFramePort`, frame by frame);
- ``python-can``: ``Bus.send(Message)`` + ``Bus.recv(0.01)`` on two ``socketcan`` buses.

Needs SocketCAN and a vcan (``--channel``, default vcan0, up); where this kernel has none, run it
in the Linux guest: ``python tools/vcan_guest.py -- python bench/socketcan_frame_cost.py``.  Prints
medians and p99 in us and the ratio python-can / raw; a benchmark, never fails on a time.

    bench/socketcan_frame_cost.py [--channel vcan0] [--frames N] [--json FILE]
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

import numpy as np  # noqa: E402


def stats(ns: list[int]) -> dict:
    us = np.asarray(ns, dtype=float) / 1e3
    return {"n": int(us.size), "p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


def raw_frames(channel: str, n: int) -> dict:
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    tx.bind((channel,))
    rx.bind((channel,))
    frame = bytearray(struct.pack("=IB3x8s", 0x181, 6, bytes(8)))
    buf = bytearray(16)
    ns = []
    clock = time.perf_counter_ns
    try:
        for k in range(n + 100):
            t0 = clock()
            tx.send(frame)
            rx.recv_into(buf, 16)
            t1 = clock()
            if k >= 100:
                ns.append(t1 - t0)
    finally:
        tx.close()
        rx.close()
    return stats(ns)


def python_can_frames(channel: str, n: int) -> dict:
    import can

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
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args()
    out = {"channel": args.channel, "kernel": os.uname().release,
           "raw": raw_frames(args.channel, args.frames),
           "python_can": python_can_frames(args.channel, args.frames)}
    out["ratio_python_can_over_raw_p50"] = out["python_can"]["p50_us"] / out["raw"]["p50_us"]
    print(f"one frame on {args.channel} (kernel {out['kernel']}), send + receive, us:")
    for name in ("raw", "python_can"):
        s = out[name]
        print(f"  {name:<11} p50 {s['p50_us']:8.1f}  p99 {s['p99_us']:8.1f}  max {s['max_us']:9.1f}  ({s['n']} frames)")
    print(f"python-can / raw socket, per frame (p50): {out['ratio_python_can_over_raw_p50']:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
