"""PDO objects with a sub-index: ``"INDEX:SUB"`` in a TPDO's or an RPDO's ``objects`` (the digital
outputs 0x60FE:01, a vendor record's entry), typed from the EDS's sub-entry, refused in one line
per problem, mapped as ``index << 16 | sub << 8 | bits``, carried into telemetry and ``status``
under the sub-entry's name, held by the soft plant's drives (an SDO upload reads what the RPDO
sent, a TPDO sends it); the soft plant's mode switched by an RPDO's 0x6060 as by SDO; and the
extra telemetry columns listed by ``arrowd --check``.
"""

from __future__ import annotations

import struct

import canopen
import pytest
from canopen.objectdictionary import ODRecord, ODVariable, datatypes
from edsvariants import with_objects

from arrowd import daemon
from arrowd.config.bus import extra_columns_line, network_settings
from arrowd.errors import ConfigError
from arrowd.supervisor.handlers import drive_object_values
from drivers.configuration import configuration
from drivers.master import DEFAULT_EDS
from drivers.settings import extra_columns, object_index, object_key, object_label, parse_object

from cyclehelp import run_until, sim_config, telemetry_cycle

RPDOS = ('rpdos: [{number: 1, objects: [0x6040, 0x6071]}, '
         '{number: 2, objects: [{object: "0x60FE:01", value: 0x10000}, {object: 0x6060, value: 10}]}]')
TPDOS = ('tpdos: [{number: 1, objects: [0x6041, 0x6064]}, {number: 2, objects: [0x60FD, "0x60FE:01"]}, '
         '{number: 3, objects: [0x6061, "0x60FE:02"]}]')
YAML = f"drives:\n  defaults:\n    {RPDOS}\n    {TPDOS}\n"


def _pdos(rpdos: str = "", tpdos: str = "", eds: str | None = None) -> str:
    return ("drives:\n" + (f"  eds: {eds}\n" if eds else "") + "  defaults:\n"
            + (f"    rpdos: {rpdos}\n" if rpdos else "") + (f"    tpdos: {tpdos}\n" if tpdos else ""))


def _problems(cfg) -> list[str]:
    with pytest.raises(ConfigError) as err:
        network_settings(cfg)                       # the daemon's and --check's validation
    return str(err.value).splitlines()


# ------------------------------------------------------------------ keys and configuration
def test_an_object_key_is_the_index_for_sub_index_0_and_index_shifted_with_the_sub_index_else():
    assert object_key(0x6060, 0) == 0x6060 and object_key(0x60FE, 1) == 0x60FE01
    assert object_index(0x6060) == (0x6060, 0) and object_index(0x60FE01) == (0x60FE, 1)
    assert object_label(0x6060) == "0x6060" and object_label(0x60FE01) == "0x60FE:01"
    assert parse_object("0x60FE:01") == parse_object("0x60fe:0x1") == 0x60FE01
    assert parse_object("0x6060:00") == 0x6060
    assert [parse_object(t) for t in ("0x60FE:1x", "0x60FE", "60FE:01", "0x60FE:100")] == [None] * 4


def test_sub_entries_are_typed_named_and_valued_from_the_eds():
    net = network_settings(sim_config(YAML))       # no problem at --check
    d = net.drives[0]
    assert d.rpdos[1].objects == (0x60FE01, 0x6060)
    assert d.rpdos[1].extras == ((0x60FE01, "I", "Physical outputs"), (0x6060, "b", "Modes of operation"))
    assert d.rpdos[1].values == ((0x60FE01, 0x10000), (0x6060, 10)) and d.rpdos[1].size == 5
    assert d.tpdos[1].extras == ((0x60FE01, "I", "Physical outputs"),) and d.tpdos[1].size == 8
    assert [c[4] for c in extra_columns((d,))] == ["q1_physical_outputs", "q1_modes_of_operation_display",
                                                   "q1_bit_mask"]


