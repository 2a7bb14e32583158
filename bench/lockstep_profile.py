#!/usr/bin/env python3
"""Where the time of one in-process lockstep CAN cycle goes.

Builds the daemon's cycle as the tests and ``make demo`` do (``config/sim.yaml``: lockstep pacing,
the soft plant in process on the memory bus of ``drivers.pairbus.memory_bus_pair`` that a
configured ``virtual`` bus becomes, ``arrowd.canopen_hw.CanopenHardware``),
homes, then runs the first seconds of docs/PAPER.md's reference trajectory
(``arrowd.trajectory.reference_trajectory``) under extended L1.

Three passes over the same scenario (same seed, same cycles), with the collector frozen and off
as in the daemon's cycle process (``arrowd.realtime.freeze_gc``):

0. **plain**: the cycles alone, nothing wrapped: simulated seconds per wall second (the headline)
   and the run's fingerprint.
1. **timed**: every stage of each cycle is timed with ``time.perf_counter`` by thin wrappers on the
   live objects (about 0.2 us per wrapper): plant dynamics (``SimPlant._step``: the
   drives' forces and ``RobotPlant.step``, one compiled call with the drive bank), sim drives (the
   rest of ``SimPlant.process_pending``: frame dispatch, 402 logic, TPDO packing), master
   (``send_sync``, ``collect_feedback``, ``send_commands``, ``poll_events``, ``end_cycle``),
   controller (``step`` of the active controller and the velocity estimator; in a steady cycle the
   steady path's compiled call, ``arrowd.loop.steady``, which also does the reference, the safety
   checks and q), safety (``SafetyMonitor``), status and telemetry (``Publisher.publish``, the
   steady path's ``publish``), and the rest of ``Cycle.step`` (bookkeeping: reference, state
   machine, controlwords).  Medians and means per cycle, in us.  Replies and events are
   drained every ``loop.command_every`` cycles, outside the timing, as the cycle process does.
2. **cProfile**: the same run under cProfile, the top functions by own time (cProfile's own
   overhead inflates small functions: read it for the ranking, pass 1 for the figures).

Simulated seconds per wall second count the cycles only, homing included (pass 1's, slowed by its
wrappers, is printed too); the fingerprint (sha256 of every cycle's measured q and commanded force,
passes 0 and 1 each) is unchanged by a change that only makes the run faster.

    bench/lockstep_profile.py [--config FILE] [--traj-s S] [--telemetry|--no-telemetry]
                              [--no-cprofile] [--top N] [--json FILE]

A benchmark: prints figures, never fails on a time.
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import json
import logging
import os
import pstats
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STAGES = ("plant_dynamics", "sim_drives", "master", "controller", "safety", "status_telemetry",
          "bookkeeping")


def build(config: str, telemetry: bool):
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_config, load_model
    from arrowd.loop.cycle import Cycle
    from arrowd.telemetry import TelemetryLayout, TelemetryRing

    logging.getLogger("arrowd").setLevel(logging.WARNING)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    cfg = load_config(config)
    if cfg.loop.pacing != "lockstep" or cfg.loop.soft_plant != "in_process":
        raise SystemExit(f"{config}: needs loop.pacing lockstep and loop.soft_plant in_process")
    model = load_model(cfg)
    hw = CanopenHardware.from_config(cfg, model)
    ring = TelemetryRing.create(TelemetryLayout(model.n_joints), capacity=1 << 14) if telemetry else None
    cyc = Cycle(cfg, model, hw, telemetry=ring)
    cyc.open()
    return cfg, model, cyc, ring


def scenario(cyc, model, traj_s: float, step):
    """Homing, then ``traj_s`` seconds of the reference trajectory; ``step`` runs one cycle.
    Returns (homing cycles, trajectory cycles)."""
    from arrowd.trajectory import plan_moves, reference_trajectory

    for _ in range(5):
        step()
    cyc.submit("home")
    k = 0
    while not (cyc.state == "ready" and cyc.homed):
        step()
        k += 1
        if cyc.state == "fault" or k > 200000:
            raise SystemExit(f"homing did not finish: state {cyc.state}, fault "
                             f"{cyc.fault and cyc.fault.message}")
    X0, moves, rests = reference_trajectory()
    traj = plan_moves(model, cyc.pose.copy(), moves, cyc.dt, **rests)
    cyc.submit("run", trajectory=traj)
    n = int(round(traj_s / cyc.dt))
    for _ in range(n):
        step()
    if cyc.state not in ("running", "ready"):
        raise SystemExit(f"trajectory did not run: state {cyc.state}, fault {cyc.fault and cyc.fault.message}")
    return k + 5, n


def drain(cyc) -> None:
    """What the cycle process does between cycles (``arrowd.loop.process``): every
    ``loop.command_every`` cycles it hands replies and events to the supervisor."""
    if cyc.cycles % cyc.cfg.loop.command_every == 0:
        cyc.replies.clear()
        cyc.events.clear()


class Timers:
    """Per-cycle accumulators; wrappers add their elapsed time into the current cycle's slot."""

    def __init__(self, capacity: int):
        self.acc = {s: 0.0 for s in ("dyn", "pending", "master", "controller", "safety", "publish")}
        self.rows = {s: np.zeros(capacity) for s in STAGES + ("total",)}
        self.k = 0

    def wrap(self, obj, name: str, slot: str):
        fn = getattr(obj, name)
        acc = self.acc
        perf = time.perf_counter

        def timed(*a, **kw):
            t0 = perf()
            try:
                return fn(*a, **kw)
            finally:
                acc[slot] += perf() - t0
        setattr(obj, name, timed)

    def close_cycle(self, total: float) -> None:
        a, r, k = self.acc, self.rows, self.k
        if k >= len(r["total"]):
            return
        r["plant_dynamics"][k] = a["dyn"]
        r["sim_drives"][k] = a["pending"] - a["dyn"]
        r["master"][k] = a["master"]
        r["controller"][k] = a["controller"]
        r["safety"][k] = a["safety"]
        r["status_telemetry"][k] = a["publish"]
        r["bookkeeping"][k] = total - a["pending"] - a["master"] - a["controller"] - a["safety"] - a["publish"]
        r["total"][k] = total
        for s in a:
            a[s] = 0.0
        self.k = k + 1


