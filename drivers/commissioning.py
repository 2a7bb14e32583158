"""Bringing up a real drive from its own files: identity, supported modes, vendor parameters, a dump.

- :func:`check_identity`: 0x1018 against the configured vendor-ID, product code and revision (any
  subset), :func:`check_cst_supported`: 0x6502 must announce cyclic synchronous torque (bit 9).
- :func:`write_verified`: one SDO write, read back, logged at INFO as
  ``node 3: 0x6072:00 (Max torque) = 3250``; every start-up write goes through it.
- :func:`compare_read_only`: a read-only object the master would write, read and compared with the
  configuration instead; :func:`check_position_factor`: ``counts_per_m`` against the drive's
  position factor objects (0x608F, 0x6091, 0x6092, 0x60A8) where its EDS has them.
- :func:`parameters_od` reads a vendor's parameters, a DCF (canopen's :func:`import_od`:
  ``ParameterValue`` entries) or a concise list of ``0xIIII[:SS] = value`` lines, into an
  :class:`~canopen.objectdictionary.ObjectDictionary`; :func:`apply_parameters` writes them with
  canopen's :meth:`RemoteNode.load_configuration` through a :class:`VerifiedSdo` (each download
  read back and logged), after leaving out the PDO objects and the objects this master configures
  itself (those are the configuration's, :func:`drivers.configuration.configuration`).
- :func:`dump_drive` reads every readable object and writes a DCF (canopen's :func:`export_od`)
  that :func:`import_od` reads back.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Iterable, Iterator

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable, datatypes
from canopen.sdo.base import SdoBase

from drivers.errors import (
    CommissioningError,
    ConfigurationMismatchError,
    DriveTimeoutError,
    SdoAbortError,
)
from drivers.sdo import SdoAccess, od_entry, od_variable
from drivers.settings import IDENTITY_OBJECTS, DriveSettings, object_index, parse_object

log = logging.getLogger(__name__)

#: 0x6502 supported drive modes: bit 9 is cyclic synchronous torque (CiA 402)
CST_SUPPORTED_BIT = 1 << 9
#: the PDO communication and mapping objects; a parameter file's are never applied (the PDOs are
#: the master's configuration)
PDO_RANGE = range(0x1400, 0x1C00)


# ------------------------------------------------------------------ one verified write
def format_value(value: object, index: int = 0) -> str:
    """A value as the start-up log shows it: decimal, but hex for the communication objects'
    (0x1000-0x1FFF) values from 2^16 up (COB-IDs with flags, PDO mapping entries)."""
    if isinstance(value, bool) or not isinstance(value, int):
        return repr(value) if isinstance(value, str) else str(value)
    return f"0x{value:08X}" if index < 0x2000 and value >= 0x10000 else str(value)


def write_verified(sdo: SdoAccess, index: int, subindex: int, value: int | float | str,
                   source: str = "") -> None:
    """Write ``index:subindex`` by SDO, read it back, log ``node N: 0xIIII:SS (Name) = value``.

    :param source: where the value comes from (a parameter file), added to an abort's message.
    :raises SdoAbortError: naming node, object, value (and ``source``) and the abort's meaning.
    :raises ConfigurationMismatchError: when the value read back differs.
    """
    var = od_variable(sdo.od, sdo.node_id, index, subindex)
    try:
        sdo.write(index, subindex, value)
    except SdoAbortError as exc:
        detail = f"= {format_value(value, index)}" + (f" from {source}" if source else "")
        raise SdoAbortError(exc.node_id, index, subindex, exc.code, "writing", var.name, detail) from None
    back = sdo.read(index, subindex)
    if back != value and var.encode_raw(back) != var.encode_raw(value):   # a REAL32 reads back rounded
        raise ConfigurationMismatchError(
            sdo.node_id, f"0x{index:04X}:{subindex:02X} ({var.name}): wrote {format_value(value, index)}, "
                         f"read back {format_value(back, index)}" + (f" ({source})" if source else ""))
    log.info("node %d: 0x%04X:%02X (%s) = %s", sdo.node_id, index, subindex, var.name, format_value(value, index))


# ------------------------------------------------------------------ identity and modes
def _read_u32(sdo: SdoAccess, index: int, subindex: int) -> int:
    """An unsigned object by SDO, decoded by the EDS when it has the entry, else as little-endian."""
    if index in sdo.od:
        return int(sdo.read(index, subindex))
    return int.from_bytes(sdo.client.upload(index, subindex)[:4], "little")


def check_identity(sdo: SdoAccess, d: DriveSettings) -> None:
    """Compare 0x1018's entries with ``d.identity``.

    :raises CommissioningError: ``node 3: 0x1018:02 (Product code): expected 0x00415258
        (identity.product_code of q3), the drive has 0x00415257``.
    """
    for sub, expected in d.identity:
        actual = _read_u32(sdo, 0x1018, sub)
        if actual != expected:
            key, name = IDENTITY_OBJECTS[sub]
            raise CommissioningError(d.node_id, f"0x1018:{sub:02X} ({name}): expected 0x{expected:08X} "
                                                f"(identity.{key} of {d.name}), the drive has 0x{actual:08X}")


def check_cst_supported(sdo: SdoAccess, d: DriveSettings) -> int:
    """0x6502 must have bit 9 (cyclic synchronous torque): the master runs the drive in mode 10.
    Returns 0x6502.

    :raises CommissioningError: naming node, object and value when it does not.
    """
    modes = _read_u32(sdo, 0x6502, 0)
    if not modes & CST_SUPPORTED_BIT:
        raise CommissioningError(d.node_id, f"0x6502:00 (Supported drive modes) = 0x{modes:08X} does not "
                                            f"announce cyclic synchronous torque (bit 9, 0x{CST_SUPPORTED_BIT:08X}), "
                                            "the mode arrowd drives in (0x6060 = 10)")
    return modes


# ------------------------------------------------------------------ read-only objects
def compare_read_only(sdo: SdoAccess, d: DriveSettings, index: int, subindex: int, value: int,
                      key: str | None) -> None:
    """A read-only (or constant) object the master would otherwise write: read it and compare it
    with the configuration's value; a match is logged at INFO.

    :raises CommissioningError: ``node 21: 0x6076:00 (Motor rated torque) is read-only and holds
        150000; rated_force_n of q1 = 200.0 gives 200000``.
    """
    var = od_variable(sdo.od, sdo.node_id, index, subindex)
    actual = sdo.read(index, subindex)
    if actual != value:
        given = f"{key} of {d.name} = {getattr(d, key)!r}" if key and hasattr(d, key) else "arrowd's configuration"
        raise CommissioningError(d.node_id, f"0x{index:04X}:{subindex:02X} ({var.name}) is {var.access_type} and "
                                            f"holds {format_value(actual, index)}; {given} gives "
                                            f"{format_value(value, index)}")
    log.info("node %d: 0x%04X:%02X (%s) = %s (%s, as configured)", sdo.node_id, index, subindex, var.name,
             format_value(value, index), var.access_type)


#: CiA 402 0x60A8 (SI unit position): byte 2 is the unit, 0x01 the metre; byte 3 the prefix (10^n)
SI_METRE = 0x01


def drive_counts_per_m(od: ObjectDictionary, read) -> float | None:
    """The drive's own encoder counts per metre from its position factor objects, where its EDS has
    them: 0x608F position encoder resolution (increments per motor revolution), 0x6091 gear ratio
    (motor per shaft revolutions, 1:1 without it), 0x6092 feed constant (feed per shaft
    revolution) and 0x60A8 the position unit (a metre with a prefix).  None when the EDS lacks
    0x608F, 0x6092 or 0x60A8 (the feed's unit is then unknown).  ``read(index, subindex)``."""
    if not all(i in od for i in (0x608F, 0x6092, 0x60A8)):
        return None
    unit = int(read(0x60A8, 0))
    if unit >> 16 & 0xFF != SI_METRE:
        return None
    prefix = (unit >> 24 & 0xFF) - (256 if unit >> 31 else 0)
    increments, motor_revs = int(read(0x608F, 1)), int(read(0x608F, 2))
    gear = int(read(0x6091, 1)) / int(read(0x6091, 2)) if 0x6091 in od else 1.0
    feed, shaft_revs = int(read(0x6092, 1)), int(read(0x6092, 2))
    if not (motor_revs and feed and shaft_revs):
        return None
    return increments / motor_revs * gear / (feed / shaft_revs) / 10.0 ** prefix


def check_position_factor(sdo: SdoAccess, d: DriveSettings) -> None:
    """``counts_per_m`` against the drive's position factor objects (:func:`drive_counts_per_m`),
    where the EDS has them.

    :raises CommissioningError: naming node, objects, the drive's counts per metre and the config's.
    """
    drive = drive_counts_per_m(sdo.od, sdo.read)
    if drive is None:
        return
    if abs(drive - d.counts_per_m) > 1e-9 * d.counts_per_m:
        raise CommissioningError(d.node_id, f"0x608F/0x6091/0x6092/0x60A8 (position factor) give {drive:g} "
                                            f"counts per metre; counts_per_m of {d.name} = {d.counts_per_m:g}")
    log.info("node %d: position factor (0x608F/0x6091/0x6092/0x60A8) = %g counts per metre, as configured",
             d.node_id, drive)


# ------------------------------------------------------------------ vendor parameters
#: a parameter line: ``0xIIII = value`` or ``0xIIII:SS = value``, the sub-index in hex as
#: everywhere in arrowd (``drivers.settings.parse_object``: ``0x6099:01``, ``0x1016:0A``)
_LINE = re.compile(r"^(0x[0-9A-Fa-f]{1,4}(?::\S+?)?)\s*=\s*(\S.*?)\s*$")


def variables(od: ObjectDictionary) -> Iterator[ODVariable]:
    """Every variable of ``od``: the top-level ones and the entries of records and arrays."""
    for index in od:
        obj = od[index]
        if isinstance(obj, (ODRecord, ODArray)):
            yield from (obj[sub] for sub in obj.subindices)
        elif isinstance(obj, ODVariable):
            yield obj


def _parse_value(var: ODVariable, text: str, where: str):
    try:
        if var.data_type in datatypes.INTEGER_TYPES:
            value = int(text, 0)
        elif var.data_type in datatypes.FLOAT_TYPES:
            value = float(text)
        elif var.data_type == datatypes.VISIBLE_STRING:
            value = text.strip('"')
        else:
            raise ValueError(f"{where}: 0x{var.index:04X}:{var.subindex:02X} ({var.name}) has a data type "
                             "a parameter list cannot set (use a DCF)")
        var.encode_raw(value)
    except (ValueError, TypeError) as exc:
        if str(exc).startswith(where):
            raise
        raise ValueError(f"{where}: 0x{var.index:04X}:{var.subindex:02X} ({var.name}): {text!r} is not a "
                         f"valid value of its type: {exc}") from None
    return value


def parameters_od(path: str | Path, eds: str, node_id: int) -> ObjectDictionary:
    """The vendor parameters in ``path`` as an object dictionary whose ``value`` is set for each
    parameter to write.

    A ``.dcf`` (or ``.eds``) file is read by canopen (its ``ParameterValue`` entries); any other
    file is a list of ``0xIIII[:SS] = value`` lines (sub-index 0 when omitted, ``#`` or ``;``
    comments, blank lines skipped) resolved against the drive's EDS ``eds``.

    :raises ValueError: naming file, line and object: an unreadable file, an object the EDS does
        not have, a value that does not fit its type.
    """
    path = Path(path)
    if path.suffix.lower() in (".dcf", ".eds"):
        try:
            return canopen.import_od(str(path), node_id)
        except Exception as exc:  # noqa: BLE001 - canopen raises what configparser raises
            raise ValueError(f"{path}: not a DCF canopen can read: {exc}") from None
    od = canopen.import_od(eds, node_id)
    for var in variables(od):
        var.value = None
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the parameter file: {exc.strerror}") from None
    seen: dict[tuple[int, int], int] = {}
    for n, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].split(";", 1)[0].strip()
        if not text:
            continue
        where = f"{path}:{n}"
        m = _LINE.match(text)
        key = None if m is None else (parse_object(m.group(1)) if ":" in m.group(1)
                                      else int(m.group(1), 16))
        if key is None:
            raise ValueError(f"{where}: expected '0xIIII = value' or '0xIIII:SS = value' (SS in "
                             f"hex), got {line.strip()!r}")
        index, sub = object_index(key)
        var = od_entry(od, index, sub)
        if var is None:
            raise ValueError(f"{where}: 0x{index:04X}:{sub:02X} is not in the drive's EDS ({Path(eds).name})")
        if (index, sub) in seen:
            raise ValueError(f"{where}: 0x{index:04X}:{sub:02X} is already set on line {seen[(index, sub)]}")
        seen[(index, sub)] = n
        if not var.writable:
            raise ValueError(f"{where}: 0x{index:04X}:{sub:02X} ({var.name}) is not writable ({var.access_type})")
        var.value = _parse_value(var, m.group(2), where)
    return od


