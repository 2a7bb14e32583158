#!/usr/bin/env python3
"""The real-time cycle's figures on this machine (issue 5: compute time, wake-up latency, overruns,
missed feedback).

Three cases, each in a fresh process paced by ``arrowd.loop.pacing.RealTimePacer`` at
``loop.rate_hz`` with the daemon's real-time settings (SCHED_FIFO, mlockall, CPU affinity where
permitted, a warning otherwise; GC frozen), one after the other in the same run:

- ``floor``: an empty loop with the same pacer: the machine's own floor;
- ``plant``: the daemon's ``Cycle`` with the soft plant stepped in process without a bus
  (``PlantHardware`` below);
- ``can``: the daemon's ``Cycle`` over CANopen (``CanopenHardware``, ``drivers.Master``) against
  ``arrow-sim --realtime`` in ANOTHER process, on python-can's ``udp_multicast`` inside a private
  network namespace (ARCHITECTURE.md: the timing benchmark uses real time with the plant in its own
  process).  The bench re-executes itself under ``unshare -n`` (lo up, 224.0.0.0/4 routed to lo);
  never multicast in the host namespace.  Where namespaces are not permitted the case is skipped
  with the reason.

In ``plant`` and ``can`` the robot is enabled without homing (the plant's encoder offsets are known,
as ``tests/cyclehelp.assume_homed`` does) and holds its pose under the configured controller for
``--seconds`` (default 10); the figures cover that hold only.  The daemon's overrun fault
(``safety.overrun_limit`` in ``overrun_window_cycles``) is lifted so the hold goes on however
often the cycle overruns, and so is the missing-feedback fault (``safety.feedback_missing_cycles``):
the worst window's overrun count is printed against the configured limit, missed TPDOs are counted.

Compute time is ``Cycle.step``'s own measurement: from SYNC to the last RPDO sent, so over CAN it
includes waiting for the six TPDOs from the other process.  Wake-up latency is how late the pacer
started the cycle.  An overrun is a cycle whose work ran past the next deadline (that deadline is
skipped).  Also printed: the share of the period the work takes and the cycles over 1 ms late or
long (host stalls: with the work near the period the sleep-then-spin loop never sleeps, and the
kernel's RT throttling, ``sched_rt_runtime_us``, stops a SCHED_FIFO task for the rest of each period).

    bench/cycle_timing.py [--config FILE] [--seconds S] [--cases floor,plant,can] [--cpu N]
                          [--sim-cpu N] [--json FILE]

A benchmark: prints figures, never fails on a time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from arrowd.hardware import Hardware  # noqa: E402
from drivers.cia402 import (CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_SHUTDOWN,  # noqa: E402
                            CW_SWITCH_ON)
from sim_plant import netns  # noqa: E402

# statusword values of the ideal drives (mask 0x6F)
SW_SWITCH_ON_DISABLED, SW_READY_TO_SWITCH_ON, SW_SWITCHED_ON = 0x0040, 0x0021, 0x0023
SW_OPERATION_ENABLED, SW_QUICK_STOP_ACTIVE, SW_FAULT = 0x0027, 0x0007, 0x0008

GROUP = "239.74.163.2"
INSIDE_ENV = "ARROW_CYCLE_TIMING_NETNS"
CASES = ("floor", "plant", "can")


# ---------------------------------------------------------------------------------------------- no-bus hardware
class Feedback:
    """Preallocated feedback of one cycle (the fields of drivers.master.Feedback the cycle reads)."""

    def __init__(self, n: int):
        self.position_m = np.zeros(n)
        self.statusword = np.zeros(n, dtype=np.uint16)
        self.fresh = np.zeros(n, dtype=bool)
        self.home_switch = np.zeros(n, dtype=bool)


class PlantHardware(Hardware):
    """The software plant stepped directly, one period per cycle, with ideal drives: the no-bus
    comparison case of this bench (the daemon and its tests use the simulated CiA 402 drives).

    Same timing as the CAN path (docs/CONVENTIONS.md): the force written in cycle k acts over
    [t_k+1, t_k+2].  Brakes hold every carriage whose drive is not in OPERATION ENABLED.
    """

    def __init__(self, plant):
        self.plant = plant
        self.n = plant.n
        self.fb = Feedback(self.n)
        self._state = np.full(self.n, SW_SWITCH_ON_DISABLED, dtype=np.uint16)
        self._latched_force = np.zeros(self.n)
        self._pending_force = np.zeros(self.n)
        self._pending_cw = np.zeros(self.n, dtype=np.uint16)
        self._braked = np.ones(self.n, dtype=bool)
        self.fail_feedback = np.zeros(self.n, dtype=bool)   #: test hook: drives whose TPDO is lost

    def open(self) -> None:
        pass

    def begin_cycle(self) -> None:
        # SYNC: latch the commands received since the last SYNC, report, then integrate one period
        self._apply_controlwords(self._pending_cw)
        np.copyto(self._latched_force, self._pending_force)
        enabled = self._state == SW_OPERATION_ENABLED
        np.logical_not(enabled, out=self._braked)
        self.fb.position_m[:] = self.plant.measured_positions()
        self.fb.home_switch[:] = self.plant.home_switches()
        self.fb.statusword[:] = self._state
        np.logical_not(self.fail_feedback, out=self.fb.fresh)
        self._latched_force[~enabled] = 0.0
        self.plant.step(self._latched_force, self._braked)

    def read(self, timeout_s: float) -> Feedback:
        return self.fb

    def write(self, controlword: np.ndarray, force_n: np.ndarray) -> None:
        np.copyto(self._pending_cw, controlword)
        np.copyto(self._pending_force, force_n)

    def _apply_controlwords(self, cw: np.ndarray) -> None:
        for i in range(self.n):
            s, c = int(self._state[i]), int(cw[i])
            if s == SW_FAULT:
                if c & CW_FAULT_RESET:
                    self._state[i] = SW_SWITCH_ON_DISABLED
                continue
            if c & 0x0002 == 0:                      # disable voltage
                self._state[i] = SW_SWITCH_ON_DISABLED
            elif c & 0x0004 == 0:                    # quick stop
                self._state[i] = SW_QUICK_STOP_ACTIVE if s == SW_OPERATION_ENABLED else SW_SWITCH_ON_DISABLED
            elif c & 0x000F == CW_SHUTDOWN:
                self._state[i] = SW_READY_TO_SWITCH_ON
            elif c & 0x000F == CW_SWITCH_ON and s in (SW_READY_TO_SWITCH_ON, SW_OPERATION_ENABLED, SW_SWITCHED_ON):
                self._state[i] = SW_SWITCHED_ON
            elif c & 0x000F == CW_ENABLE_OPERATION and s == SW_READY_TO_SWITCH_ON:
                self._state[i] = SW_SWITCHED_ON          # 3, then 4 at the next SYNC
            elif c & 0x000F == CW_ENABLE_OPERATION and s in (SW_SWITCHED_ON, SW_OPERATION_ENABLED):
                self._state[i] = SW_OPERATION_ENABLED

    def inject_fault(self, drive_index: int) -> None:
        """Test hook: drive i (0-based) goes to FAULT."""
        self._state[drive_index] = SW_FAULT


# ---------------------------------------------------------------------------------------------- config
def bench_config(base: str, cpu: int | None, interface: str, rate_hz: float | None = None,
                 feedback_timeout_us: float | None = None) -> str:
    """A temporary configuration over ``base``: real-time pacing, no plant in process, zero encoder
    offsets (known to the bench, so no homing), the overrun fault lifted, the bus on ``interface``."""
    from arrowd.config import load_config

    cfg = load_config(base)
    win = cfg.safety.overrun_window_cycles
    buses = cfg.buses.buses if cfg.buses is not None else ()
    chans = ", ".join(f"{{name: {b.name}, interface: {interface}, channel: '{GROUP}', bitrate: {b.bitrate}, "
                      f"fd: {str(b.fd).lower()}, record: null}}" for b in buses)
    cpus = f", cpus: [{cpu}]" if cpu is not None else ""
    rate = f", rate_hz: {rate_hz}" if rate_hz else ""
    rate += f", feedback_timeout_us: {feedback_timeout_us}" if feedback_timeout_us else ""
    text = f"include: {Path(base).resolve()}\nloop: {{pacing: realtime, soft_plant: none{cpus}{rate}}}\n"
    text += (f"safety: {{overrun_limit: {win + 1}, overrun_window_cycles: {win}, "
             f"feedback_missing_cycles: 1000000000}}\n")
    text += "plant: {encoder: {offsets_m: zero}}\n"
    if chans:
        text += f"buses: {{channels: [{chans}]}}\n"
    f = tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="cycle-timing-", delete=False)
    f.write(text)
    f.close()
    return f.name


# ---------------------------------------------------------------------------------------------- one case
def _pct(a) -> dict:
    import numpy as np

    if len(a) == 0:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "max": round(float(np.max(a)), 1)}


def _worst_window(flags, window: int) -> int:
    import numpy as np

    if len(flags) == 0:
        return 0
    c = np.concatenate([[0], np.cumsum(flags.astype(np.int64))])
    if len(flags) <= window:
        return int(c[-1])
    return int(np.max(c[window:] - c[:-window]))


def run_case(case: str, config: str, seconds: float, base_cfg) -> dict:
    """Runs in its own process: the real-time settings apply to it alone."""
    import logging

    import numpy as np

    from arrowd.config import load_config
    from arrowd.loop.pacing import RealTimePacer, apply_realtime_settings, freeze_gc

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="cycle_timing[%(process)d] %(levelname)s %(name)s: %(message)s")
    logging.getLogger("canopen").setLevel(logging.ERROR)
    cfg = load_config(config)
    lc = cfg.loop
    period = lc.period_s
    n = int(round(seconds / period))
    out: dict = {"case": case, "rate_hz": lc.rate_hz, "seconds": seconds,
                 "feedback_timeout_us": lc.feedback_timeout_s * 1e6, "spin_us": lc.spin_s * 1e6,
                 "priority": lc.priority, "lock_memory": lc.lock_memory}
    cyc = None
    try:
        if case != "floor":
            from arrowd.loop.cycle import Cycle
            from arrowd.loop.shared import StatusBlock
            from arrowd.model import load_model

            model = load_model(cfg)
            if case == "plant":
                from sim_plant.dynamics import RobotPlant

                plant = RobotPlant(model, cfg.plant, period)
                hw = PlantHardware(plant)
                offsets = -plant.encoder_offsets_m
            else:
                from arrowd.canopen_hw import CanopenHardware

                hw = CanopenHardware.from_config(cfg, model)
                offsets = np.zeros(model.n_joints)       # plant.encoder.offsets_m: zero (bench config)
            status = StatusBlock(local=True, ring=n + int(5.0 / period))
            cyc = Cycle(cfg, model, hw, status=status)
            cyc.open()
        warnings = apply_realtime_settings(lc.priority, list(lc.cpus), lc.lock_memory)
        out["warnings"] = warnings
        out["policy"] = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_OTHER: "SCHED_OTHER"}.get(
            os.sched_getscheduler(0), str(os.sched_getscheduler(0)))
        out["cpus"] = sorted(os.sched_getaffinity(0))
        flags = np.zeros(n, dtype=bool)
        pacer = RealTimePacer(period, lc.spin_s)
        freeze_gc()
        perf = time.perf_counter
        if cyc is None:
            lat = np.zeros(n)
            comp = np.zeros(n)
            pacer.start()
            overran = False
            for k in range(n):
                latency = pacer.wait()
                t0 = perf()
                comp[k] = perf() - t0
                lat[k] = latency
                flags[k] = overran = pacer.finish()
            out.update(cycles=n, missed_feedback=0, state="-")
        else:
            pacer.start()
            overran = False

            def run(cycles: int, until=None) -> int:
                nonlocal overran
                for k in range(cycles):
                    latency = pacer.wait()
                    cyc.step(latency, overran)
                    overran = pacer.finish()
                    if until is not None and until():
                        return k + 1
                return cycles

            run(int(2.0 / period), lambda: cyc.state == "disabled")
            if cyc.state != "disabled":
                raise RuntimeError(f"the drives did not report in (state {cyc.state}, fault "
                                   f"{cyc.fault and cyc.fault.message})")
            cyc.offsets[:] = offsets
            cyc.homed = True
            cyc.safety.check_limits = True
            cyc.submit("enable")
            run(int(3.0 / period), lambda: cyc.state == "ready")
            if cyc.state != "ready":
                raise RuntimeError(f"the drives did not enable (state {cyc.state}, fault "
                                   f"{cyc.fault and cyc.fault.message})")
            run(int(0.2 / period))                          # settle the hold
            k0, miss0, over0 = status._k, cyc.missed_feedback, cyc.overruns
            bus = np.zeros((n, 2))        # per cycle: sending (SYNC + RPDOs), collecting the TPDOs
            acc = [0.0, 0.0]
            if case == "can":
                m = hw.master
                for name, slot in (("send_sync", 0), ("send_commands", 0), ("collect_feedback", 1)):
                    fn = getattr(m, name)

                    def timed(*a, _fn=fn, _slot=slot):
                        t0 = perf()
                        try:
                            return _fn(*a)
                        finally:
                            acc[_slot] += perf() - t0
                    setattr(m, name, timed)
            fault_at = -1 if cyc.fault is not None else None      # -1: during the 0.2 s settling
            for k in range(n):
                latency = pacer.wait()
                cyc.step(latency, overran)
                flags[k] = overran = pacer.finish()
                bus[k] = acc
                acc[0] = acc[1] = 0.0
                if fault_at is None and cyc.fault is not None:
                    fault_at = k
            out["fault_after_s"] = None if fault_at is None else round(fault_at * period, 4)
            out["state_at_start"] = "fault" if fault_at == -1 else "ready"
            if case == "can":
                out["send_us"] = _pct(bus[:, 0] * 1e6)
                out["collect_feedback_us"] = _pct(bus[:, 1] * 1e6)
            k1 = status._k
            comp = status.compute_us[k0:k1] * 1e-6
            lat = status.latency_us[k0:k1] * 1e-6
            out.update(cycles=k1 - k0, missed_feedback=cyc.missed_feedback - miss0, state=cyc.state,
                       fault=cyc.fault and cyc.fault.message, overruns_counted=cyc.overruns - over0,
                       hold_error_um=float(np.max(np.abs(cyc.q - cyc.q_d)) * 1e6))
            if case == "can":
                m = hw.master
                out["stale_frames"] = m.stale_frames
        comp, lat = np.asarray(comp), np.asarray(lat)
        out["compute_us"] = _pct(comp * 1e6)
        out["latency_us"] = _pct(lat * 1e6)
        #: share of the cycle's CPU taken by the work (the pacer spins up to spin_us more)
        out["busy_fraction"] = float(comp.mean() / period) if len(comp) else 0.0
        #: cycles that started or ran more than 1 ms late: host stalls (RT throttling, the hypervisor)
        out["stalls_over_1ms"] = int(np.count_nonzero((lat > 1e-3) | (comp > 1e-3)))
        out["overruns"] = int(flags.sum())
        out["skipped_deadlines"] = pacer.skipped
        out["overrun_rate"] = float(flags.mean()) if n else 0.0
        win = base_cfg["overrun_window_cycles"]
        out["worst_window_overruns"] = _worst_window(flags, win)
        out["overrun_window_cycles"] = win
        out["overrun_limit_configured"] = base_cfg["overrun_limit"]
    except Exception as exc:  # noqa: BLE001 - reported as the case's result, the run goes on
        out["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        if cyc is not None:
            try:
                cyc.shutdown()
            except Exception:  # noqa: BLE001
                pass
    return out


# ---------------------------------------------------------------------------------------------- orchestration
def _child(case: str, args, config: str, base_cfg: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--run-case", case, "--config-file", config,
           "--seconds", str(args.seconds), "--base-safety", json.dumps(base_cfg)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                       timeout=args.seconds * 3 + 120)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("CASE ")]
    if not lines:
        return {"case": case, "error": f"no result (rc {r.returncode}): {r.stderr.strip()[-1500:]}"}
    res = json.loads(lines[-1][5:])
    if r.stderr.strip():
        res["stderr"] = r.stderr.strip()[-1500:]
    return res


def _can_case(args, config: str, base_cfg: dict) -> dict:
    """arrow-sim --realtime in its own process (pinned to --sim-cpu), then the cycle."""
    if not netns.inside_private_namespace():
        return {"case": "can", "skipped": "refusing udp_multicast: this is not a private network "
                                          "namespace (interfaces other than lo are present)"}
    sim = subprocess.Popen([sys.executable, "-m", "sim_plant.cli", "--config", config, "--interface",
                            "udp_multicast", "--channel", GROUP, "--realtime"],
                           cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    sim_info: dict = {}
    try:
        sim_info["banner"] = sim.stderr.readline().strip()
        if args.sim_cpu is not None:
            try:
                os.sched_setaffinity(sim.pid, {args.sim_cpu})
                sim_info["cpus"] = [args.sim_cpu]
            except OSError as exc:
                sim_info["warning"] = f"cannot pin arrow-sim to CPU {args.sim_cpu}: {exc}"
        if args.sim_priority:
            try:
                os.sched_setscheduler(sim.pid, os.SCHED_FIFO, os.sched_param(args.sim_priority))
                sim_info["policy"] = f"SCHED_FIFO {args.sim_priority}"
            except OSError as exc:
                sim_info["policy"] = f"default ({exc})"
        if sim.poll() is not None:
            return {"case": "can", "error": f"arrow-sim exited: {sim.stderr.read()[-1500:]}"}
        res = _child("can", args, config, base_cfg)
        sim_info["exit_code"] = sim.poll()       # None: still running at the end of the case
    finally:
        sim.terminate()
        try:
            _, err = sim.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            sim.kill()
            _, err = sim.communicate()
        if err and err.strip():
            sim_info["stderr"] = err.strip()[-800:]
            sim_info["last_error"] = err.strip().splitlines()[-1]
    res["arrow_sim"] = sim_info
    return res


def orchestrate(args) -> dict:
    from arrowd.config import load_config

    base = load_config(args.config)
    base_cfg = {"overrun_limit": base.safety.overrun_limit,
                "overrun_window_cycles": base.safety.overrun_window_cycles}
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    results = {"config": args.config, "seconds": args.seconds, "cases": {}, "host": os.uname().nodename,
               "cpus_online": os.cpu_count(), "netns": bool(os.environ.get(INSIDE_ENV))}
    config = bench_config(args.config, args.cpu, "udp_multicast", args.rate, args.feedback_timeout_us)
    try:
        for case in cases:
            if case == "can":
                if not os.environ.get(INSIDE_ENV):
                    results["cases"]["can"] = {"case": "can", "skipped": args.can_skip_reason or
                                               "not inside a private network namespace"}
                    continue
                results["cases"]["can"] = _can_case(args, config, base_cfg)
            else:
                results["cases"][case] = _child(case, args, config, base_cfg)
    finally:
        os.unlink(config)
    return results


def print_table(res: dict) -> None:
    rate = next((r["rate_hz"] for r in res["cases"].values() if "rate_hz" in r), float("nan"))
    rt = _rt_throttle()
    if rt:
        res["rt_throttle"] = rt
    print(f"cycle timing at {rate:g} Hz, {res['seconds']:g} s per case, "
          f"{res['cpus_online']} CPUs; config {res['config']}")
    head = (f"{'case':<7}{'cycles':>8}  {'compute us p50/p99/max':>24}  {'latency us p50/p99/max':>24}"
            f"{'overruns':>10}{'rate':>8}{'worst 1 win':>12}{'missed fb':>10}")
    if res.get("rt_throttle"):
        print(res["rt_throttle"])
    print(head)
    for name, r in res["cases"].items():
        if "skipped" in r or "error" in r:
            print(f"{name:<7}  {'skipped: ' + r['skipped'] if 'skipped' in r else 'error: ' + r['error']}")
            continue
        c, lt = r["compute_us"], r["latency_us"]
        print(f"{name:<7}{r['cycles']:>8}  {c['p50']:>8.1f}/{c['p99']:>7.1f}/{c['max']:>7.0f}  "
              f"{lt['p50']:>8.1f}/{lt['p99']:>7.1f}/{lt['max']:>7.0f}{r['overruns']:>10}"
              f"{100 * r['overrun_rate']:>7.2f}%{r['worst_window_overruns']:>12}{r['missed_feedback']:>10}")
    for name, r in res["cases"].items():
        notes = []
        if r.get("policy"):
            notes.append(f"{r['policy']} on CPUs {r.get('cpus')}")
        for w in r.get("warnings", []):
            notes.append("warning: " + w)
        if r.get("state") not in (None, "-"):
            if r.get("fault"):
                when = ("within 0.2 s of enabling, before the measured hold"
                        if r.get("state_at_start") == "fault" else f"after {r.get('fault_after_s')} s of the hold")
                notes.append(f"FAULT {when}: {r['fault']}; end state {r['state']}")
            else:
                notes.append(f"held to the end (state {r['state']}), |q - q_d| at the end "
                             f"{r.get('hold_error_um', float('nan')):.2f} um")
        if "busy_fraction" in r:
            notes.append(f"work takes {100 * r['busy_fraction']:.0f} % of the period; "
                         f"{r['stalls_over_1ms']} cycles over 1 ms late or long")
        if "worst_window_overruns" in r:
            notes.append(f"worst {r['overrun_window_cycles']}-cycle window {r['worst_window_overruns']} overruns "
                         f"(the daemon faults at {r['overrun_limit_configured']})")
        if "collect_feedback_us" in r:
            a, b = r["send_us"], r["collect_feedback_us"]
            notes.append(f"in compute: sending SYNC + RPDOs p50 {a['p50']} us, waiting for and reading the "
                         f"TPDOs p50 {b['p50']} us (p99 {b['p99']})")
        if "stale_frames" in r:
            notes.append(f"late TPDOs (stale) {r['stale_frames']}")
        if "arrow_sim" in r:
            a = r["arrow_sim"]
            notes.append(f"arrow-sim: {a.get('policy', 'default policy')}, CPUs {a.get('cpus', 'any')}"
                         + (f", exited {a['exit_code']} before the end: {a.get('last_error')}"
                            if a.get("exit_code") is not None else ""))
        if notes:
            print(f"  {name}: " + "; ".join(notes))


def _rt_throttle() -> str | None:
    """The kernel's real-time throttling (a SCHED_FIFO task that never sleeps is stopped for
    period - runtime every period)."""
    try:
        run = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
        per = int(Path("/proc/sys/kernel/sched_rt_period_us").read_text())
    except (OSError, ValueError):
        return None
    if run < 0:
        return "RT throttling off"
    return f"RT throttling: SCHED_FIFO may use {run / 1e3:g} ms of every {per / 1e3:g} ms"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "config" / "arrow.yaml"))
    p.add_argument("--seconds", type=float, default=10.0, help="hold time measured per case")
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--rate", type=float, default=None, help="loop.rate_hz override (default: the config's)")
    p.add_argument("--feedback-timeout-us", type=float, default=None,
                   help="loop.feedback_timeout_us override (default: the config's)")
    p.add_argument("--cpu", type=int, default=1, help="CPU the cycle is pinned to (-1: no pinning)")
    p.add_argument("--sim-cpu", type=int, default=0, help="CPU arrow-sim is pinned to (-1: no pinning)")
    p.add_argument("--sim-priority", type=int, default=70,
                   help="SCHED_FIFO priority of arrow-sim (0: default policy), below the cycle's")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--run-case", help=argparse.SUPPRESS)
    p.add_argument("--config-file", help=argparse.SUPPRESS)
    p.add_argument("--base-safety", help=argparse.SUPPRESS)
    p.add_argument("--can-skip-reason", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.cpu is not None and args.cpu < 0:
        args.cpu = None
    if args.sim_cpu is not None and args.sim_cpu < 0:
        args.sim_cpu = None

    if args.run_case:
        res = run_case(args.run_case, args.config_file, args.seconds, json.loads(args.base_safety))
        print("CASE " + json.dumps(res), flush=True)
        return 0

    if args.json:
        args.json = str(Path(args.json).resolve())
    args.config = str(Path(args.config).resolve())
    wants_can = "can" in args.cases.split(",")
    if wants_can and not os.environ.get(INSIDE_ENV) and not args.can_skip_reason:
        problem = netns.problem()
        if problem is None:
            fwd = ["--config", args.config, "--seconds", str(args.seconds), "--cases", args.cases,
                   "--cpu", str(-1 if args.cpu is None else args.cpu),
                   "--sim-cpu", str(-1 if args.sim_cpu is None else args.sim_cpu),
                   "--sim-priority", str(args.sim_priority)] + (["--json", args.json] if args.json else []) \
                + (["--rate", str(args.rate)] if args.rate else []) \
                + (["--feedback-timeout-us", str(args.feedback_timeout_us)] if args.feedback_timeout_us else [])
            env = dict(os.environ, **{INSIDE_ENV: "1"})
            return subprocess.call(netns.command([sys.executable, str(Path(__file__).resolve())] + fwd),
                                   env=env, cwd=ROOT)
        args.can_skip_reason = problem
    res = orchestrate(args)
    print_table(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
