"""The real-time settings of a process: SCHED_FIFO, CPU affinity, mlockall, the CPUs' idle latency,
idle pollers and the frozen garbage collector.

Used by the cycle's process (``arrowd.loop.process``) and by the soft plant's own
(``arrow-sim --realtime``), so it sits below both and imports nothing else of arrowd.  Each setting
that the process may not take is a warning (returned and logged), never an error: the cycle runs
without it, and ``status`` shows what its timing is then.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import logging
import os
import subprocess
import sys

log = logging.getLogger(__name__)

MCL_CURRENT = 1
MCL_FUTURE = 2
MCL_ONFAULT = 4         #: Linux 4.4: lock each page when it is first touched, not all at once


#: the open /dev/cpu_dma_latency of this process: the request holds while it stays open
_IDLE_LATENCY_FD: list[int] = []


def lock_all_memory(libc) -> int:
    """mlockall of every page this process has touched and will touch, each locked when first
    touched (MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT); 0, or the errno.  A kernel older than 4.4
    (EINVAL) gets MCL_CURRENT | MCL_FUTURE.

    Locked on fault, a page once used is never paged out again, as with the plain flags; what
    differs is what is never used: the plain flags make every mapped page resident at once (all of
    LLVM's 179 MB library that numba maps, a whole trajectory ring at its attach, 3.8 ms in the
    cycle's thread for 26 MB) and break copy-on-write on every page a forked process shares with
    its parent.  The cycle touches what its cycles need while it warms up, before the robot is
    enabled; a page touched for the first time later (the next block of a trajectory ring) costs
    a minor fault, under a microsecond here."""
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return 0
    err = ctypes.get_errno()
    if err != errno.EINVAL:
        return err
    return 0 if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0 else ctypes.get_errno()


def apply_realtime_settings(priority: int | None, cpus: list[int] | None, lock_memory: bool,
                            idle_latency_us: int | None = None) -> list[str]:
    """SCHED_FIFO, CPU affinity, mlockall and (``idle_latency_us``) the deepest idle state the
    CPUs may enter, where the process may; a warning (returned and logged) for each that it may
    not.  Never raises.

    ``idle_latency_us`` is a PM QoS request on ``/dev/cpu_dma_latency``, held for the life of the
    process (cyclictest does the same): 0 keeps idle CPUs polling instead of halting, which on a
    virtual machine saves the exit from a halted vCPU at every wake-up of the cycle.  Only a
    cpuidle driver honours it: where the kernel has none (``current_driver`` "none", as on this
    VM) it changes nothing, which the warnings say (:func:`start_idle_pollers` polls instead)."""
    warnings: list[str] = []
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except (OSError, ValueError) as exc:
            warnings.append(f"cannot pin the cycle to CPUs {cpus}: {exc}")
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"cannot set SCHED_FIFO priority {priority} ({exc}); running with the "
                            f"default policy: expect wake-up latencies of 100 us and more")
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            err = lock_all_memory(libc)
            if err:
                warnings.append(f"mlockall failed: {os.strerror(err)}; page faults may stall the cycle")
        except OSError as exc:
            warnings.append(f"mlockall unavailable: {exc}")
    if idle_latency_us is not None and not _IDLE_LATENCY_FD:
        try:
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, int(idle_latency_us).to_bytes(4, "little", signed=True))
            _IDLE_LATENCY_FD.append(fd)
        except OSError as exc:
            warnings.append(f"cannot hold the CPUs' idle latency at {idle_latency_us} us "
                            f"(/dev/cpu_dma_latency: {exc.strerror or exc})")
        if cpuidle_driver() == "none":
            warnings.append(f"the idle latency of {idle_latency_us} us changes nothing here: the kernel "
                            "has no cpuidle driver, so idle CPUs halt whatever is asked")
    for w in warnings:
        log.warning(w)
    return warnings


def keep_off_cpus(cpus: list[int] | None) -> list[str]:
    """Every thread of this process moved off ``cpus`` (the cycle process's ``loop.cpus``), onto
    the other CPUs it may use; threads it starts later inherit that.  The supervisor's Python,
    scheduled on the cycle's CPU while the cycle sleeps, leaves the cycle its caches cold and is
    preempted at every wake-up.  Nothing when ``cpus`` is empty or leaves no other CPU; a warning
    (returned and logged) for a thread that may not be moved.  Linux (``/proc/self/task``)."""
    if not cpus:
        return []
    allowed = os.sched_getaffinity(0)
    others = allowed - set(cpus)
    if not others or others == allowed:
        return []
    warnings: list[str] = []
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as exc:
        tids = []
        warnings.append(f"cannot list this process's threads to keep them off CPUs {cpus}: {exc}")
    for tid in tids:
        try:
            os.sched_setaffinity(tid, others)
        except ProcessLookupError:       # the thread ended meanwhile
            pass
        except OSError as exc:
            warnings.append(f"cannot keep thread {tid} off CPUs {cpus}: {exc}")
    for w in warnings:
        log.warning(w)
    return warnings


def cpuidle_driver() -> str | None:
    """The kernel's cpuidle driver ("none": idle CPUs halt, no PM QoS request changes that), or
    None when sysfs does not say."""
    try:
        with open("/sys/devices/system/cpu/cpuidle/current_driver") as f:
            return f.read().strip()
    except OSError:
        return None


#: what an idle poller runs: pinned to its CPU at SCHED_IDLE, killed with its parent, a spin
_IDLE_POLLER = """
import ctypes, os, signal, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))     # PR_SET_PDEATHSIG
if os.getppid() != parent:
    sys.exit(0)
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
while True:
    pass
"""


def start_idle_pollers(cpus: list[int]) -> tuple[list, list[str]]:
    """Keep ``cpus`` from ever going idle: one process per CPU, pinned there at SCHED_IDLE (it runs
    only when nothing else would), spinning until it is stopped or this process dies.

    Why: a virtual machine's halted vCPU waits for the host to run it again, which can take
    hundreds of microseconds and now and then milliseconds (docs/performance.md); a spinning vCPU takes its interrupt at once, and the
    real-time task that it wakes preempts the spinner.  What idle=poll does on a kernel that
    offers it; the kernel here has no cpuidle driver that a PM QoS request could keep polling.
    Returns (the processes: ``stop_idle_pollers`` ends them, warnings)."""
    procs, warnings = [], []
    for cpu in cpus:
        try:
            procs.append(subprocess.Popen([sys.executable, "-I", "-S", "-c", _IDLE_POLLER, str(cpu),
                                           str(os.getpid())], stdin=subprocess.DEVNULL))
        except OSError as exc:
            warnings.append(f"cannot start the idle poller of CPU {cpu}: {exc}")
    for w in warnings:
        log.warning(w)
    return procs, warnings


def stop_idle_pollers(procs: list) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def freeze_gc() -> None:
    """Move every object allocated so far out of the collector's reach and stop automatic GC,
    so no collection pause lands in the cycle."""
    gc.collect()
    gc.freeze()
    gc.disable()
