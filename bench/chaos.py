#!/usr/bin/env python3
"""Chaos, measured: random SIGKILLs of the daemon's supervisor or cycle process, and SIGSTOP/SIGCONT
pauses of either, at random moments of homing and motion, each kill followed by a restart.

The soft plant lives in this script's process, outside the processes it kills: six simulated
drives and the robot (``sim_plant.plant.SimPlant``) on ``udp_can`` (SocketCAN frames as UDP
multicast on loopback) in lockstep, one period per SYNC, inside a private network namespace this
script makes for itself (``sim_plant.netns``: multicast never leaves it).  The daemon (``arrowd``,
``loop.soft_plant: none``, quick homing) runs beside it as a process of its own in its own session.

Each round: a daemon started (or the one the last round restarted), homed, then a move recorded to
a CSV file; one moment is drawn in the homing or the move, and at it either a pause (SIGSTOP of the
supervisor or the cycle for 0.05-1 s, then SIGCONT; the round goes on to the next moment) or a
kill (SIGKILL of the supervisor or the cycle).  After a kill, the figures:

- **stop_s**: plant time from the kill to every drive at rest (none in OPERATION ENABLED, every
  carriage slower than 1 mm/s): with the cycle killed the SYNCs stop and the plant runs alone
  (``SimPlant.run_alone``: the drives see the master's heartbeat stop, 0x1016, and quick-stop,
  0x6007); with the supervisor killed the orphaned cycle stops the robot itself and exits;
- **travel_m**: the largest carriage travel from the kill to rest;
- **recording_lag_s**: how far before the kill the recording on disk ends (the CSV the supervisor
  wrote, or the spool of rows it streamed when it was the one killed), None when unreadable;
- **restart_clean**: the next daemon on the same socket took the lock, found no stale shared
  memory of its socket beside its own, and commissioned the drives again (``disabled``, no fault).

The bound each kill is held to: the master heartbeat timeout (0x1016) plus the quick-stop ramp
(0x6085) from the fastest carriage speed, plus one heartbeat period, for a killed cycle; the
orphaned cycle's controlled stop and settle (``arrowd.loop.process.SETTLE_LIMIT_S``) plus the
stop's deceleration, for a killed supervisor.

    bench/chaos.py --kills N [--seed S] [--json FILE] [--max-wall-s S]

Prints one line per event and the summary; exits 1 when a kill broke a target (a benchmark of
behaviour, not of speed: the times are plant time, the same on any machine).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: a carriage slower than this is at rest, m/s
REST_SPEED_M_S = 1e-3
#: the recording must reach this close to the kill, s
RECORDING_LAG_S = 0.1
#: generous upper bound of one wait for a state (the machine may be loaded)
WAIT_S = 300.0
CONFIG = """include: {root}/config/arrow.yaml
loop:
  pacing: lockstep
  soft_plant: none
  priority: 0
  lock_memory: false
  start_timeout_s: 600
homing:
  search_speed_m_s: 0.02
  latch_speed_m_s: 0.002
  home_move_s: 0.3
buses:
  channels:
    - {{name: arrow0, interface: udp_can, channel: arrow0, bitrate: 1000000, fd: false, record: null}}
daemon:
  socket: {dir}/arrowd.sock
  runs_dir: {dir}/runs
