"""Extra RPDO objects: an RPDO maps, beside 0x6040 and 0x6071, any object the drive's EDS marks
PDO-mappable and writable, with a constant from the configuration (``{object: 0x6060, value: 10}``
in its ``objects``) that every RPDO frame carries: typed and range-checked from the EDS at
``--check`` and start-up (one line per problem), encoded once at start-up into the RPDO's bytes
(both codec paths, against tests/oracles/drivers_cyclic.py), stored by the soft plant's drives
(an SDO upload reads the value sent).
"""

from __future__ import annotations

import struct
from dataclasses import replace

import canopen
import numpy as np
import pytest
from canopen.objectdictionary import ODVariable, datatypes
from edsvariants import with_objects
from test_batchio import Rig

from arrowd import daemon
from arrowd.config.bus import network_settings
from arrowd.errors import ConfigError
from drivers.master import DEFAULT_EDS
from drivers.netcheck import drive_problems, value_problems
from drivers.settings import TYPE_RANGES, BusSettings, DriveSettings, NetworkSettings, PdoSettings

from cyclehelp import run_until, sim_config
from oracles.drivers_cyclic import ReferenceCodec, datagram_fields


def _rpdos(yaml_list: str) -> str:
    return f"drives:\n  defaults:\n    rpdos: {yaml_list}\n"


# ------------------------------------------------------------------ configuration
def test_an_rpdo_maps_eds_objects_with_their_values_typed_from_the_eds():
    cfg = sim_config(_rpdos("[{number: 1, objects: [0x6040, 0x6071]}, "
                            "{number: 2, objects: [{object: 0x6060, value: 10}, {object: 0x6072, value: 1500}]}]"))
    net = network_settings(cfg)                                  # no problem at --check
    r = net.drives[0].rpdos[1]
    assert r.objects == (0x6060, 0x6072)
    assert r.extras == ((0x6060, "b", "Modes of operation"), (0x6072, "H", "Max torque"))
    assert r.values == ((0x6060, 10), (0x6072, 1500)) and r.size == 3
    assert r.constant_data() == struct.pack("<bH", 10, 1500)
    assert net.drives[0].extra_objects == ()                    # nothing arrives in the row from it
    assert net.drives[0].rpdos[0].constant_data() == bytes(4)


def test_every_problem_of_an_rpdo_extra_is_one_line_naming_drive_rpdo_object_and_value():
    cfg = sim_config(_rpdos(
        "[{number: 1, objects: [0x6040, 0x6071, {object: 0x6060, value: 200}]}, "
        "{number: 2, objects: [{object: 0x2345, value: 1}, {object: 0x1008, value: 1}, "
        "{object: 0x6061, value: 1}, 0x6072]}]"))
    with pytest.raises(ConfigError) as err:
        network_settings(cfg)
    lines = str(err.value).splitlines()
    assert len(lines) == 6 * 5, lines
    mine = [ln.split("node 1: ", 1)[1] for ln in lines if "(q1)" in ln]
    assert mine == [
        "RPDO 1 maps 0x6060 (Modes of operation) = 200: out of the range of its type INTEGER8 (-128..127)",
        "RPDO 2 maps 0x2345, which is not in the drive's EDS",
        "RPDO 2 maps 0x1008 (Manufacturer device name), which the EDS does not mark PDO-mappable",
        "RPDO 2 maps 0x6061 (Modes of operation display), which is ro (an RPDO needs it writable)",
        "RPDO 2 maps 0x6072 (Max torque) with no value: an RPDO's extra object sends a constant, "
        "{object: 0x6072, value: V} in its objects"], mine
    cfg = sim_config(_rpdos("[{number: 1, objects: [0x6040, 0x6071, {object: 0x6060, value: 1.5}]}]"))
    with pytest.raises(ConfigError) as err:
        network_settings(cfg)
    assert str(err.value).splitlines()[0].endswith(
        "node 1: RPDO 1 maps 0x6060 (Modes of operation) = 1.5: its type INTEGER8 takes an integer (-128..127)")


@pytest.mark.parametrize("entry, message", [
    ("{object: 0x6040, value: 1}", "0x6040 (controlword) is arrowd's own"),
    ("{object: 0x6060, value: yes}", "the value of 0x6060 must be a number"),
    ("{object: 0x6060, val: 10}", "an object with its value is {object: INDEX, value: V}"),
    ("0x6041", "0x6041 cannot be mapped here"),
])
def test_an_rpdo_entry_arrowd_cannot_read_is_refused_at_load(entry, message):
    with pytest.raises(ConfigError, match="rpdos") as err:
        sim_config(_rpdos(f"[{{number: 1, objects: [0x6040, 0x6071, {entry}]}}]"))
    assert message in str(err.value), str(err.value)