def test_the_mapping_entry_of_a_sub_entry_carries_its_sub_index():
    net = network_settings(sim_config(YAML))
    od = canopen.import_od(DEFAULT_EDS)
    cfg = configuration(net.drives[0], net, od)
    assert (0x1601, 1, 0x60FE0120, "mapping: Physical outputs") in cfg      # RPDO 2: 0x60FE:01, 32 bits
    assert (0x1601, 2, 0x60600008, "mapping: Modes of operation") in cfg
    assert (0x1A01, 2, 0x60FE0120, "mapping: Physical outputs") in cfg      # TPDO 2
    assert (0x1A02, 2, 0x60FE0220, "mapping: Bit mask") in cfg              # TPDO 3: 0x60FE:02


def _ro_bit_mask(od) -> None:
    od[0x60FE][2].access_type = "ro"


def test_each_problem_of_a_sub_entry_is_one_line_naming_drive_pdo_and_object(tmp_path):
    lines = _problems(sim_config(_pdos(tpdos='[{number: 1, objects: [0x6041, 0x6064]}, '
                                             '{number: 2, objects: ["0x60FE:03", "0x607D:01"]}]')))
    assert len(lines) == 12, lines                  # two per drive
    assert lines[0].endswith("(q1): node 1: TPDO 2 maps 0x60FE:03, which is not in the drive's EDS"), lines[0]
    assert lines[1].endswith("(q1): node 1: TPDO 2 maps 0x607D:01 (Min position limit), which the EDS does "
                             "not mark PDO-mappable"), lines[1]
    eds = with_objects(tmp_path / "ro-mask.eds", _ro_bit_mask)
    lines = _problems(sim_config(_pdos(rpdos='[{number: 1, objects: [0x6040, 0x6071, '
                                             '{object: "0x60FE:02", value: 1}, "0x60FE:01"]}]', eds=eds)))
    assert lines[:2] == [
        lines[0].split("node 1: ")[0] + "node 1: RPDO 1 maps 0x60FE:02 (Bit mask), which is ro (an RPDO needs "
        "it writable)",
        lines[0].split("node 1: ")[0] + "node 1: RPDO 1 maps 0x60FE:01 (Physical outputs) with no value: an "
        "RPDO's extra object sends a constant, {object: \"0x60FE:01\", value: V} in its objects"], lines


@pytest.mark.parametrize("entry, why", [
    ('"0x60FE:1x"', "'0x60FE:1x' is no object: an index such as 0x6061 or \"INDEX:SUB\" with the sub-index "
                    "in hex, such as \"0x60FE:01\""),
    ('"0x0FFF:01"', "'0x0FFF:01': 0xFFF is no object index (0x1000..0xFFFF)"),
    ("0x60FE01", "0x60FE01 is no object index (0x1000..0xFFFF)"),
])
def test_a_malformed_object_is_refused_where_the_file_gives_it(entry, why):
    with pytest.raises(ConfigError) as err:
        sim_config(_pdos(tpdos=f"[{{number: 1, objects: [0x6041, 0x6064, {entry}]}}]"))
    assert "drives.defaults.tpdos[0].objects" in str(err.value) and str(err.value).endswith(why), str(err.value)
    with pytest.raises(ConfigError) as err:
        sim_config(_pdos(rpdos=f"[{{number: 1, objects: [0x6040, 0x6071, {{object: {entry}, value: 1}}]}}]"))
    assert str(err.value).endswith(why), str(err.value)


def _outputs_record(od) -> None:
    """A vendor record 0x2100 whose entries are named as 0x60FE's ("Physical outputs"), twice."""
    rec = ODRecord("Vendor outputs", 0x2100)
    for sub, name in ((0, "Highest sub-index supported"), (1, "Physical outputs"), (2, "Physical outputs")):
        v = ODVariable(name, 0x2100, sub)
        v.data_type = datatypes.UNSIGNED8 if sub == 0 else datatypes.UNSIGNED16
        v.access_type, v.pdo_mappable = ("const", False) if sub == 0 else ("rw", True)
        v.default, v.default_raw = (2, "2") if sub == 0 else (0, "0")
        rec.add_member(v)
    od.add_object(rec)


