"""The drivers' own settings: plain frozen dataclasses, no YAML (arrowd.config.bus builds them).

Units: SI in every field name that carries one (``_m``, ``_n``, ``_s``, ``_ms``, ``_hz``); drive
units (counts, per mille of rated force, mN) appear only inside the drivers.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field

#: objects the cyclic codec knows: index -> (struct code, name)
PDO_OBJECTS: dict[int, tuple[str, str]] = {
    0x6040: ("H", "controlword"),
    0x6071: ("h", "target torque"),
    0x6041: ("H", "statusword"),
    0x6064: ("i", "position actual value"),
    0x606C: ("i", "velocity actual value"),
    0x6077: ("h", "torque actual value"),
    0x60FD: ("I", "digital inputs"),
}
RPDO_OBJECTS = (0x6040, 0x6071)
TPDO_OBJECTS = (0x6041, 0x6064, 0x606C, 0x6077, 0x60FD)
#: the struct code of each CiA 301 data type an extra TPDO object may have (an object the cycle
#: does not consume, carried into telemetry and status): BOOLEAN, INTEGER8/16/32,
#: UNSIGNED8/16/32, REAL32
EXTRA_TYPES: dict[int, str] = {0x1: "B", 0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I", 0x8: "f"}
#: each of those types' CiA 301 name and the range of its values (an extra RPDO object's constant)
TYPE_RANGES: dict[int, tuple[str, float, float]] = {
    0x1: ("BOOLEAN", 0, 1), 0x2: ("INTEGER8", -2**7, 2**7 - 1), 0x3: ("INTEGER16", -2**15, 2**15 - 1),
    0x4: ("INTEGER32", -2**31, 2**31 - 1), 0x5: ("UNSIGNED8", 0, 2**8 - 1), 0x6: ("UNSIGNED16", 0, 2**16 - 1),
    0x7: ("UNSIGNED32", 0, 2**32 - 1), 0x8: ("REAL32", -3.4028234663852886e38, 3.4028234663852886e38)}

#: 0x1018 sub-index -> (configuration key, CiA 301 name) of the identity entries arrowd checks
IDENTITY_OBJECTS: dict[int, tuple[str, str]] = {1: ("vendor_id", "Vendor-ID"), 2: ("product_code", "Product code"),
                                                3: ("revision", "Revision number")}

#: 0x6007 abort connection option code by name
ABORT_CONNECTION = {"none": 0, "fault": 1, "disable_voltage": 2, "quick_stop": 3}

CAN_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

#: a mapped object ``INDEX:SUB`` as written in a configuration: ``0x60FE:01`` (index 4 hex digits
#: at most, sub-index 1 or 2 hex digits, CiA 301's notation; ``0x60FE:0x01`` too)
_OBJECT_TEXT = re.compile(r"^0x([0-9A-Fa-f]{1,4}):(?:0x)?([0-9A-Fa-f]{1,2})$")


# A PDO's object is one int key: the index itself for sub-index 0 (0x6060, as every PDO mapped
# before sub-indexes could be), ``index << 8 | sub`` for a sub-entry (0x60FE:01 -> 0x60FE01).  An
# index is 0x1000..0xFFFF, so a sub-entry's key (0x100001 and above) is never an index: arrowd's own
# objects, the codec's and the soft plant's tables stay keyed by index, and a mapping with no
# sub-entry is the one it always was.
def object_key(index: int, sub: int = 0) -> int:
    """The key of object ``index:sub`` in :attr:`PdoSettings.objects`."""
    return index if sub == 0 else index << 8 | sub


def object_index(key: int) -> tuple[int, int]:
    """(index, sub-index) of a PDO object's key (:func:`object_key`)."""
    return (key, 0) if key <= 0xFFFF else (key >> 8, key & 0xFF)


def object_label(key: int) -> str:
    """A PDO object as lines name it: ``0x6060`` (sub-index 0), ``0x60FE:01``."""
    index, sub = object_index(key)
    return f"0x{index:04X}" if sub == 0 else f"0x{index:04X}:{sub:02X}"


def is_object_key(key: int) -> bool:
    """``key`` is an index 0x1000..0xFFFF, or a sub-entry 1..255 of one (:func:`object_key`)."""
    index, sub = object_index(key)
    return 0x1000 <= index <= 0xFFFF and (key <= 0xFFFF or sub >= 1)


