"""The real-time soft-plant cell against the clock: arrowd and arrow-sim as two processes.

Inside a private network namespace that this script makes for itself (multicast never leaves it),
on ``config/sim-rt.yaml`` (the ``udp_can`` transport, 5 kHz, real-time pacing):

1. **floor**: the empty loop with the daemon's own pacer (``arrowd.loop.pacing.RealTimePacer``) and
   the same real-time settings (CPU, SCHED_FIFO priority, mlockall, GC frozen), ``--floor-seconds``;
   at the same time the same loop on the plant's CPU with the plant's priority (``plant_cpu``):
   wake-ups more than 2 ms late there are ten SYNCs the plant cannot answer;
2. **cell**: ``arrow-sim --realtime`` and ``arrowd`` started as a cell PC would, a client
   subscribed to telemetry and another polling ``status`` at 50 Hz; homing, then the reference
   trajectory (``examples/reference.yaml``) run again and again, each run recorded, for
   ``--seconds`` in all;
3. **lockstep**: the same robot, homing and first run in lockstep in one process, for the RMS_J
   the real-time run is compared with.

Printed and (``--json FILE``) written: ``rate_hz, cycles, overruns, missed_feedback, fault``,
``fault_in`` (the state the daemon faulted in), ``compute_us {p50, p99, max}, latency_us {p50,
p99, p999, max}, rms_j_mm`` (first run),
``rms_j_mm_runs``, ``rms_j_lockstep_mm``, ``floor {cycles, overruns, latency_us {...}}``,
``sim_cpu_share`` (arrow-sim's CPU time over wall time), ``feedback_missing_cycles`` (the cell's;
``--feedback-missing-cycles N`` overrides it).  Timing percentiles cover every recorded cycle of
every run; counters cover the whole cell.  ``--timeline FILE`` records every frame of the bus with
its arrival time meanwhile (``bench/bus_timeline.py``, a passive listener; ``--analyse FILE``).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/loop_timing.py [--seconds 60] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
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
CONFIG = ROOT / "config" / "sim-rt.yaml"


def _pct(a: np.ndarray, p999: bool = False) -> dict:
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return {}
    out = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}
    if p999:
        out["p999"] = float(np.percentile(a, 99.9))
    out["max"] = float(a.max())
    return out


# ---------------------------------------------------------------------------- the floor
def floor_main(config: str, seconds: float, out: str, where: str = "cycle") -> None:
    """The empty loop: the daemon's pacer and real-time settings, nothing else (a child process).
    ``where``: ``cycle`` (the cycle's CPU and priority) or ``plant`` (arrow-sim's: the same loop
    on the plant's CPU, which shows the stalls the plant suffers there)."""
    from arrowd.config import load_config
    from arrowd.loop.pacing import make_pacer
    from arrowd.realtime import apply_realtime_settings, freeze_gc

    cfg = load_config(config)
    lc = cfg.loop
    if where == "plant":
        apply_realtime_settings(cfg.plant.realtime_priority, list(cfg.plant.realtime_cpus), False)
        if cfg.plant.realtime_idle_poll:            # as arrow-sim does (plant.realtime.idle_poll)
            from arrowd.realtime import start_idle_pollers
            start_idle_pollers(list(cfg.plant.realtime_cpus))     # killed when this child exits
    else:
        apply_realtime_settings(lc.priority, list(lc.cpus), lc.lock_memory, lc.idle_latency_us)
    pacer = make_pacer("realtime", lc.period_s, lc.spin_s)
    n = int(seconds * lc.rate_hz)
    lat = np.zeros(n)
    over = np.zeros(n, dtype=bool)
    freeze_gc()
    pacer.start()
    overran = False
    for k in range(n):
        lat[k] = pacer.wait()
        over[k] = overran
        overran = pacer.finish()
    np.savez(out, latency_s=lat, overran=over)


def run_floor(config: Path, seconds: float) -> dict:
    """The floor on the cycle's CPU and, at the same time, on the plant's: ``{cycles, overruns,
    latency_us, stalls_over_2ms, plant_cpu: {...}}`` (a wake-up more than 2 ms late: ten cycles)."""
    with tempfile.TemporaryDirectory() as d:
        children = {}
        for where in ("cycle", "plant"):
            out = Path(d) / f"floor-{where}.npz"
            children[where] = (out, subprocess.Popen([sys.executable, str(Path(__file__).resolve()),
                                                      "--floor-child", str(config), str(seconds), str(out),
                                                      where]))
        res = {}
        for where, (out, child) in children.items():
            if child.wait() != 0:
                raise SystemExit(f"the {where} floor failed")
            z = np.load(out)
            lat = z["latency_s"]
            res[where] = {"cycles": int(lat.size), "overruns": int(z["overran"].sum()),
                          "latency_us": _pct(lat * 1e6, p999=True), "stalls_over_2ms": int((lat > 2e-3).sum())}
        return dict(res["cycle"], plant_cpu=res["plant"])


# ---------------------------------------------------------------------------- the cell
class Listener(threading.Thread):
    """A client subscribed to telemetry (every notification read and counted); it notes the state
    the daemon was in when it faulted (``fault_in``: homing, running, ...)."""

    def __init__(self, sock: str):
        super().__init__(daemon=True)
        from arrowd.server import Client

        self.client = Client(sock)
        self.client.call("subscribe", {"topics": ["telemetry", "state", "fault"]})
        self.count = 0
        self.fault_in: str | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                note = self.client.next_notification(timeout=0.5)
            except Exception:  # noqa: BLE001 - the daemon went away at the end
                return
            if note is None:
                continue
            self.count += 1
            topic, params = note
            if (topic == "state" and isinstance(params, dict) and params.get("state") == "fault"
                    and self.fault_in is None):
                self.fault_in = params.get("previous")


class Poller(threading.Thread):
    """A client polling ``status`` at 50 Hz, as a cell's HMI would."""

    def __init__(self, sock: str):
        super().__init__(daemon=True)
        from arrowd.server import Client

        self.client = Client(sock)
        self.count = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.02):
            try:
                self.client.call("status")
                self.count += 1
            except Exception:  # noqa: BLE001
                return


