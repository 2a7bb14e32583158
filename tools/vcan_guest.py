"""A Linux guest with SocketCAN for machines whose kernel has none (docs/testing.md, "The vcan
tier").

The guest needs no disk image: Debian's kernel (``linux-image-amd64``) boots under QEMU
(``qemu-system-x86``, software emulation: ``-accel tcg -cpu max``) with an initramfs built here, at
run time, from ``busybox-static`` and the kernel's own modules (virtio, 9p, overlay).  The init
mounts this machine's ``/`` read-only over 9p under an overlay whose upper layer is a tmpfs and
switches into it, so the guest has this machine's Python, venv and checkout as they are and writes
nothing back; a second, writable 9p share (the results directory) carries files out.  Files read
over 9p cost a round trip through the emulated machine per lookup (a process importing numpy,
scipy and numba spends most of its start there), so the files a caller names (``preload``: e.g.
:func:`python_files`, what a Python program imports) also travel in the initramfs, as a layer of the
overlay above 9p: the same paths, read from memory, anything not named still from 9p.  There the
run script loads ``vcan`` and ``can_raw``, brings ``vcan0`` up, runs the command as root in the
current directory and powers off; QEMU then exits.

Use::

    python tools/vcan_guest.py [--results DIR] [--timeout S] -- COMMAND [ARG...]

prints the command's output (the guest's console) and exits with its exit code.  The tests' vcan
tier (``tests/vcan/``) boots it once for the whole tier.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import selectors
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

#: modules the initramfs loads, in dependency order (``kernel/`` relative paths without ``.ko``)
INITRAMFS_MODULES = (
    "drivers/virtio/virtio_ring", "drivers/virtio/virtio", "drivers/virtio/virtio_pci_legacy_dev",
    "drivers/virtio/virtio_pci_modern_dev", "drivers/virtio/virtio_pci", "fs/netfs/netfs",
    "fs/fscache/fscache", "net/9p/9pnet", "net/9p/9pnet_virtio", "fs/9p/9p", "fs/overlayfs/overlay",
)
QEMU = "qemu-system-x86_64"
BUSYBOX = "/bin/busybox"
#: what apt-get installs for the guest (.ci/run)
DEBIAN_PACKAGES = ("qemu-system-x86", "linux-image-amd64", "busybox-static", "can-utils")
#: environment passed on into the guest (the rest is the run script's own)
PASS_ENV = ("PYTHONPATH", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "NUMBA_CACHE_DIR", "NUMBA_DISABLE_JIT",
            "ARROW_VCAN_RESULTS", "PYTEST_ADDOPTS", "TERM")

INIT = r"""#!/bin/busybox sh
/bin/busybox mkdir -p /bin /sbin /proc /sys /dev /lower /upper /newroot
/bin/busybox --install -s /bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
for m in $(cat /modules.list); do insmod "/modules/$m.ko" || echo "vcan-guest: insmod $m failed"; done
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144,cache=loose host /lower || exec sh
mount -t tmpfs -o size=75% upper /upper
mkdir -p /upper/up /upper/work /preload
mount -t overlay overlay -o lowerdir=/preload:/lower,upperdir=/upper/up,workdir=/upper/work /newroot || exec sh
mkdir -p "/newroot$RESULTS" /newroot/arrow-vcan
mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 results "/newroot$RESULTS" || exec sh
cp /run.sh /newroot/arrow-vcan/run.sh
mount --move /proc /newroot/proc
mount --move /sys /newroot/sys
mount --move /dev /newroot/dev
exec chroot /newroot /bin/sh /arrow-vcan/run.sh
"""

RUN = r"""set +e
mount -t tmpfs tmpfs /run
mkdir -p /dev/shm /dev/pts
mount -t tmpfs tmpfs /dev/shm
mount -t devpts devpts /dev/pts
cut -d' ' -f1 /proc/uptime > "$RESULTS/booted_s"
ip link set lo up
modprobe vcan && modprobe can_raw
ip link add dev vcan0 type vcan && ip link set vcan0 mtu 16 && ip link set vcan0 up
export HOME=/root PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export OPENBLAS_CORETYPE=Haswell ARROW_VCAN_GUEST=1
{env}
cd {cwd}
echo "vcan-guest: up after $(cat "$RESULTS/booted_s") s: $(uname -r), $(nproc) CPUs"
{command}
echo $? > "$RESULTS/exit_code"
cut -d' ' -f1 /proc/uptime > "$RESULTS/ended_s"
sync
echo o > /proc/sysrq-trigger
sleep 30
"""


def kernel_version() -> str | None:
    """The newest installed kernel under /boot whose modules include SocketCAN and vcan."""
    found = []
    for path in glob.glob("/boot/vmlinuz-*"):
        ver = path[len("/boot/vmlinuz-"):]
        mods = Path("/lib/modules") / ver / "kernel"
        if (mods / "net/can/can-raw.ko").exists() and (mods / "drivers/net/can/vcan.ko").exists():
            found.append(ver)
    if not found:
        return None
    return max(found, key=lambda v: [int(x) if x.isdigit() else 0 for x in re.split(r"[.-]", v)])


def problem() -> str | None:
    """Why the guest cannot boot here (which package is missing), or None when it can."""
    missing = []
    if not shutil.which(QEMU):
        missing.append("qemu-system-x86")
    if kernel_version() is None:
        missing.append("linux-image-amd64 (a /boot/vmlinuz-* with can-raw.ko and vcan.ko)")
    if not os.path.exists(BUSYBOX) or "static" not in _file_kind(BUSYBOX):
        missing.append("busybox-static")
    if missing:
        return ("no Linux guest for SocketCAN: missing " + ", ".join(missing)
                + " (as root: apt-get install -y " + " ".join(DEBIAN_PACKAGES) + ")")
    ver = kernel_version()
    for m in INITRAMFS_MODULES:
        if not (Path("/lib/modules") / ver / "kernel" / f"{m}.ko").exists():
            return f"kernel {ver} lacks the module {m}.ko the guest's initramfs needs"
    return None


def _file_kind(path: str) -> str:
    """'static' for a statically linked ELF (no PT_INTERP program header), else 'dynamic'."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return ""
    return "dynamic" if b"/lib64/ld-linux" in head or b"/lib/ld-linux" in head else "static"


