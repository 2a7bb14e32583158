"""``arrow-sim``: the soft plant (robot dynamics + six simulated CiA 402 drives) as its own process.

``arrow-sim --config FILE --channel NAME --interface NAME [--lockstep|--realtime] [--log FILE]
[--cpu-report]``

``--cpu-report`` prints, at exit, the process's CPU time (user + system) over the wall time of the
run: its share of one core.  numpy, numba and the plant are imported by :func:`main` after
``OPENBLAS_NUM_THREADS`` is set (a BLAS worker thread costs the plant its answer's latency).
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
import threading
import time

from arrowd import __version__
from arrowd.errors import ArrowdError
from arrowd.realtime import (
    apply_realtime_settings,
    start_idle_pollers,
    stop_idle_pollers,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="arrow-sim", description="Simulated ARROW with six CiA 402 drives.")
    p.add_argument("--version", action="version", version=f"arrow-sim {__version__}")
    p.add_argument("--config", required=True, metavar="FILE")
    p.add_argument("--channel", default=None,
                   help="python-can channel(s), comma-separated per bus (default: the config's)")
    p.add_argument("--interface", default=None, help="python-can interface (default: the config's)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="step the dynamics once per SYNC (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="step the dynamics on the wall clock")
    p.add_argument("--log", metavar="FILE", help="record the first bus (.blf, .asc or .log)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="exit after S wall seconds")
    p.add_argument("--cpu-report", action="store_true",
                   help="at exit, print the CPU share of one core used while running (user+system / wall)")
    return p


def cpu_report(t0: os.times_result, wall0: float, plant) -> str:
    """The CPU share since ``t0``/``wall0`` (``os.times()``, ``time.monotonic()``), as a line."""
    t1, wall = os.times(), time.monotonic() - wall0
    user, system = t1.user - t0.user, t1.system - t0.system
    share = (user + system) / wall if wall > 0 else 0.0
    return (f"arrow-sim: CPU {100.0 * share:.1f} % of one core over {wall:.2f} s wall (user {user:.2f} s, "
            f"system {system:.2f} s); {plant.syncs} SYNCs, {plant.frames} frames, "
            f"plant time {plant.dynamics.t:.3f} s")


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    args = build_parser().parse_args(argv)
    # numpy, numba, canopen and the plant: after the environment above (the module's text)
    from arrowd.config import load_config
    from drivers.errors import CanopenError
    from sim_plant.plant import PlantDiverged, plant_from_config

    try:
        cfg = load_config(args.config)
        plant = plant_from_config(cfg, lockstep=args.lockstep,
                                  channels=args.channel.split(",") if args.channel else None,
                                  interface=args.interface, seed=args.seed, record=args.log)
    except (ArrowdError, CanopenError) as exc:
        print(f"arrow-sim: {exc}", file=sys.stderr)
        return 1
    pollers: list = []
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if not args.lockstep:
        # plant.realtime: its CPU and SCHED_FIFO priority (a warning, not a failure, where not allowed)
        for w in apply_realtime_settings(cfg.plant.realtime_priority, list(cfg.plant.realtime_cpus), False):
            print(f"arrow-sim: {w}", file=sys.stderr)
        if cfg.plant.realtime_idle_poll:         # its CPUs never halt (plant.realtime.idle_poll)
            pollers, problems = start_idle_pollers(list(cfg.plant.realtime_cpus))
            for w in problems:
                print(f"arrow-sim: {w}", file=sys.stderr)
        # everything allocated so far (modules, the object dictionaries, numba) out of the
        # collector's reach: a collection then walks only what the loop allocates (short-lived
        # frames), not the whole heap, which would hold a SYNC's answer for milliseconds (the
        # collector stays on in the plant)
        gc.collect()
        gc.freeze()
    mode = "lockstep" if args.lockstep else "real time"
    buses = ", ".join(f"{p.settings.interface}:{p.settings.channel}" for p in plant.ports)
    print(f"arrow-sim: {len(plant.drives)} drives on {buses}, {mode}", file=sys.stderr, flush=True)
    t0, wall0 = os.times(), time.monotonic()
    try:
        plant.run_forever(stop, args.duration)
    except (CanopenError, PlantDiverged) as exc:
        print(f"arrow-sim: {exc}", file=sys.stderr)
        return 1
    finally:
        if args.cpu_report:
            print(cpu_report(t0, wall0, plant), file=sys.stderr, flush=True)
        plant.close()
        if pollers:
            stop_idle_pollers(pollers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