def _wait_done(client, busy: str, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        st = client.call("status")
        if st["state"] != busy:
            return st
        if time.monotonic() > deadline:
            raise SystemExit(f"still {busy} after {timeout:.0f} s")
        time.sleep(0.05)


def run_cell(config: Path, seconds: float, workdir: Path, timeline: str | None = None) -> dict:
    from arrowd.config import load_config
    from arrowd.metrics import rms_j
    from arrowd.server import Client
    from arrowd.telemetry import load_run
    from arrowd.trajectory import files, parse

    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    sock = workdir / "arrowd.sock"
    sim_log = open(workdir / "arrow-sim.log", "w")
    daemon_log = open(workdir / "arrowd.log", "w")
    sim = subprocess.Popen([sys.executable, "-m", "sim_plant.cli", "--config", str(config), "--realtime",
                            "--cpu-report"], stdout=sim_log, stderr=subprocess.STDOUT, env=env)
    # the drives power up (boot-up frames) before the master resets them, as in a cell
    deadline = time.monotonic() + 120
    while "drives on" not in (workdir / "arrow-sim.log").read_text():
        if sim.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"arrow-sim did not start; see {workdir}/arrow-sim.log")
        time.sleep(0.05)
    daemon = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(config),
                               "--socket", str(sock)], stdout=daemon_log, stderr=subprocess.STDOUT,
                              env=env, cwd=str(workdir))
    result: dict = {}
    sniffer = None
    if timeline:                       # a passive listener on the bus (bench/bus_timeline.py)
        sniffer = subprocess.Popen([sys.executable, str(ROOT / "bench" / "bus_timeline.py"), "--record",
                                    load_config(config).buses.buses[0].channel, str(seconds + 30),
                                    timeline], env=env)
    try:
        deadline = time.monotonic() + 120
        while not sock.exists():
            if daemon.poll() is not None or sim.poll() is not None:
                raise SystemExit(f"the cell did not start; see {workdir}/arrowd.log and arrow-sim.log")
            if time.monotonic() > deadline:
                raise SystemExit("the daemon's socket did not appear within 120 s")
            time.sleep(0.1)
        client = Client(str(sock))
        listener, poller = Listener(str(sock)), Poller(str(sock))
        listener.start()
        poller.start()
        cfg = load_config(config)
        t_start = time.monotonic()
        from arrowd.server import RpcError

        runs = []
        try:
            client.call("home")
            st = _wait_done(client, "homing", cfg.homing.timeout_s + 60)
        except RpcError as exc:            # a fault before homing could start: reported below
            st = {"state": "fault", "fault": str(exc)}
        params = parse.to_run_params(files.load_trajectory(str(ROOT / "examples" / "reference.yaml")))
        while st["state"] == "ready" and time.monotonic() - t_start < seconds:
            rec = workdir / "runs" / f"run{len(runs)}.npz"   # the daemon records under its runs_dir only
            try:
                client.call("run", dict(params, record=str(rec)))
            except RpcError:              # a fault latched since the last status: reported below
                break
            st = _wait_done(client, "running", 60)
            runs.append(rec)                # a faulted run still leaves its recording
        for th in (listener, poller):
            th.stop.set()
        final = client.call("status")
        compute, latency, rms = [], [], []
        for rec in runs:
            deadline = time.monotonic() + 30
            while not rec.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            run = load_run(rec)
            compute.append(np.ravel(run["compute_us"]))
            latency.append(np.ravel(run["latency_us"]))
            rms.append(rms_j(run["qd"], run["q"]) * 1e3)
        cyc = final["cycle"]
        result = {"rate_hz": cyc["rate_hz"], "cycles": cyc["cycles"], "overruns": cyc["overruns"],
                  "missed_feedback": cyc["missed_feedback"], "fault": final["fault"],
                  "fault_in": listener.fault_in,
                  "state": final["state"], "runs": len(runs),
                  "compute_us": _pct(np.concatenate(compute)) if compute else {},
                  "latency_us": _pct(np.concatenate(latency), p999=True) if latency else {},
                  "rms_j_mm": rms[0] if rms else None, "rms_j_mm_runs": rms,
                  "telemetry_notifications": listener.count, "status_polls": poller.count,
                  "wall_s": time.monotonic() - t_start}
    finally:
        for p in (daemon, sim):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (daemon, sim):
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
        if sniffer is not None:
            sniffer.send_signal(signal.SIGINT)
            sniffer.wait(60)
        sim_log.close()
        daemon_log.close()
    share = None
    for line in (workdir / "arrow-sim.log").read_text().splitlines():
        # arrow-sim --cpu-report: "arrow-sim: CPU 17.6 % of one core over ..."
        if line.startswith("arrow-sim: CPU ") and "% of one core" in line:
            try:
                share = float(line.split("CPU ", 1)[1].split("%", 1)[0]) / 100.0
            except ValueError:
                pass
    result["sim_cpu_share"] = share
    return result


