#!/usr/bin/env python3
"""What the soft plant costs per cycle: one dynamics step, one SYNC's drive work, the lockstep plant.

1. **dynamics step**: ``RobotPlant.step`` with every effect of ``config/sim.yaml``'s plant section on,
   the numba kernels (the numpy reference is ``tests/oracles/plant_dynamics.py``), under a joint PD
   hold plus a sine force (the robot moves but stays in its workspace); plus the SYNC sample
   (``RobotPlant.sample``: encoder reading and home switches).
2. **lockstep plant** (``sim_plant.plant.SimPlant`` and ``drivers.master.Master`` on
   ``arrowd.canopen_hw``'s lockstep virtual buses, as ``make demo``): the drives are brought up,
   enabled in cyclic synchronous torque, and held by a PD on the true joint positions; per cycle the
   master sends SYNC + 6 RPDOs (untimed) and ``SimPlant.process_pending`` is timed: total
   (the lockstep plant cost), the dynamics inside it, the SYNC's drive work (``SimPlant._on_sync``:
   sample, the drive bank's SYNC, the TPDOs sent) and the rest (frame reception and dispatch);
   then the drive bank's kernel alone (``sim_plant.drivebank``), into the bank's own rows: the
   "no bus" figure (the drive logic without the bus).

    bench/plant_cost.py [--cycles N] [--config FILE] [--json FILE]

A benchmark: prints median and p99 in us, never fails on a time.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def stats(ts) -> dict:
    a = np.asarray(ts) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": int(a.size)}


def dynamics_step(cfg, model, n: int) -> dict:
    from sim_plant.dynamics import RobotPlant

    p = RobotPlant(model, cfg.plant, 1.0 / cfg.loop.rate_hz, seed=3)
    q0 = p.q.copy()
    push = np.array([40.0, -30.0, 60.0, 55.0, 35.0, -45.0])
    brakes = np.zeros(model.n_joints, dtype=bool)
    perf = time.perf_counter
    ts, tm = [], []
    for k in range(n):
        f = -2e4 * (p.q - q0) - 300.0 * p.qdot + push * np.sin(k * 0.01)
        t0 = perf()
        p.step(f, brakes)
        t1 = perf()
        p.sample() if hasattr(p, "sample") else (p.measured_positions(), p.home_switches())
        t2 = perf()
        ts.append(t1 - t0)
        tm.append(t2 - t1)
    return {"step": stats(ts), "sample": stats(tm)}


def lockstep_plant(cfg, model, cycles: int) -> dict:
    from arrowd.canopen_hw import pair_buses
    from arrowd.config.bus import network_settings
    from drivers.cia402 import State
    from drivers.master import Master
    from sim_plant.plant import plant_from_config

    logging.getLogger("canopen").setLevel(logging.WARNING)
    net = network_settings(cfg)
    mbuses, pbuses = pair_buses(net)
    plant = plant_from_config(cfg, lockstep=True, buses=pbuses)
    master = Master(net, buses=mbuses, pump=plant.process_pending, clock=lambda: plant.t)
    dyn = plant.dynamics
    perf = time.perf_counter
    acc = {"dyn": 0.0, "sync": 0.0}

    def wrap(obj, name, slot):
        fn = getattr(obj, name)

        def timed(*a, **kw):
            t0 = perf()
            try:
                return fn(*a, **kw)
            finally:
                acc[slot] += perf() - t0
        setattr(obj, name, timed)

    n = plant.n
    cw = np.zeros(n, dtype=np.uint16)
    q0 = dyn.q.copy()
    rows = {k: [] for k in ("total", "dynamics", "sync_drives", "dispatch")}
    try:
        plant.start()
        master.start()
        wrap(dyn, "step", "dyn")
        wrap(plant, "_on_sync", "sync")
        for k in range(cycles + 400):
            if k < 400:                         # enable: shutdown, switch on, enable operation
                cw[:] = 0x06 if k < 10 else (0x07 if k < 20 else 0x0F)
            force = -2e4 * (dyn.q - q0) - 300.0 * dyn.qdot
            master.send_sync()
            acc["dyn"] = acc["sync"] = 0.0
            t0 = perf()
            plant.process_pending()
            total = perf() - t0
            master.collect_feedback(0.0)
            master.send_commands(cw, force)
            if k >= 400:
                rows["total"].append(total)
                rows["dynamics"].append(acc["dyn"])
                rows["sync_drives"].append(acc["sync"])
                rows["dispatch"].append(total - acc["dyn"] - acc["sync"])
        states = master.states()
        if any(s is not State.OPERATION_ENABLED for s in states):
            raise SystemExit(f"drives not enabled: {states}")
        # the six drives' SYNC logic alone: the bank's kernel into its own rows (frames packed,
        # none sent)
        from sim_plant import drive_kernels as K
        bank = plant.bank
        no_bus = []
        m_arr, sw = dyn.measured_positions().copy(), np.zeros(n, dtype=bool)
        idx = np.arange(n, dtype=np.int64)
        for _ in range(cycles):
            t0 = perf()
            bank._cnt[0] = 0
            K.sync_drives(idx, bank.ist, bank.fst, bank.par, bank.rx, bank.rpdo, bank.tpdo, bank.mt, dyn.dt, 0.5,
                          m_arr, sw, bank._rows, bank._iov, bank._cnt, -1, 0, bank._st)
            no_bus.append(perf() - t0)
    finally:
        master.close()
        plant.close()
    out = {k: stats(v) for k, v in rows.items()}
    out["six_on_sync_no_bus"] = stats(no_bus)
    out["drives_per_cycle"] = stats(np.asarray(rows["total"]) - np.asarray(rows["dynamics"]))
    out["max_q_error_m"] = float(np.max(np.abs(dyn.q - q0)))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "config" / "sim.yaml"))
    p.add_argument("--cycles", type=int, default=5000)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)

    from arrowd.config import load_config, load_model
    cfg = load_config(args.config)
    model = load_model(cfg)
    t0 = time.perf_counter()
    from sim_plant.dynamics import warm_up
    warm_up()
    res: dict = {"config": args.config, "cycles": args.cycles, "warm_up_s": time.perf_counter() - t0}
    print(f"warm_up (numba kernels compiled or loaded from cache): {res['warm_up_s']:.2f} s")
    print(f"{'(us)':<44}{'median':>9}{'p99':>9}")
    res["dynamics"] = {}
    for mode, n in (("compiled", args.cycles),):
        r = res["dynamics"][mode] = dynamics_step(cfg, model, n)
        print(f"{'dynamics step, ' + mode:<44}{r['step']['median_us']:>9.2f}{r['step']['p99_us']:>9.2f}")
        print(f"{'  SYNC sample (encoders, switches), ' + mode:<44}"
              f"{r['sample']['median_us']:>9.2f}{r['sample']['p99_us']:>9.2f}")
    r = res["lockstep"] = lockstep_plant(cfg, model, args.cycles)
    print("lockstep plant per cycle (compiled dynamics, compiled drive bank), "
          f"{args.cycles} cycles enabled and held:")
    for k, label in (("total", "process_pending (lockstep plant cost)"), ("dynamics", "  dynamics step"),
                     ("drives_per_cycle", "  drives (all but the dynamics)"),
                     ("sync_drives", "    SYNC: sample + 6 drives + TPDOs"),
                     ("dispatch", "    frame reception and dispatch"),
                     ("six_on_sync_no_bus", "six drives' SYNC, no bus (kernel)")):
        print(f"{label:<44}{r[k]['median_us']:>9.2f}{r[k]['p99_us']:>9.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
