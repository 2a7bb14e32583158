"""Helpers of the vcan tier: where it runs, vcan interfaces, the plant as a process.

Every wait here waits for a state with a generous upper bound (the guest runs Python about ten
times slower than this machine, with both cores busy); nothing passes or fails on a wall-clock margin.
"""

from __future__ import annotations

import errno
import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HERE_CONFIG = Path(__file__).resolve().parent
#: the whole tier in the guest (boot, a second boot if the first hangs, imports, every test): an
#: upper bound, never a margin (the tier takes 5-15 minutes beside the host's tests on 2 cores)
GUEST_TIMEOUT_S = 1500.0
#: one process's start-up in the guest (imports of numpy, scipy, canopen, numba's cache)
START_S = 180.0
#: environment of the processes a test starts
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(
    [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))

shell_quote = shlex.quote


def socketcan_problem() -> str | None:
    """Why this kernel cannot open a raw CAN socket, or None."""
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return "this Python has no AF_CAN"
    try:
        socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return "this kernel has no SocketCAN (AF_CAN not supported)"
        return f"cannot open a CAN socket: {exc}"
    return None


def may_create_interfaces() -> str | None:
    """Why the suite may not create vcan interfaces here, or None."""
    if not shutil.which("ip"):
        return "no ip command (iproute2)"
    name = f"avprobe{os.getpid() % 10000}"
    r = subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot create a vcan interface: {r.stderr.strip()}"
    subprocess.run(["ip", "link", "delete", name], capture_output=True)
    return None


def mode() -> tuple[str, str]:
    """(native | guest | skip, why)."""
    forced = os.environ.get("ARROW_VCAN", "")
    if forced == "skip":
        return "skip", "ARROW_VCAN=skip"
    native = socketcan_problem() or may_create_interfaces()
    if native is None and forced != "guest":
        return "native", "this kernel has SocketCAN and vcan"
    if forced == "native":
        return "skip", f"ARROW_VCAN=native but {native}"
    sys.path.insert(0, str(ROOT / "tools"))
    import vcan_guest

    guest = vcan_guest.problem()
    if guest is None:
        return "guest", f"{native}: in the Linux guest"
    return "skip", f"{native}; {guest}"


def kernels_for_guest(ready: Path) -> dict:
    """The guest loads the numba kernels from this checkout's own cache (beside the sources, seen
    through 9p with their mtimes): the suite compiles them for a generic x86-64 CPU
    (``NUMBA_CPU_NAME``, tests/conftest.py), since LLVM names the emulated CPU differently and
    numba would compile all again there at a tenth of the speed.  Returns at once with the
    environment the guest's processes need; ``ready`` appears when the kernels are compiled (the
    run's one compilation under xdist, else one started here, while the guest boots), and the
    guest's first vcan test waits for it (:func:`wait_for_kernels`)."""
    import threading

    import kernelwarm

    shared = os.environ.get(kernelwarm.SHARED_ENV)
    compiled = Path(shared) / kernelwarm.KERNELS_READY if shared else ready.with_name("kernels-compiled")
    if not shared:
        kernelwarm.start(compiled, ENV)

    def relay():
        why = kernelwarm.wait(compiled, 900.0)
        tmp = ready.with_suffix(".tmp")
        tmp.write_text("ok" if why is None else why)
        tmp.replace(ready)

    ready.unlink(missing_ok=True)
    threading.Thread(target=relay, name="vcan-kernels", daemon=True).start()
    return {"NUMBA_CPU_NAME": os.environ.get("NUMBA_CPU_NAME", "generic"), READY_ENV: str(ready)}


#: what the tier's processes import in the guest (pytest and the tests, arrow-sim, arrowd and its
#: cycle process): their files are preloaded into it (:func:`guest_preload`)
GUEST_IMPORTS = ("pytest", "numpy", "scipy.interpolate", "numba", "yaml", "can", "can.interfaces.socketcan",
                 "can.interfaces.virtual", "canopen", "cmath", "arrowd.daemon", "arrowd.supervisor",
                 "arrowd.loop.process", "arrowd.control.kernels", "arrowd.model.kernels", "arrowd.trajectory.stream",
                 "arrowd.trajectory.plan", "arrowd.config.checks", "arrowd.server.client", "arrowd.telemetry",
                 "sim_plant.cli", "sim_plant.plant", "sim_plant.kernels", "drivers.batchio")
#: numba's code generation for the CPU, which loading a cached kernel sets up
_NUMBA_TARGET = ("from numba.core.registry import cpu_target; cpu_target.target_context.refresh(); "
                 "cpu_target.typing_context.refresh()")


def guest_preload() -> list[str]:
    """The files the guest's processes import, read once here (``vcan_guest.run``'s ``preload``):
    everything but this checkout's own packages, whose sources numba's cache knows by their
    mtime to the nanosecond (the initramfs keeps whole seconds: numba would compile again)."""
    sys.path.insert(0, str(ROOT / "tools"))
    import vcan_guest

    return vcan_guest.python_files(sys.executable, list(GUEST_IMPORTS), then=_NUMBA_TARGET, env=ENV,
                                   exclude=tuple(str(ROOT / d) for d in ("arrowd", "drivers", "sim_plant",
                                                                          "tests", "tools", "config", "bench")))


#: the file that says the kernels are compiled (set for the guest's processes)
READY_ENV = "ARROW_VCAN_KERNELS_READY"


def wait_for_kernels(timeout_s: float = 600.0) -> str | None:
    """In the guest: wait until the host has compiled the kernels; None, or why that failed."""
    import kernelwarm

    path = os.environ.get(READY_ENV)
    return None if not path else kernelwarm.wait(Path(path), timeout_s)


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


