"""What a network's settings ask of its drives' EDS and of its buses, one line per problem (pure:
settings and object dictionaries in, lines out).

The daemon's start-up and ``arrowd --check`` both call :func:`network_problems` (through
``arrowd.config.bus.network_settings``), so what ``--check`` passes the daemon accepts:

- every object the master configures that the drive lacks and the configuration needs
  (:func:`drivers.configuration.plan`, e.g. 0x6098 with a ``homing_method``);
- every PDO's mapping: each object (an index, or a sub-entry named ``0x60FE:01``) in the EDS,
  PDO-mappable there, readable for a TPDO and writable for an RPDO, an extra object (one the
  cycle does not consume or send) of a type the codec decodes or encodes, an extra RPDO object's
  constant given and within its type's range, and the PDO within one frame of its bus (8 bytes
  classic, 64 CAN FD);
- no two extra TPDO objects of a drive on one telemetry column.
"""

from __future__ import annotations

from pathlib import Path

from canopen.objectdictionary import ObjectDictionary

from drivers.configuration import plan
from drivers.sdo import od_entry
from drivers.settings import (
    EXTRA_TYPES,
    PDO_OBJECTS,
    TYPE_RANGES,
    DriveSettings,
    NetworkSettings,
    PdoSettings,
    extra_columns,
    object_index,
    object_label,
)

#: data bytes of one frame: classic CAN, CAN FD
CLASSIC_BYTES, FD_BYTES = 8, 64


def pdo_problems(d: DriveSettings, p: PdoSettings, kind: str, od: ObjectDictionary, fd: bool,
                 bus: str) -> list[str]:
    """The problems of one PDO (``kind``: ``TPDO`` or ``RPDO``) of drive ``d`` on bus ``bus``."""
    out = []
    for index in p.objects:
        var = od_entry(od, *object_index(index))
        label = object_label(index)
        if var is None:
            out.append(f"{kind} {p.number} maps {label}, which is not in the drive's EDS")
        elif not var.pdo_mappable:
            out.append(f"{kind} {p.number} maps {label} ({var.name}), which the EDS does not mark "
                       "PDO-mappable")
        elif kind == "TPDO" and not var.readable or kind == "RPDO" and not var.writable:
            out.append(f"{kind} {p.number} maps {label} ({var.name}), which is {var.access_type} "
                       f"(a{'' if kind == 'TPDO' else 'n'} {kind} needs it "
                       f"{'readable' if kind == 'TPDO' else 'writable'})")
        elif index not in PDO_OBJECTS and var.data_type not in EXTRA_TYPES:
            out.append(f"{kind} {p.number} maps {label} ({var.name}), whose data type 0x{var.data_type:04X} "
                       f"arrowd does not {'decode' if kind == 'TPDO' else 'encode'} "
                       "(BOOLEAN, INTEGER8/16/32, UNSIGNED8/16/32, REAL32)")
        elif kind == "RPDO" and index not in PDO_OBJECTS:
            out += value_problems(p, index, var.name, var.data_type)
    limit = FD_BYTES if fd else CLASSIC_BYTES
    if p.typed and p.size > limit:
        frame = "a CAN FD frame" if fd else "a classic CAN frame"
        out.append(f"{kind} {p.number} maps {p.size} bytes "
                   f"({', '.join(object_label(i) for i in p.objects)}); {frame} on bus {bus!r} carries at "
                   f"most {limit}" + ("" if fd else " (fd: true on the bus carries 64)"))
    return out


def value_problems(p: PdoSettings, index: int, name: str, data_type: int) -> list[str]:
    """The line of an RPDO's extra object ``index`` whose constant is missing, no number of its
    type (an integer but for REAL32) or outside the type's range; none when it is sendable."""
    value = p.value(index)
    type_name, lo, hi = TYPE_RANGES[data_type]
    label = object_label(index)
    where = f"RPDO {p.number} maps {label} ({name})"
    if value is None:
        shown = label if object_index(index)[1] == 0 else f'"{label}"'
        return [f"{where} with no value: an RPDO's extra object sends a constant, "
                f"{{object: {shown}, value: V}} in its objects"]
    if data_type != 0x8 and not isinstance(value, int):
        return [f"{where} = {value!r}: its type {type_name} takes an integer ({lo}..{hi})"]
    if not lo <= value <= hi:
        rng = f"{lo:g}..{hi:g}" if data_type == 0x8 else f"{lo}..{hi}"
        return [f"{where} = {value!r}: out of the range of its type {type_name} ({rng})"]
    return []


def drive_problems(d: DriveSettings, net: NetworkSettings, od: ObjectDictionary, eds_name: str = "") -> list[str]:
    """Every problem of drive ``d`` against its EDS ``od`` and its bus, one line each (no prefix)."""
    fd = net.bus(d.bus).fd
    out = list(plan(d, net, od, eds_name).problems)
    for kind, pdos in (("RPDO", d.rpdos), ("TPDO", d.tpdos)):
        for p in pdos:
            out += pdo_problems(d, p, kind, od, fd, d.bus)
    return out + column_problems(d)


def column_problems(d: DriveSettings) -> list[str]:
    """One line per telemetry column two extra TPDO objects of drive ``d`` would share (their EDS
    names alike even with a sub-entry's parent named, :func:`drivers.settings.extra_columns`)."""
    by_column: dict[str, list[int]] = {}
    for _, key, _, _, column in extra_columns((d,)):
        by_column.setdefault(column, []).append(key)
    return [f"TPDO objects {', '.join(object_label(k) for k in keys)} would share the telemetry column "
            f"{column!r} (their EDS names give the same column): map one of them"
            for column, keys in by_column.items() if len(keys) > 1]


def network_problems(net: NetworkSettings, od: list[ObjectDictionary], eds: str | None = None) -> list[list[str]]:
    """:func:`drive_problems` of every drive of ``net`` (``od[i]`` drive i's dictionary)."""
    name = Path(eds).name if eds else ""
    return [drive_problems(d, net, od[i], name) for i, d in enumerate(net.drives)]
