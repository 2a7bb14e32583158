"""The cycle's own work, per phase and in total, on the reference trajectory.

``Cycle.step`` (``arrowd.loop.cycle``) records the start of each of its phases (``Cycle.phase_ns``).
This script runs the daemon's cycle (the same ``Cycle`` over ``CanopenHardware`` and the real codec)
through homing and then the reference trajectory (``arrowd.trajectory.reference_trajectory``, 9.6 s)
back to back until at least ``--cycles`` cycles of trajectory have run, and reports p50 / p99 / max
in us of every phase and of the whole step; then, per cycle, the frames (``read_inputs`` +
``write_outputs``: the system calls and the codec) against the rest of the cycle, and the whole
step of the steady cycles apart from the others (a cycle that takes the phases one by one: a state
change, a request, a fault, the homing's end); and the whole step of the first homing's cycles, the
steady ones apart from the others (the 60 s cell of ``bench/loop_timing.py`` is in homing first).

``--plant process`` (default): as on a cell.  The soft plant is ``arrow-sim --realtime`` in its own
process on CPU 0, the cycle runs at 5 kHz on the real-time pacer pinned to CPU 1 (SCHED_FIFO 80,
mlockall, GC frozen), both on ``udp_can`` (SocketCAN's frames on loopback multicast, the raw-socket
path) inside a private network namespace this script makes for itself.  The plant answers each SYNC
while the cycle sleeps, so the step is the cycle's own work (a TPDO not in yet is waited for in
``read_inputs``, at most ``loop.feedback_timeout_us``; such cycles are counted).

In a steady cycle (``arrowd.loop.steady``: nearly every cycle of the trajectory) ``check_faults``
is the check that the cycle is steady (with the drives' events polled), ``request`` and
``reference`` are empty, ``control`` is the compiled call from the joint state to the checked command
(q and the velocity estimate included, which ``read_inputs`` does in the other cycles), and
``publish`` the compiled timing and telemetry row with the status header when due.

The cell runs with ``safety.overrun_limit`` out of the way and ``feedback_missing_cycles`` at 0.5 s
(the cycle's cost is measured, not the VM's stalls, which reach 100 ms; a drive silent for longer,
e.g. one that left NMT operational, is a fault, not cycles of bridged feedback measured); a fault that still comes (a following error after a
long plant stall) is reset, the robot enabled again and moved back to X0 (homed again only if it
is not homed), unmeasured, up to ``--max-faults`` times, so the figures cover ``--cycles`` cycles
of trajectory; the faults are listed.

``--plant inline``: lockstep, the plant in the same thread (``config/sim.yaml``'s arrangement); its
work (it answers the SYNC inside ``read_inputs``) is timed apart and taken out.  Its frames travel
on the in-process memory bus (``drivers.memorybus``: copied, no system call), so its frames are not
a cell's.  The plant's Python
then shares the caches with the cycle, so the figures are higher than a cell's.
``--interface virtual`` (inline only) uses python-can's virtual bus (the codec's python-can path).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/cycle_cost.py [--cycles 100000] [--plant process|inline] [--json FILE]
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


class Faulted(SystemExit):
    """The cycle latched a fault: the measurement ends there."""


def _config(plant: str, interface: str) -> str:
    """The configuration of the run (a temporary file next to the shipped ones)."""
    if plant == "process":
        text = (f"include: {ROOT / 'config' / 'sim-rt.yaml'}\n"
                "safety:\n  overrun_limit: 1000000\n  feedback_missing_cycles: 2500\n")
    elif interface == "virtual":
        return str(ROOT / "config" / "sim.yaml")
    else:
        text = (f"include: {ROOT / 'config' / 'sim.yaml'}\n"
                "buses:\n  channels:\n"
                f"    - {{name: arrow0, interface: {interface}, channel: arrow0, bitrate: 1000000, "
                "fd: true, data_bitrate: 5000000, record: null}\n"
                "drives:\n  defaults:\n    tpdos: [{number: 1, objects: [0x6041, 0x6064, 0x60FD]}]\n")
    f = tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False)
    f.write(text)
    f.close()
    return f.name


def measure(config: str, min_cycles: int, plant_mode: str, max_faults: int = 20) -> dict:
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_config, load_model
    from arrowd.loop.cycle import PHASES, Cycle
    from arrowd.loop.pacing import make_pacer
    from arrowd.realtime import apply_realtime_settings, freeze_gc
    from arrowd.telemetry import TelemetryLayout, TelemetryRing
    from arrowd.trajectory import plan_moves, reference_trajectory

    logging.getLogger("arrowd").setLevel(logging.WARNING)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    cfg = load_config(config)
    model = load_model(cfg)
    warm = _warm_up()
    sim = None
    if plant_mode == "process":
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        sim = subprocess.Popen([sys.executable, "-m", "sim_plant.cli", "--config", config, "--realtime"],
                               stderr=subprocess.PIPE, text=True, env=env)
        line = sim.stderr.readline()           # its banner: the drives are powered and listening
        if "drives on" not in line:
            raise SystemExit(f"arrow-sim did not start: {line}{sim.stderr.read()}")
        lc = cfg.loop
        apply_realtime_settings(lc.priority, list(lc.cpus), lc.lock_memory, lc.idle_latency_us)
        pacer = make_pacer("realtime", lc.period_s, lc.spin_s)
    else:
        pacer = make_pacer("lockstep", cfg.loop.period_s)
    hw = CanopenHardware.from_config(cfg, model)
    ring = TelemetryRing.create(TelemetryLayout(model.n_joints), capacity=1 << 16)
    X0, moves, rests = reference_trajectory()
    reference = plan_moves(model, model.home_pose, moves, cfg.loop.period_s, **rests)   # before the drives start
    cyc = Cycle(cfg, model, hw, telemetry=ring)
    if plant_mode == "process":
        cyc.plan_home_move_in_cycle = False       # planned here, between cycles, as the supervisor does
    plant_ns = [0]
    if hw.plant is not None:
        plant = hw.plant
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
    freeze_gc()
    cyc.open()
    pacer.start()
    waited = [0]
    overran = [False]
    done = [0]
    fault = None
    planned: list = []

    def plan_home_move(payload):
        """In a thread of normal priority on the other CPU (a SCHED_FIFO thread beside the cycle's
        would starve it), as the supervisor's process does it."""
        from arrowd.trajectory.plan import plan_move_to

        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, {0})

        planned.append(plan_move_to(model, payload["pose"], model.home_pose, payload["duration_s"], cyc.dt))

    def step():
        latency = pacer.wait()
        cyc.step(latency, overran[0])
        overran[0] = pacer.finish()
        if cyc.cycles % cyc.cfg.loop.command_every == 0:   # what the cycle process does
            cyc.replies.clear()
            for ev in cyc.events:
                if ev.topic == "home_move":         # planned beside the cycle, as the supervisor does
                    threading.Thread(target=plan_home_move, args=(ev.payload,), daemon=True).start()
            cyc.events.clear()
        if planned:
            cyc.submit("run", trajectory=planned.pop(), state="homing")
            ring.read()                  # the supervisor's telemetry writer
        if cyc.state == "fault":
            raise Faulted(f"fault at cycle {cyc.cycles} ({done[0]} cycles measured): {cyc.fault.kind}: "
                          f"{cyc.fault.message}")
        if not cyc.fb.all_fresh:
            waited[0] += 1

    traj = reference
    n_phase = len(PHASES)
    rows = np.zeros((min_cycles + len(traj) + 10, n_phase + 2))   # phases, total, steady (0/1)
    homing_rows = np.zeros((400000, 2))          # the first homing's cycles: total, steady (0/1)
    homing_done = [0]
    homing_overruns = 0
    overruns0 = 0

    def timed_step(row) -> None:
        """One cycle, its phases' times (the plant's work taken out) in ``row``."""
        plant_ns[0] = 0
        steady0 = cyc.steady.cycles if cyc.steady is not None else 0
        step()
        ns = cyc.phase_ns
        for i in range(n_phase):
            row[i] = ns[i + 1] - ns[i]
        row[0] -= plant_ns[0]
        row[n_phase] = ns[n_phase] - ns[0] - plant_ns[0]
        row[n_phase + 1] = cyc.steady is not None and cyc.steady.cycles != steady0

    def home(timed: bool = False) -> None:
        cyc.submit("home")
        k = 0
        row = np.zeros(n_phase + 2)
        while not (cyc.state == "ready" and cyc.homed):
            if timed:
                timed_step(row)
                homing_rows[k] = row[n_phase:]
                homing_done[0] = k + 1
            else:
                step()
            k += 1
            if k >= len(homing_rows):
                raise Faulted(f"homing did not finish: state {cyc.state}")

    def steps_until(pred, n: int, what: str) -> None:
        for _ in range(n):
            step()
            if pred():
                return
        raise Faulted(f"{what}: still {cyc.state} after {n} cycles")

    def recover() -> None:
        """After a fault (a plant stall on this VM ends a run now and then): reset, let the robot
        come to rest, enable (still homed: the offsets stand), move back to X0 (planned in a thread
        of normal priority, as the supervisor plans) and go on; none of these cycles is measured."""
        cyc.submit("reset")
        for _ in range(5000):
            try:
                step()
            except Faulted:
                pass
            if cyc.state == "disabled":
                break
        else:
            raise Faulted(f"no reset: state {cyc.state}")
        for _ in range(2500):            # 0.5 s for the robot to come to rest on its brakes
            step()
        if not cyc.homed:
            home()
            return
        cyc.submit("enable")
        steps_until(lambda: cyc.state == "ready", 20000, "enable")
        back: list = []

        def plan_back(pose):
            from arrowd.trajectory.plan import plan_move_to

            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            os.sched_setaffinity(0, {0})
            back.append(plan_move_to(model, pose, model.home_pose, 2.0, cyc.dt))

        threading.Thread(target=plan_back, args=(cyc.pose.copy(),), daemon=True).start()
        steps_until(lambda: bool(back), 100000, "planning the move back to X0")
        cyc.submit("run", trajectory=back.pop())
        step()
        steps_until(lambda: cyc.state != "running", 100000, "the move back to X0")
        if cyc.state != "ready":
            raise Faulted(f"the move back to X0 ended in state {cyc.state}")

    faults: list[str] = []
    try:
        # the drives configured and every TPDO in once (a home request before that is refused)
        steps_until(lambda: cyc.state == "disabled", 25000, "the drives' start")
        overruns_h = cyc.overruns
        home(timed=True)
        homing_overruns = cyc.overruns - overruns_h
        waited[0] = 0
        overruns0 = cyc.overruns
        while done[0] < min_cycles:
            try:
                cyc.submit("run", trajectory=traj)
                step()
                while cyc.state == "running":
                    timed_step(rows[done[0]])
                    done[0] += 1
                    if done[0] == len(rows):
                        break
                for _ in range(10):          # the trajectory ends at X0: settle, then run it again
                    step()
            except Faulted as exc:
                faults.append(str(exc))
                while True:
                    if len(faults) >= max_faults:
                        raise
                    try:
                        recover()
                        break
                    except Faulted as again:
                        faults.append(str(again))
    except Faulted as exc:
        fault = str(exc)
    finally:
        gc.enable()
        cyc.shutdown()
        ring.close()
        if sim is not None:
            sim.terminate()
            sim.wait(30)
    done = done[0]
    hrows = homing_rows[:homing_done[0]]
    if done == 0:
        raise SystemExit(fault or "nothing measured")
    steady = rows[:done, n_phase + 1] != 0
    rows = rows[:done, :n_phase + 1] * 1e-3

    def pct(a) -> dict:
        if a.size == 0:
            return {"p50": None, "p99": None, "max": None}
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

    stats = {name: pct(rows[:, i]) for i, name in enumerate(PHASES + ("total",))}
    # the frames (read_inputs: receive + decode; write_outputs: pack + send) against the rest of
    # the cycle, per cycle; and the total of the steady cycles alone, and of the others
    frames = rows[:, PHASES.index("read_inputs")] + rows[:, PHASES.index("write_outputs")]
    split = {"frames": pct(frames), "rest": pct(rows[:, n_phase] - frames),
             "steady_total": pct(rows[steady, n_phase]), "other_total": pct(rows[~steady, n_phase]),
             "steady_share": float(steady.mean()),
             "homing_total": pct(hrows[:, 0] * 1e-3), "homing_steady_total": pct(hrows[hrows[:, 1] != 0, 0] * 1e-3),
             "homing_other_total": pct(hrows[hrows[:, 1] == 0, 0] * 1e-3),
             "homing_steady_share": float((hrows[:, 1] != 0).mean()) if len(hrows) else None,
             "homing_cycles": int(len(hrows)), "homing_overruns": int(homing_overruns)}
    return {"parts": {k: v for k, v in stats.items() if k != "total"}, "total": stats["total"], "split": split,
            "cycles": done, "warm_up_s": warm, "late_feedback_cycles": waited[0],
            "overruns": cyc.overruns - overruns0, "plant": plant_mode, "fault": fault,
            "faults_recovered": faults[:len(faults) - (1 if fault else 0)]}


