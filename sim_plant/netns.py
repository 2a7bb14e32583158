"""Running a soft plant across processes on python-can's ``udp_multicast`` interface, safely.

Multicast must never leave this machine, so cross-process runs happen only inside a private network
namespace made for them (``unshare -n``, then lo up and 224.0.0.0/4 routed to lo).  Used by the
cross-process tests and by the real-time benches (``bench/cycle_cost.py``, ``bench/loop_timing.py``).
"""

from __future__ import annotations

import shlex
import shutil
import socket
import subprocess

#: shell commands that make the fresh namespace's loopback carry multicast
SETUP = "ip link set lo up && ip route add 224.0.0.0/4 dev lo"


def problem() -> str | None:
    """Why a private namespace with multicast on lo cannot be used here, or None when it can."""
    if not shutil.which("unshare") or not shutil.which("ip"):
        return "unshare or ip not installed"
    r = subprocess.run(["unshare", "-n", "sh", "-c", SETUP], capture_output=True, text=True)
    if r.returncode != 0:
        return f"private network namespaces not permitted here: {r.stderr.strip()}"
    try:
        import msgpack  # noqa: F401  (python-can's udp_multicast needs it)
    except ImportError:
        return "msgpack not installed (python-can's udp_multicast needs it)"
    return None


def command(argv: list[str]) -> list[str]:
    """The command line that runs ``argv`` inside a new private namespace with multicast on lo."""
    return ["unshare", "-n", "sh", "-c", f"{SETUP}; exec {' '.join(shlex.quote(a) for a in argv)}"]


def inside_private_namespace() -> bool:
    """True when this process sees no network interface but lo (a namespace unshare -n made)."""
    try:
        return [name for _, name in socket.if_nameindex()] == ["lo"]
    except OSError:
        return False