class VerifiedSdo(SdoBase):
    """The SDO client canopen's :meth:`RemoteNode.load_configuration` writes through: each download
    goes to the drive by :func:`write_verified` (read back, logged); uploads are the drive's."""

    def __init__(self, sdo: SdoAccess, od: ObjectDictionary, source: str):
        super().__init__(0x600 + sdo.node_id, 0x580 + sdo.node_id, od)
        self.access = sdo
        self.source = source
        self.written: list[tuple[int, int]] = []

    def upload(self, index: int, subindex: int) -> bytes:
        return self.access.client.upload(index, subindex)

    def download(self, index: int, subindex: int, data: bytes, force_segment: bool = False) -> None:
        obj = self.od[index]
        var = obj if isinstance(obj, ODVariable) else obj[subindex]
        write_verified(self.access, index, subindex, var.decode_raw(data), self.source)
        self.written.append((index, subindex))


def apply_parameters(sdo: SdoAccess, od: ObjectDictionary, source: str,
                     own: Iterable[tuple[int, int, object]] = ()) -> list[tuple[int, int]]:
    """Write the parameters of ``od`` (:func:`parameters_od`) to the drive with canopen's
    :meth:`RemoteNode.load_configuration` (every writable object with a value), each write read
    back and logged; returns the (index, subindex) written, in order.

    Left out (removed from ``od``): the PDO objects (0x1400-0x1BFF) and the objects in ``own``
    (``(index, subindex, value)`` the master has written itself); an own object the file sets to
    another value is named in a warning.

    :raises SdoAbortError: naming node, object, value and ``source``.
    :raises ConfigurationMismatchError: a value read back differs.
    """
    own_values = {(i, s): v for i, s, v in own}
    node_id = sdo.node_id
    for index in [i for i in od if i in PDO_RANGE]:
        del od[index]
    for var in variables(od):
        key = (var.index, var.subindex)
        if key in own_values and var.value is not None:
            if var.value != own_values[key]:
                log.warning("node %d: 0x%04X:%02X (%s) = %s in %s not applied: arrowd's configuration writes %s",
                            node_id, var.index, var.subindex, var.name, format_value(var.value, var.index), source,
                            format_value(own_values[key], var.index))
            var.value = None
    node = canopen.RemoteNode(node_id, od)
    node.sdo = verified = VerifiedSdo(sdo, od, source)
    node.load_configuration()
    return verified.written


# ------------------------------------------------------------------ dump
def dump_drive(sdo: SdoAccess, eds: str, path: str | Path) -> tuple[int, list[str]]:
    """Read every readable object of the drive by SDO and write them as the ``ParameterValue``s of a
    DCF at ``path`` (the drive's EDS ``eds`` gives the objects and their types).  Returns the
    number of objects read and a line per object the drive refused to read (left without a value).

    :raises DriveTimeoutError: the drive stopped answering.
    """
    od = canopen.import_od(eds, sdo.node_id)
    od.node_id = sdo.node_id
    read, refused = 0, []
    for var in variables(od):
        var.value = None
        var.value_raw = None
        if not var.readable:
            continue
        try:
            value = sdo.read(var.index, var.subindex)
        except SdoAbortError as exc:
            refused.append(str(exc))
            continue
        except DriveTimeoutError:
            raise
        var.value = value
        if isinstance(value, int) and value < 0:
            var.value_raw = str(value)      # canopen writes hex, which its reader cannot take signed
        read += 1
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        canopen.export_od(od, f, "dcf")
    return read, refused
