"""What a SocketCAN interface says about itself (``ip -details -json link show NAME``): its kind, state,
MTU and bit timing, and how that compares with a bus's settings.

``arrowd --check`` plans the bus load with the bit rates the link really has where it has them (a
real CAN controller) and warns where they differ from the configuration; a ``vcan`` has no wire and
no bit timing, so the configured rates stay.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from typing import Callable

from drivers.canframe import CANFD_MTU
from drivers.settings import BusSettings


@dataclass(frozen=True)
class LinkInfo:
    name: str
    kind: str                       #: "can", "vcan", ... (linkinfo.info_kind)
    up: bool
    mtu: int
    bitrate: int | None             #: bittiming.bitrate (None: no bit timing, e.g. vcan)
    data_bitrate: int | None        #: data_bittiming.bitrate (CAN FD)
    fd: bool                        #: ctrlmode has FD (a can link) or the MTU is 72 (vcan)
    state: str | None               #: ERROR-ACTIVE, ERROR-WARNING, ERROR-PASSIVE, BUS-OFF, ...


def parse_link(text: str) -> LinkInfo:
    """The :class:`LinkInfo` of ``ip -details -json link show NAME``'s output.

    :raises ValueError: not that command's JSON.
    """
    try:
        entry = json.loads(text)[0]
        name = entry["ifname"]
    except (ValueError, LookupError, TypeError) as exc:
        raise ValueError(f"not the JSON of `ip -details -json link show`: {exc}") from None
    info = entry.get("linkinfo") or {}
    data = info.get("info_data") or {}
    mtu = int(entry.get("mtu", 0))
    kind = info.get("info_kind", entry.get("link_type", "?"))
    ctrl = data.get("ctrlmode") or []
    return LinkInfo(
        name=name, kind=kind, up="UP" in (entry.get("flags") or []), mtu=mtu,
        bitrate=(data.get("bittiming") or {}).get("bitrate"),
        data_bitrate=(data.get("data_bittiming") or {}).get("bitrate"),
        fd=("FD" in ctrl) if kind == "can" else mtu == CANFD_MTU, state=data.get("state"))


def read_link(name: str, run: Callable = subprocess.run) -> LinkInfo | str:
    """The interface ``name`` as ``ip`` reports it, or why it cannot be read (a sentence)."""
    if run is subprocess.run and not shutil.which("ip"):
        return "the ip command (iproute2) is not installed"
    r = run(["ip", "-details", "-json", "link", "show", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"no network interface {name!r} ({(r.stderr or '').strip() or 'ip failed'})"
    try:
        return parse_link(r.stdout)
    except ValueError as exc:
        return str(exc)


def compare(bus: BusSettings, link: LinkInfo) -> list[str]:
    """Where the link differs from the bus's settings, one warning each (empty: they agree)."""
    out = []
    where = f"bus {bus.name!r} ({link.name})"
    if not link.up:
        out.append(f"{where}: the interface is down")
    if link.bitrate is not None and link.bitrate != bus.bitrate:
        out.append(f"{where}: the link runs at {link.bitrate} bit/s, the configuration says {bus.bitrate}")
    if bus.fd and not link.fd:
        out.append(f"{where}: configured for CAN FD, but the link is not in FD mode (MTU {link.mtu})")
    if not bus.fd and link.fd and link.kind == "can":
        out.append(f"{where}: the link is in FD mode, the configuration uses classic frames")
    if bus.fd and link.data_bitrate is not None and link.data_bitrate != bus.data_bitrate:
        out.append(f"{where}: the link's data bit rate is {link.data_bitrate} bit/s, the configuration "
                   f"says {bus.data_bitrate}")
    if link.state not in (None, "ERROR-ACTIVE", "STOPPED"):
        out.append(f"{where}: the controller is {link.state}")
    return out
