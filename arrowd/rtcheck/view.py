"""What the readiness checks look at: a :class:`SystemView`, every field read from the files of a
root directory (``/`` on the machine itself; a fixture tree in the tests), so that each check is a
pure function of it (``arrowd.rtcheck.checks``).

The files are the kernel's own: ``/proc/sys/kernel/version`` (what ``uname -v`` prints),
``/sys/kernel/realtime``, ``/sys/kernel/debug/sched/preempt``, ``/proc/cmdline``, the CPUs'
``/sys/devices/system/cpu`` (isolated, nohz_full, cpufreq, cpuidle, topology), ``/proc/cpuinfo``,
every task's ``/proc/PID/status``, ``/proc/interrupts`` and ``/proc/irq/N/smp_affinity_list``, the
network interfaces' ``/sys/class/net``, this process's ``/proc/self/{status,limits,environ}`` and
the installed systemd unit.  A file that is missing or unreadable is None (or empty): the check
that needs it says so.
"""

from __future__ import annotations

import os
import re
import resource
from dataclasses import dataclass, field
from pathlib import Path

#: where an installed ``arrowd.service`` may be, in systemd's order (the first found is the unit)
UNIT_DIRS = ("etc/systemd/system", "run/systemd/system", "usr/lib/systemd/system", "lib/systemd/system")
UNIT_NAME = "arrowd.service"


@dataclass(frozen=True)
class IdleState:
    name: str
    latency_us: int          #: the exit latency the kernel gives the state
    disabled: bool


@dataclass(frozen=True)
class CpuView:
    governor: str | None                 #: cpufreq's scaling_governor; None: no cpufreq for it
    idle_states: tuple[IdleState, ...]   #: cpuidle's states (none without a cpuidle driver)
    siblings: tuple[int, ...]            #: thread_siblings_list (itself included)


@dataclass(frozen=True)
class Task:
    pid: int
    name: str
    ppid: int
    cpus: frozenset[int]                 #: Cpus_allowed_list
    kernel_thread: bool


@dataclass(frozen=True)
class NetView:
    tx_queue_len: int | None
    irqs: tuple[int, ...]                #: the device's interrupts (msi_irqs, irq, /proc/interrupts)


@dataclass(frozen=True)
class SystemView:
    root: str
    kernel_version: str | None           #: ``uname -v``
    kernel_realtime: str | None          #: /sys/kernel/realtime ("1" on a PREEMPT_RT kernel)
    preempt_mode: str | None             #: /sys/kernel/debug/sched/preempt ("none voluntary (full)")
    cmdline: str
    isolated: frozenset[int] | None      #: /sys/devices/system/cpu/isolated
    nohz_full: frozenset[int] | None
    online: frozenset[int]
    cpus: dict[int, CpuView]
    cpuidle_driver: str | None
    hypervisor: bool                     #: /proc/cpuinfo's flags name one
    tasks: tuple[Task, ...]
    irq_names: dict[int, str]            #: /proc/interrupts: IRQ -> its line's device names
    irq_affinity: dict[int, frozenset[int]]
    net: dict[str, NetView]              #: the interfaces asked for (absent: no such interface)
    rtprio_limit: int | None             #: RLIMIT_RTPRIO, soft (None: unlimited)
    memlock_limit: int | None            #: RLIMIT_MEMLOCK, soft, bytes (None: unlimited)
    cap_eff: int                         #: this process's effective capabilities
    self_pid: int
    environ: dict[str, str] = field(default_factory=dict)   #: this process's environment
    unit_path: str | None = None         #: the installed arrowd.service (relative to root)
    unit_text: str = ""                  #: its text, with its drop-ins' after it


def parse_cpu_list(text: str | None) -> frozenset[int] | None:
    """"0-2,5" -> {0, 1, 2, 5}; None for None; flags of a boot parameter ("domain,2-3") skipped."""
    if text is None:
        return None
    cpus: set[int] = set()
    for part in text.strip().split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?(?::\d+/\d+)?", part.strip())
        if m:
            lo = int(m.group(1))
            cpus.update(range(lo, int(m.group(2) or lo) + 1))
    return frozenset(cpus)


class _Reader:
    def __init__(self, root: str):
        self.root = Path(root)

    def text(self, rel: str) -> str | None:
        try:
            return (self.root / rel).read_text()
        except (OSError, UnicodeDecodeError):
            return None

    def line(self, rel: str) -> str | None:
        t = self.text(rel)
        return None if t is None else t.strip()

    def listdir(self, rel: str) -> list[str]:
        try:
            return os.listdir(self.root / rel)
        except OSError:
            return []


def _status_fields(text: str | None) -> dict[str, str]:
    out = {}
    for line in (text or "").splitlines():
        key, _, value = line.partition(":")
        out[key.strip()] = value.strip()
    return out


def _cpu(r: _Reader, n: int) -> CpuView:
    base = f"sys/devices/system/cpu/cpu{n}"
    states = []
    for name in sorted(r.listdir(f"{base}/cpuidle"), key=lambda s: int(s[5:]) if s[5:].isdigit() else 0):
        if not name.startswith("state"):
            continue
        lat = r.line(f"{base}/cpuidle/{name}/latency")
        states.append(IdleState(r.line(f"{base}/cpuidle/{name}/name") or name,
                                int(lat) if lat and lat.isdigit() else 0,
                                r.line(f"{base}/cpuidle/{name}/disable") == "1"))
    siblings = parse_cpu_list(r.line(f"{base}/topology/thread_siblings_list")) or frozenset({n})
    return CpuView(r.line(f"{base}/cpufreq/scaling_governor"), tuple(states), tuple(sorted(siblings)))