def test_a_tpdo_entry_takes_no_value():
    with pytest.raises(ConfigError, match="expected a list of object indexes"):
        sim_config("drives:\n  defaults:\n    tpdos: [{number: 1, objects: [0x6041, 0x6064, "
                   "{object: 0x6061, value: 10}]}]\n")


def test_an_rpdo_type_no_pdo_encodes_and_a_frame_too_long_are_lines_of_the_check():
    od = canopen.import_od(DEFAULT_EDS)
    od[0x1008].pdo_mappable, od[0x1008].access_type = True, "rw"      # VISIBLE_STRING, mappable here
    big = PdoSettings(1, (0x6040, 0x6071, 0x6072, 0x6060, 0x607C), extras=(
        (0x6072, "H", "Max torque"), (0x6060, "b", "Modes of operation"), (0x607C, "i", "Home offset")),
        values=((0x6072, 1), (0x6060, 10), (0x607C, -5)))
    od[0x607C].pdo_mappable = True
    d = DriveSettings("q1", 1, "b0", rpdos=(big, PdoSettings(2, (0x1008,), extras=((0x1008, "", ""),),
                                                             values=((0x1008, 1),))))
    net = NetworkSettings(buses=(BusSettings("b0"),), drives=(d,))
    assert [p for p in drive_problems(d, net, od) if "RPDO" in p] == [
        "RPDO 1 maps 11 bytes (0x6040, 0x6071, 0x6072, 0x6060, 0x607C); a classic CAN frame on bus 'b0' "
        "carries at most 8 (fd: true on the bus carries 64)",
        "RPDO 2 maps 0x1008 (Manufacturer device name), whose data type 0x0009 arrowd does not encode "
        "(BOOLEAN, INTEGER8/16/32, UNSIGNED8/16/32, REAL32)"]
    fd = NetworkSettings(buses=(BusSettings("b0", fd=True),), drives=(replace(d, rpdos=(big,)),))
    assert [p for p in drive_problems(fd.drives[0], fd, od) if "RPDO" in p] == []       # 64 bytes in CAN FD


@pytest.mark.parametrize("data_type", sorted(TYPE_RANGES))
def test_a_value_at_its_types_limits_passes_and_one_past_them_is_a_line(data_type):
    name, lo, hi = TYPE_RANGES[data_type]
    step = 1e32 if data_type == 0x8 else 1

    def problems(value):
        p = PdoSettings(2, (0x2000,), extras=((0x2000, "f", "x"),), values=((0x2000, value),))
        return value_problems(p, 0x2000, "x", data_type)

    assert problems(lo) == problems(hi) == []
    for value in (lo - step, hi + step):
        assert problems(value) == [f"RPDO 2 maps 0x2000 (x) = {value!r}: out of the range of its type {name} "
                                   f"({f'{lo:g}..{hi:g}' if data_type == 0x8 else f'{lo}..{hi}'})"]


def test_settings_refuse_an_object_in_two_rpdos_and_a_value_for_no_extra():
    extra = ((0x6060, "b", "Modes of operation"),)
    with pytest.raises(ValueError, match="mapped into two RPDOs"):
        DriveSettings("q1", 1, "b0", rpdos=(PdoSettings(1, (0x6040, 0x6071, 0x6060), extras=extra),
                                            PdoSettings(2, (0x6060,), extras=extra)))
    with pytest.raises(ValueError, match="not a number for one of its extra objects"):
        PdoSettings(1, (0x6040, 0x6071), values=((0x6060, 10),))


# ------------------------------------------------------------------ the RPDO bytes
#: one constant of every type an RPDO encodes, on three RPDOs (two with arrowd's own objects)
CONSTANTS = [(0x2001, "b", -100), (0x2002, "B", 200), (0x2003, "h", -30000), (0x2004, "H", 60000),
             (0x2006, "i", -2**31), (0x2007, "I", 2**32 - 1), (0x2008, "f", -3.25e-3)]


def _drive(bus="b0"):
    def pdo(number, own, consts):
        return PdoSettings(number, own + tuple(i for i, _, _ in consts),
                           extras=tuple((i, c, f"obj {i:X}") for i, c, _ in consts),
                           values=tuple((i, v) for i, _, v in consts))
    return DriveSettings(name="q1", node_id=1, bus=bus, rpdos=(
        pdo(1, (0x6040,), CONSTANTS[:3]), pdo(2, (0x6071,), CONSTANTS[3:5]), pdo(3, (), CONSTANTS[5:])))