def run_scenario(args, make_step):
    """A fresh cycle through :func:`scenario`, each cycle run by ``make_step(cyc)``'s function, then
    closed: (cycle, homing cycles, trajectory cycles)."""
    cfg, model, cyc, ring = build(args.config, args.telemetry)
    try:
        n_home, n_traj = scenario(cyc, model, args.traj_s, make_step(cyc))
    finally:
        cyc.shutdown()
        if ring is not None:
            ring.close()
    return cyc, n_home, n_traj


def timed_step(cyc, wall: list, digest, close_cycle=None):
    """One cycle, its wall time added to ``wall[0]`` (and given to ``close_cycle``), its q and
    force into the run's fingerprint, then the cycle process's drain, both outside the time."""
    perf = time.perf_counter

    def step():
        t0 = perf()
        cyc.step()
        dt = perf() - t0
        wall[0] += dt
        if close_cycle is not None:
            close_cycle(dt)
        digest.update(cyc.q.tobytes())
        digest.update(cyc.force.tobytes())
        drain(cyc)
    return step


def plain_pass(args) -> dict:
    wall, digest = [0.0], hashlib.sha256()
    cyc, n_home, n_traj = run_scenario(args, lambda cyc: timed_step(cyc, wall, digest))
    return {"cycles": n_home + n_traj, "wall_s": wall[0],
            "sim_s_per_wall_s": (n_home + n_traj) * cyc.dt / wall[0], "fingerprint": digest.hexdigest()[:16]}


def _wrap_stages(cyc, T) -> None:
    """``T``'s timers on the live objects of ``cyc`` (see the module)."""
    hw, plant = cyc.hw, cyc.hw.plant
    T.wrap(plant, "_step", "dyn")
    T.wrap(plant, "process_pending", "pending")
    for name in ("send_sync", "collect_feedback", "send_commands", "poll_events", "end_cycle"):
        T.wrap(hw.master, name, "master")
    if cyc.steady is not None:           # a steady cycle's q, velocity, reference, control and safety
        T.wrap(cyc.steady, "control", "controller")
        T.wrap(cyc.steady, "publish", "publish")
    for c in list(cyc.controllers.values()) + [cyc.homing_controller]:
        T.wrap(c, "step", "controller")
    T.wrap(cyc.velocity, "update", "controller")
    for name in ("check", "count_feedback", "count_overrun"):
        T.wrap(cyc.safety, name, "safety")
    T.wrap(cyc.publisher, "publish", "publish")
    # send_sync runs inside hw.begin_cycle before process_pending; the master timer covers it only