# ---------------------------------------------------------------------------- lockstep reference
def lockstep_rms(config: Path) -> float:
    """RMS_J (mm) of the first reference run after homing, in lockstep in one process."""
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_config, load_model
    from arrowd.loop.cycle import Cycle
    from arrowd.metrics import rms_j
    from arrowd.trajectory import files
    from arrowd.trajectory.plan import prepare_moves

    text = (f"include: {config}\nloop:\n  pacing: lockstep\n  soft_plant: in_process\n  priority: 0\n"
            "  lock_memory: false\n  cpus: []\nbuses:\n  channels:\n    - {name: arrow0, interface: virtual, "
            "channel: lockstep-ref, bitrate: 1000000, fd: true, data_bitrate: 5000000, record: null}\n")
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        f.write(text)
    try:
        cfg = load_config(f.name)
    finally:
        os.unlink(f.name)
    model = load_model(cfg)
    cyc = Cycle(cfg, model, CanopenHardware.from_config(cfg, model))
    cyc.open()
    try:
        for _ in range(5):
            cyc.step()
        cyc.submit("home")
        while not (cyc.state == "ready" and cyc.homed):
            cyc.step()
            if cyc.state == "fault":
                raise SystemExit(f"lockstep homing failed: {cyc.fault.message}")
        moves = files.load_trajectory(str(ROOT / "examples" / "reference.yaml"))
        traj = prepare_moves(model, cyc.pose.copy(), moves.to_moves(), cyc.dt)
        cyc.submit("run", trajectory=traj)
        cyc.step()
        qd, q = [], []
        while cyc.state == "running":
            cyc.step()
            qd.append(cyc.reference.q_d.copy())
            q.append(cyc.q.copy())
        return rms_j(np.array(qd), np.array(q)) * 1e3
    finally:
        cyc.shutdown()


