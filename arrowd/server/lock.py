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
"""

from __future__ import annotations

import errno
import fcntl
import os
import stat
from multiprocessing import reduction
from pathlib import Path

from arrowd.errors import ArrowdError


class CellLocked(ArrowdError):
    """Another daemon holds the cell's lock."""


def lock_path_for(socket_path: str | os.PathLike) -> Path:
    p = Path(socket_path)
    return p.with_name(p.name + ".lock")


def _alive(pid: int) -> bool:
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
        state = "" if _alive(pid) else ", no longer running"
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