def link(name: str) -> dict | None:
    """``ip -details -json link show NAME`` as a dict, or None when there is no such interface."""
    r = ip("-details", "-json", "link", "show", name, check=False)
    if r.returncode != 0:
        return None
    return json.loads(r.stdout)[0]


@contextmanager
def vcan_interface(name: str, mtu: int = 16):
    """A vcan interface ``name`` with ``mtu`` (16 classic, 72 CAN FD), up; created if missing
    (and then deleted), its MTU restored if it existed."""
    existed = link(name) is not None
    old_mtu = link(name)["mtu"] if existed else None
    if not existed:
        ip("link", "add", "dev", name, "type", "vcan")
    ip("link", "set", name, "down")
    ip("link", "set", name, "mtu", str(mtu))
    ip("link", "set", name, "up")
    try:
        yield name
    finally:
        if existed:
            ip("link", "set", name, "up", check=False)
            ip("link", "set", name, "mtu", str(old_mtu), check=False)
        else:
            ip("link", "delete", name, check=False)


class Proc:
    """A child process whose stderr is collected by a thread (so it never blocks on a full pipe)."""

    def __init__(self, argv: list[str], **kw):
        import threading

        self.argv = argv
        self.p = subprocess.Popen(argv, cwd=kw.pop("cwd", ROOT), env=kw.pop("env", ENV), stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, **kw)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout_s: float = START_S) -> str:
        """The first output line containing ``text``; raises with the output so far if the process
        ends or ``timeout_s`` passes first."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for ln in list(self.lines):
                if text in ln:
                    return ln
            if self.p.poll() is not None:
                self._t.join(5)
                for ln in self.lines:
                    if text in ln:
                        return ln
                raise AssertionError(f"{self.argv[:4]} exited ({self.p.returncode}) before {text!r}:\n"
                                     + self.output())
            time.sleep(0.05)
        raise AssertionError(f"no {text!r} from {self.argv[:4]} within {timeout_s:.0f} s:\n" + self.output())

    def output(self) -> str:
        return "\n".join(self.lines[-80:])

    def stop(self, timeout_s: float = 60.0) -> int:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._t.join(5)
        return self.p.returncode


def arrow_sim(config: str | Path, channel: str, *extra: str, wait: bool = True) -> Proc:
    """``arrow-sim --config CONFIG --interface socketcan --channel CHANNEL --lockstep``, up (its
    drives listening) when this returns (``wait``)."""
    p = Proc([sys.executable, "-m", "sim_plant.cli", "--config", str(config), "--interface", "socketcan",
              "--channel", channel, "--lockstep", *extra])
    if wait:
        p.wait_for("drives on socketcan")
    return p


class Cell:
    """arrowd and arrow-sim as two lockstep processes on vcan0 (``tests/vcan/cell.yaml``), started
    together without waiting (:meth:`wait_up` waits): the vcan tier starts it before its other
    tests, which run on other interfaces meanwhile, since each process takes a minute or more to
    start in the guest."""

    CONFIG = HERE_CONFIG / "cell.yaml"
    CHANNEL = "vcan0"

    def __init__(self, tmp: Path):
        from contextlib import ExitStack

        self.tmp = tmp
        self.sock = tmp / "arrowd.sock"
        self._stack = ExitStack()
        self._stack.enter_context(vcan_interface(self.CHANNEL, 16))
        # both at once: arrowd's NMT reset may come before the plant is up, whose drives then
        # announce themselves with their power-on boot-up, as real drives do
        self.sim = arrow_sim(self.CONFIG, self.CHANNEL, wait=False)
        # in the cell's directory: its runs_dir (``runs``) is there, where the recordings go
        self.daemon = Proc([sys.executable, "-m", "arrowd.daemon", "--config", str(self.CONFIG),
                            "--socket", str(self.sock)], cwd=tmp)
        self.client = None
        self._stopped = False

    def wait_up(self, timeout_s: float = 2 * START_S):
        """The client of the daemon, once the plant is up and the daemon serves."""
        if self.client is None:
            self.sim.wait_for("drives on socketcan", timeout_s)
            self.daemon.wait_for("serving on", timeout_s)
            from arrowd.server.client import Client

            self.client = Client(str(self.sock), timeout=600.0)
        return self.client

    def stop(self) -> None:
        """Both processes ended (SIGTERM), the interface gone; safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        try:
            if self.client is not None:
                self.client.close()
            self.daemon.stop(120)
            self.sim.stop(60)
        finally:
            self._stack.close()


def write_summary(tr, tier: dict) -> None:
    """The vcan tier's line in pytest's summary: its counts and where it ran (the guest's times);
    ``tier`` as tests/vcan/conftest.py keeps it (under xdist, the first worker's ``tier.json``, which
    the controller reads in tests/conftest.py)."""
    ids = set(tier["nodeids"])
    counts: dict = {}
    for outcome in ("passed", "failed", "skipped", "error"):
        counts[outcome] = sum(1 for r in tr.stats.get(outcome, []) if getattr(r, "nodeid", None) in ids
                              and getattr(r, "when", "call") in ("call", "setup"))
    line = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
    m = tier["mode"]
    if m == "guest" and "wall_s" in tier:
        boot = tier.get("booted_s")
        ran = tier.get("ran_s")
        line += (f" in the Linux guest: {tier['wall_s']:.1f} s of wall time (boot "
                 f"{boot if boot is not None else '?'} s, tests {f'{ran:.1f}' if ran else '?'} s; the numba "
                 f"kernels it loads, compiled here: {tier.get('kernels')})")
    elif m == "guest":
        line += " (the guest was not booted)"
    elif m == "native":
        line += " natively (this kernel's SocketCAN)"
    else:
        line += f" ({tier['reason']})"
    tr.write_sep("-", "vcan tier")
    tr.write_line(f"vcan tier: {line}")
