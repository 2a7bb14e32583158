#!/usr/bin/env python3
"""Cost per call of the cycle's math, the numpy oracles (tests/oracles) against the numba kernels.

A closed loop of extended L1 on the software plant (config/arrow.yaml, docs/PAPER.md's reference
trajectory) records each cycle's inputs; every target then replays them, one timed call per cycle
(time.perf_counter_ns around the call, the inputs copied into the cycle's kind of buffers
beforehand), with the garbage collector frozen and disabled as in the cycle process.  Targets: each
controller's ``step``, ``VelocityEstimator.update``, ``SafetyMonitor.check`` and ``count_feedback``,
and ``cycle math``: those four calls of one cycle together (velocity, extended L1, feedback count,
check), the figure the 40 us budget is about.

    bench/controller_cost.py [--config FILE] [--calls N] [--json FILE]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))       # the numpy oracles, the tests' reference

from arrowd.config import load_config, load_model  # noqa: E402
from arrowd.control import VelocityEstimator, make_controller, warm_up  # noqa: E402
from arrowd.safety import SafetyMonitor  # noqa: E402
from arrowd.trajectory import plan_moves, reference_trajectory  # noqa: E402
from sim_plant.dynamics import RobotPlant  # noqa: E402

from oracles.controllers import make_oracle  # noqa: E402
from oracles.filters import VelocityOracle  # noqa: E402
from oracles.safety import SafetyOracle  # noqa: E402

DT = 1.0 / 5000.0


def record(cfg, model, calls: int) -> dict:
    """Each cycle's inputs of a closed loop of (compiled) extended L1 on the plant."""
    start, moves, _ = reference_trajectory()
    traj = plan_moves(model, start, moves, DT)
    n = model.n_joints
    calls = min(calls, len(traj))
    plant = RobotPlant(model, cfg.plant, DT, X0=traj.X[0])
    ctrl = make_controller("extended_l1", cfg.control, DT, n)
    vel = VelocityEstimator(DT, n, cfg.control.velocity_cutoff_hz)
    off = plant.encoder_offsets_m
    q0 = plant.measured_positions() - off
    ctrl.reset(q0)
    vel.reset(q0)
    rec = {k: np.empty((calls, n)) for k in ("q", "qdot", "force")}
    rec["saturated"] = np.empty((calls, n), dtype=bool)
    pending = np.zeros(n)
    for k in range(calls):
        q = plant.measured_positions() - off
        v = vel.update(q)
        out = ctrl.step(q, v, traj.q[k], traj.qdot[k], traj.qddot[k], traj.Y[k], traj.R[k])
        plant.step(pending)
        pending[:] = out.force_n
        rec["q"][k], rec["qdot"][k], rec["force"][k], rec["saturated"][k] = q, v, out.force_n, out.saturated
    for key, arr in (("q_d", traj.q), ("qdot_d", traj.qdot), ("qddot_d", traj.qddot), ("Y", traj.Y),
                     ("R", traj.R)):
        rec[key] = np.array(arr[:calls])
    return rec


def measure(rec: dict, cfg, model, compiled: bool) -> dict:
    """name -> per-call times in ns, replaying ``rec`` once per target."""
    n = model.n_joints
    calls = len(rec["q"])
    lo, hi = cfg.robot.rail_travel_m
    buf = {k: np.zeros(rec[k].shape[1:], dtype=rec[k].dtype) for k in rec}   # the cycle's buffers
    fresh = np.ones(n, dtype=bool)
    keys = tuple(rec)

    def load(k):
        for key in keys:
            np.copyto(buf[key], rec[key][k])

    b = buf
    timings = {}
    make = make_controller if compiled else make_oracle
    Velocity = VelocityEstimator if compiled else VelocityOracle
    Monitor = SafetyMonitor if compiled else SafetyOracle
    for name in ("pd", "l1", "extended_l1"):
        ctrl = make(name, cfg.control, DT, n)
        ctrl.reset(rec["q"][0])
        timings[name] = _time(calls, load, lambda ctrl=ctrl: ctrl.step(b["q"], b["qdot"], b["q_d"],
                                                                       b["qdot_d"], b["qddot_d"],
                                                                       b["Y"], b["R"]))
    vel = Velocity(DT, n, cfg.control.velocity_cutoff_hz)
    vel.reset(rec["q"][0])
    timings["velocity update"] = _time(calls, load, lambda: vel.update(b["q"]))
    mon = Monitor(cfg.safety, n, DT, lo, hi)
    timings["safety check"] = _time(calls, load, lambda: mon.check(b["q"], b["q_d"], b["qdot_d"], b["force"],
                                                                   b["saturated"], True, b["R"]))
    timings["count_feedback"] = _time(calls, load, lambda: mon.count_feedback(fresh))
    ctrl = make("extended_l1", cfg.control, DT, n)
    ctrl.reset(rec["q"][0])
    vel.reset(rec["q"][0])

    def cycle():
        v = vel.update(b["q"])
        out = ctrl.step(b["q"], v, b["q_d"], b["qdot_d"], b["qddot_d"], b["Y"], b["R"])
        mon.count_feedback(fresh)
        return mon.check(b["q"], b["q_d"], b["qdot_d"], out.force_n, out.saturated, True, b["R"])

    timings["cycle math"] = _time(calls, load, cycle)
    return timings


def _time(calls: int, load, fn) -> np.ndarray:
    t = np.empty(calls, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(calls):
        load(k)
        t0 = clock()
        fn()
        t[k] = clock() - t0
    return t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "arrow.yaml"))
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    model = load_model(args.config)
    t_warm = warm_up()
    t0 = time.perf_counter()
    rec = record(cfg, model, args.calls)
    t_rec = time.perf_counter() - t0
    gc.collect()
    gc.freeze()
    gc.disable()
    res = {}
    try:
        empty = _time(len(rec["q"]), lambda k: None, lambda: None)
        for compiled in (False, True):
            for name, t in measure(rec, cfg, model, compiled).items():
                res.setdefault(name, {})["compiled" if compiled else "numpy"] = _stats(t)
    finally:
        gc.enable()
    print(f"{len(rec['q'])} calls per target ({t_rec:.1f} s to record the closed loop); warm_up "
          f"{t_warm:.3f} s; timer + call overhead {np.median(empty):.0f} ns (not subtracted)")
    print(f"{'':<18} {'numpy median':>13} {'p99':>8}   {'compiled median':>15} {'p99':>8}   (us)")
    for name, r in res.items():
        a, c = r["numpy"], r["compiled"]
        print(f"{name:<18} {a['median_us']:13.2f} {a['p99_us']:8.2f}   {c['median_us']:15.2f} {c['p99_us']:8.2f}")
    if args.json:
        meta = {"calls": len(rec["q"]), "warm_up_s": t_warm, "timer_overhead_ns": float(np.median(empty)),
                "python": platform.python_version(), "machine": platform.machine(),
                "controller_config": args.config}
        Path(args.json).write_text(json.dumps({"meta": meta, "results": res}, indent=2))
    return 0


def _stats(t_ns: np.ndarray) -> dict:
    us = t_ns / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "mean_us": float(np.mean(us)), "max_us": float(np.max(us))}


if __name__ == "__main__":
    sys.exit(main())