def parse_object(text: str) -> int | None:
    """The key of ``"0xIIII:SS"`` (sub-index in hex, :data:`_OBJECT_TEXT`), or None when malformed."""
    m = _OBJECT_TEXT.match(text.strip())
    if m is None:
        return None
    return object_key(int(m.group(1), 16), int(m.group(2), 16))


def mapping_entry(key: int, bits: int) -> int:
    """A PDO mapping object's entry (0x1600/0x1A00 sub n): ``index << 16 | sub << 8 | bits``."""
    index, sub = object_index(key)
    return index << 16 | sub << 8 | bits


def object_size(index: int) -> int:
    return struct.calcsize("<" + PDO_OBJECTS[index][0])


def column_name(parameter_name: str) -> str:
    """An EDS ParameterName as a telemetry column's second part: lower case, every run of other
    characters than letters and digits one ``_`` ("Modes of operation display" ->
    ``modes_of_operation_display``)."""
    return "_".join(re.findall(r"[a-z0-9]+", parameter_name.lower())) or "object"


#: python-can interfaces with no wire: in memory, and transports over a network (frames as
#: datagrams or TCP); no bit-rate limit, so a bus load is not applicable to them
MEMORY_INTERFACES = ("virtual",)
NETWORK_INTERFACES = ("udp_can", "udp_multicast", "socketcand", "remote")
WIRELESS_INTERFACES = MEMORY_INTERFACES + NETWORK_INTERFACES


@dataclass(frozen=True)
class BusSettings:
    name: str                       #: the name drives refer to
    interface: str = "virtual"      #: python-can interface: virtual, socketcan, udp_multicast, ...
    channel: str = "arrow0"         #: python-can channel: can0, vcan0, a virtual channel name, ...
    bitrate: int = 1_000_000        #: nominal (arbitration) bit rate, bit/s
    fd: bool = False                #: PDOs as CAN FD frames with bit-rate switch
    data_bitrate: int = 5_000_000   #: CAN FD data-phase bit rate, bit/s
    record: str | None = None       #: a bus recording (.blf, .asc or .log by suffix), or None
    virtual_link: bool = False      #: the channel is a vcan (found by ``arrowd --check``): no wire

    @property
    def has_wire(self) -> bool:
        """False for the interfaces with no wire and no bit-rate limit: python-can's ``virtual``
        (in memory), the network transports (``udp_can``, ``udp_multicast``, ...) and a socketcan
        ``vcan``."""
        return self.interface not in WIRELESS_INTERFACES and not self.virtual_link