def test_sub_entries_of_the_same_name_take_their_parents_name_or_are_refused(tmp_path):
    eds = with_objects(tmp_path / "vendor-outputs.eds", _outputs_record)
    cfg = sim_config(_pdos(tpdos='[{number: 1, objects: [0x6041, 0x6064]}, '
                                 '{number: 2, objects: ["0x60FE:01", "0x2100:01"]}]', eds=eds))
    d = network_settings(cfg).drives[0]
    assert [c[3:] for c in extra_columns((d,))] == [
        ("Digital outputs Physical outputs", "q1_digital_outputs_physical_outputs"),
        ("Vendor outputs Physical outputs", "q1_vendor_outputs_physical_outputs")]
    lines = _problems(sim_config(_pdos(tpdos='[{number: 1, objects: [0x6041, 0x6064]}, '
                                             '{number: 2, objects: ["0x2100:01", "0x2100:02"]}]', eds=eds)))
    assert len(lines) == 6 and lines[0].endswith(
        "node 1: TPDO objects 0x2100:01, 0x2100:02 would share the telemetry column "
        "'q1_vendor_outputs_physical_outputs' (their EDS names give the same column): map one of them"), lines[0]


def test_arrowd_check_lists_the_extra_telemetry_columns(capsys, tmp_path):
    cfg = sim_config(YAML)
    path = tmp_path / "subidx.yaml"
    path.write_text(open(cfg.source).read())
    assert daemon.main(["--config", str(path), "--check"]) == 0
    out = capsys.readouterr().out.splitlines()
    line = "telemetry: extra columns " + ", ".join(c[4] for c in extra_columns(cfg.drives.drives))
    assert line in out and extra_columns_line(cfg) == line
    assert line.startswith("telemetry: extra columns q1_physical_outputs, q1_modes_of_operation_display, "
                           "q1_bit_mask, q2_physical_outputs, ")
    assert extra_columns_line(sim_config()) is None                        # no extras: no line


# ------------------------------------------------------------------ the soft plant's drives
def _drive():
    """A drive of a one-drive bank, NMT OPERATIONAL with RPDO 1 = 0x6060, TPDO 1 = 0x6061 +
    0x60FE:01 and TPDO 2 = 0x60FE:02, its frames into a list."""
    from arrowd.config.bus import network_settings as settings
    from sim_plant.drivebank import BankDrive, DriveBank

    net = settings(sim_config())
    sent = []
    bank = DriveBank(1, [[0]])
    d = BankDrive(net.drives[0], DEFAULT_EDS, sent.append, bank=bank, index=0)
    bank.attach(d)
    d.boot(0.0)
    for index, sub, value in ((0x1400, 1, 0x80000201), (0x1600, 0, 0), (0x1600, 1, 0x60600008), (0x1600, 0, 1),
                              (0x1400, 1, 0x201), (0x1800, 1, 0x80000181), (0x1A00, 0, 0),
                              (0x1A00, 1, 0x60610008), (0x1A00, 2, 0x60FE0120), (0x1A00, 0, 2), (0x1800, 1, 0x181),
                              (0x1801, 1, 0x80000281), (0x1A01, 0, 0), (0x1A01, 1, 0x60FE0220), (0x1A01, 0, 1),
                              (0x1801, 2, 1), (0x1801, 1, 0x281)):
        one_byte = sub == 0 or sub == 2 and index in (0x1400, 0x1801)     # counts, transmission type
        assert _download(d, sent, index, sub, value, size=1 if one_byte else 4) == 0, (hex(index), sub)
    d.on_nmt(b"\x01\x01", 0.0)
    return d, bank, sent


def _download(d, sent, index, sub, value, size=4):
    """An expedited SDO download: the drive's reply (its abort code, or 0)."""
    sent.clear()
    d.on_sdo(bytes([0x23 | (4 - size) << 2, index & 0xFF, index >> 8, sub]) + value.to_bytes(size, "little")
             + bytes(4 - size))
    reply = sent[-1].data
    return int.from_bytes(reply[4:8], "little") if reply[0] == 0x80 else 0


def _sync(d, bank, sent, rpdo: bytes | None = None) -> tuple[int, int, int]:
    """One SYNC (the RPDO ``rpdo`` received before it): 0x6061, 0x60FE:01 and 0x60FE:02 sent."""
    import numpy as np

    if rpdo is not None:
        d.on_rpdo(0x201, rpdo)
    sent.clear()
    bank.sync(0, 2e-4, np.zeros(1), np.zeros(1, dtype=bool), None)
    frames = {m.arbitration_id: bytes(m.data) for m in sent}
    return struct.unpack("<bI", frames[0x181]) + struct.unpack("<I", frames[0x281])


