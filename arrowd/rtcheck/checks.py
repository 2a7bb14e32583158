"""The readiness checks: can this machine hold the cycle the configuration asks for, and if not,
what to change.  Each check is a pure function of a :class:`~arrowd.rtcheck.view.SystemView` and
the cycle's :class:`Needs`, and returns :class:`Finding` s that say what was found, why it matters
and the one change that fixes it (docs/cell-pc.md walks through them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from arrowd.rtcheck.view import SystemView, parse_cpu_list

CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23
#: an idle state that takes longer than this to leave delays every wake-up of the cycle
IDLE_EXIT_LIMIT_US = 10
#: a CAN interface's transmit queue holds at least this many cycles of the bus's frames
TX_QUEUE_CYCLES = 4
#: the real-time settings of ``systemd/arrowd.service`` (``tests/test_rtcheck.py`` holds this
#: table to that file): key -> the words its value must hold
UNIT_SETTINGS = {"LimitRTPRIO": ("99",), "LimitMEMLOCK": ("infinity",),
                 "AmbientCapabilities": ("CAP_SYS_NICE", "CAP_IPC_LOCK")}


@dataclass(frozen=True)
class Needs:
    """What the cycle asks of the machine (the configuration's ``loop`` and SocketCAN buses)."""

    rate_hz: float
    cpus: tuple[int, ...]
    priority: int
    lock_memory: bool
    idle_latency_us: int | None
    can: tuple[tuple[str, int], ...] = ()   #: (SocketCAN interface, frames it sends per cycle)

    @classmethod
    def from_config(cls, cfg) -> Needs:
        lc, can = cfg.loop, []
        buses, drives = getattr(cfg, "buses", None), getattr(cfg, "drives", None)
        for bus in (buses.buses if buses is not None else ()):
            if bus.interface == "socketcan":       # its RPDOs and the SYNC, every cycle
                rpdos = sum(len(d.rpdos) for d in (drives.drives if drives is not None else ())
                            if d.bus == bus.name)
                can.append((bus.channel, 1 + rpdos))
        return cls(lc.rate_hz, tuple(lc.cpus), lc.priority, lc.lock_memory, lc.idle_latency_us,
                   tuple(can))

    @property
    def period_us(self) -> float:
        return 1e6 / self.rate_hz


@dataclass(frozen=True)
class Finding:
    check: str
    ok: bool | None          #: None: nothing to judge (the check does not apply, or cannot tell)
    found: str
    why: str = ""
    fix: str = ""

    def line(self) -> str:
        mark = {True: "ok  ", False: "FAIL", None: "note"}[self.ok]
        text = f"{mark} {self.check}: {self.found}"
        if self.ok is False:
            text += f"; {self.why}; fix: {self.fix}"
        return text


def _cpus(cpus) -> str:
    return ",".join(str(c) for c in sorted(cpus)) or "none"


def _boot_param(cmdline: str, name: str) -> str | None:
    m = re.search(rf"(?:^|\s){re.escape(name)}=(\S+)", cmdline)
    return m.group(1) if m else None


def kernel(v: SystemView, n: Needs) -> list[Finding]:
    version = v.kernel_version or "?"
    if "PREEMPT_RT" in version or v.kernel_realtime == "1":
        return [Finding("kernel", True, f"PREEMPT_RT (uname -v: {version})")]
    model = next((m for m in ("PREEMPT_DYNAMIC", "PREEMPT_LAZY", "PREEMPT") if m in version.split()),
                 "no preemption named")
    dynamic = ""
    if v.preempt_mode:
        mode = re.search(r"\((\w+)\)", v.preempt_mode)
        dynamic = f", dynamic preemption {mode.group(1) if mode else v.preempt_mode}"
    elif "PREEMPT_DYNAMIC" in version:
        given = _boot_param(v.cmdline, "preempt")
        dynamic = (f", dynamic preemption {given} (preempt= on the command line)" if given else
                   ", dynamic preemption the build's default (/sys/kernel/debug/sched/preempt "
                   "not readable)")
    return [Finding("kernel", False, f"not PREEMPT_RT: {model}{dynamic} (uname -v: {version})",
                    f"without PREEMPT_RT the cycle's wake-up waits behind kernel code that cannot be "
                    f"preempted (softirqs, spinlocks, drivers), at times longer than the "
                    f"{n.period_us:.0f} us period",
                    "boot a PREEMPT_RT kernel (Debian: linux-image-rt-amd64; mainline 6.12 and later: "
                    "CONFIG_PREEMPT_RT=y)")]


def machine(v: SystemView, n: Needs) -> list[Finding]:
    if not v.hypervisor:
        return [Finding("machine", True, "bare metal (no hypervisor flag in /proc/cpuinfo)")]
    return [Finding("machine", False, "a virtual machine (/proc/cpuinfo: hypervisor)",
                    "the host schedules the virtual CPUs: a vCPU not running when the cycle's timer "
                    "fires wakes when the host runs it again, whatever the guest is set to",
                    "run the cell on bare metal")]


def isolation(v: SystemView, n: Needs) -> list[Finding]:
    if not n.cpus:
        return [Finding("cpus", False, "loop.cpus is empty: the cycle may run on any CPU",
                        "the cycle shares its CPU with every other task and interrupt",
                        "name an isolated CPU in loop.cpus (e.g. loop.cpus: [1])")]
    offline = [c for c in n.cpus if c not in v.online]
    if offline:
        return [Finding("cpus", False, f"loop.cpus {_cpus(n.cpus)}: CPU {_cpus(offline)} is not online "
                        f"(online: {_cpus(v.online)})", "the cycle cannot be pinned there",
                        "name online CPUs in loop.cpus")]
    isolated = v.isolated if v.isolated is not None else (
        parse_cpu_list(_boot_param(v.cmdline, "isolcpus")) or frozenset())
    nohz = v.nohz_full if v.nohz_full is not None else (
        parse_cpu_list(_boot_param(v.cmdline, "nohz_full")) or frozenset())
    missing_iso = [c for c in n.cpus if c not in isolated]
    missing_nohz = [c for c in n.cpus if c not in nohz]
    found = f"loop.cpus {_cpus(n.cpus)}; isolated: {_cpus(isolated)}; nohz_full: {_cpus(nohz)}"
    if not missing_iso and not missing_nohz:
        return [Finding("cpus", True, found)]
    want = _cpus(n.cpus)
    return [Finding("cpus", False, found,
                    "on a CPU that is not isolated the scheduler puts other tasks beside the cycle, "
                    "and without nohz_full the scheduler's tick interrupts it every millisecond",
                    f"add isolcpus={want} nohz_full={want} rcu_nocbs={want} to the kernel command line")]


def other_tasks(v: SystemView, n: Needs) -> list[Finding]:
    if not n.cpus:
        return []
    cpus = set(n.cpus)
    others = [t for t in v.tasks if not t.kernel_thread and t.pid != v.self_pid
              and t.ppid != v.self_pid and t.cpus & cpus]
    if not others:
        return [Finding("other tasks", True, f"no other process may run on CPU {_cpus(cpus)}")]
    names = ", ".join(f"{t.name} ({t.pid})" for t in others[:5]) + (", ..." if len(others) > 5 else "")
    return [Finding("other tasks", False, f"{len(others)} other processes may run on CPU {_cpus(cpus)}: "
                    f"{names}", "each of them can take the cycle's CPU while the cycle sleeps and leave "
                    "its caches cold, or hold it when the cycle wakes",
                    f"isolcpus={_cpus(cpus)} on the kernel command line keeps every process off it "
                    f"(or move the ones named: taskset -apc OTHER_CPUS PID)")]


def governor(v: SystemView, n: Needs) -> list[Finding]:
    cpus = n.cpus or tuple(sorted(v.online))
    govs = {c: v.cpus[c].governor for c in cpus if c in v.cpus}
    slow = {c: g for c, g in govs.items() if g is not None and g != "performance"}
    if slow:
        found = ", ".join(f"CPU {c} {g}" for c, g in sorted(slow.items()))
        return [Finding("frequency", False, f"frequency governor {found}",
                        "a governor that lowers the clock while the cycle sleeps makes each cycle's "
                        "work slower and its length vary",
                        "cpupower frequency-set -g performance (or cpufreq.default_governor=performance "
                        "on the kernel command line)")]
    if all(g is None for g in govs.values()):
        return [Finding("frequency", True, f"no frequency scaling on CPU {_cpus(govs)} (no cpufreq)")]
    return [Finding("frequency", True, f"governor performance on CPU {_cpus(govs)}")]


def idle(v: SystemView, n: Needs) -> list[Finding]:
    cpus = n.cpus or tuple(sorted(v.online))
    if not any(v.cpus[c].idle_states for c in cpus if c in v.cpus):
        found = f"no cpuidle states (driver {v.cpuidle_driver or 'unknown'}): idle CPUs halt"
        if v.hypervisor:
            return [Finding("idle", False, found,
                            "a halted virtual CPU waits for the host to run it again when the "
                            "cycle's timer fires", "idle=poll on the kernel command line")]
        return [Finding("idle", True, found)]
    deep = sorted({(s.name, s.latency_us) for c in cpus if c in v.cpus for s in v.cpus[c].idle_states
                   if not s.disabled and s.latency_us > IDLE_EXIT_LIMIT_US}, key=lambda s: s[1])
    held = n.idle_latency_us is not None and n.idle_latency_us <= IDLE_EXIT_LIMIT_US
    if not deep:
        return [Finding("idle", True, f"no idle state on CPU {_cpus(cpus)} takes over "
                                      f"{IDLE_EXIT_LIMIT_US} us to leave")]
    states = ", ".join(f"{name} {lat} us" for name, lat in deep)
    if held:
        return [Finding("idle", True, f"idle states {states} on CPU {_cpus(cpus)}, kept out by "
                                      f"loop.idle_latency_us: {n.idle_latency_us}")]
    return [Finding("idle", False, f"idle states {states} (exit latency) enabled on CPU {_cpus(cpus)}",
                    "the cycle's CPU sleeps in them between cycles, and each wake-up waits their exit",
                    "loop.idle_latency_us: 0 (the daemon keeps the CPUs out of them while it runs)")]


def smt(v: SystemView, n: Needs) -> list[Finding]:
    busy = {}
    for c in n.cpus:
        if c not in v.cpus:
            continue
        for s in v.cpus[c].siblings:
            if s != c and s in v.online and s not in n.cpus and not (v.isolated and s in v.isolated):
                busy[c] = s
    if not n.cpus:
        return []
    if not busy:
        return [Finding("smt", True, f"no SMT sibling of CPU {_cpus(n.cpus)} in use")]
    pairs = ", ".join(f"CPU {c}'s sibling {s}" for c, s in sorted(busy.items()))
    return [Finding("smt", False, f"{pairs} runs other tasks",
                    "an SMT sibling shares the core's caches and execution units: its load slows the "
                    "cycle's work by as much as half",
                    f"take the sibling offline (echo 0 > /sys/devices/system/cpu/cpu{next(iter(busy.values()))}"
                    f"/online) or nosmt on the kernel command line")]


def _limit(value: int | None) -> str:
    return "unlimited" if value is None else str(value)


def limits(v: SystemView, n: Needs) -> list[Finding]:
    out = []
    if n.priority:
        if v.cap_eff >> CAP_SYS_NICE & 1:
            out.append(Finding("rtprio", True, "CAP_SYS_NICE (SCHED_FIFO at any priority)"))
        elif v.rtprio_limit is None or v.rtprio_limit >= n.priority:
            out.append(Finding("rtprio", True, f"RLIMIT_RTPRIO {_limit(v.rtprio_limit)} >= loop.priority "
                                               f"{n.priority}"))
        else:
            out.append(Finding("rtprio", False, f"RLIMIT_RTPRIO {v.rtprio_limit} < loop.priority "
                               f"{n.priority} and no CAP_SYS_NICE",
                               "the cycle cannot take SCHED_FIFO and runs at the default policy, behind "
                               "every other task", "LimitRTPRIO=99 in the unit (systemd/arrowd.service)"))
    if n.lock_memory:
        if v.cap_eff >> CAP_IPC_LOCK & 1:
            out.append(Finding("memlock", True, "CAP_IPC_LOCK (mlockall of any size)"))
        elif v.memlock_limit is None:
            out.append(Finding("memlock", True, "RLIMIT_MEMLOCK unlimited"))
        else:
            out.append(Finding("memlock", False, f"RLIMIT_MEMLOCK {v.memlock_limit} bytes and no "
                               "CAP_IPC_LOCK", "mlockall fails and a page fault can stall the cycle",
                               "LimitMEMLOCK=infinity in the unit (systemd/arrowd.service)"))
    return out


def can(v: SystemView, n: Needs) -> list[Finding]:
    if not n.can:
        return [Finding("can", None, "no SocketCAN bus in the configuration")]
    out = []
    for name, frames in n.can:
        net = v.net.get(name)
        if net is None:
            out.append(Finding(f"{name}", False, "no such network interface",
                               "the daemon cannot open the bus", f"bring {name} up (arrow-can@{name}.service, "
                               "docs/install.md)"))
            continue
        need = TX_QUEUE_CYCLES * frames
        if net.tx_queue_len is not None and net.tx_queue_len < need:
            out.append(Finding(f"{name} queue", False, f"txqueuelen {net.tx_queue_len}, {frames} frames "
                               f"sent per cycle", f"a queue shorter than {TX_QUEUE_CYCLES} cycles of frames "
                               "drops frames (ENOBUFS) as soon as the wire falls a cycle behind",
                               f"ip link set {name} txqueuelen {max(need, 128)}"))
        else:
            out.append(Finding(f"{name} queue", True, f"txqueuelen {_limit(net.tx_queue_len)}, {frames} "
                                                      "frames sent per cycle"))
        if not net.irqs:
            out.append(Finding(f"{name} interrupts", None, "no interrupt of its own (a virtual or USB "
                                                           "interface)"))
            continue
        wrong = {i: v.irq_affinity.get(i) for i in net.irqs
                 if n.cpus and not (v.irq_affinity.get(i) or frozenset()) <= set(n.cpus)}
        found = ", ".join(f"IRQ {i} on CPU {_cpus(v.irq_affinity.get(i) or ())}" for i in net.irqs)
        if wrong:
            irq = next(iter(wrong))
            out.append(Finding(f"{name} interrupts", False, found,
                               "the bus's frames are taken in on another CPU and each wake-up crosses "
                               "CPUs, behind whatever runs there",
                               f"echo {_cpus(n.cpus)} > /proc/irq/{irq}/smp_affinity_list (and keep "
                               "irqbalance off it: IRQBALANCE_BANNED_CPULIST)"))
        else:
            out.append(Finding(f"{name} interrupts", True if n.cpus else None, found))
    return out


def _unit_values(text: str) -> dict[str, str]:
    values: dict[str, str] = {}
    for line in text.splitlines():
        key, eq, value = line.strip().partition("=")
        if eq and not key.startswith(("#", ";")):
            key = key.strip()
            values[key] = (values.get(key, "") + " " + value.strip()).strip() \
                if key == "AmbientCapabilities" else value.strip()
    return values


def service(v: SystemView, n: Needs) -> list[Finding]:
    started = v.environ.get("INVOCATION_ID")
    if v.unit_path is not None:
        values = _unit_values(v.unit_text)
        lacking = [f"{k}={' '.join(words)}" for k, words in UNIT_SETTINGS.items()
                   if not all(w in values.get(k, "").split() for w in words)]
        if lacking:
            return [Finding("service", False, f"{v.unit_path} lacks {', '.join(lacking)}",
                            "the service starts without the rights the cycle's real-time settings need",
                            f"add {' '.join(lacking)} to its [Service] section (as systemd/arrowd.service)")]
        now = f"started by systemd (invocation {started[:8]})" if started else "not started by systemd now"
        return [Finding("service", True, f"{v.unit_path} carries the real-time settings; {now}")]
    if started:
        return [Finding("service", True, f"started by systemd (invocation {started[:8]})")]
    return [Finding("service", False, "not started by systemd and no arrowd.service installed",
                    "started by hand, the daemon has the limits of the shell that started it",
                    "install systemd/arrowd.service (docs/install.md, \"Running as a service\")")]


#: every check, in the report's order
CHECKS = (kernel, machine, isolation, other_tasks, smt, governor, idle, limits, can, service)


def run_checks(v: SystemView, n: Needs) -> list[Finding]:
    return [f for check in CHECKS for f in check(v, n)]