@dataclass(frozen=True)
class PdoSettings:
    number: int                     #: 1..4 (RPDOn / TPDOn)
    #: mapped objects (full length): an index (sub-index 0) or "INDEX:SUB" (a sub-entry, "0x60FE:01"),
    #: any PDO-mappable EDS object, in an RPDO as {object: INDEX or "INDEX:SUB", value: V} (extras:
    #: docs/CANOPEN.md); each held as its object_key (the index, or index << 8 | sub)
    objects: tuple[int, ...]
    every: int = 1                  #: transmission type 1..240: every n-th SYNC (TPDO); RPDO: 1
    #: the objects outside :data:`PDO_OBJECTS` (extras): (object key, struct code, EDS ParameterName),
    #: from the drive's EDS (arrowd.config.bus); code and name empty for one the EDS cannot type
    #: (``--check`` names why: not in the EDS, not mappable, a type a PDO cannot carry)
    extras: tuple[tuple[int, str, str], ...] = ()
    #: an RPDO's constants: (object key, value) of each extra it sends, the same value in every frame
    #: (an integer, or a float for REAL32; its range is a line of ``--check``, drivers.netcheck)
    values: tuple[tuple[int, int | float], ...] = ()

    def __post_init__(self) -> None:
        if not 1 <= self.number <= 4:
            raise ValueError(f"PDO number must be 1..4, got {self.number}")
        if not 1 <= self.every <= 240:
            raise ValueError(f"PDO transmission type must be 1..240, got {self.every}")
        bad = [i for i in self.objects if not is_object_key(i)]
        if bad:
            raise ValueError(f"objects {', '.join(f'0x{i:X}' for i in bad)} are no object keys "
                             "(index 0x1000..0xFFFF, or index << 8 | sub-index 1..255)")
        for index, code, _ in self.extras:
            if index in PDO_OBJECTS or index not in self.objects or code not in ("", *EXTRA_TYPES.values()):
                raise ValueError(f"PDO {self.number}: extra object {object_label(index)} ({code!r}) is not one "
                                 "of its mapped objects outside arrowd's own with a PDO type")
        known = {e[0] for e in self.extras}
        for index, value in self.values:
            if index not in known or isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"PDO {self.number}: the value {value!r} of {object_label(index)} is not a "
                                 "number for one of its extra objects")
        unknown = [i for i in self.objects if i not in PDO_OBJECTS and i not in known]
        if unknown:
            raise ValueError(f"objects {', '.join(object_label(i) for i in unknown)} are not mappable without "
                             f"their type from the EDS (extras; arrowd's own: "
                             f"{', '.join(f'0x{i:04X}' for i in PDO_OBJECTS)})")

    @property
    def typed(self) -> bool:
        """Every mapped object has a known type (arrowd's own, or an extra typed from the EDS)."""
        return all(code for _, code, _ in self.extras)

    def code(self, index: int) -> str:
        """The struct code of mapped object ``index``."""
        if index in PDO_OBJECTS:
            return PDO_OBJECTS[index][0]
        return next(c for i, c, _ in self.extras if i == index)

    def object_name(self, index: int) -> str:
        """Mapped object ``index``'s name (arrowd's, or the EDS ParameterName of an extra)."""
        if index in PDO_OBJECTS:
            return PDO_OBJECTS[index][1]
        return next(n for i, _, n in self.extras if i == index)

    @property
    def size(self) -> int:
        """Data bytes of the PDO (every object typed: :attr:`typed`)."""
        return sum(struct.calcsize("<" + self.code(i)) for i in self.objects)

    def value(self, index: int) -> int | float | None:
        """The constant an RPDO sends in extra object ``index`` (None: the configuration gives none)."""
        return next((v for i, v in self.values if i == index), None)

    def constant_data(self) -> bytes:
        """An RPDO's data with its constants in place and zeros where arrowd's own objects go (the
        cycle writes those): encoded once, at start-up.  Every extra typed and given a value in
        its type's range (what ``--check`` passes)."""
        return struct.pack("<" + "".join(self.code(i) for i in self.objects),
                           *(0 if i in PDO_OBJECTS else self.value(i) for i in self.objects))


