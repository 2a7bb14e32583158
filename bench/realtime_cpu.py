#!/usr/bin/env python3
"""CPU share of the real-time soft plant while a master runs its 5 kHz cycle against it.

The master (``drivers.master.Master``: heartbeat, SYNC, collect the TPDOs, six RPDOs) brings the
drives up, enables them and holds the robot with a joint PD on the fed-back positions, paced on
absolute 200 us deadlines by ``time.sleep`` (a cycle more than a period late is dropped and
counted, not made up).  Measured over the
``--seconds`` window after bring-up: the plant's user + system CPU time over wall time.

- ``--mode netns`` (default): ``arrow-sim --realtime --cpu-report`` as its own process, on
  ``udp_can`` (SocketCAN's frames as loopback multicast, the real-time cell's transport), both
  inside a private network namespace (``sim_plant.netns``; multicast never leaves it); the plant's
  CPU is read from ``/proc/<pid>/stat``.
- ``--mode thread``: ``SimPlant.run_forever`` in a thread of this process on python-can
  ``virtual`` buses (``--bus lockstep``: the in-process pair of ``drivers.pairbus``); its CPU is
  read from ``/proc/self/task/<tid>/stat`` (the GIL is shared with the master thread).

    bench/realtime_cpu.py [--mode netns|thread] [--bus virtual|lockstep] [--seconds S] [--config FILE]
                          [--json FILE]

A benchmark: prints figures, never fails on a time.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import can  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHANNEL = "realtime-cpu"        #: the udp_can channel both ends open (a name: udp_can picks its group)
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(stat_path: str) -> float:
    """utime + stime of a process or thread, s (``/proc/.../stat`` fields 14 and 15)."""
    with open(stat_path) as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def run_master(net, seconds: float, plant_stat: str, buses=None) -> dict:
    """Bring up, enable, then ``seconds`` of 5 kHz cycles; the plant's CPU over that window."""
    from drivers.master import Master

    master = Master(net, buses=buses, clock=time.monotonic)
    try:
        master.start()
        master.enable()
        period = 1.0 / net.cycle_rate_hz
        n = master.n
        cw = np.full(n, 0x0F, dtype=np.uint16)
        fb = master.feedback
        master.send_sync()
        master.collect_feedback(time.monotonic() + 0.05)
        q0 = fb.position_m.copy()
        prev = q0.copy()
        force = np.zeros(n)
        cycles = fresh = late = 0
        c0, w0 = cpu_s(plant_stat), time.monotonic()
        t_next = w0
        end = w0 + seconds
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if t_next > now:
                time.sleep(t_next - now)
            elif now - t_next > period:          # more than a period behind: skip, count it
                late += 1
                t_next = now
            t_next += period
            master.send_sync()
            master.collect_feedback(time.monotonic() + 0.6 * period)
            fresh += int(fb.fresh.all())
            q = fb.position_m
            force[:] = -2.0e4 * (q - q0) - 300.0 * (q - prev) / period
            prev[:] = q
            master.send_commands(cw, force)
            cycles += 1
        wall = time.monotonic() - w0
        cpu = cpu_s(plant_stat) - c0
        events = [e.kind for e in master.poll_events()]
        master.disable()
        return {"cycles": cycles, "wall_s": wall, "sync_rate_hz": cycles / wall, "late_cycles": late,
                "cycles_with_all_feedback": fresh, "plant_cpu_s": cpu, "plant_cpu_share": cpu / wall,
                "max_position_error_m": float(np.max(np.abs(fb.position_m - q0))), "events": events}
    finally:
        master.close()


def inside_netns(args) -> dict:
    from arrowd.config import load_config
    from arrowd.config.bus import network_settings

    cmd = [sys.executable, "-m", "sim_plant.cli", "--config", args.config, "--interface", "udp_can",
           "--channel", CHANNEL, "--realtime", "--cpu-report"]
    sim = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        banner = sim.stderr.readline().strip()
        net = network_settings(load_config(args.config))
        net = replace(net, buses=tuple(replace(b, interface="udp_can", channel=CHANNEL) for b in net.buses))
        out = run_master(net, args.seconds, f"/proc/{sim.pid}/stat")
        out["banner"] = banner
    finally:
        sim.send_signal(signal.SIGINT)
        try:
            _, err = sim.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            _, err = sim.communicate()
    out["arrow_sim_report"] = [ln for ln in err.splitlines() if "CPU" in ln]
    out["arrow_sim_rc"] = sim.returncode
    return out


def in_thread(args) -> dict:
    from arrowd.config import load_config
    from arrowd.config.bus import network_settings
    from sim_plant.plant import plant_from_config

    cfg = load_config(args.config)
    ch = "realtime-cpu"
    net = network_settings(cfg)
    net = replace(net, buses=tuple(replace(b, interface="virtual", channel=ch) for b in net.buses))
    if args.bus == "lockstep":                 # the in-process lockstep pair (raw SocketCAN frames)
        from drivers.pairbus import bus_pair

        pairs = {b.name: bus_pair(ch) for b in net.buses}
        mbus = {name: ends[0] for name, ends in pairs.items()}
        pbus = {name: ends[1] for name, ends in pairs.items()}
    else:
        pbus = {b.name: can.Bus(interface="virtual", channel=ch) for b in net.buses}
        mbus = None
    plant = plant_from_config(cfg, lockstep=False, buses=pbus, channels=[ch] * len(net.buses),
                              interface="virtual")
    stop = threading.Event()
    tid: list[int] = []

    def body():
        tid.append(threading.get_native_id())
        plant.run_forever(stop)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    while not tid:
        time.sleep(0.001)
    try:
        out = run_master(net, args.seconds, f"/proc/self/task/{tid[0]}/stat", mbus)
    finally:
        stop.set()
        th.join(5)
        plant.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=("netns", "thread"), default="netns")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--bus", choices=("virtual", "lockstep"), default="virtual",
                   help="--mode thread: python-can's VirtualBus or the in-process pair (drivers.pairbus)")
    p.add_argument("--config", default=str(ROOT / "config" / "arrow.yaml"))
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    if args.mode == "netns" and not args.inside:
        from sim_plant import netns

        why = netns.problem()
        if why:
            raise SystemExit(f"--mode netns: {why} (try --mode thread)")
        argv_in = [sys.executable, str(Path(__file__).resolve()), "--mode", "netns", "--inside",
                   "--seconds", str(args.seconds), "--config", args.config]
        r = subprocess.run(netns.command(argv_in), cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            sys.stderr.write(r.stderr)
            return r.returncode
        res = json.loads(r.stdout.strip().splitlines()[-1])
    elif args.inside:
        print(json.dumps(inside_netns(args)))
        return 0
    else:
        res = in_thread(args)
    res["mode"] = args.mode if args.mode == "netns" else f"thread, {args.bus} buses"
    res["per_sync_cpu_us"] = 1e6 * res["plant_cpu_s"] / max(res["cycles"], 1)
    print(f"real-time plant ({res['mode']}): {res['cycles']} cycles in {res['wall_s']:.2f} s "
          f"({res['sync_rate_hz']:.0f} SYNC/s, {res['late_cycles']} late, "
          f"{res['cycles_with_all_feedback']} with every TPDO in time); plant CPU {res['plant_cpu_s']:.2f} s "
          f"= {100 * res['plant_cpu_share']:.1f} % of one core; robot held to "
          f"{res['max_position_error_m'] * 1e3:.3f} mm; {res['per_sync_cpu_us']:.0f} us of plant CPU per SYNC")
    for line in res.get("arrow_sim_report", []):
        print(f"  {line}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