def test_an_rpdos_mode_switches_the_drive_as_an_sdo_download_does_and_one_it_lacks_is_refused():
    d, bank, sent = _drive()
    assert d.mode == 10 and _sync(d, bank, sent)[0] == 10             # the EDS's mode: CST
    assert _sync(d, bank, sent, bytes([6]))[0] == 6 and d.mode == 6    # homing, as by SDO
    assert d.node.sdo.upload(0x6060, 0) == b"\x06"                    # the mode in force
    assert _download(d, sent, 0x6060, 0, 1, size=1) == 0x06090030     # profile position: not announced
    assert _sync(d, bank, sent, bytes([1]))[0] == 6 and d.mode == 6    # refused by RPDO as by SDO
    assert _sync(d, bank, sent, bytes([10]))[0] == 10 and d.mode == 10
    assert d.node.sdo.upload(0x6060, 0) == b"\x0a"
    assert _download(d, sent, 0x6060, 0, 6, size=1) == 0 and _sync(d, bank, sent)[0] == 6


def test_a_tpdo_sends_the_outputs_as_the_dictionary_holds_them():
    d, bank, sent = _drive()
    assert _sync(d, bank, sent)[1:] == (0, 0)
    assert _download(d, sent, 0x60FE, 1, 0x10001) == 0 and _download(d, sent, 0x60FE, 2, 0xFF) == 0
    assert _sync(d, bank, sent)[1:] == (0x10001, 0xFF)
    d.on_nmt(b"\x81\x01", 0.0)                                         # reset: the EDS's values again
    assert d.get(0x60FE, 1) == 0


# ------------------------------------------------------------------ through the cycle
@pytest.fixture(scope="module")
def subidx_cycle():
    """The cycle over CAN on the soft plant: RPDO 2 = 0x60FE:01 (0x10000) + 0x6060 (10), TPDO 2 =
    0x60FD + 0x60FE:01, TPDO 3 = 0x6061 + 0x60FE:02, writing telemetry."""
    cyc, hw, ring, layout = telemetry_cycle(sim_config(YAML), capacity=256)
    run_until(cyc, lambda c: c.state == "disabled", 10)
    yield cyc, hw, ring, layout
    cyc.shutdown()
    ring.close()


def _rows(cyc, ring, n: int):
    ring.skip()
    for _ in range(n):
        cyc.step()
    return ring.read()[0]


def test_a_tpdo_carries_a_sub_entry_into_the_row_and_status_and_the_drive_holds_the_rpdos(subidx_cycle):
    cyc, hw, ring, layout = subidx_cycle
    rows = _rows(cyc, ring, 3)
    for k, drive in enumerate(hw.plant.drives, start=1):
        assert (rows[:, layout.column(f"q{k}_physical_outputs")] == 0x10000).all()
        assert (rows[:, layout.column(f"q{k}_bit_mask")] == 0).all()
        assert drive.node.sdo.upload(0x60FE, 1) == struct.pack("<I", 0x10000)     # as the RPDO sent it
        assert drive.node.sdo.upload(0x1601, 1) == struct.pack("<I", 0x60FE0120)
    values = drive_object_values(extra_columns(cyc.cfg.drives.drives), cyc.status.snapshot()["extras"])
    assert values["q2"] == {"Physical outputs": 0x10000, "Modes of operation display": 10, "Bit mask": 0}
    hw.plant.drives[2].node.sdo.download(0x60FE, 2, struct.pack("<I", 0xA5))       # the plant's dictionary
    last = _rows(cyc, ring, 2)[-1]
    assert last[layout.column("q3_bit_mask")] == 0xA5 and last[layout.column("q1_bit_mask")] == 0


def test_the_rpdos_mode_brings_a_drive_set_to_another_mode_back_to_cst(subidx_cycle):
    cyc, hw, ring, layout = subidx_cycle
    drive = hw.plant.drives[3]
    drive.node.sdo.download(0x6060, 0, b"\x06")       # q4 to homing mode behind the daemon's back
    assert drive.mode == 6
    rows = _rows(cyc, ring, 2)                         # the next RPDO 2 carries 0x6060 = 10
    assert drive.mode == 10 and (rows[:, layout.column("q4_modes_of_operation_display")] == 10).all()