def _warm_up() -> float:
    from arrowd.control.jit import warm_up

    return float(warm_up())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--plant", default="process", choices=("process", "inline"))
    p.add_argument("--interface", default="udp_can", choices=("virtual", "udp_can"))
    p.add_argument("--cycles", type=int, default=100000)
    p.add_argument("--max-faults", type=int, default=20,
                   help="faults recovered from (reset, back to X0) before the measurement ends")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--inside-namespace", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.plant == "process" and args.interface != "udp_can":
        raise SystemExit("--plant process runs on udp_can")
    if args.interface == "udp_can" and not args.inside_namespace:
        from sim_plant import netns

        why = netns.problem()
        if why:
            raise SystemExit(f"cannot run on udp_can: {why}")
        cmd = [sys.executable, str(Path(__file__).resolve()), *(argv if argv is not None else sys.argv[1:]),
               "--inside-namespace"]
        return subprocess.call(netns.command(cmd))
    config = _config(args.plant, args.interface)
    try:
        res = measure(config, args.cycles, args.plant, args.max_faults)
    finally:
        if Path(config).parent != ROOT / "config":      # a temporary file of _config
            os.unlink(config)
    res["interface"] = args.interface
    where = ("arrow-sim --realtime in its own process, cycle at 5 kHz real time" if args.plant == "process"
             else "lockstep, plant in the same thread (its work excluded)")
    print(f"cycle's own work over {res['cycles']} cycles of the reference trajectory "
          f"({args.interface}; {where}), us:")
    print(f"  {'phase':16s} {'p50':>8s} {'p99':>8s} {'max':>9s}")
    for name, s in list(res["parts"].items()) + [("total", res["total"])]:
        print(f"  {name:16s} {s['p50']:8.2f} {s['p99']:8.2f} {s['max']:9.1f}")
    sp = res["split"]
    print(f"  per cycle: frames (read + write) and the rest; steady cycles ({100 * sp['steady_share']:.2f} %) and the others:")
    for name in ("frames", "rest", "steady_total", "other_total"):
        s = sp[name]
        if s["p50"] is not None:
            print(f"  {name:16s} {s['p50']:8.2f} {s['p99']:8.2f} {s['max']:9.1f}")
    print(f"  cycles with a TPDO not in at the start: {res['late_feedback_cycles']}; overruns {res['overruns']}")
    if sp["homing_cycles"]:
        print(f"  the first homing, {sp['homing_cycles']} cycles, {sp['homing_overruns']} overruns; "
              f"steady cycles {100 * sp['homing_steady_share']:.2f} %:")
        for name in ("homing_total", "homing_steady_total", "homing_other_total"):
            s = sp[name]
            if s["p50"] is not None:
                print(f"  {name:20s} {s['p50']:8.2f} {s['p99']:8.2f} {s['max']:9.1f}")
    for f in res["faults_recovered"]:
        print(f"  recovered (reset, back to X0; not measured): {f}")
    if res["fault"]:
        print(f"  the run ended early: {res['fault']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
