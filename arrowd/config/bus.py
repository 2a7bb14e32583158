"""The optional ``buses`` and ``drives`` sections: CAN buses and CiA 402 drives, parsed into the
drivers' own settings (:mod:`drivers.settings`). :func:`network_settings` joins them with
``loop.rate_hz`` (the SYNC rate) into a :class:`drivers.settings.NetworkSettings`.

::

    buses:
      master_node_id: 127          # the master's heartbeat is 0x700 + this
      master_heartbeat_ms: 20
      load_warning: 0.8            # --check warns above this load
      sdo_timeout_ms: 300          # start-up, wall clock: per SDO reply, for every boot-up, to
      boot_timeout_ms: 2000        #   reach a CiA 402 state (a slow machine or a long bus needs more)
      state_timeout_ms: 1000
      boot_wait_s: null            # drives that have not booted: awaited indefinitely (or N s), socket served
      channels:
        - {name: arrow0, interface: virtual, channel: arrow0, bitrate: 1000000, fd: false,
           data_bitrate: 5000000, record: null}        # record: a .blf/.asc/.log bus recording
    drives:
      eds: arrow-drive.eds         # next to this file, else the shipped one; a real drive's EDS replaces it
      defaults: {counts_per_m: 1.0e7, rated_force_n: 200.0, ...}   # any DriveSettings key
      axes:
        - {name: q1, node_id: 1, bus: arrow0}          # any default may be overridden here
        - {name: q2, node_id: 2, bus: arrow0,
           identity: {vendor_id: 0x00000A77, product_code: 0x00415257, revision: 0x00010000},  # 0x1018, any subset
           dcf: q2.dcf}                                # vendor parameters: a DCF or "0xIIII[:SS] = value" lines
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from arrowd import shipped
from arrowd.config.reader import Section
from arrowd.errors import ConfigError
from drivers.busload import load_table, max_feasible_rate_hz, network_load
from drivers.linkinfo import compare, read_link
from drivers.settings import (
    ABORT_CONNECTION,
    EXTRA_TYPES,
    IDENTITY_OBJECTS,
    PDO_OBJECTS,
    RPDO_OBJECTS,
    TPDO_OBJECTS,
    BusSettings,
    DriveSettings,
    NetworkSettings,
    PdoSettings,
    column_name,
    extra_columns,
    is_object_key,
    object_index,
    object_label,
    parse_object,
)

#: the simulated drive's EDS, shipped with arrowd (``drives.eds`` when the file names none)
DEFAULT_EDS_NAME = "arrow-drive.eds"


def shipped_or_local(sec: Section, key: str, what: str) -> str:
    """The file ``sec[key]`` names: relative to the configuration file that holds the key, or, for
    a bare name not found there, the shipped file of that name (:func:`arrowd.shipped.resolve`)."""
    name = sec.str(key)
    found = shipped.resolve(name, sec.file_of(key))
    if found is None or not found.is_file():
        raise sec.error(key, f"no such {what} file: {name!r} (neither next to "
                             f"{sec.file_of(key)} nor a shipped file)")
    return str(found)


@dataclass(frozen=True)
class BusesConfig:
    buses: tuple[BusSettings, ...]
    master_node_id: int
    master_heartbeat_ms: int
    load_warning: float
    sdo_timeout_s: float = 0.3
    #: after NMT reset node, the wait for the boot-ups of the drives that are powered; a drive
    #: still silent then is awaited as boot_wait_s says
    boot_timeout_s: float = 2.0
    state_timeout_s: float = 1.0
    #: how long from the NMT reset the start-up waits for drives that have not booted (a cabinet
    #: powered after the PC), serving the socket meanwhile; null: indefinitely (a service); 0: no
    #: longer than boot_timeout_ms; then the start-up fails naming them
    boot_wait_s: float | None = None


@dataclass(frozen=True)
class DrivesConfig:
    drives: tuple[DriveSettings, ...]
    eds: str | None
    bus_where: tuple[str, ...]       #: "file:line: drives.axes[i].bus" per drive, for later errors
    #: "file:line: <key path>" where each drive's max_force_n was set (axis, defaults, or the axis
    #: itself when the drivers' default applies), for the checks against control.force_limit_n
    force_where: tuple[str, ...] = ()
    axes_where: str = ""             #: "file:line: drives.axes"
    where: tuple[str, ...] = ()      #: "file:line: drives.axes[i]" per drive, for the EDS's problems


def parse_buses(sec: Section) -> BusesConfig:
    out = []
    for b in sec.sections("channels", min_len=1):
        name = b.str("name")
        try:
            bus = BusSettings(
                name=name,
                interface=b.str("interface", "virtual"),
                channel=b.str("channel", name),
                bitrate=b.int("bitrate", 1_000_000, minval=10_000, maxval=1_000_000),
                fd=b.bool("fd", False),
                data_bitrate=b.int("data_bitrate", 5_000_000, minval=1_000_000, maxval=12_000_000),
                record=b.str("record", None),
            )
        except ValueError as exc:
            if isinstance(exc, ConfigError):
                raise
            raise b.error(None, str(exc)) from None
        if bus.record is not None and Path(bus.record).suffix.lower() not in (".blf", ".asc", ".log", ".csv", ".trc"):
            raise b.error("record", f"a recording must end in .blf, .asc or .log, got {bus.record!r}")
        b.check_unused()
        out.append(bus)
    names = [b.name for b in out]
    for k, name in enumerate(names):
        if name in names[:k]:
            raise sec.error("channels", f"bus name {name!r} used twice")
    cfg = BusesConfig(
        buses=tuple(out),
        master_node_id=sec.int("master_node_id", 127, minval=1, maxval=127),
        master_heartbeat_ms=sec.int("master_heartbeat_ms", 20, minval=1, maxval=65535),
        load_warning=sec.float("load_warning", 0.8, above=0.0, maxval=1.0),
        sdo_timeout_s=sec.float("sdo_timeout_ms", 300.0, above=0.0) * 1e-3,
        boot_timeout_s=sec.float("boot_timeout_ms", 2000.0, above=0.0) * 1e-3,
        state_timeout_s=sec.float("state_timeout_ms", 1000.0, above=0.0) * 1e-3,
        boot_wait_s=sec.float("boot_wait_s", None, minval=0.0),
    )
    sec.check_unused()
    return cfg


def _object(sec: Section, key: str, v: Any, example: str, whole: Any) -> int:
    """One mapped object of ``sec[key]``: an index (sub-index 0) or the string ``"0xIIII:SS"``, as
    its key (:func:`drivers.settings.object_key`)."""
    if isinstance(v, str):
        parsed = parse_object(v)
        if parsed is None:
            raise sec.error(key, f"{v!r} is no object: an index such as 0x6061 or \"INDEX:SUB\" with the "
                                 "sub-index in hex, such as \"0x60FE:01\"")
        if not is_object_key(parsed):
            raise sec.error(key, f"{v!r}: 0x{object_index(parsed)[0]:X} is no object index (0x1000..0xFFFF)")
        return parsed
    if not isinstance(v, int) or isinstance(v, bool):
        raise sec.error(key, f"expected a list of object indexes such as {example}, got {whole!r}")
    if not 0x1000 <= v <= 0xFFFF:
        raise sec.error(key, f"0x{v:X} is no object index (0x1000..0xFFFF)")
    return v


def _objects(sec: Section, key: str, own: tuple[int, ...],
             valued: bool) -> tuple[tuple[int, ...], tuple[tuple[int, int | float], ...]]:
    """The objects of a PDO and, for an RPDO (``valued``), the constants of its extras: an entry is
    an index, ``"INDEX:SUB"`` (a sub-entry, e.g. ``"0x60FE:01"``), or ``{object: INDEX or
    "INDEX:SUB", value: V}`` (an RPDO's extra, the value it sends in every frame); each as its key
    (:func:`drivers.settings.object_key`).  Of arrowd's own objects only ``own`` may be mapped
    here; any other object is an extra, checked against the EDS by :mod:`drivers.netcheck`."""
    value = sec.raw(key)
    example = "[0x6040, 0x6071, {object: 0x6060, value: 10}]" if valued else "[0x6041, 0x6064]"
    if not isinstance(value, list) or not value:
        raise sec.error(key, f"expected a list of object indexes such as {example}, got {value!r}")
    indexes, values = [], []
    for v in value:
        if isinstance(v, dict) and valued:
            if set(v) != {"object", "value"} or isinstance(v["object"], bool) \
                    or not isinstance(v["object"], (int, str)):
                raise sec.error(key, f"an object with its value is {{object: INDEX, value: V}}, got {v!r}")
            obj = _object(sec, key, v["object"], example, value)
            if isinstance(v["value"], bool) or not isinstance(v["value"], (int, float)):
                raise sec.error(key, f"the value of {object_label(obj)} must be a number, got {v['value']!r}")
            if obj in PDO_OBJECTS:
                raise sec.error(key, f"{object_label(obj)} ({PDO_OBJECTS[obj][1]}) is arrowd's own: "
                                     "the cycle sends it, it takes no value")
            values.append((obj, v["value"]))
            v = obj
        else:
            v = _object(sec, key, v, example, value)
        if v in PDO_OBJECTS and v not in own:
            raise sec.error(key, f"0x{v:04X} cannot be mapped here (arrowd's own here: "
                                 f"{', '.join(f'0x{a:04X} {PDO_OBJECTS[a][1]}' for a in own)}; "
                                 "or an object of the EDS)")
        indexes.append(v)
    return tuple(indexes), tuple(values)


def _pdos(sec: Section, key: str, own: tuple[int, ...]) -> tuple[PdoSettings, ...]:
    """The PDOs under ``key``; an object outside arrowd's own an untyped extra until the EDS is
    read (:func:`_typed_extras`)."""
    out = []
    for p in sec.sections(key, min_len=1):
        number = p.int("number", minval=1, maxval=4)
        objects, values = _objects(p, "objects", own, key == "rpdos")
        pdo = PdoSettings(number=number, objects=objects, every=p.int("every", 1, minval=1, maxval=240),
                          extras=tuple((i, "", "") for i in objects if i not in PDO_OBJECTS), values=values)
        p.check_unused()
        out.append(pdo)
    return tuple(out)


def _drive_fields(sec: Section, base: dict[str, Any]) -> dict[str, Any]:
    f = dict(base)
    if sec.has("counts_per_m"):
        f["counts_per_m"] = sec.float("counts_per_m", above=0.0)
    if sec.has("direction"):
        f["direction"] = sec.int("direction", minval=-1, maxval=1)
        if f["direction"] == 0:
            raise sec.error("direction", "must be +1 or -1, got 0")
    if sec.has("rated_force_n"):
        f["rated_force_n"] = sec.float("rated_force_n", above=0.0)
    if sec.has("max_force_n"):
        f["max_force_n"] = sec.float("max_force_n", above=0.0)
    if sec.has("position_limits_m"):
        f["position_limits_m"] = sec.range("position_limits_m")
    if sec.has("quick_stop_decel_m_s2"):
        f["quick_stop_decel_m_s2"] = sec.float("quick_stop_decel_m_s2", above=0.0)
    if sec.has("quick_stop_option"):
        f["quick_stop_option"] = sec.int("quick_stop_option", minval=0, maxval=8)
    if sec.has("following_error_window_m"):
        f["following_error_window_m"] = sec.float("following_error_window_m", above=0.0)
    if sec.has("homing_method"):       # null: the homing objects are not written
        f["homing_method"] = (None if sec.raw("homing_method") is None
                              else sec.int("homing_method", minval=-128, maxval=127))
    if sec.has("home_switch"):         # which input carries the home switch, and its level
        hs = sec.section("home_switch")
        obj = hs.int("object", 0x60FD, minval=0x60FD, maxval=0x60FD)
        f["home_switch"] = (obj, hs.int("bit", 2, minval=0, maxval=31), hs.str("active", "high", choices=("high", "low")))
        hs.check_unused()
    if sec.has("polarity"):
        f["polarity"] = sec.str("polarity", choices=("normal", "inverted"))
    if sec.has("homing_speeds_m_s"):
        v = sec.vector("homing_speeds_m_s", 2, above=0.0)
        f["homing_speeds_m_s"] = (float(v[0]), float(v[1]))
    if sec.has("homing_accel_m_s2"):
        f["homing_accel_m_s2"] = sec.float("homing_accel_m_s2", above=0.0)
    if sec.has("home_offset_m"):
        f["home_offset_m"] = sec.float("home_offset_m")
    for key in ("heartbeat_ms", "heartbeat_timeout_ms", "master_timeout_ms"):
        if sec.has(key):
            f[key] = sec.int(key, minval=1, maxval=65535)
    if sec.has("abort_connection"):
        f["abort_connection"] = sec.str("abort_connection", choices=ABORT_CONNECTION)
    if sec.has("rpdos"):
        f["rpdos"] = _pdos(sec, "rpdos", RPDO_OBJECTS)
    if sec.has("tpdos"):
        f["tpdos"] = _pdos(sec, "tpdos", TPDO_OBJECTS + RPDO_OBJECTS)
    if sec.has("identity"):
        ident = sec.section("identity")
        f["identity"] = tuple((sub, ident.int(key, minval=0, maxval=0xFFFFFFFF))
                              for sub, (key, _) in IDENTITY_OBJECTS.items() if ident.has(key))
        ident.check_unused()
    if sec.has("dcf"):
        path = Path(sec.str("dcf"))
        if not path.is_absolute():
            path = Path(sec.file_of("dcf")).resolve().parent / path
        if not path.is_file():
            raise sec.error("dcf", f"no such parameter file: {path}")
        f["dcf"] = str(path)
        f["_dcf_where"] = f"{sec.where('dcf')}: {sec.key_path('dcf')}"
    return f


def parse_drives(sec: Section) -> DrivesConfig:
    defaults: dict[str, Any] = {}
    if sec.has("defaults"):
        d = sec.section("defaults")
        defaults = _drive_fields(d, {})
        d.check_unused()
    drives, wheres, dcf_wheres, force_wheres, axis_wheres = [], [], [], [], []
    names: dict[str, int] = {}
    axes = sec.sections("axes", min_len=1)
    for k, axis in enumerate(axes):
        fields = _drive_fields(axis, defaults)
        fields.update(name=axis.str("name", f"q{k + 1}"),
                      node_id=axis.int("node_id", k + 1, minval=1, maxval=127),
                      bus=axis.str("bus"))
        dcf_wheres.append(fields.pop("_dcf_where", None))
        axis.check_unused()
        if fields["name"] in names:
            raise axis.error("name", f"axis name {fields['name']!r} is already used by "
                                     f"drives.axes[{names[fields['name']]}] (each axis needs its own)")
        names[fields["name"]] = k
        if axis.has("max_force_n"):
            force_wheres.append(f"{axis.where('max_force_n')}: {axis.key_path('max_force_n')}")
        elif "max_force_n" in defaults:
            force_wheres.append(f"{d.where('max_force_n')}: {d.key_path('max_force_n')}")
        else:
            force_wheres.append(f"{axis.where()}: {axis.key_path('max_force_n')} (default "
                                f"{DriveSettings.max_force_n} N)")
        drives.append(fields)
        wheres.append(f"{axis.where('bus')}: {axis.key_path('bus')}")
        axis_wheres.append(f"{axis.where()}: drives.axes[{k}] ({fields['name']})")
    eds = shipped_or_local(sec, "eds", "EDS") if sec.has("eds") else str(shipped.path(DEFAULT_EDS_NAME))
    sec.check_unused()
    for key in ("rpdos", "tpdos"):
        typed = iter(_typed_extras([f[key] for f in drives if key in f], eds, key == "rpdos"))
        for fields in drives:
            if key in fields:
                fields[key] = next(typed)
    for k, (fields, axis) in enumerate(zip(drives, axes, strict=True)):
        try:
            drives[k] = DriveSettings(**fields)
        except ValueError as exc:
            raise axis.error(None, str(exc)) from None
    _check_parameter_files(drives, dcf_wheres, eds)
    return DrivesConfig(drives=tuple(drives), eds=eds, bus_where=tuple(wheres),
                        force_where=tuple(force_wheres), axes_where=f"{sec.where('axes')}: {sec.key_path('axes')}",
                        where=tuple(axis_wheres))


def _typed_extras(tpdos: list[tuple[PdoSettings, ...]], eds: str,
                  rpdo: bool = False) -> list[tuple[PdoSettings, ...]]:
    """Each PDO's extra objects (outside :data:`drivers.settings.PDO_OBJECTS`) typed from the EDS:
    struct code and ParameterName of each that the EDS holds (``od[index][sub]`` for a record's or
    an array's sub-entry), PDO-mappable, readable (a TPDO's) or writable (an RPDO's, ``rpdo``), of
    a type a PDO can carry (:data:`drivers.settings.EXTRA_TYPES`); the others stay untyped for
    :mod:`drivers.netcheck`'s lines.  A TPDO's sub-entry whose name gives the telemetry column of
    another extra of the same drive is named ``<parent> <sub-entry>`` (``Digital outputs Physical
    outputs``) instead.  The EDS is read only when a PDO maps an extra."""
    if not any(i not in PDO_OBJECTS for pdos in tpdos for p in pdos for i in p.objects):
        return tpdos
    import canopen  # heavy: only a mapping with extras needs the EDS here

    from drivers.sdo import od_entry

    od = canopen.import_od(eds)
    out = []
    for pdos in tpdos:
        typed, found = [], {}
        for p in pdos:
            extras = []
            for i in p.objects:
                if i in PDO_OBJECTS:
                    continue
                var = od_entry(od, *object_index(i))
                if (var is not None and var.pdo_mappable and (var.writable if rpdo else var.readable)
                        and var.data_type in EXTRA_TYPES):
                    extras.append((i, EXTRA_TYPES[var.data_type], var.name))
                    found[i] = var
                else:
                    extras.append((i, "", ""))
            typed.append(replace(p, extras=tuple(extras)))
        out.append(tuple(typed) if rpdo else _distinct_names(tuple(typed), found))
    return out


def _distinct_names(pdos: tuple[PdoSettings, ...], found: dict) -> tuple[PdoSettings, ...]:
    """``pdos`` (one drive's TPDOs) with each sub-entry whose column another extra of the drive has
    too named ``<parent's ParameterName> <its own>``; a column still shared is a line of
    :mod:`drivers.netcheck`."""
    columns = [column_name(name) for p in pdos for _, code, name in p.extras if code]
    shared = {c for c in columns if columns.count(c) > 1}
    if not shared:
        return pdos
    return tuple(replace(p, extras=tuple(
        (i, code, f"{found[i].parent.name} {name}" if code and object_index(i)[1] and column_name(name) in shared
         else name) for i, code, name in p.extras)) for p in pdos)


def _check_parameter_files(drives: list[DriveSettings], wheres: list[str | None], eds: str) -> None:
    """Read each drive's vendor parameter file against the EDS now, so that a typo stops
    ``--check`` and start-up with its file and line (the drive itself judges the values)."""
    from drivers.commissioning import parameters_od  # canopen: heavy, only for a parameter file

    for d, where in zip(drives, wheres):
        if d.dcf is None:
            continue
        try:
            parameters_od(d.dcf, eds, d.node_id)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None


def network_settings(cfg: Any) -> NetworkSettings:
    """The drivers' settings from a loaded configuration (``buses``, ``drives``, ``loop.rate_hz``).

    :raises ConfigError: if a section is missing or a drive names an unknown bus / a used node-ID.
    """
    buses, drives = cfg.buses, cfg.drives
    if buses is None or drives is None:
        raise ConfigError(f"{cfg.source}: the CANopen path needs both the 'buses' and 'drives' sections")
    loop = getattr(cfg, "loop", None)
    rate = float(loop.rate_hz) if loop is not None else 5000.0
    names = [b.name for b in buses.buses]
    seen: dict[tuple[str, int], str] = {}
    for d, where in zip(drives.drives, drives.bus_where):
        if d.bus not in names:
            raise ConfigError(f"{where}: unknown bus {d.bus!r} (buses: {', '.join(names)})")
        if (d.bus, d.node_id) in seen:
            raise ConfigError(f"{where}: node_id {d.node_id} of {d.name} is used by {seen[(d.bus, d.node_id)]} "
                              f"on bus {d.bus!r}")
        if d.node_id == buses.master_node_id:
            raise ConfigError(f"{where}: node_id {d.node_id} of {d.name} is the master's (buses.master_node_id)")
        seen[(d.bus, d.node_id)] = d.name
    try:
        net = NetworkSettings(buses=buses.buses, drives=drives.drives, cycle_rate_hz=rate,
                              master_node_id=buses.master_node_id,
                              master_heartbeat_ms=buses.master_heartbeat_ms,
                              load_warning=buses.load_warning, eds=drives.eds,
                              sdo_timeout_s=buses.sdo_timeout_s, boot_timeout_s=buses.boot_timeout_s,
                              state_timeout_s=buses.state_timeout_s, boot_wait_s=buses.boot_wait_s)
    except ValueError as exc:
        raise ConfigError(f"{cfg.source}: {exc}") from None
    return _against_eds(net, drives)


def _against_eds(net: NetworkSettings, drives: DrivesConfig) -> NetworkSettings:
    """The drives' settings checked against their EDS and buses (:mod:`drivers.netcheck`: one line
    per problem, all of them in one ConfigError), with ``polarity`` folded into ``direction`` for
    a drive whose EDS has no 0x607E (the conversion's sign)."""
    import canopen  # heavy, and only the CANopen path needs it

    from drivers.master import DEFAULT_EDS
    from drivers.netcheck import network_problems

    eds = net.eds or DEFAULT_EDS
    od = canopen.import_od(eds)
    out = []
    for d in net.drives:
        if d.polarity == "inverted" and 0x607E not in od:
            d = replace(d, direction=-d.direction, polarity=None)
        elif d.polarity is not None and 0x607E not in od:
            d = replace(d, polarity=None)
        out.append(d)
    net = replace(net, drives=tuple(out))
    wheres = drives.where or tuple(f"drives.axes[{k}] ({d.name})" for k, d in enumerate(net.drives))
    lines = [f"{where}: node {d.node_id}: {line}"
             for d, where, problems in zip(net.drives, wheres, network_problems(net, [od] * len(net.drives), eds))
             for line in problems]
    if lines:
        raise ConfigError("\n".join(lines))
    return net


def extra_columns_line(cfg: Any) -> str | None:
    """``arrowd --check``'s line of the telemetry columns the drives' extra TPDO objects add, in
    the row's order (:func:`drivers.settings.extra_columns`, what the daemon's telemetry layout
    holds), e.g. ``telemetry: extra columns q1_modes_of_operation_display, ...``; None without."""
    columns = [c[4] for c in extra_columns(cfg.drives.drives)] if cfg.drives is not None else []
    return f"telemetry: extra columns {', '.join(columns)}" if columns else None


def bus_load_report(cfg: Any) -> tuple[str, int]:
    """The bus-load table of ``arrowd --check`` and its exit status: 1 when a bus with a wire is
    over 100 % (worst-case stuffing) at ``loop.rate_hz``, naming the highest rate that fits."""
    if cfg.buses is None and cfg.drives is None:
        return "bus load: no CAN buses configured (no buses/drives sections)", 0
    net = network_settings(cfg)
    # SocketCAN buses: the bit rates the links really have where they have them (a vcan has none)
    link_lines, planned = [], []
    for b in net.buses:
        if b.interface == "socketcan":
            link = read_link(b.channel)
            if isinstance(link, str):
                link_lines.append(f"warning: bus {b.name!r}: cannot read the link: {link}; planned with "
                                  "the configured bit rates")
            else:
                link_lines += [f"warning: {w}" for w in compare(b, link)]
                if link.bitrate is not None:
                    b = replace(b, bitrate=link.bitrate, data_bitrate=link.data_bitrate or b.data_bitrate)
                    link_lines.append(f"bus {b.name!r}: planned with the link's {b.bitrate} bit/s"
                                      + (f" / {b.data_bitrate} bit/s" if b.fd else ""))
                else:
                    b = replace(b, virtual_link=link.kind == "vcan")
                    link_lines.append(f"bus {b.name!r}: {link.name} is a {link.kind} link without bit "
                                      "timing" + (" (no wire: its load is shown, never refused)"
                                                  if b.virtual_link else "; planned with the configured bit rates"))
        planned.append(b)
    net = replace(net, buses=tuple(planned))
    loads = network_load(net)
    lines = [f"bus load at {net.cycle_rate_hz:g} Hz (SYNC + RPDOs + TPDOs per cycle, heartbeats; "
             "frame lengths of Linux can/length.h, without and with worst-case bit stuffing):",
             load_table(loads)]
    rc = 0
    over = [b for b in loads if b.over]
    if over:
        rc = 1
        lines.append(f"error: bus {', '.join(repr(b.bus.name) for b in over)} over 100 % at "
                     f"{net.cycle_rate_hz:g} Hz; the highest feasible cycle rate is "
                     f"{max_feasible_rate_hz(loads):.0f} Hz (loop.rate_hz), or use more buses, "
                     "CAN FD or smaller PDOs")
    for b in loads:
        if b.limited and not b.over and b.load_worst > net.load_warning:
            lines.append(f"warning: bus {b.bus.name!r} at {100 * b.load_worst:.0f} % (worst case), above "
                         f"buses.load_warning {100 * net.load_warning:.0f} %")
    return "\n".join(lines + link_lines), rc