#: what :func:`python_files` runs: the modules imported with an audit hook that notes every file
#: opened, then the files mapped (the interpreter, shared libraries, extension modules)
_LIST_FILES = r"""
import json, sys
opened = set()
sys.addaudithook(lambda event, args: opened.add(args[0]) if event == "open" and isinstance(args[0], str) else None)
import importlib
for name in sys.argv[3:]:
    importlib.import_module(name)
exec(sys.argv[2])
with open("/proc/self/maps") as maps:
    mapped = {line.split(None, 5)[5].strip() for line in maps if len(line.split(None, 5)) == 6}
with open(sys.argv[1], "w") as out:
    json.dump(sorted(p for p in opened | mapped if p.startswith("/")), out)
"""


def python_files(python: str, modules: list[str], *, then: str = "", env: dict | None = None,
                 exclude: tuple[str, ...] = ()) -> list[str]:
    """The files ``python`` reads to import ``modules`` and run the code ``then`` (sources,
    bytecode, extension modules, data, the interpreter and its shared libraries), for :func:`run`'s
    ``preload``; none under ``exclude``.

    :raises RuntimeError: the imports failed (with their error output).
    """
    with tempfile.NamedTemporaryFile("r", suffix=".json") as out:
        r = subprocess.run([python, "-c", _LIST_FILES, out.name, then, *modules], capture_output=True, text=True,
                           env=env)
        if r.returncode != 0:
            raise RuntimeError(f"listing the files of {modules}: {r.stderr.strip()[-2000:]}")
        paths = json.load(out)
    keep = set()
    exclude = tuple(os.path.realpath(e) for e in exclude) + ("/proc", "/sys", "/dev", out.name)
    for path in paths:
        # canonical: a directory in the preload layer must never hide a symbolic link of 9p's
        path = os.path.realpath(path)
        if any(path == e or path.startswith(e.rstrip("/") + "/") for e in exclude):
            continue
        if os.path.isfile(path):
            keep.add(path)
    return sorted(keep)


def _cpio_entry(f, name: str, st: os.stat_result, data: bytes = b"") -> None:
    """One newc header and name, then ``data`` (each padded to 4 bytes; one link each, so the
    inode numbers do not matter)."""
    fields = (0, st.st_mode, 0, 0, 1, int(st.st_mtime), len(data), 0, 0, 0, 0, len(name) + 1, 0)
    head = b"070701" + b"".join(b"%08X" % v for v in fields) + name.encode() + b"\0"
    f.write(head + b"\0" * (-len(head) % 4))
    f.write(data + b"\0" * (-len(data) % 4))