# ---------------------------------------------------------------------------- main
def print_result(res: dict) -> None:
    f, c = res["floor"], res["cell"]
    for name, fl in (("cycle's CPU", f), ("plant's CPU", f["plant_cpu"])):
        print(f"floor on the {name} (empty loop, same pacer, {fl['cycles']} cycles): overruns {fl['overruns']} "
              f"({100 * fl['overruns'] / max(fl['cycles'], 1):.3f} %), wake-ups over 2 ms late "
              f"{fl['stalls_over_2ms']}, latency us {fl['latency_us']}")
    print(f"cell ({c['wall_s']:.0f} s, {c['runs']} reference runs, {c['telemetry_notifications']} telemetry "
          f"notifications, {c['status_polls']} status polls): state {c['state']}, fault {c['fault']}"
          + (f" (in state {c['fault_in']})" if c.get("fault_in") else ""))
    print(f"  cycles {c['cycles']}, overruns {c['overruns']} ({100 * c['overruns'] / max(c['cycles'], 1):.3f} %), "
          f"missed feedback {c['missed_feedback']} ({100 * c['missed_feedback'] / max(6 * c['cycles'], 1):.3f} % "
          f"of TPDOs)")
    print(f"  compute us {c['compute_us']}")
    print(f"  latency us {c['latency_us']}")
    print(f"  RMS_J first run {c['rms_j_mm']} mm (all runs {[round(v, 4) for v in c['rms_j_mm_runs']]}), "
          f"lockstep {res['rms_j_lockstep_mm']:.4f} mm")
    print(f"  arrow-sim CPU share {c['sim_cpu_share']}")


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--floor-child":
        floor_main(sys.argv[2], float(sys.argv[3]), sys.argv[4], sys.argv[5] if len(sys.argv) > 5 else "cycle")
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default=str(CONFIG))
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--floor-seconds", type=float, default=20.0)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--keep", metavar="DIR", help="keep the logs and recordings in DIR")
    p.add_argument("--timeline", metavar="FILE",
                   help="record every frame of the cell's bus with its arrival time (bench/bus_timeline.py)")
    p.add_argument("--feedback-missing-cycles", type=int, metavar="N",
                   help="override safety.feedback_missing_cycles for the cell (printed with the result)")
    p.add_argument("--inside-namespace", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if not args.inside_namespace:
        from sim_plant import netns

        why = netns.problem()
        if why:
            raise SystemExit(f"loop_timing needs a private network namespace: {why}")
        cmd = [sys.executable, str(Path(__file__).resolve()),
               *(argv if argv is not None else sys.argv[1:]), "--inside-namespace"]
        return subprocess.call(netns.command(cmd))
    config = Path(args.config).resolve()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="loop-timing-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.feedback_missing_cycles is not None:
        override = work / "cell.yaml"
        override.write_text(f"include: {config}\nsafety:\n  feedback_missing_cycles: {args.feedback_missing_cycles}\n")
        config = override
    res = {"floor": run_floor(config, args.floor_seconds)}
    res["cell"] = run_cell(config, args.seconds, work, args.timeline)
    res["rms_j_lockstep_mm"] = lockstep_rms(config)
    print_result(res)
    from arrowd.config import load_config

    res["feedback_missing_cycles"] = load_config(config).safety.feedback_missing_cycles
    print(f"  safety.feedback_missing_cycles {res['feedback_missing_cycles']}")
    flat = dict(res["cell"], floor=res["floor"], rms_j_lockstep_mm=res["rms_j_lockstep_mm"],
                feedback_missing_cycles=res["feedback_missing_cycles"])
    if args.json:
        Path(args.json).write_text(json.dumps(flat, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
