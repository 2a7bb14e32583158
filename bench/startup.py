#!/usr/bin/env python3
"""The daemon's start to systemd's READY=1, on a cold numba cache and on a warm one, and its stop.

Each start is ``arrowd --config FILE --socket ...`` as a process of its own with a NOTIFY_SOCKET
this script reads (the service's own protocol): the figure is the wall time from the process's
start to its READY=1 datagram.  The configuration is FILE (default config/sim.yaml, the soft
plant) with ``loop.numba_cache_dir`` set to a directory of this script's:

1. **cold**: the directory empty, as on the first start after an install (every kernel compiled,
   the EXTEND_TIMEOUT_USEC datagrams counted);
2. **precompile**: ``arrowd --precompile`` into another empty directory (the unit's
   ``ExecStartPre=``), then a start on it;
3. **warm**: ``--starts N`` starts on the directory a start filled.

After each start the daemon is sent SIGTERM once ``disabled``: the stop's figure is the wall time
from the signal to its exit (code 0).

    bench/startup.py [--config FILE] [--starts N] [--phases cold,precompile,warm] [--json FILE]

``--phases precompile,warm`` leaves the cold start out (the warm starts then run on the cache the
precompile filled: a check that it holds every kernel a start needs).  The sources must not change
during a run: a cache directory holds the kernels of one version of them (``arrowd.control.jit``).

A benchmark: prints the figures (s), never fails on a time.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
#: the longest a start may take here before the script gives up (a cold start on a loaded machine)
START_LIMIT_S = 1200.0


def start_once(config: Path, place: Path) -> dict:
    """One start to READY=1 and its SIGTERM stop: seconds, and the datagrams that came."""
    notify = place / "notify.sock"
    notify.unlink(missing_ok=True)
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(notify))
    rx.settimeout(1.0)
    log = open(place / "arrowd.log", "wb")
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(config),
                             "--socket", str(place / "d.sock")], cwd=place, stdout=log,
                            stderr=subprocess.STDOUT, env=dict(ENV, NOTIFY_SOCKET=str(notify)))
    extends = 0
    ready_s = None
    try:
        while ready_s is None:
            if proc.poll() is not None:
                tail = (place / "arrowd.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"arrowd exited ({proc.returncode}) before READY=1:\n{tail}")
            if time.monotonic() - t0 > START_LIMIT_S:
                raise RuntimeError(f"no READY=1 within {START_LIMIT_S:.0f} s")
            try:
                fields = rx.recv(4096).decode().split("\n")
            except socket.timeout:
                continue
            extends += sum(f.startswith("EXTEND_TIMEOUT_USEC=") for f in fields)
            if "READY=1" in fields:
                ready_s = time.monotonic() - t0
        t1 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(120)
        stop_s = time.monotonic() - t1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
        rx.close()
    return {"ready_s": round(ready_s, 2), "stop_s": round(stop_s, 2), "exit_code": code,
            "extend_timeout_datagrams": extends}


def cached_config(base: Path, config: Path, cache: Path, name: str) -> Path:
    path = base / name
    # the start's own bound as long as this script's: a cold start on a loaded machine is slow
    path.write_text(f"include: {config.resolve()}\nloop:\n  numba_cache_dir: {cache}\n"
                    f"  start_timeout_s: {START_LIMIT_S:.0f}\n")
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=ROOT / "config" / "sim.yaml")
    p.add_argument("--starts", type=int, default=3, help="warm starts (default 3)")
    p.add_argument("--phases", default="cold,precompile,warm",
                   help="which of cold, precompile, warm (default all three, in that order)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    phases = set(args.phases.split(","))
    out: dict = {"config": str(args.config), "cpus": os.cpu_count(),
                 "date": time.strftime("%Y-%m-%d"), "load_1min_at_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="arrowd-startup-", dir="/tmp") as tmp:
        base = Path(tmp)
        cold = cached_config(base, args.config, base / "cold-cache", "cold.yaml")
        pre = cached_config(base, args.config, base / "pre-cache", "pre.yaml")
        warm_config = cold
        if "cold" in phases:
            out["cold"] = start_once(cold, base)
            print(f"cold start: READY=1 after {out['cold']['ready_s']:.1f} s "
                  f"({out['cold']['extend_timeout_datagrams']} EXTEND_TIMEOUT_USEC), "
                  f"stop {out['cold']['stop_s']:.2f} s", flush=True)
        if "precompile" in phases:
            t0 = time.monotonic()
            r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--precompile", "--config",
                                str(pre)], env=ENV, capture_output=True, text=True)
            out["precompile"] = {"seconds": round(time.monotonic() - t0, 2), "exit_code": r.returncode,
                                 "output": r.stdout.strip().splitlines()}
            cached = set((base / "pre-cache").rglob("*.nb*"))
            out["after_precompile"] = start_once(pre, base)
            # what the start compiled that the precompile had not: none, when it holds every kernel
            out["after_precompile"]["cache_files_the_start_added"] = sorted(
                str(f.relative_to(base)) for f in set((base / "pre-cache").rglob("*.nb*")) - cached)
            print(f"arrowd --precompile: {out['precompile']['seconds']:.1f} s (exit "
                  f"{r.returncode}); then READY=1 after {out['after_precompile']['ready_s']:.1f} s",
                  flush=True)
            if "cold" not in phases:
                warm_config = pre
        if "warm" in phases:
            if "cold" not in phases and "precompile" not in phases:
                start_once(cold, base)                   # fills the cache, not counted
            warm = [start_once(warm_config, base) for _ in range(args.starts)]
            out["warm"] = warm
            ready = sorted(w["ready_s"] for w in warm)
            stop = sorted(w["stop_s"] for w in warm)
            out["warm_ready_median_s"] = ready[len(ready) // 2]
            out["warm_stop_median_s"] = stop[len(stop) // 2]
            print(f"warm start: READY=1 after {out['warm_ready_median_s']:.1f} s (median of "
                  f"{len(warm)}: {ready}); stop {out['warm_stop_median_s']:.2f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