def write_preload(f, paths: list[str], root: str = "preload") -> int:
    """Append to ``f`` a newc archive with each of ``paths`` (regular files, canonical paths) under
    ``root``/, their directories first; bytes of file data written."""
    dirs: set[str] = set()
    total = 0
    _cpio_entry(f, root, os.stat("/"))
    for path in sorted(set(paths)):
        try:
            st = os.stat(path)
            if not stat.S_ISREG(st.st_mode):
                continue
            with open(path, "rb") as src:
                data = src.read()
        except OSError:
            continue
        parts = Path(path).parts[1:]
        for k in range(1, len(parts)):
            d = "/" + "/".join(parts[:k])
            if d not in dirs:
                dirs.add(d)
                _cpio_entry(f, root + d, os.stat(d))
        _cpio_entry(f, root + path, st, data)
        total += len(data)
    _cpio_entry(f, "TRAILER!!!", os.stat_result((0,) * 10))
    return total


def build_initramfs(workdir: Path, run_script: str, results: Path, preload: list[str] = ()) -> Path:
    """A newc cpio archive (uncompressed) with busybox, the modules and the two scripts, followed by
    one with the ``preload`` files under /preload (the kernel unpacks both)."""
    ver = kernel_version()
    root = workdir / "initramfs"
    (root / "bin").mkdir(parents=True, exist_ok=True)
    (root / "modules").mkdir(exist_ok=True)
    shutil.copy2(BUSYBOX, root / "bin" / "busybox")
    names = []
    for m in INITRAMFS_MODULES:
        name = Path(m).name
        shutil.copy2(Path("/lib/modules") / ver / "kernel" / f"{m}.ko", root / "modules" / f"{name}.ko")
        names.append(name)
    (root / "modules.list").write_text("\n".join(names) + "\n")
    init = INIT.replace("$RESULTS", str(results))
    (root / "init").write_text(init)
    (root / "init").chmod(0o755)
    (root / "run.sh").write_text(run_script)
    out = workdir / "initramfs.cpio"
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    with open(out, "wb") as f:
        subprocess.run([BUSYBOX, "cpio", "-o", "-H", "newc"], input="\n".join(files).encode(), cwd=root,
                       stdout=f, stderr=subprocess.DEVNULL, check=True)
        if preload:
            f.seek(0, os.SEEK_END)
            f.write(b"\0" * (-f.tell() % 4))
            write_preload(f, list(preload))
    return out


@dataclass
class GuestRun:
    exit_code: int | None   #: the command's exit code (None: it never finished)
    console: str            #: everything the guest printed
    wall_s: float           #: from starting QEMU to its exit
    booted_s: float | None  #: guest uptime when the run script began (its boot)
    ran_s: float | None     #: guest uptime from then to the command's end


def _one_boot(argv: list[str], booted: Path, out: list[str], console_to, cancel, *, deadline: float,
              boot_deadline: float | None) -> str:
    """Run QEMU once, its console appended to ``out``: "ended" (QEMU exited), "killed" (past
    ``deadline``), "cancelled", or "no boot" (no ``booted`` file by ``boot_deadline``)."""
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        while True:
            now = time.monotonic()
            if now >= deadline:
                out.append(f"\nvcan-guest: killed after {now - t0:.0f} s\n")
                return "killed"
            if cancel is not None and cancel.is_set():
                out.append(f"\nvcan-guest: cancelled after {now - t0:.0f} s\n")
                return "cancelled"
            if boot_deadline is not None and now >= boot_deadline:
                if not booted.exists():
                    return "no boot"
                boot_deadline = None
            if not sel.select(min(deadline - now, 1.0)):
                if proc.poll() is not None:
                    return "ended"
                continue
            chunk = os.read(proc.stdout.fileno(), 65536)
            if not chunk:
                return "ended"
            text = chunk.decode(errors="replace")
            out.append(text)
            if console_to is not None:
                console_to.write(text)
                console_to.flush()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


#: kernel command line: the serial console, quiet, power off when init ends; no crypto self-tests
#: at boot (nothing in the guest uses the kernel's crypto, and under emulation a self-test's
#: thread can hang the boot with a soft lockup)
KERNEL_ARGS = "console=ttyS0 quiet loglevel=3 panic=-1 cryptomgr.notests"