def _tasks(r: _Reader) -> tuple[Task, ...]:
    tasks = []
    for pid in r.listdir("proc"):
        if not pid.isdigit():
            continue
        f = _status_fields(r.text(f"proc/{pid}/status"))
        if "Cpus_allowed_list" not in f:
            continue                      # gone meanwhile, or not readable
        ppid = int(f.get("PPid", "0") or 0)
        kthread = f["Kthread"] == "1" if "Kthread" in f else (pid == "2" or ppid == 2)
        tasks.append(Task(int(pid), f.get("Name", "?"), ppid,
                          parse_cpu_list(f["Cpus_allowed_list"]) or frozenset(), kthread))
    return tuple(sorted(tasks, key=lambda t: t.pid))


def _interrupts(r: _Reader) -> dict[int, str]:
    """IRQ number -> the rest of its /proc/interrupts line after the per-CPU counts."""
    out = {}
    lines = (r.text("proc/interrupts") or "").splitlines()
    ncpu = len(lines[0].split()) if lines else 0
    for line in lines[1:]:
        head, _, rest = line.partition(":")
        if head.strip().isdigit():
            out[int(head)] = " ".join(rest.split()[ncpu:])
    return out


def _net(r: _Reader, name: str, irq_names: dict[int, str]) -> NetView | None:
    base = f"sys/class/net/{name}"
    if not (r.root / base).exists():
        return None
    irqs = {int(i) for i in r.listdir(f"{base}/device/msi_irqs") if i.isdigit()}
    legacy = r.line(f"{base}/device/irq")
    if legacy and legacy.isdigit() and int(legacy) > 0:
        irqs.add(int(legacy))
    irqs.update(n for n, names in irq_names.items() if re.search(rf"(?<![\w-]){re.escape(name)}(?![\w])", names))
    q = r.line(f"{base}/tx_queue_len")
    return NetView(int(q) if q and q.isdigit() else None, tuple(sorted(irqs)))


def _limits(r: _Reader) -> tuple[int | None, int | None]:
    """(RLIMIT_RTPRIO, RLIMIT_MEMLOCK), soft, None for unlimited: this process's own (the resource
    module) on the machine itself, /proc/self/limits of a fixture tree."""
    def norm(v):
        return None if v in (resource.RLIM_INFINITY, "unlimited") else int(v)

    if str(r.root) == "/":
        return (norm(resource.getrlimit(resource.RLIMIT_RTPRIO)[0]),
                norm(resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]))
    found = {}
    for line in (r.text("proc/self/limits") or "").splitlines():
        for key in ("Max realtime priority", "Max locked memory"):
            if line.startswith(key):
                found[key] = norm(line[len(key):].split()[0])
    return found.get("Max realtime priority", 0), found.get("Max locked memory", 0)


def _unit(r: _Reader) -> tuple[str | None, str]:
    for d in UNIT_DIRS:
        text = r.text(f"{d}/{UNIT_NAME}")
        if text is not None:
            dropins = [r.text(f"{dd}/{UNIT_NAME}.d/{n}") or "" for dd in UNIT_DIRS
                       for n in sorted(r.listdir(f"{dd}/{UNIT_NAME}.d")) if n.endswith(".conf")]
            return f"/{d}/{UNIT_NAME}", "\n".join([text, *dropins])
    return None, ""


def read_view(root: str = "/", interfaces: tuple[str, ...] = ()) -> SystemView:
    """The system as the files under ``root`` show it; ``interfaces``: the network interfaces
    (the configuration's SocketCAN channels) whose queue and interrupts to read."""
    r = _Reader(root)
    online = parse_cpu_list(r.line("sys/devices/system/cpu/online")) or frozenset()
    irq_names = _interrupts(r)
    affinity = {}
    for n in irq_names:
        cpus = parse_cpu_list(r.line(f"proc/irq/{n}/smp_affinity_list"))
        if cpus is not None:
            affinity[n] = cpus
    net = {}
    for name in interfaces:
        v = _net(r, name, irq_names)
        if v is not None:
            net[name] = v
    self_status = _status_fields(r.text("proc/self/status"))
    environ = {}
    for item in (r.text("proc/self/environ") or "").split("\0"):
        key, eq, value = item.partition("=")
        if eq:
            environ[key] = value
    rtprio, memlock = _limits(r)
    unit_path, unit_text = _unit(r)
    cpuinfo = r.text("proc/cpuinfo") or ""
    return SystemView(
        root=str(root), kernel_version=r.line("proc/sys/kernel/version"),
        kernel_realtime=r.line("sys/kernel/realtime"), preempt_mode=r.line("sys/kernel/debug/sched/preempt"),
        cmdline=r.line("proc/cmdline") or "",
        isolated=parse_cpu_list(r.line("sys/devices/system/cpu/isolated")),
        nohz_full=parse_cpu_list(r.line("sys/devices/system/cpu/nohz_full")),
        online=online, cpus={n: _cpu(r, n) for n in sorted(online)},
        cpuidle_driver=r.line("sys/devices/system/cpu/cpuidle/current_driver"),
        hypervisor=bool(re.search(r"^flags\s*:.*\bhypervisor\b", cpuinfo, re.M)),
        tasks=_tasks(r), irq_names=irq_names, irq_affinity=affinity, net=net,
        rtprio_limit=rtprio, memlock_limit=memlock,
        cap_eff=int(self_status.get("CapEff", "0") or "0", 16),
        self_pid=int(self_status.get("Pid", "0") or 0), environ=environ,
        unit_path=unit_path, unit_text=unit_text)