"""


def wait_for(pred, what: str, timeout: float = WAIT_S, poll_s: float = 0.01):
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(poll_s)


class PlantThread:
    """The plant's stand-alone loop in a thread (lockstep: it steps on the daemon's SYNCs), which
    can be stopped so that the plant runs alone (no master) in this thread."""

    def __init__(self, plant):
        self.plant = plant
        self._stop = None
        self._thread = None

    def run(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.plant.run_forever, args=(self._stop,),
                                        daemon=True, name="plant")
        self._thread.start()

    def halt(self) -> None:
        self._stop.set()
        self._thread.join()


class Daemon:
    def __init__(self, config: Path, directory: Path, n: int):
        self.log_path = directory / f"arrowd-{n}.log"
        self.socket = directory / "arrowd.sock"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(config)],
                                     cwd=directory, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     env=dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1"))

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def call(self, method: str, **params):
        from arrowd.server import Client

        with Client(str(self.socket), timeout=60) as c:
            return c.call(method, **params)

    def status_or_none(self):
        from arrowd.server import RpcError

        if self.proc.poll() is not None:
            raise RuntimeError(f"arrowd exited ({self.proc.returncode}):\n{self.log()[-3000:]}")
        try:
            return self.call("status")
        except (OSError, RpcError):
            return None

    def wait_state(self, *states: str) -> dict:
        return wait_for(lambda: (s := self.status_or_none()) and s["state"] in states and s,
                        f"state {states}")

    def cycle_pid(self) -> int:
        for task in Path(f"/proc/{self.proc.pid}/task").iterdir():
            for c in (task / "children").read_text().split():
                if Path(f"/proc/{c}/comm").read_text().strip() == "arrowd-cycle":
                    return int(c)
        raise RuntimeError("no cycle process")

    def group_gone(self) -> bool:
        try:
            os.killpg(self.proc.pid, 0)
        except ProcessLookupError:
            return True
        return False

    def close(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()
        self._log.close()


def at_rest(plant) -> bool:
    from drivers.cia402 import State

    return (not any(d.state is State.OPERATION_ENABLED for d in plant.drives)
            and float(abs(plant.dynamics.qdot).max()) < REST_SPEED_M_S)


def recording_end(path: Path, layout) -> float | None:
    """The last time (the row's ``t``) the recording on disk holds: the CSV when written, else the
    spool of raw rows (``.NAME.rows``, float64 rows of the layout's width) the writer streamed."""
    import numpy as np

    if path.exists():
        last = None
        header = None
        for line in path.read_text(errors="replace").splitlines():
            if not line or line.startswith("#"):
                continue
            if header is None:
                header = line.split(",")
                continue
            try:
                last = float(line.split(",")[header.index("t")])
            except (ValueError, IndexError):
                break
        return last
    spool = path.with_name(f".{path.name}.rows")
    if spool.exists():
        data = np.fromfile(spool, dtype=np.float64)
        rows = data[: data.size // layout.width * layout.width].reshape(-1, layout.width)
        return float(rows[-1, layout["t"]][0]) if len(rows) else None
    return None


def bounds(cfg) -> dict:
    """The targets of a kill, s of plant time."""
    from arrowd.config.bus import network_settings
    from arrowd.loop.process import SETTLE_LIMIT_S

    net = network_settings(cfg)
    v = cfg.safety.max_joint_speed_m_s
    cycle = max(d.master_timeout_ms / 1e3 + net.master_heartbeat_ms / 1e3
                + v / d.quick_stop_decel_m_s2 for d in net.drives)
    return {"cycle": round(cycle, 4),
            "supervisor": round(v / cfg.safety.stop_decel_m_s2 + SETTLE_LIMIT_S + 0.2, 4)}


def run(kills: int, seed: int, directory: Path, max_wall_s: float | None = None,
        json_path: str | None = None) -> dict:
    from arrowd.config import load_config
    from arrowd.server.lock import blocks_of, shm_name
    from arrowd.telemetry import TelemetryLayout
    from sim_plant.plant import plant_from_config

    rnd = random.Random(seed)
    config = directory / "chaos.yaml"
    config.write_text(CONFIG.format(root=ROOT, dir=directory))
    cfg = load_config(config)
    layout = TelemetryLayout(6)
    bound = bounds(cfg)
    plant = plant_from_config(cfg, lockstep=True)
    pt = PlantThread(plant)
    pt.run()
    out: dict = {"seed": seed, "bounds_s": bound, "kills": [], "pauses": [], "plant_rebuilt": 0}
    n = 0
    daemon = Daemon(config, directory, n)
    started = time.monotonic()
    try:
        daemon.wait_state("disabled")
        while len(out["kills"]) < kills:
            if max_wall_s is not None and time.monotonic() - started > max_wall_s:
                out["stopped_early"] = f"--max-wall-s {max_wall_s:g} reached"
                print(f"chaos: {out['stopped_early']} after {len(out['kills'])} kills", flush=True)
                break
            homing = rnd.random() < 0.4
            victim = rnd.choice(["supervisor", "cycle"])
            pauses = rnd.randint(0, 1)
            daemon.call("home", wait=False)
            daemon.wait_state("homing")
            record = directory / "runs" / f"move-{len(out['kills'])}.csv"
            if not homing:
                daemon.wait_state("ready")
                goal = [rnd.uniform(-0.05, 0.05), rnd.uniform(-0.05, 0.05),
                        rnd.uniform(-0.32, -0.28), 0.0]
                daemon.call("move_to", pose=goal, duration=rnd.uniform(1.0, 3.0), record=str(record))
                daemon.wait_state("running")
            for _ in range(pauses):                      # SIGSTOP/SIGCONT, then on
                time.sleep(rnd.uniform(0.0, 0.3))
                who = rnd.choice(["supervisor", "cycle"])
                pid = daemon.proc.pid if who == "supervisor" else daemon.cycle_pid()
                t0 = plant.t
                os.kill(pid, signal.SIGSTOP)
                time.sleep(rnd.uniform(0.05, 1.0))
                os.kill(pid, signal.SIGCONT)
                st = daemon.wait_state("homing", "running", "ready", "fault", "disabled")
                out["pauses"].append({"target": who, "phase": "homing" if homing else "motion",
                                      "plant_s_paused": round(plant.t - t0, 4),
                                      "state_after": st["state"],
                                      "fault": (st.get("fault") or {}).get("kind")})
                print(f"pause {who:10s} {'homing' if homing else 'motion':6s}: state after "
                      f"{st['state']}", flush=True)
            time.sleep(rnd.uniform(0.0, 0.4))
            phase = daemon.status_or_none()
            phase_state = phase["state"] if phase else "?"
            st = daemon.status_or_none()
            offset = plant.t - st["cycle"]["cycles"] / cfg.loop.rate_hz if st else None
            cyc = daemon.cycle_pid()
            pid = daemon.proc.pid if victim == "supervisor" else cyc
            os.kill(pid, signal.SIGKILL)
            t_kill = plant.t
            q_kill = plant.dynamics.q.copy()
            travel = 0.0
            rest_t = None
            if victim == "supervisor":              # the orphan stops the robot, then exits
                while rest_t is None or Path(f"/proc/{cyc}").exists():
                    travel = max(travel, float(abs(plant.dynamics.q - q_kill).max()))
                    if rest_t is None and at_rest(plant):
                        rest_t = plant.t
                    if not Path(f"/proc/{cyc}").exists() and rest_t is None:
                        break
                    time.sleep(0.001)
                daemon.proc.wait(60)
            pt.halt()                                # no more SYNCs: the plant alone
            if rest_t is None:
                t_kill = min(t_kill, plant.t)
                for _ in range(int(5.0 * cfg.loop.rate_hz / 10)):
                    plant.run_alone(10 / cfg.loop.rate_hz)
                    travel = max(travel, float(abs(plant.dynamics.q - q_kill).max()))
                    if at_rest(plant):
                        rest_t = plant.t
                        break
            pt.run()
            # the rest of the killed daemon: a supervisor whose cycle died stops cleanly
            if victim == "cycle":
                daemon.wait_state("fault")
                daemon.proc.send_signal(signal.SIGTERM)
                code = daemon.proc.wait(120)
            else:
                code = None
            wait_for(daemon.group_gone, "the killed daemon's processes to exit", 120)
            end = recording_end(record, layout) if not homing else None
            lag = (None if end is None or offset is None
                   else round((t_kill - offset) - end, 4))
            daemon.close()
            n += 1
            daemon = Daemon(config, directory, n)
            st = daemon.wait_state("disabled", "fault")
            log = daemon.log()
            blocks = blocks_of(daemon.socket)
            clean = (st["state"] == "disabled" and st["fault"] is None and "holding" in log
                     and blocks == sorted(shm_name(daemon.socket, r, daemon.proc.pid)
                                          for r in ("status", "telemetry")))
            kill = {"target": victim, "phase": "homing" if homing else "motion",
                    "state_at_kill": phase_state,
                    "stop_s": None if rest_t is None else round(rest_t - t_kill, 4),
                    "travel_m": round(travel, 6), "recording_lag_s": lag,
                    "supervisor_exit_code": code, "restart_clean": clean,
                    "stale_blocks_swept": "removed the shared memory a dead daemon" in log}
            kill["within_bound"] = kill["stop_s"] is not None and kill["stop_s"] <= bound[victim]
            out["kills"].append(kill)
            if json_path:                # what is done so far, should the run be cut short
                write_json(json_path, out)
            print(f"kill {len(out['kills']):3d} {victim:10s} {kill['phase']:6s} ({phase_state}): "
                  f"rest after {kill['stop_s']} s, travel {1e3 * travel:.2f} mm, recording lag "
                  f"{lag} s, restart clean {clean}", flush=True)
    finally:
        daemon.close()
        pt.halt()
        plant.close()
    out["wall_s"] = round(time.monotonic() - started, 1)
    return out


def write_json(path: str, out: dict) -> None:
    Path(path).write_text(json.dumps(dict(out, summary=summary(out)), indent=1) + "\n")


def summary(out: dict) -> dict:
    k = out["kills"]
    stops = [x["stop_s"] for x in k if x["stop_s"] is not None]
    moving = [x for x in k if x["phase"] == "motion"]
    lags = [x["recording_lag_s"] for x in moving]
    s = {"kills": len(k), "pauses": len(out["pauses"]),
         "by_target": {t: sum(x["target"] == t for x in k) for t in ("supervisor", "cycle")},
         "stopped_within_bound": sum(x["within_bound"] for x in k),
         "stop_s_max": {t: max((x["stop_s"] for x in k if x["target"] == t and x["stop_s"] is not None),
                               default=None) for t in ("supervisor", "cycle")},
         "stop_s_median": sorted(stops)[len(stops) // 2] if stops else None,
         "travel_mm_max": round(1e3 * max((x["travel_m"] for x in k), default=0.0), 3),
         "recordings": len(moving),
         "recordings_within_0.1_s": sum(v is not None and v <= RECORDING_LAG_S for v in lags),
         "recording_lag_s_max": max((v for v in lags if v is not None), default=None),
         "restarts_clean": sum(x["restart_clean"] for x in k),
         "pauses_ending_in_a_fault": sum(p["fault"] is not None for p in out["pauses"])}
    s["all_targets_met"] = (s["stopped_within_bound"] == s["kills"] and s["restarts_clean"] == s["kills"]
                            and s["recordings_within_0.1_s"] == s["recordings"])
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=10)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", metavar="FILE", help="the figures, written after every kill")
    p.add_argument("--max-wall-s", type=float, default=None, metavar="S",
                   help="stop after the kill that ends past S wall seconds (a slow machine)")
    p.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    from sim_plant import netns

    if not args.inside:
        reason = netns.problem()
        if reason:
            print(f"chaos: {reason}", file=sys.stderr)
            return 2
        cmd = [sys.executable, str(Path(__file__).resolve()), "--inside", "--kills", str(args.kills),
               "--seed", str(args.seed)] + (["--json", str(Path(args.json).resolve())] if args.json else []) \
            + (["--max-wall-s", str(args.max_wall_s)] if args.max_wall_s is not None else [])
        return subprocess.call(netns.command(cmd))
    with tempfile.TemporaryDirectory(prefix="arrowd-chaos-", dir="/tmp") as tmp:
        out = run(args.kills, args.seed, Path(tmp), args.max_wall_s, args.json)
    out["summary"] = summary(out)
    print(json.dumps(out["summary"], indent=1))
    if args.json:
        write_json(args.json, out)
    return 0 if out["summary"]["all_targets_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
