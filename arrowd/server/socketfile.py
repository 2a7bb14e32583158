"""The command socket's file: its path made ready, bound with its permissions, removed at the end.

The socket file is the first gate of access (``arrowd.server.access``): it is created with the
configured ``mode`` (never world-writable) and ``group``, atomically (bound under a temporary name,
given its mode and group, then renamed), so that no client ever sees it with other permissions.
A stale socket of this daemon's user is removed; a live one (another server answers), a regular
file, a symlink or another user's socket is refused.
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import stat
from pathlib import Path

from arrowd.server.access import group_name

log = logging.getLogger("arrowd.server")


def check_mode(mode: int) -> None:
    """Refuse (ValueError) what is not a permission mode, or one that lets anybody connect."""
    if not 0 <= mode <= 0o777:
        raise ValueError(f"socket mode {mode:o} is not a permission mode (0000-0777)")
    if mode & 0o002:
        raise ValueError(f"socket mode {mode:04o} would make the command socket world-writable "
                         f"(anybody could move the robot); refused")


def check_path(path: Path) -> None:
    """Make way for the socket: create its directory, remove a stale socket of ours; refuse
    (OSError) a live one, a regular file, a symlink or another user's socket."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() or path.is_symlink():
        st = path.lstat()
        if not stat.S_ISSOCK(st.st_mode):
            raise OSError(errno.EEXIST, f"{path} exists and is not a socket; not removing it")
        if st.st_uid != os.geteuid():
            raise OSError(errno.EEXIST, f"{path} is a socket of uid {st.st_uid}, not of this "
                                        f"daemon (uid {os.geteuid()}); not removing it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(str(path))
        except OSError:
            log.info("removing stale socket %s", path)
            path.unlink()
        else:
            raise OSError(errno.EADDRINUSE, f"{path}: another server is listening there")
        finally:
            probe.close()


def bind(path: Path, mode: int, group: int | None,
         backlog: int) -> tuple[socket.socket, tuple[int, int]]:
    """A non-blocking listening socket at ``path`` with ``mode`` and ``group`` (None: the
    process's), and the file's (device, inode) for :func:`unlink_own`."""
    check_path(path)
    # bound under a temporary name, given its mode and group, then renamed: no client ever
    # sees the socket with other permissions than the configured ones
    tmp = path.with_name(f".{path.name}.{os.getpid()}.new")
    if tmp.exists() or tmp.is_symlink():
        tmp.unlink()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        old = os.umask(0o777)
        try:
            sock.bind(str(tmp))
        finally:
            os.umask(old)
        if group is not None:
            try:
                os.chown(tmp, -1, group)
            except OSError as exc:
                raise OSError(exc.errno, f"cannot give {path} to group {group_name(group)} "
                                         f"(daemon.socket_group): {exc.strerror}") from None
        os.chmod(tmp, mode)
        os.rename(tmp, path)
        sock.listen(backlog)
    except BaseException:
        sock.close()
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    st = path.stat()
    sock.setblocking(False)
    return sock, (st.st_dev, st.st_ino)


def unlink_own(path: Path, inode: tuple[int, int] | None) -> None:
    """Remove ``path`` if it is still the socket file we bound (not one a successor made)."""
    try:
        st = path.lstat()
        if (st.st_dev, st.st_ino) == inode:
            path.unlink()
    except OSError:
        pass
