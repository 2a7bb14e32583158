"""The cycle's own work, per phase and in total, on the reference trajectory.

``Cycle.step`` (``arrowd.loop.cycle``) records the start of each of its phases (``Cycle.phase_ns``).
This script runs the daemon's cycle in lockstep against the soft plant in the same process: homing,
then the reference trajectory (``arrowd.trajectory.reference_trajectory``, 9.6 s) back to back until
at least ``--cycles`` cycles of trajectory have run, and reports p50 / p99 / max in us of every
phase and of the whole step.  The plant's own work (it answers the SYNC inside ``read_inputs``, in
lockstep) is timed apart and taken out of ``read_inputs`` and the total: what is left is what the
cycle costs on a real cell, where the drives answer on their own.

Frames go through the daemon's real codec: ``--interface virtual`` on python-can's virtual bus
(its python-can fallback), ``--interface udp_can`` on the raw-socket path over ``drivers.udpcan``
(SocketCAN's frame layout on UDP multicast), for which the script re-executes itself inside a
private network namespace (multicast never leaves it).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/cycle_cost.py [--cycles 100000] [--interface udp_can] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _config(interface: str, base: str) -> str:
    """A lockstep in-process config on ``interface`` (a temporary file including ``base``)."""
    if interface == "virtual":
        return base
    text = (f"include: {Path(base).resolve()}\n"
            "buses:\n  channels:\n"
            f"    - {{name: arrow0, interface: {interface}, channel: arrow0, bitrate: 1000000, "
            "fd: true, data_bitrate: 5000000, record: null}\n"
            "drives:\n  defaults:\n    tpdos: [{number: 1, objects: [0x6041, 0x6064, 0x60FD]}]\n")
    f = tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False, dir=str(ROOT / "config"))
    f.write(text)
    f.close()
    return f.name


def measure(config: str, min_cycles: int, compiled: bool | None) -> dict:
    import logging

    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_config
    from arrowd.loop.cycle import PHASES, Cycle
    from arrowd.loop.pacing import freeze_gc
    from arrowd.model import load_model
    from arrowd.telemetry import TelemetryLayout, TelemetryRing
    from arrowd.trajectory import plan_moves, reference_trajectory

    logging.getLogger("arrowd").setLevel(logging.WARNING)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    cfg = load_config(config)
    model = load_model(cfg)
    warm = _warm_up()
    hw = CanopenHardware.from_config(cfg, model)
    ring = TelemetryRing.create(TelemetryLayout(model.n_joints), capacity=1 << 16)
    cyc = Cycle(cfg, model, hw, telemetry=ring)
    plant = hw.plant
    plant_ns = [0]
    inner = plant.process_pending
    perf_ns = time.perf_counter_ns

    def timed_pending():
        t = perf_ns()
        try:
            return inner()
        finally:
            plant_ns[0] += perf_ns() - t
    plant.process_pending = timed_pending
    if hasattr(hw.master, "pump"):
        hw.master.pump = timed_pending
    cyc.open()

    def step():
        cyc.step()
        if cyc.cycles % cyc.cfg.loop.command_every == 0:   # what the cycle process does
            cyc.replies.clear()
            cyc.events.clear()
            ring.read()                  # the supervisor's telemetry writer
        if cyc.state == "fault":
            raise SystemExit(f"fault: {cyc.fault.kind}: {cyc.fault.message}")

    for _ in range(5):
        step()
    cyc.submit("home")
    k = 0
    while not (cyc.state == "ready" and cyc.homed):
        step()
        k += 1
        if k > 400000:
            raise SystemExit(f"homing did not finish: state {cyc.state}")
    X0, moves, rests = reference_trajectory()
    traj = plan_moves(model, cyc.pose.copy(), moves, cyc.dt, **rests)
    n_phase = len(PHASES)
    rows = np.zeros((min_cycles + len(traj) + 10, n_phase + 1))
    done = 0
    freeze_gc()
    try:
        while done < min_cycles:
            cyc.submit("run", trajectory=traj)
            step()
            while cyc.state == "running":
                plant_ns[0] = 0
                step()
                ns = cyc.phase_ns
                r = rows[done]
                for i in range(n_phase):
                    r[i] = ns[i + 1] - ns[i]
                r[0] -= plant_ns[0]
                r[n_phase] = ns[n_phase] - ns[0] - plant_ns[0]
                done += 1
            for _ in range(10):          # the trajectory ends at X0: settle, then run it again
                step()
    finally:
        import gc

        gc.enable()
        cyc.shutdown()
        ring.close()
    rows = rows[:done] * 1e-3
    stats = {}
    for i, name in enumerate(PHASES + ("total",)):
        a = rows[:, i]
        stats[name] = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                       "max": float(a.max())}
    return {"parts": {k: v for k, v in stats.items() if k != "total"}, "total": stats["total"],
            "cycles": done, "warm_up_s": warm}


def _warm_up() -> float:
    from arrowd.control.jit import warm_up

    return float(warm_up())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default=str(ROOT / "config" / "sim.yaml"))
    p.add_argument("--interface", default="virtual", choices=("virtual", "udp_can"))
    p.add_argument("--cycles", type=int, default=100000)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--inside-namespace", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.interface == "udp_can" and not args.inside_namespace:
        from sim_plant import netns

        why = netns.problem()
        if why:
            raise SystemExit(f"cannot run on udp_can: {why}")
        import subprocess

        cmd = [sys.executable, str(Path(__file__).resolve()), *(argv if argv is not None else sys.argv[1:]),
               "--inside-namespace"]
        return subprocess.call(netns.command(cmd))
    config = _config(args.interface, args.config)
    try:
        res = measure(config, args.cycles, None)
    finally:
        if config != args.config:
            os.unlink(config)
    res["interface"] = args.interface
    print(f"cycle's own work over {res['cycles']} cycles of the reference trajectory "
          f"({args.interface}; plant work excluded), us:")
    print(f"  {'phase':16s} {'p50':>8s} {'p99':>8s} {'max':>9s}")
    for name, s in list(res["parts"].items()) + [("total", res["total"])]:
        print(f"  {name:16s} {s['p50']:8.2f} {s['p99']:8.2f} {s['max']:9.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
