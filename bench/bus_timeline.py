"""A passive listener on a ``udp_can`` bus: every frame with the kernel's arrival time, and what the
SYNC/TPDO timing of a real-time cell looks like from the wire.

``record(channel, seconds, out)`` joins the bus's multicast group with ``SO_TIMESTAMPNS`` (the time
the datagram reached the socket, not the time this process read it) and writes ``out`` (.npz):
``t_ns`` (CLOCK_REALTIME), ``can_id``, ``sender`` (the UDP source port: one per sending bus, so the
master's frames and the plant's are told apart).  ``analyse(path, rate_hz)`` gives, per SYNC, the
time to each drive's TPDO (0x180 + node), the SYNC-to-SYNC interval and the SYNCs whose TPDOs came
later than ``late_us`` after it, with the longest gaps of the bus.

    python bench/bus_timeline.py --analyse FILE [--rate-hz 5000]

(``bench/loop_timing.py --timeline FILE`` records the cell's bus with it.)  It must run where the
bus's group is routed to lo (a private network namespace), as every ``udp_can`` user.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import struct
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SO_TIMESTAMPNS = 35          #: asm-generic/socket.h (SCM_TIMESTAMPNS is the same number)
SYNC_ID = 0x080


def record(channel: str, seconds: float, out: str) -> int:
    """Listen to ``channel`` for ``seconds``; write the frames to ``out``; the number of frames."""
    from drivers.udpcan import UdpCanBus, resolve_channel

    group, port = resolve_channel(channel, UdpCanBus.DEFAULT_PORT)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 24)
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    s.bind((group, port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                 socket.inet_aton(group) + socket.inet_aton(UdpCanBus.LOCAL_ADDRESS))
    s.settimeout(0.1)
    n_max = int(seconds * 60_000) + 1000
    t_ns = np.zeros(n_max, dtype=np.int64)
    can_id = np.zeros(n_max, dtype=np.uint32)
    sender = np.zeros(n_max, dtype=np.uint16)
    end = time.monotonic() + seconds
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    n = 0
    cmsg_space = socket.CMSG_SPACE(16)
    while n < n_max and time.monotonic() < end and not stop:
        try:
            data, anc, _flags, addr = s.recvmsg(72, cmsg_space)
        except (socket.timeout, InterruptedError):
            continue
        for level, kind, value in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                sec, nsec = struct.unpack("qq", value[:16])
                t_ns[n] = sec * 1_000_000_000 + nsec
        can_id[n] = struct.unpack_from("<I", data)[0] & 0x1FFFFFFF
        sender[n] = addr[1]
        n += 1
    np.savez(out, t_ns=t_ns[:n], can_id=can_id[:n], sender=sender[:n])
    return n


def analyse(path: str, rate_hz: float = 5000.0, late_us: float | None = None) -> dict:
    """Per SYNC: the delay to each TPDO answering it and the SYNC intervals (us), summarised."""
    z = np.load(path)
    t = (z["t_ns"] - z["t_ns"][0]) / 1e3
    cid = z["can_id"]
    period = 1e6 / rate_hz
    late_us = period if late_us is None else late_us
    syncs = np.nonzero(cid == SYNC_ID)[0]
    tpdo = (cid >= 0x181) & (cid <= 0x1FF)
    nodes = sorted(set(int(c) - 0x180 for c in cid[tpdo]))
    if len(syncs) < 2:
        return {"frames": int(len(t)), "syncs": int(len(syncs))}
    # each TPDO answers the last SYNC before it
    owner = np.searchsorted(t[syncs], t, side="right") - 1
    delay = np.full((len(syncs), len(nodes)), np.nan)
    for j, node in enumerate(nodes):
        idx = np.nonzero(cid == 0x180 + node)[0]
        idx = idx[owner[idx] >= 0]
        k = owner[idx]
        first = np.unique(k, return_index=True)[1]
        delay[k[first], j] = t[idx[first]] - t[syncs[k[first]]]
    last = np.nanmax(np.where(np.isnan(delay), np.inf, delay), axis=1)
    interval = np.diff(t[syncs])
    late = np.nonzero(last > late_us)[0]
    gaps = np.argsort(np.diff(t))[-10:][::-1]
    return {
        "frames": int(len(t)), "syncs": int(len(syncs)), "nodes": nodes, "span_s": float(t[-1] / 1e6),
        "tpdo_after_sync_us": _pct(last[np.isfinite(last)]),
        "sync_interval_us": _pct(interval),
        "syncs_unanswered": int(np.isinf(last).sum()),
        "syncs_answered_late": int(len(late)),
        "late_examples": [{"sync": int(k), "at_ms": round(float(t[syncs[k]] / 1e3), 3),
                           "last_tpdo_us": (None if np.isinf(last[k]) else round(float(last[k]), 1)),
                           "interval_before_us": round(float(interval[k - 1]), 1) if k else None}
                          for k in late[:20]],
        "longest_gaps": [{"at_ms": round(float(t[i] / 1e3), 3), "us": round(float(t[i + 1] - t[i]), 1),
                          "before": hex(int(cid[i])), "after": hex(int(cid[i + 1]))} for i in gaps],
    }


def _pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {}
    return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "p999": round(float(np.percentile(a, 99.9)), 1), "max": round(float(a.max()), 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--record", nargs=3, metavar=("CHANNEL", "SECONDS", "OUT"))
    p.add_argument("--analyse", metavar="FILE")
    p.add_argument("--rate-hz", type=float, default=5000.0)
    p.add_argument("--late-us", type=float, default=None)
    args = p.parse_args(argv)
    if args.record:
        channel, seconds, out = args.record
        print(f"bus_timeline: {record(channel, float(seconds), out)} frames", file=sys.stderr)
    if args.analyse:
        print(json.dumps(analyse(args.analyse, args.rate_hz, args.late_us), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
