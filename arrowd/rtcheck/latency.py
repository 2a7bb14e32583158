"""``arrowd latency-test``: can this machine wake the cycle on time?

The daemon's own pacer (``arrowd.loop.pacing.RealTimePacer``: sleep to an absolute deadline, spin
the last ``loop.spin_us``) at the configuration's rate, with an empty cycle, in a process of its
own under the cycle process's settings (``arrowd.realtime.apply_realtime_settings``: SCHED_FIFO
``loop.priority``, ``loop.cpus``, ``loop.lock_memory``, ``loop.idle_latency_us``; the GC frozen),
as the cycle process takes them.  This process, like the daemon's supervisor, keeps off the
cycle's CPUs, and runs beside it the reference: the same pacer without spin and without any
real-time setting, a thread of the default policy, what the machine gives a task that asks for
nothing.

A live line shows the latest wake-up latency, the latest so far and the overruns (rewritten on a
terminal, a line a second otherwise); at the end the figures (``arrowd.rtcheck.figures``) with the
verdict against the cycle's budget.  The child process writes its counts to shared arrays that
this process reads; nothing but the pacer and the counting runs in it.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import sys
import threading
import time

from arrowd.loop.pacing import RealTimePacer
from arrowd.realtime import apply_realtime_settings, freeze_gc, keep_off_cpus
from arrowd.rtcheck.figures import NBINS, bin_of, cycle_work, percentiles, verdict

#: the shared header's slots
CYCLES, LATEST, LARGEST, LARGEST_AT, OVERRUNS, SKIPPED, DONE = range(7)
HEADER = 7


def pace(period_s: float, spin_s: float, seconds: float, head, hist, realtime: tuple | None = None,
         conn=None) -> None:
    """Run the pacer for ``seconds`` with an empty cycle, counting every wake-up in ``hist`` and
    the header ``head``.  ``realtime``: (priority, cpus, lock_memory, idle_latency_us) to take
    first, as the cycle process does; its warnings go to ``conn``."""
    if realtime is not None:
        logging.getLogger("arrowd.realtime").disabled = True    # its warnings are in the figures
        warnings = apply_realtime_settings(realtime[0], list(realtime[1]), realtime[2], realtime[3])
        freeze_gc()
        if conn is not None:
            conn.send(warnings)
            conn.close()
    pacer = RealTimePacer(period_s, spin_s)
    largest = 0.0
    pacer.start()
    t0 = time.monotonic_ns()
    end_ns = t0 + int(seconds * 1e9)
    while True:
        us = pacer.wait() * 1e6
        # the empty cycle: count the wake-up
        hist[bin_of(us)] += 1
        head[CYCLES] += 1
        head[LATEST] = us
        if us > largest:
            largest = us
            head[LARGEST] = us
            head[LARGEST_AT] = (time.monotonic_ns() - t0) * 1e-9
        missed = pacer.finish()
        if missed:
            head[OVERRUNS] += 1
            head[SKIPPED] += missed
        if time.monotonic_ns() >= end_ns:
            break
    # a stall at the end skips deadlines past the test's span: they are not the test's
    head[SKIPPED] = min(head[SKIPPED], max(0, pacer.deadlines_until(end_ns) - head[CYCLES]))
    head[DONE] = 1.0


def _live(head, ref_head, elapsed: float) -> str:
    return (f"{elapsed:6.1f} s  latency {head[LATEST]:8.1f} us  max {head[LARGEST]:9.1f} us  "
            f"overruns {int(head[OVERRUNS])}  (reference max {ref_head[LARGEST]:.1f} us)")


def _summary(head, hist, rate_hz: float, seconds: float) -> dict:
    lat = percentiles(hist, head[LARGEST])
    return {"samples": int(head[CYCLES]), "expected_cycles": int(round(rate_hz * seconds)),
            "overruns": int(head[OVERRUNS]), "skipped_deadlines": int(head[SKIPPED]),
            "latency_us": lat, "longest_stall": {"us": lat["max"], "at_s": round(head[LARGEST_AT], 3)}}


def run(cfg, seconds: float, work: tuple[float, str], out=sys.stdout) -> dict:
    """The test on ``cfg``'s loop for ``seconds``; prints the live line to ``out`` and returns
    the figures."""
    lc = cfg.loop
    ctx = multiprocessing.get_context("spawn")
    head, hist = ctx.RawArray("d", HEADER), ctx.RawArray("q", NBINS)
    ref_head, ref_hist = [0.0] * HEADER, [0] * NBINS
    rx, tx = ctx.Pipe(duplex=False)
    keep_off_cpus(list(lc.cpus))             # as the daemon's supervisor: the cycle's CPUs left to it
    settings = (lc.priority, tuple(lc.cpus), lc.lock_memory, lc.idle_latency_us)
    child = ctx.Process(target=pace, name="arrowd-latency", daemon=True,
                        args=(lc.period_s, lc.spin_s, seconds, head, hist, settings, tx))
    child.start()
    tx.close()
    warnings = rx.recv() if rx.poll(60.0) else ["the test's process did not report its settings"]
    reference = threading.Thread(target=pace, name="reference", daemon=True,
                                 args=(lc.period_s, 0.0, seconds, ref_head, ref_hist))
    reference.start()
    tty = out.isatty()
    t0 = time.monotonic()
    next_line = t0 + 1.0
    while child.is_alive():
        child.join(0.25 if tty else max(0.0, next_line - time.monotonic()))
        now = time.monotonic()
        if tty:
            out.write("\r" + _live(head, ref_head, now - t0))
            out.flush()
        elif now >= next_line and child.is_alive():
            out.write(_live(head, ref_head, now - t0) + "\n")
            out.flush()
            next_line += 1.0
    if tty:
        out.write("\n")
    reference.join()
    if child.exitcode != 0 or not head[DONE]:
        raise RuntimeError(f"the test's process failed (exit code {child.exitcode})")
    res = {"config": cfg.source, "rate_hz": lc.rate_hz, "period_us": round(lc.period_s * 1e6, 3),
           "seconds": seconds,
           "settings": {"priority": lc.priority, "cpus": list(lc.cpus), "lock_memory": lc.lock_memory,
                        "spin_us": round(lc.spin_s * 1e6, 3), "idle_latency_us": lc.idle_latency_us,
                        "warnings": warnings},
           **_summary(head, hist, lc.rate_hz, seconds),
           "reference": _summary(ref_head, ref_hist, lc.rate_hz, seconds),
           "work_us": work[0], "work_from": work[1]}
    res.update(verdict(res["latency_us"], res["overruns"], res["period_us"], work[0]))
    return res


def figures_text(res: dict) -> str:
    lat, ref = res["latency_us"], res["reference"]["latency_us"]
    s = res["settings"]
    lines = [f"latency test: {res['seconds']:g} s at {res['rate_hz']:g} Hz ({res['config']}), "
             f"SCHED_FIFO {s['priority']}, CPUs {','.join(map(str, s['cpus'])) or 'any'}, "
             f"memory locked {'yes' if s['lock_memory'] else 'no'}, spin {s['spin_us']:g} us"]
    lines += [f"  warning: {w}" for w in s["warnings"]]
    lines += [f"  {'wake-up latency, us':24s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s}",
              f"  {'cycle (its settings)':24s} {lat['p50']:8.1f} {lat['p99']:8.1f} {lat['p999']:8.1f} "
              f"{lat['max']:9.1f}",
              f"  {'reference (none, no spin)':24s} {ref['p50']:8.1f} {ref['p99']:8.1f} {ref['p999']:8.1f} "
              f"{ref['max']:9.1f}",
              f"  cycles {res['samples']} of {res['expected_cycles']}; overruns {res['overruns']} "
              f"({res['skipped_deadlines']} deadlines skipped); longest stall "
              f"{res['longest_stall']['us']:.1f} us at {res['longest_stall']['at_s']:.3f} s",
              f"  budget: period {res['period_us']:g} us - the cycle's work {res['work_us']:g} us = "
              f"{res['budget_us']:g} us (the work: {res['work_from']})",
              f"  {res['verdict_text']}"]
    return "\n".join(lines)


def latency_test_main(cfg, seconds: float, json_path: str | None = None, cycle_cost: str | None = None,
                      work_us: float | None = None) -> int:
    """``arrowd latency-test``: 0 when the verdict is ready, 1 otherwise."""
    work = cycle_work(cycle_cost, work_us)
    res = run(cfg, seconds, work)
    print(figures_text(res))
    if json_path:
        with open(json_path, "w") as f:
            json.dump(res, f, indent=2)
            f.write("\n")
    return 0 if res["verdict"] == "ready" else 1