@pytest.mark.parametrize("batched, fd", [(False, False), (True, False), (False, True), (True, True)])
def test_the_rpdo_bytes_carry_the_constants_on_both_paths_as_the_reference_packs_them(batched, fd):
    drive = _drive()
    rig = Rig(drives=(drive,), fds=(fd,), batched=batched)
    ref = ReferenceCodec((drive,), [0], (fd,))
    cob_ids = {cid for cid, *_ in ref.rpdos}
    rng = np.random.default_rng(29)
    try:
        for _ in range(5):
            cw = rng.integers(0, 1 << 16, 1).astype(np.uint16)
            force = rng.normal(0.0, 400.0, 1)
            rig.codec.send_commands(cw, force)
            sent = {cid: data for cid, data in map(datagram_fields, rig.sent(0)) if cid in cob_ids}
            assert sent == ref.commands(cw, force)
            assert sent[0x201][2:] == struct.pack("<bBh", -100, 200, -30000)
            assert sent[0x301][2:] == struct.pack("<Hi", 60000, -2**31)
            assert sent[0x401] == struct.pack("<If", 2**32 - 1, -3.25e-3)
    finally:
        rig.close()


def test_constant_data_leaves_arrowds_own_objects_zero_at_their_offsets():
    r = _drive().rpdos[1]
    assert r.constant_data() == b"\0\0" + struct.pack("<Hi", 60000, -2**31) and r.size == 8


# ------------------------------------------------------------------ through the cycle on the soft plant
def _vendor_objects(od):
    for name, index, data_type in (("Torque offset", 0x60B2, datatypes.INTEGER16),
                                   ("Brake output", 0x2100, datatypes.BOOLEAN),
                                   ("Vendor setpoint", 0x2101, datatypes.REAL32)):
        v = ODVariable(name, index, 0)
        v.data_type, v.access_type, v.pdo_mappable = data_type, "rw", True
        v.default, v.default_raw = 0, "0"
        od.add_object(v)


@pytest.fixture(scope="module")
def rpdo_cycle(tmp_path_factory):
    """The cycle over CAN on the soft plant, RPDO 2 sending 0x6060 = 10, 0x60B2 = -1234, 0x2100 = 1
    and 0x2101 = 2.5 (a vendor EDS with those objects)."""
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_model
    from arrowd.loop.cycle import Cycle

    eds = with_objects(tmp_path_factory.mktemp("eds") / "vendor-rpdo.eds", _vendor_objects)
    cfg = sim_config(f"drives:\n  eds: {eds}\n  defaults:\n    rpdos: [{{number: 1, objects: [0x6040, 0x6071]}}, "
                     "{number: 2, objects: [{object: 0x6060, value: 10}, {object: 0x60B2, value: -1234}, "
                     "{object: 0x2100, value: 1}, {object: 0x2101, value: 2.5}]}]\n")
    model = load_model(cfg)
    hw = CanopenHardware.from_config(cfg, model, seed=7)
    cyc = Cycle(cfg, model, hw)
    cyc.open()
    yield cyc, hw
    cyc.shutdown()


def _upload(drive, index):
    raw = drive.node.sdo.upload(index, 0)
    return drive.node.object_dictionary[index].decode_raw(raw)


def test_the_simulated_drives_store_the_values_the_rpdos_send(rpdo_cycle):
    cyc, hw = rpdo_cycle
    run_until(cyc, lambda c: c.state == "disabled", 10)
    for _ in range(3):
        cyc.step()
    for drive in hw.plant.drives:
        assert [drive.node.sdo.upload(0x1601, k) for k in range(5)] == [
            struct.pack("<B", 4), struct.pack("<I", 0x60600008), struct.pack("<I", 0x60B20010),
            struct.pack("<I", 0x21000008), struct.pack("<I", 0x21010020)]
        assert _upload(drive, 0x60B2) == -1234 and _upload(drive, 0x2100) is True
        assert _upload(drive, 0x2101) == 2.5 and _upload(drive, 0x6060) == 10
        assert _upload(drive, 0x6061) == 10                   # the mode: CST, as configured


def test_arrowd_check_names_an_rpdo_value_out_of_range_and_passes_one_in_range(capsys, tmp_path):
    bad = sim_config(_rpdos("[{number: 1, objects: [0x6040, 0x6071, {object: 0x6060, value: -129}]}]"))
    path = tmp_path / "rpdo.yaml"
    path.write_text(open(bad.source).read())
    assert daemon.main(["--config", str(path), "--check"]) == 1
    out = capsys.readouterr()
    assert "configuration valid" not in out.out and "Traceback" not in out.err
    assert out.err.startswith("arrowd: ") and ("(q1): node 1: RPDO 1 maps 0x6060 (Modes of operation) = -129: "
                                               "out of the range of its type INTEGER8 (-128..127)") in out.err
    path.write_text(open(bad.source).read().replace("value: -129", "value: -128"))
    assert daemon.main(["--config", str(path), "--check"]) == 0
    assert "configuration valid" in capsys.readouterr().out