def run(command: str, results: Path, *, cwd: str | None = None, timeout_s: float = 900.0,
        memory_mb: int = 4096, cpus: int | None = None, env: dict | None = None,
        console_to=None, preload: list[str] = (), cancel=None, boot_timeout_s: float = 180.0,
        boot_attempts: int = 2) -> GuestRun:
    """Boot the guest, run ``command`` (a shell command line) there as root in ``cwd`` with
    ``vcan0`` up, power off.  ``results`` (created) is shared writable at the same path.
    ``preload``: files the guest reads from memory instead of 9p (:func:`python_files`); they must
    not change meanwhile (the guest would see them as they were).  ``cancel`` (a
    ``threading.Event``): once set, QEMU is killed and the run ends as unfinished.

    A guest whose run script has not begun ``boot_timeout_s`` after QEMU started (an emulated boot
    that hung) is killed and booted again, up to ``boot_attempts`` boots in all; ``timeout_s``
    bounds the whole run, every boot included.

    :raises RuntimeError: the guest cannot boot here (:func:`problem`).
    """
    why = problem()
    if why:
        raise RuntimeError(why)
    results = Path(results).absolute()
    results.mkdir(parents=True, exist_ok=True)
    for name in ("booted_s", "ended_s", "exit_code"):
        (results / name).unlink(missing_ok=True)
    env = dict((k, os.environ[k]) for k in PASS_ENV if k in os.environ) | dict(env or {})
    exports = "\n".join(f"export {k}={shlex.quote(v)}" for k, v in env.items())
    script = RUN.format(env=exports, cwd=shlex.quote(cwd or os.getcwd()), command=command).replace(
        "$RESULTS", shlex.quote(str(results)))
    ver = kernel_version()
    cpus = cpus or min(os.cpu_count() or 1, 4)
    with tempfile.TemporaryDirectory(prefix="vcan-guest-") as tmp:
        initrd = build_initramfs(Path(tmp), script, results, preload)
        argv = [QEMU, "-accel", "tcg,thread=multi", "-cpu", "max", "-smp", str(cpus), "-m", str(memory_mb),
                "-nographic", "-no-reboot", "-nic", "none",
                "-kernel", f"/boot/vmlinuz-{ver}", "-initrd", str(initrd), "-append", KERNEL_ARGS,
                "-virtfs", "local,path=/,mount_tag=host,security_model=none,readonly=on,multidevs=remap",
                "-virtfs", f"local,path={results},mount_tag=results,security_model=none,multidevs=remap"]
        t0 = time.monotonic()
        out: list[str] = []
        for attempt in range(1, boot_attempts + 1):
            ended = _one_boot(argv, results / "booted_s", out, console_to, cancel, deadline=t0 + timeout_s,
                              boot_deadline=(time.monotonic() + boot_timeout_s if attempt < boot_attempts
                                             else None))
            if ended != "no boot":
                break
            note = (f"\nvcan-guest: the guest did not boot within {boot_timeout_s:.0f} s (boot {attempt} of "
                    f"{boot_attempts}): killed, booting again\n")
            out.append(note)
            if console_to is not None:
                console_to.write(note)
                console_to.flush()
        wall = time.monotonic() - t0

    def number(name):
        try:
            return float((results / name).read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return None

    code = number("exit_code")
    booted, ended = number("booted_s"), number("ended_s")
    return GuestRun(None if code is None else int(code), "".join(out), wall, booted,
                    None if booted is None or ended is None else ended - booted)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="vcan_guest", description=__doc__.split("\n\n")[0])
    p.add_argument("--results", default=None, help="writable directory shared with the guest "
                   "(default: a temporary one)")
    p.add_argument("--timeout", type=float, default=900.0, metavar="S")
    p.add_argument("--memory-mb", type=int, default=4096)
    p.add_argument("command", nargs=argparse.REMAINDER)
    args = p.parse_args(argv)
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        p.error("give a command after --")
    why = problem()
    if why:
        print(f"vcan_guest: {why}", file=sys.stderr)
        return 2
    results = Path(args.results) if args.results else Path(tempfile.mkdtemp(prefix="vcan-results-"))
    r = run(shlex.join(cmd), results, timeout_s=args.timeout, memory_mb=args.memory_mb,
            console_to=sys.stdout)
    print(f"vcan_guest: exit code {r.exit_code}, wall {r.wall_s:.1f} s, boot {r.booted_s} s, "
          f"command {r.ran_s} s; results in {results}", file=sys.stderr)
    return 1 if r.exit_code is None else r.exit_code


if __name__ == "__main__":
    sys.exit(main())