def timed_pass(args) -> dict:
    wall, digest = [0.0], hashlib.sha256()
    timers: list = []

    def make_step(cyc):
        T = Timers(int((args.traj_s + 30.0) / cyc.dt))
        timers.append(T)
        _wrap_stages(cyc, T)
        return timed_step(cyc, wall, digest, T.close_cycle)

    cyc, n_home, n_traj = run_scenario(args, make_step)
    T = timers[0]
    k = T.k
    out = {"cycles": n_home + n_traj, "homing_cycles": n_home, "trajectory_cycles": n_traj,
           "wall_s": wall[0], "sim_s_per_wall_s": (n_home + n_traj) * cyc.dt / wall[0]}
    for phase, sl in (("all", slice(0, k)), ("trajectory", slice(max(k - n_traj, 0), k))):
        out[phase] = {s: {"median_us": float(np.median(T.rows[s][sl]) * 1e6),
                          "mean_us": float(np.mean(T.rows[s][sl]) * 1e6)} for s in STAGES + ("total",)}
    #: sha256 of every cycle's measured q and commanded force: equal before and after a change
    #: that only makes the run faster
    out["fingerprint"] = digest.hexdigest()[:16]
    out["final_q"] = cyc.q.tolist()
    out["final_force"] = cyc.force.tolist()
    return out


def cprofile_pass(args) -> dict:
    prof = cProfile.Profile()

    def make_step(cyc):
        def step():
            prof.enable()
            cyc.step()
            prof.disable()
            drain(cyc)
        return step

    cyc, n_home, n_traj = run_scenario(args, make_step)
    n = n_home + n_traj
    st = pstats.Stats(prof)
    rows = []
    for (fname, line, func), (_cc, nc, tt, ct, _) in st.stats.items():  # type: ignore[attr-defined]
        rows.append({"function": f"{Path(fname).name}:{line}({func})" if line else func,
                     "calls_per_cycle": nc / n, "own_us_per_cycle": tt / n * 1e6,
                     "cum_us_per_cycle": ct / n * 1e6})
    rows.sort(key=lambda r: -r["own_us_per_cycle"])
    return {"cycles": n, "top_own": rows[:args.top],
            "top_cumulative": sorted(rows, key=lambda r: -r["cum_us_per_cycle"])[:args.top]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "config" / "sim.yaml"))
    p.add_argument("--traj-s", type=float, default=3.0, help="seconds of the reference trajectory")
    p.add_argument("--telemetry", action=argparse.BooleanOptionalAction, default=True,
                   help="a telemetry ring as the daemon's cycle process has (default on)")
    p.add_argument("--no-cprofile", dest="cprofile", action="store_false")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)

    from arrowd.realtime import freeze_gc

    freeze_gc()                          # as the cycle process: no collection inside the cycles
    res = {"config": args.config, "traj_s": args.traj_s, "telemetry": args.telemetry}
    res["plain"] = pl = plain_pass(args)
    res["sim_s_per_wall_s"] = pl["sim_s_per_wall_s"]
    res["timed"] = t = timed_pass(args)
    print(f"lockstep over CAN, in process: {t['cycles']} cycles ({t['homing_cycles']} homing, "
          f"{t['trajectory_cycles']} reference trajectory), {pl['wall_s']:.2f} s wall, "
          f"{pl['sim_s_per_wall_s']:.3f} simulated s per wall s (timed pass: "
          f"{t['sim_s_per_wall_s']:.3f}); run fingerprint {pl['fingerprint']} (q and force of every cycle)")
    if t["fingerprint"] != pl["fingerprint"]:
        print(f"the timed pass's fingerprint differs: {t['fingerprint']} (the run is not deterministic)")
    print(f"{'stage (us per cycle)':<22}{'median all':>12}{'mean all':>10}{'median traj':>13}{'mean traj':>11}")
    for s in STAGES + ("total",):
        a, b = t["all"][s], t["trajectory"][s]
        print(f"{s:<22}{a['median_us']:>12.1f}{a['mean_us']:>10.1f}{b['median_us']:>13.1f}{b['mean_us']:>11.1f}")
    if args.cprofile:
        res["cprofile"] = c = cprofile_pass(args)
        print(f"\ncProfile (inflated by the profiler), top {args.top} by own time, us per cycle:")
        print(f"{'own':>8}{'cum':>9}{'calls':>7}  function")
        for r in c["top_own"]:
            print(f"{r['own_us_per_cycle']:>8.1f}{r['cum_us_per_cycle']:>9.1f}{r['calls_per_cycle']:>7.1f}  {r['function']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
