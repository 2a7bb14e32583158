"""``arrowd scan``: what answers on a bus, matched against the configured drives, before a
configuration exists or to check one (docs/real-cell.md).

- ``arrowd scan --bus can0``: the SocketCAN interface ``can0`` (no configuration needed);
- ``arrowd scan --config F [--bus NAME]``: the configured buses (or the one named), each node
  found matched against the drive configured at its node-ID (identity 0x1018, CiA 402, CST in
  0x6502), and the configured drives that did not answer listed; with ``loop.soft_plant:
  in_process`` the soft plant's simulated drives answer;
- ``--write-config FILE``: a ``drives:`` section for the CiA 402 nodes found (one axis each,
  identity filled in) for the user to edit and include beside the configuration's other sections.

The scan itself is :func:`drivers.scan.scan_bus` (canopen's scanner and SDO client); nothing is
written to any node.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from arrowd.canopen_hw import pair_buses
from arrowd.config import load_config
from arrowd.config.bus import DEFAULT_EDS_NAME, network_settings
from arrowd.errors import ArrowdError
from arrowd.plugins import soft_plant_builder
from drivers.bus import open_bus
from drivers.commissioning import CST_SUPPORTED_BIT
from drivers.errors import CanopenError
from drivers.scan import FoundNode, scan_bus, table
from drivers.settings import IDENTITY_OBJECTS, BusSettings, DriveSettings

log = logging.getLogger("arrowd.scan")


def match(node: FoundNode, d: DriveSettings | None) -> str:
    """What the configuration says of ``node``: ``q1: matches``, ``q1: <the first difference>``
    or ``not configured``."""
    if d is None:
        return "not configured"
    if not node.is_drive:
        return f"{d.name}: not a CiA 402 drive"
    for sub, expected in d.identity:
        key, name = IDENTITY_OBJECTS[sub]
        actual = getattr(node, key)
        if actual != expected:
            shown = "-" if actual is None else f"0x{actual:08X}"
            return f"{d.name}: {name} {shown}, configured 0x{expected:08X} (identity.{key})"
    if node.modes is not None and not node.modes & CST_SUPPORTED_BIT:
        return f"{d.name}: no cyclic synchronous torque in 0x6502"
    return f"{d.name}: matches"


def drives_section(found: dict[str, list[FoundNode]], eds: str | None) -> str:
    """The ``drives:`` section of the CiA 402 nodes in ``found`` (bus name -> nodes), for
    ``--write-config``: one axis per node, identity filled in, the keys a user must set named."""
    lines = ["# written by `arrowd scan`: one axis per CiA 402 drive found, identity as it answered.",
             "# Edit the names (one per robot chain, in chain order) and the drive's units and limits;",
             "# include it beside the configuration's other sections (docs/real-cell.md).",
             "drives:",
             f"  eds: {eds or 'arrow-drive.eds'}   # the drives' EDS (a real drive's replaces arrow-sim's)",
             "  # defaults: {counts_per_m: ..., rated_force_n: ..., max_force_n: ..., homing_method: null}",
             "  axes:"]
    k = 0
    for bus, nodes in found.items():
        for n in nodes:
            if not n.is_drive:
                continue
            k += 1
            ident = ", ".join(f"{key}: 0x{getattr(n, key):08X}" for key in ("vendor_id", "product_code", "revision")
                              if getattr(n, key) is not None)
            lines.append(f"    - {{name: q{k}, node_id: {n.node_id}, bus: {bus}"
                         + (f", identity: {{{ident}}}" if ident else "") + "}"
                         + (f"   # {n.name}" if n.name else ""))
    return "\n".join(lines) + "\n"


def _scan_config(config_path: str, bus_name: str | None, wait_s: float) -> tuple[dict, dict, str | None]:
    """(bus name -> nodes found, bus name -> {node-ID: drive}, the EDS) of a configuration."""
    cfg = load_config(config_path)
    net = network_settings(cfg)
    buses = [b for b in net.buses if bus_name is None or b.name == bus_name]
    if not buses:
        raise ArrowdError(f"{cfg.source}: no bus {bus_name!r} (buses: {', '.join(b.name for b in net.buses)})")
    configured = {b.name: {d.node_id: d for d in net.drives_on(b.name)} for b in buses}
    found: dict[str, list[FoundNode]] = {}
    if cfg.loop.soft_plant != "none":            # the soft plant's drives answer, in this thread
        virtual = all(b.interface == "virtual" for b in net.buses)
        mbuses, pbuses = pair_buses(net) if virtual else ({}, {})
        plant, _ = soft_plant_builder(cfg)(cfg, lockstep=True, buses=pbuses)
        try:
            plant.start()
            for b in buses:
                bus = mbuses[b.name] if b.name in mbuses else open_bus(b)
                try:
                    found[b.name] = scan_bus(bus, pump=plant.process_pending, master_node_id=net.master_node_id,
                                             **_timing(wait_s, net.sdo_timeout_s))
                finally:
                    bus.shutdown()
        finally:
            plant.close()
    else:
        for b in buses:
            bus = open_bus(b)
            try:
                found[b.name] = scan_bus(bus, master_node_id=net.master_node_id,
                                         **_timing(wait_s, net.sdo_timeout_s))
            finally:
                bus.shutdown()
    return found, configured, net.eds


def _timing(wait_s: float, sdo_timeout_s: float | None) -> dict:
    """scan_bus's listening window and SDO timeout: ``--wait``, and the configuration's
    ``buses.sdo_timeout_ms`` when longer."""
    return {"listen_s": wait_s, "sdo_timeout_s": max(wait_s, sdo_timeout_s or 0.0)}


def scan_main(bus_name: str | None, config_path: str | None, write_config: str | None,
              wait_s: float = 0.3) -> int:
    logging.getLogger("canopen").setLevel(logging.WARNING)
    try:
        if config_path is not None:
            found, configured, eds = _scan_config(config_path, bus_name, wait_s)
        elif bus_name is not None:
            bus = open_bus(BusSettings(name=bus_name, interface="socketcan", channel=bus_name))
            try:
                found, configured, eds = {bus_name: scan_bus(bus, **_timing(wait_s, None))}, {bus_name: {}}, None
            finally:
                bus.shutdown()
        else:
            print("arrowd scan: give --bus NAME (a SocketCAN interface) or --config FILE", file=sys.stderr)
            return 2
    except (ArrowdError, CanopenError) as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    rc = 0
    for name, nodes in found.items():
        drives = configured.get(name, {})
        print(f"bus {name!r}: {len(nodes)} node{'s' if len(nodes) != 1 else ''} answered")
        if nodes:
            print(table(nodes, {n.node_id: match(n, drives.get(n.node_id)) if config_path else "-"
                                for n in nodes}))
        missing = [d for nid, d in sorted(drives.items()) if nid not in {n.node_id for n in nodes}]
        for d in missing:
            print(f"configured drive {d.name} (node {d.node_id}) did not answer")
        if missing or any(not match(n, drives.get(n.node_id)).endswith(": matches")
                          for n in nodes if n.node_id in drives):
            rc = 1
    if write_config is not None:
        shipped_eds = eds is not None and Path(eds).name == DEFAULT_EDS_NAME
        Path(write_config).write_text(drives_section(found, DEFAULT_EDS_NAME if shipped_eds else eds))
        print(f"{write_config}: drives section for {sum(n.is_drive for ns in found.values() for n in ns)} "
              "drives written")
    return rc
