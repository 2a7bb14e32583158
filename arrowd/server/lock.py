"""One daemon per cell: an exclusive ``flock`` on a lock file next to the command socket.

The supervisor takes it first thing at start-up, before any shared memory, process or bus
exists; a second daemon on the same socket finds it held and stops with a message naming the
lock file and the pids that hold it, having sent nothing on any bus.  The cycle process inherits
the same open file (so the same lock): a supervisor killed with SIGKILL leaves its cycle process
holding it while that one stops the robot, and no new daemon can reset the drives under it.
The kernel releases the lock when the last holder exits, however it exits.  A clean stop removes
the file while still holding the lock; a taker checks, once it holds the lock, that the path still
names the file it locked (else it locked a removed file and tries again), so removing it never
lets two daemons in.  The file's content, the holders' pids, is only informative.

The daemon's shared-memory blocks are named after the lock too (:func:`shm_name`: the socket
path's hash, the supervisor's pid, the block's role), so that a daemon killed whole (SIGKILL to
its process group: nobody unlinks anything) leaves blocks the next daemon on the same socket can
tell as its predecessor's: holding the lock, it knows no other daemon of that socket lives, and
:func:`sweep_stale_blocks` removes them before it creates its own.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import logging
import os
import stat
from multiprocessing import reduction
from pathlib import Path

from arrowd.errors import ArrowdError

log = logging.getLogger("arrowd")

#: where POSIX shared memory lives (``multiprocessing.shared_memory``'s blocks are files here)
SHM_DIR = Path("/dev/shm")


class CellLocked(ArrowdError):
    """Another daemon holds the cell's lock."""


def lock_path_for(socket_path: str | os.PathLike) -> Path:
    p = Path(socket_path)
    return p.with_name(p.name + ".lock")


def shm_prefix(socket_path: str | os.PathLike) -> str:
    """``arrowd-<12 hex digits>``: the start of every shared-memory block name of the daemons on
    this socket (the digits: sha256 of its absolute path, short enough for any path)."""
    digest = hashlib.sha256(os.path.abspath(os.fspath(socket_path)).encode()).hexdigest()[:12]
    return f"arrowd-{digest}"


def shm_name(socket_path: str | os.PathLike, role: str, pid: int | None = None) -> str:
    """The name of the block ``role`` (``status``, ``telemetry``) of the daemon whose supervisor
    is ``pid`` (default: this process) on ``socket_path``."""
    return f"{shm_prefix(socket_path)}-{os.getpid() if pid is None else pid}-{role}"


def blocks_of(socket_path: str | os.PathLike, shm_dir: Path = SHM_DIR) -> list[str]:
    """The names of the shared-memory blocks of daemons on ``socket_path`` that exist now."""
    prefix = shm_prefix(socket_path) + "-"
    try:
        return sorted(e.name for e in os.scandir(shm_dir) if e.name.startswith(prefix))
    except FileNotFoundError:
        return []


def sweep_stale_blocks(socket_path: str | os.PathLike, shm_dir: Path = SHM_DIR) -> list[str]:
    """Remove the blocks of earlier daemons on ``socket_path`` (every block of its prefix); returns
    their names.  Call it holding the cell's lock and before creating this daemon's own: then no
    other daemon of this socket is alive (a killed supervisor's orphaned cycle process holds the
    lock too), so every such block is a dead daemon's, whatever its pid now names (this one's
    too, in a PID namespace where each start gets the same pid)."""
    removed = []
    for name in blocks_of(socket_path, shm_dir):
        try:
            os.unlink(shm_dir / name)
        except FileNotFoundError:
            continue
        except OSError as exc:
            log.warning("cannot remove the stale shared memory %s: %s", shm_dir / name, exc.strerror)
            continue
        removed.append(name)
    if removed:
        log.warning("removed the shared memory a dead daemon on %s left: %s", socket_path,
                    ", ".join(removed))
    return removed


def process_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe_holders(text: str) -> str:
    """``"1234 1240"`` (supervisor, cycle process) -> a phrase naming them and whether they run."""
    pids = [int(w) for w in text.split() if w.isdigit()]
    if not pids:
        return "pid unknown"
    names = ("supervisor", "cycle process")
    parts = []
    for i, pid in enumerate(pids[:2]):
        state = "" if process_alive(pid) else ", no longer running"
        parts.append(f"pid {pid} ({names[i]}{state})")
    return ", ".join(parts)


class CellLock:
    """``CellLock(socket_path).acquire()`` or :class:`CellLocked`; ``fd`` while held."""

    def __init__(self, socket_path: str | os.PathLike):
        self.path = lock_path_for(socket_path)
        self.fd = -1

    def acquire(self) -> "CellLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            fd = self._open()
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    holders = describe_holders(os.pread(fd, 64, 0).decode("ascii", "replace"))
                    raise CellLocked(f"another arrowd holds {self.path} ({holders}): one daemon per "
                                     f"cell; this one stops before touching any bus") from None
                mine = os.fstat(fd)
                try:
                    now = os.stat(self.path, follow_symlinks=False)
                except FileNotFoundError:
                    now = None
            except BaseException:
                os.close(fd)
                raise
            if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                self.fd = fd
                self.note(os.getpid())
                return self
            os.close(fd)            # the holder removed it as we opened it: take the new one
        raise CellLocked(f"{self.path} keeps being replaced; cannot take the lock")

    def _open(self) -> int:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise CellLocked(f"{self.path} is a symlink; refusing to use it as the lock file") from None
            raise CellLocked(f"cannot open the lock file {self.path}: {exc.strerror}") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise CellLocked(f"{self.path} is not a regular file; refusing to use it as the lock file")
        return fd

    def note(self, *pids: int) -> None:
        """Write the holders' pids into the file (supervisor first, then the cycle process)."""
        if self.fd < 0:
            return
        data = (" ".join(map(str, pids)) + "\n").encode()
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, data, 0)

    def release(self, remove: bool = True) -> None:
        """Give the lock up; ``remove``: delete the file first (while still holding it)."""
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            if remove:
                try:
                    if os.path.samestat(os.fstat(fd), os.stat(self.path, follow_symlinks=False)):
                        os.unlink(self.path)
                except OSError:
                    pass
            os.close(fd)

    @property
    def held(self) -> bool:
        return self.fd >= 0


class InheritedFd:
    """A descriptor handed to a ``multiprocessing`` spawn child as the same open file (so an
    ``flock`` on it is shared); in the child it unpickles to the descriptor number."""

    def __init__(self, fd: int):
        self.fd = fd

    def __reduce__(self):
        return _detach, (reduction.DupFd(self.fd),)


def _detach(dup) -> int:
    return dup.detach()