@dataclass(frozen=True)
class DriveSettings:
    name: str                               #: e.g. "q1"
    node_id: int                            #: 1..127
    bus: str                                #: BusSettings.name
    counts_per_m: float = 1.0e6             #: encoder resolution (0x6064 counts per metre)
    direction: int = 1                      #: +1 or -1: sign between drive and joint axis
    rated_force_n: float = 300.0            #: 0x6076 (written in mN)
    max_force_n: float = 600.0              #: 0x6072 (per mille of rated)
    position_limits_m: tuple[float, float] = (-1.35, 1.35)   #: 0x607D:01/02 (active once homed)
    quick_stop_decel_m_s2: float = 20.0     #: 0x6085 (counts/s^2)
    quick_stop_option: int = 6              #: 0x605A (6: quick-stop ramp, stay in QUICK STOP)
    following_error_window_m: float = 0.005  #: 0x6065 (counts)
    #: 0x6098 (35/37: home on the current position); null: the homing objects (0x6098, 0x6099,
    #: 0x609A, 0x607C) are not written (arrowd's coordinated homing never uses the drive's own)
    homing_method: int | None = 37
    homing_speeds_m_s: tuple[float, float] = (0.02, 0.005)   #: 0x6099:01/02 (counts/s)
    homing_accel_m_s2: float = 0.5          #: 0x609A (counts/s^2)
    home_offset_m: float = 0.0              #: 0x607C (counts)
    heartbeat_ms: int = 50                  #: 0x1017, the drive's heartbeat period
    heartbeat_timeout_ms: int = 150         #: the master's timeout for this drive's heartbeat
    master_timeout_ms: int = 100            #: 0x1016:01, the drive's timeout for the master's heartbeat
    abort_connection: str = "quick_stop"    #: 0x6007 on losing the master: none|fault|disable_voltage|quick_stop
    rpdos: tuple[PdoSettings, ...] = (PdoSettings(1, (0x6040, 0x6071)),)
    tpdos: tuple[PdoSettings, ...] = (PdoSettings(1, (0x6041, 0x6064)),)
    #: the drive's expected identity, checked against 0x1018 at boot: (sub-index, value) pairs,
    #: 1 vendor-ID, 2 product code, 3 revision number (any subset; empty: not checked)
    identity: tuple[tuple[int, int], ...] = ()
    dcf: str | None = None                  #: vendor parameters (a DCF, or lines "0xIIII[:SS] = value")
    #: the drive's own polarity, 0x607E (normal | inverted); unset: not written.  A drive without
    #: 0x607E gets it in the conversion's sign instead (arrowd.config.bus folds it into direction)
    polarity: str | None = None
    #: the home switch: (object, bit, active), a bit of 0x60FD (digital inputs) active ``high`` or ``low``
    home_switch: tuple[int, int, str] = (0x60FD, 2, "high")

    def __post_init__(self) -> None:
        for sub, value in self.identity:
            if sub not in IDENTITY_OBJECTS or not 0 <= value <= 0xFFFFFFFF:
                raise ValueError(f"drive {self.name}: identity entry (0x1018:{sub:02X}, {value}) out of range")
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"drive {self.name}: node_id must be 1..127, got {self.node_id}")
        if self.direction not in (1, -1):
            raise ValueError(f"drive {self.name}: direction must be +1 or -1, got {self.direction}")
        if self.abort_connection not in ABORT_CONNECTION:
            raise ValueError(f"drive {self.name}: abort_connection must be one of "
                             f"{', '.join(ABORT_CONNECTION)}, got {self.abort_connection!r}")
        if self.polarity not in (None, "normal", "inverted"):
            raise ValueError(f"drive {self.name}: polarity must be normal or inverted, got {self.polarity!r}")
        obj, bit, active = self.home_switch
        if obj != 0x60FD or not 0 <= bit <= 31 or active not in ("high", "low"):
            raise ValueError(f"drive {self.name}: home_switch must be a bit 0..31 of 0x60FD (digital inputs), "
                             f"active high or low, got object 0x{obj:04X}, bit {bit}, active {active!r}")
        if not 0 < self.max_force_n / self.rated_force_n * 1000 <= 32767:
            raise ValueError(f"drive {self.name}: max_force_n / rated_force_n out of range")
        mapped_r = [i for p in self.rpdos for i in p.objects]
        own_r = [i for i in mapped_r if i in PDO_OBJECTS]
        if sorted(own_r) != sorted(RPDO_OBJECTS):
            raise ValueError(f"drive {self.name}: the RPDOs must map 0x6040 and 0x6071 once each, "
                             f"got {', '.join(object_label(i) for i in own_r)}")
        if len(set(mapped_r)) != len(mapped_r):
            raise ValueError(f"drive {self.name}: an object is mapped into two RPDOs")
        for p in self.tpdos:
            if p.values:
                raise ValueError(f"drive {self.name}: TPDO {p.number} gives values (only an RPDO sends constants)")
        mapped_t = [i for p in self.tpdos for i in p.objects]
        for i in mapped_t:
            if i in PDO_OBJECTS and i not in TPDO_OBJECTS:
                raise ValueError(f"drive {self.name}: {object_label(i)} cannot be mapped into a TPDO")
        if len(set(mapped_t)) != len(mapped_t):
            raise ValueError(f"drive {self.name}: an object is mapped into two TPDOs")
        if 0x6041 not in mapped_t or 0x6064 not in mapped_t:
            raise ValueError(f"drive {self.name}: the TPDOs must map 0x6041 and 0x6064")
        for p in self.rpdos + self.tpdos:
            if p.typed and p.size > 64:
                raise ValueError(f"drive {self.name}: PDO {p.number} has {p.size} bytes (max 64)")
        feedback = [p for p in self.tpdos if 0x6064 in p.objects][0]
        if feedback.every != 1:
            raise ValueError(f"drive {self.name}: the TPDO with 0x6064 must go on every SYNC")

    @property
    def extra_objects(self) -> tuple[tuple[int, str, str], ...]:
        """The extra TPDO objects (object key, struct code, EDS ParameterName), in mapping order: what
        the codec decodes into its extras and the cycle carries into telemetry and status (the
        typed ones: an untyped one never passes the EDS check)."""
        return tuple(e for p in self.tpdos for i in p.objects for e in p.extras if e[0] == i and e[1])

    # unit conversions, once, here
    @property
    def permille_per_n(self) -> float:
        return 1000.0 / self.rated_force_n

    @property
    def max_torque_permille(self) -> int:
        return int(round(self.max_force_n * self.permille_per_n))

    @property
    def home_switch_mask(self) -> int:
        return 1 << self.home_switch[1]

    @property
    def home_switch_invert(self) -> int:
        """The home switch's bit when it is active low (0 when high)."""
        return self.home_switch_mask if self.home_switch[2] == "low" else 0

    def counts(self, metres: float) -> int:
        return int(round(metres * self.counts_per_m * self.direction))

    def rpdo_cob_id(self, number: int) -> int:
        return 0x100 + 0x100 * number + self.node_id       # 0x200, 0x300, ... + node

    def tpdo_cob_id(self, number: int) -> int:
        return 0x080 + 0x100 * number + self.node_id       # 0x180, 0x280, ... + node


