"""arrow-sim's EDS as other drives: variants of the shipped ``arrow-drive.eds`` written by canopen
(``import_od``, edit, ``export_od``), so that the soft plant's drives answer as those drives do.

- :func:`read_only_rated_torque`: 0x6076 read-only, holding the vendor's value;
- :func:`cst_only`: 0x6502 announcing CST only, no homing objects (0x6098, 0x6099, 0x609A, 0x607C);
- :func:`vendor_drive`: both, plus the position factor objects (0x608F, 0x6091, 0x6092, 0x60A8:
  ``um_per_count`` micrometres per count) and 0x607E polarity;
- :func:`with_objects`: any other edit (a callable on the dictionary).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, datatypes

from drivers.master import DEFAULT_EDS

HOMING_OBJECTS = (0x6098, 0x6099, 0x609A, 0x607C)


def _var(name: str, index: int, sub: int, data_type: int, access: str, default: int,
         mappable: bool = False) -> ODVariable:
    v = ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default, v.pdo_mappable = data_type, access, default, mappable
    v.default_raw = str(default)
    return v


def _record(name: str, index: int, subs: list[tuple[str, int, int, str, int]]) -> ODRecord:
    rec = ODRecord(name, index)
    rec.add_member(_var("Highest sub-index supported", index, 0, datatypes.UNSIGNED8, "const", len(subs)))
    for k, (sub_name, _, data_type, access, default) in enumerate(subs, start=1):
        rec.add_member(_var(sub_name, index, k, data_type, access, default))
    return rec


def with_objects(path: Path, edit: Callable[[canopen.ObjectDictionary], None]) -> str:
    """The shipped EDS with ``edit`` applied, written to ``path``; returns the path."""
    od = canopen.import_od(DEFAULT_EDS)
    edit(od)
    for obj in list(od.values()):                 # the writer wants every default as text
        members = obj.values() if isinstance(obj, (ODRecord, ODArray)) else [obj]
        for v in members:
            if getattr(v, "default_raw", None) is None and v.default is not None:
                v.default_raw = str(v.default)
    path = Path(path)
    with open(path, "w") as f:
        canopen.export_od(od, f, "eds")
    return str(path)


def _read_only_6076(od, rated_mn: int) -> None:
    v = od[0x6076]
    v.access_type, v.default, v.default_raw = "ro", rated_mn, str(rated_mn)


def _cst_only(od) -> None:
    for index in HOMING_OBJECTS:
        del od[index]
    v = od[0x6502]
    v.default, v.default_raw = 0x200, "0x00000200"


def read_only_rated_torque(path: Path, rated_mn: int = 150_000) -> str:
    return with_objects(path, lambda od: _read_only_6076(od, rated_mn))


def cst_only(path: Path) -> str:
    return with_objects(path, _cst_only)


def vendor_drive(path: Path, rated_mn: int = 150_000, um_per_count: float = 0.5) -> str:
    """A drive of another vendor: read-only rated torque, CST only and no homing objects, its
    position factor for ``um_per_count`` and 0x607E."""
    increments = int(round(1000 / um_per_count))       # per revolution of a 1 mm feed

    def edit(od):
        _read_only_6076(od, rated_mn)
        _cst_only(od)
        od.add_object(_record("Position encoder resolution", 0x608F, [
            ("Encoder increments", 1, datatypes.UNSIGNED32, "ro", increments),
            ("Motor revolutions", 2, datatypes.UNSIGNED32, "ro", 1)]))
        od.add_object(_record("Feed constant", 0x6092, [
            ("Feed", 1, datatypes.UNSIGNED32, "ro", 1000),
            ("Shaft revolutions", 2, datatypes.UNSIGNED32, "ro", 1)]))
        od.add_object(_var("SI unit position", 0x60A8, 0, datatypes.UNSIGNED32, "ro", 0xFA010000))
        od.add_object(_var("Polarity", 0x607E, 0, datatypes.UNSIGNED8, "rw", 0))
    return with_objects(path, edit)
