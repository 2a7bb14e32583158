"""What the live view costs: the supervisor's CPU with the live server at ``live.rate_hz`` and one
subscribed client, and the cycle's p50 / p99 with and without that client, in one run.

Starts ``arrowd`` on ``config/sim.yaml`` (the soft plant in lockstep: deterministic whatever the
machine's load) with ``live.enabled`` on a free port, homes it, and then alternates phases of
``--phase-s`` seconds without and with a client (the ``websockets`` package, subprotocol
``foxglove.sdk.v1``, subscribed to every live channel and reading all it gets), the robot moving
back and forth meanwhile, ``--rounds`` times.  Per phase: the supervising process's CPU (its
threads' user + system time from /proc, the cycle's process not included) per second of the
cycle's own time (lockstep runs faster or slower than the clock, and the live view's rate is in
the cycle's time: this is its cost at ``live.rate_hz`` in real time; ``..._of_wall`` is per wall
second), the cycle process's likewise, the cycle's ``compute_us`` and ``latency_us`` p50 / p99 as
``status`` reports them at the phase's end (the status block's recent cycles: the daemon's own
cycle, as ``bench/cycle_cost.py`` reports it), the overruns during it and the live messages the
client got per second of the cycle's time.  The figures of a kind are the median over its phases.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/live_cost.py [--phase-s 10] [--rounds 3] [--rate-hz 250] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from websockets.sync.client import connect

from arrowd.live.channels import TOPICS
from arrowd.server.client import Client

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system seconds of process ``pid``'s threads (its children not included)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def cycle_pid(pid: int) -> int:
    for task in Path(f"/proc/{pid}/task").iterdir():
        for c in (task / "children").read_text().split():
            if Path(f"/proc/{c}/comm").read_text().strip() == "arrowd-cycle":
                return int(c)
    raise RuntimeError("no cycle process")


class Reader:
    """A Foxglove client subscribed to every live channel, counting the messages it reads."""

    def __init__(self, address: str):
        self.ws = connect(address, subprotocols=["foxglove.sdk.v1"], open_timeout=30).__enter__()
        channels = {}
        while not set(TOPICS) <= set(channels):
            msg = self.ws.recv(timeout=30)
            if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                channels.update({c["topic"]: c["id"] for c in json.loads(msg)["channels"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": k + 1, "channelId": channels[t]} for k, t in enumerate(TOPICS)]}))
        self.messages = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                frame = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            if isinstance(frame, bytes) and frame[0] == 1:
                struct.unpack_from("<IQ", frame, 1)
                self.messages += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.ws.close()


def mover(sock: str, stop: threading.Event) -> None:
    """The robot back and forth along x while the phases run."""
    x = 0.02
    with Client(sock, timeout=120) as c:
        while not stop.is_set():
            c.call("move_to", {"pose": [x, 0.0, -0.30, 0.0], "duration": 1.0, "wait": True})
            x = -x


def phase(sock: str, sup: int, cyc: int, seconds: float, reader: Reader | None) -> dict:
    with Client(sock, timeout=30) as c:
        before = c.call("status")
        s0, c0, w0 = cpu_s(sup), cpu_s(cyc), time.monotonic()
        m0 = reader.messages if reader else 0
        time.sleep(seconds)                 # a benchmark's measuring window, not a test's wait
        s1, c1, w1 = cpu_s(sup), cpu_s(cyc), time.monotonic()
        after = c.call("status")
    wall = w1 - w0
    cy = after["cycle"]
    # the cycle's own time: lockstep runs it faster or slower than the clock, and the live view's
    # rate is in it; its cost per second of that time is its cost at that rate in real time
    sim = (cy["cycles"] - before["cycle"]["cycles"]) / cy["rate_hz"]
    return {"client": reader is not None, "wall_s": wall, "cycle_s": sim,
            "supervisor_cpu_pct": 100 * (s1 - s0) / sim, "cycle_cpu_pct": 100 * (c1 - c0) / sim,
            "supervisor_cpu_pct_of_wall": 100 * (s1 - s0) / wall,
            "compute_us_p50": cy["compute_us"]["p50"], "compute_us_p99": cy["compute_us"]["p99"],
            "latency_us_p50": cy["latency_us"]["p50"], "latency_us_p99": cy["latency_us"]["p99"],
            "overruns": cy["overruns"] - before["cycle"]["overruns"],
            "live_messages_per_s": ((reader.messages - m0) / sim) if reader else 0.0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--phase-s", type=float, default=10.0)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--rate-hz", type=float, default=250.0)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="arrowd-live-cost-"))
    cfg = work / "live.yaml"
    cfg.write_text(f"include: {SIM}\n"
                   f"live:\n  enabled: true\n  port: 0\n  rate_hz: {args.rate_hz}\n")
    sock = str(work / "arrowd.sock")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    log = open(work / "arrowd.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(cfg),
                             "--socket", sock], cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)
    stop = threading.Event()
    try:
        deadline = time.monotonic() + 600
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"arrowd exited; see {work / 'arrowd.log'}")
            try:
                with Client(sock, timeout=5) as c:
                    st = c.call("status")
                if st["state"] == "disabled":
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit("arrowd did not start")
            time.sleep(0.2)
        with Client(sock, timeout=300) as c:
            c.call("home", {"wait": True})
            address = c.call("status")["live"]
        cyc = cycle_pid(proc.pid)
        threading.Thread(target=mover, args=(sock, stop), daemon=True).start()
        phases = []
        for _ in range(args.rounds):
            phases.append(phase(sock, proc.pid, cyc, args.phase_s, None))
            reader = Reader(address)
            try:
                phases.append(phase(sock, proc.pid, cyc, args.phase_s, reader))
            finally:
                reader.close()
    finally:
        stop.set()
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
        log.close()

    def med(client: bool, key: str) -> float:
        return statistics.median(ph[key] for ph in phases if ph["client"] == client)

    keys = ("supervisor_cpu_pct", "supervisor_cpu_pct_of_wall", "cycle_cpu_pct", "compute_us_p50", "compute_us_p99",
            "latency_us_p50", "latency_us_p99", "overruns", "live_messages_per_s")
    result = {"bench": " ".join(["bench/live_cost.py", *(sys.argv[1:] if argv is None else argv)]),
              "rate_hz": args.rate_hz, "phase_s": args.phase_s, "rounds": args.rounds,
              "without_client": {k: med(False, k) for k in keys},
              "with_client": {k: med(True, k) for k in keys}, "phases": phases,
              "date": time.strftime("%Y-%m-%d", time.gmtime())}
    print(f"live view at {args.rate_hz:g} Hz, {args.rounds} x {args.phase_s:g} s per kind "
          f"(medians; CPU per second of the cycle's time), the robot moving:")
    print(f"  {'':<24}{'no client':>12}{'one client':>12}")
    for k in keys:
        print(f"  {k:<24}{result['without_client'][k]:>12.2f}{result['with_client'][k]:>12.2f}")
    print(f"  the live view's cost in the supervisor: "
          f"{result['with_client']['supervisor_cpu_pct'] - result['without_client']['supervisor_cpu_pct']:.2f} % of a core")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
