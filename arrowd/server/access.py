"""Who is on the other end of the command socket, and what they may call.

The socket file itself is the first gate (mode 0660, group ``daemon.socket_group``: only that
group's members can connect).  Each connection's peer is read once from the kernel (SO_PEERCRED:
pid, uid, primary gid; SO_PEERGROUPS, or ``/proc/PID/status`` where the kernel lacks it, for the
supplementary groups).  A member of ``daemon.readonly_group`` (primary or supplementary) may call
only the methods registered read-only (``status``, ``subscribe``, ``unsubscribe``,
``get_estimates``); everything else is refused with -32006 naming the group.
"""

from __future__ import annotations

import grp
import socket
import struct
from dataclasses import dataclass

SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)   # Linux >= 4.13; Python 3.11 lacks the name
_UCRED = struct.Struct("3i")
MAX_GROUPS = 256


@dataclass(frozen=True)
class Peer:
    """The process that connected: pid, uid, primary gid and every group it belongs to."""

    pid: int
    uid: int
    gid: int
    groups: frozenset[int]

    def __str__(self) -> str:
        return f"pid {self.pid} uid {self.uid} gid {self.gid}"


UNKNOWN_PEER = Peer(-1, -1, -1, frozenset())


def _proc_groups(pid: int) -> frozenset[int]:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("Groups:"):
                    return frozenset(int(g) for g in line.split()[1:])
    except (OSError, ValueError):
        pass
    return frozenset()


def peer_of(sock: socket.socket) -> Peer:
    """The kernel's credentials of ``sock``'s peer (UNKNOWN_PEER where it has none)."""
    try:
        pid, uid, gid = _UCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                      _UCRED.size))
    except OSError:
        return UNKNOWN_PEER
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, 4 * MAX_GROUPS)
        groups = frozenset(struct.unpack(f"{len(raw) // 4}I", raw[:len(raw) // 4 * 4]))
    except OSError:
        groups = _proc_groups(pid)
    return Peer(pid, uid, gid, groups | {gid})


def group_id(value: str | int | None, key: str) -> int | None:
    """A group given by name or number, as a gid; ``key`` names the setting in the error."""
    if value is None or value == "":
        return None
    if isinstance(value, int) or (isinstance(value, str) and value.isdigit()):
        return int(value)
    try:
        return grp.getgrnam(value).gr_gid
    except KeyError:
        raise ValueError(f"{key}: no group named {value!r} on this machine") from None


def group_name(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


@dataclass(frozen=True)
class AccessPolicy:
    """``readonly_gid``: members of that group may call read-only methods only (None: nobody is
    restricted beyond the socket file's own permissions)."""

    readonly_gid: int | None = None

    def read_only(self, peer: Peer) -> bool:
        return self.readonly_gid is not None and self.readonly_gid in peer.groups

    def refusal(self, method: str) -> str:
        return (f"{method!r} refused: this client is in the read-only group "
                f"{group_name(self.readonly_gid)!r} (daemon.readonly_group), which may call only "
                f"status, subscribe, unsubscribe and get_estimates")