@dataclass(frozen=True)
class NetworkSettings:
    buses: tuple[BusSettings, ...]
    drives: tuple[DriveSettings, ...]
    cycle_rate_hz: float = 5000.0           #: SYNC rate (= the daemon's cycle rate; 0x1006)
    master_node_id: int = 127               #: the master's heartbeat is 0x700 + this
    master_heartbeat_ms: int = 20           #: the master's heartbeat period
    load_warning: float = 0.8               #: warn above this bus load (fraction)
    eds: str | None = None                  #: the drives' EDS (None: drivers.master.DEFAULT_EDS, the simulated drive's)
    extra: dict = field(default_factory=dict)
    #: start-up timeouts in wall seconds, per SDO reply, for every boot-up, to reach a CiA 402 state
    #: (None: drivers.master.Master's defaults, 0.3, 2 and 1 s); a slow machine needs more
    sdo_timeout_s: float | None = None
    boot_timeout_s: float | None = None
    state_timeout_s: float | None = None
    #: how long, from the NMT reset node, a start-up waits for drives that have not booted once
    #: ``boot_timeout_s`` is over (None: indefinitely; 0: no longer than ``boot_timeout_s``)
    boot_wait_s: float | None = 0.0

    def __post_init__(self) -> None:
        names = [b.name for b in self.buses]
        if len(set(names)) != len(names):
            raise ValueError("two buses have the same name")
        for d in self.drives:
            if d.bus not in names:
                raise ValueError(f"drive {d.name}: unknown bus {d.bus!r} (buses: {', '.join(names)})")
        seen = set()
        for d in self.drives:
            if (d.bus, d.node_id) in seen:
                raise ValueError(f"drive {d.name}: node_id {d.node_id} used twice on bus {d.bus!r}")
            seen.add((d.bus, d.node_id))
            if d.node_id == self.master_node_id:
                raise ValueError(f"drive {d.name}: node_id {d.node_id} is the master's")

    @property
    def period_us(self) -> int:
        return int(round(1e6 / self.cycle_rate_hz))

    def bus(self, name: str) -> BusSettings:
        return next(b for b in self.buses if b.name == name)

    def drives_on(self, name: str) -> tuple[DriveSettings, ...]:
        return tuple(d for d in self.drives if d.bus == name)


def extra_columns(drives) -> list[tuple[str, int, str, str, str]]:
    """Every drive's extra TPDO objects in order, as the codec's extras array holds them: (drive
    name, object key (:func:`object_key`), struct code, EDS ParameterName, telemetry column
    ``<drive>_<name>``, e.g. ``q1_modes_of_operation_display``, ``q1_physical_outputs`` for
    0x60FE:01: lower case, digits and single underscores, a valid field name of the MCAP
    recording's ros2msg schema too).  A sub-entry's name is its own ParameterName, or, when another
    extra of the drive has the same column, ``<parent> <sub-entry>`` (arrowd.config.bus)."""
    return [(d.name, index, code, name, f"{column_name(d.name)}_{column_name(name)}")
            for d in drives for index, code, name in d.extra_objects]
