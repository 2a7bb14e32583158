"""Commissioning real drives, on the soft plant's simulated drives over a virtual CAN bus: identity
(0x1018) and CST support (0x6502) at boot, vendor parameters applied by SDO (canopen's
load_configuration, each write read back), every start-up write logged, the DCF dump that canopen
reads back, and a fault's 0x603F / 0x1001 read and reported."""

from __future__ import annotations

import logging
import re
import subprocess
import sys
from dataclasses import replace

import canopen
import pytest
from test_can_support import Rig, network

from arrowd.config import load_config
from arrowd.config.bus import network_settings
from arrowd.errors import ConfigError
from drivers import SdoAbortError
from drivers.commissioning import variables
from drivers.errors import CommissioningError
from drivers.master import DEFAULT_EDS

from conftest import ROOT
from cyclehelp import enable_and_hold, plant_cycle, run_until


def with_drive_at(net, i, **kw):
    """``net`` with drive ``i`` (0-based) changed."""
    drives = list(net.drives)
    drives[i] = replace(drives[i], **kw)
    return replace(net, drives=tuple(drives))


def od_value(od, index, sub=0):
    obj = od[index]
    return (obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]).value


# ------------------------------------------------------------------ identity and modes
def test_simulated_drive_answers_its_identity_and_supported_modes():
    rig = Rig(network(2))
    try:
        m = rig.master
        assert m.read_object(1, 0x1018, 1) == 0x00000A77              # vendor-ID (made up)
        assert m.read_object(1, 0x1018, 2) == 0x00415257              # product code
        assert m.read_object(1, 0x1018, 3) == 0x00010000              # revision
        assert m.read_object(1, 0x1018, 4) == 0x41520000 + 2          # serial: per node
        assert m.read_object(1, 0x6502) == 0x220                      # homing (bit 5) and CST (bit 9)
    finally:
        rig.close()


def test_matching_identity_starts():
    ident = ((1, 0x00000A77), (2, 0x00415257), (3, 0x00010000))
    rig = Rig(with_drive_at(network(3), 1, identity=ident))
    try:
        assert rig.master.nmt_state == ["OPERATIONAL"] * 3
    finally:
        rig.close()


@pytest.mark.parametrize("sub,key,expected,actual", [
    (2, "product_code", 0x00415258, 0x00415257),
    (1, "vendor_id", 0x00000123, 0x00000A77),
    (3, "revision", 0x00020000, 0x00010000),
])
def test_identity_mismatch_is_refused_in_one_line_naming_node_object_and_both_values(sub, key, expected, actual):
    rig = Rig(with_drive_at(network(3), 2, identity=((sub, expected),)), start=False)
    try:
        with pytest.raises(CommissioningError) as err:
            rig.master.start()
        names = {1: "Vendor-ID", 2: "Product code", 3: "Revision number"}
        assert str(err.value) == (f"node 3: 0x1018:{sub:02X} ({names[sub]}): expected 0x{expected:08X} "
                                  f"(identity.{key} of q3), the drive has 0x{actual:08X}")
        assert "\n" not in str(err.value) and err.value.node_id == 3
        assert rig.master.nmt_state[2] != "OPERATIONAL"
    finally:
        rig.close()


def test_a_drive_without_cyclic_synchronous_torque_is_refused(tmp_path):
    # the same drive, announcing profile torque (bit 3) and homing (bit 5) but not CST (bit 9)
    eds = tmp_path / "no-cst.eds"
    text = open(DEFAULT_EDS).read()
    text = re.sub(r"(\[6502\][^\[]*DefaultValue=)0x00000220", r"\g<1>0x00000028", text)
    assert "0x00000028" in text
    eds.write_text(text)
    rig = Rig(replace(network(2), eds=str(eds)), start=False)
    try:
        with pytest.raises(CommissioningError, match=re.escape(
                "node 1: 0x6502:00 (Supported drive modes) = 0x00000028 does not announce cyclic "
                "synchronous torque (bit 9, 0x00000200)")):
            rig.master.start()
    finally:
        rig.close()


# ------------------------------------------------------------------ every write logged
def test_every_start_up_write_is_logged_with_node_object_name_and_value(caplog):
    caplog.set_level(logging.INFO, logger="drivers")
    rig = Rig(network(2))
    try:
        lines = [r.getMessage() for r in caplog.records if r.name == "drivers.commissioning"]
        for i in range(2):
            own = rig.master.configuration(i)
            mine = [ln for ln in lines if ln.startswith(f"node {i + 1}: ")]
            assert len(mine) == len(own)
            for line, (index, sub, value, _) in zip(mine, own):
                m = re.fullmatch(rf"node {i + 1}: 0x{index:04X}:{sub:02X} \((.+)\) = (\S+)", line)
                assert m, line
                shown = m.group(2)
                assert (int(shown, 16) if shown.startswith("0x") else int(shown)) == value
        assert "node 1: 0x6060:00 (Modes of operation) = 10" in lines
        assert "node 2: 0x1016:01 (Consumer heartbeat time 1) = 0x007F0064" in lines
        assert "node 1: 0x607D:01 (Min position limit) = -13500000" in lines
    finally:
        rig.close()


# ------------------------------------------------------------------ vendor parameters
def test_parameter_list_is_applied_after_arrowds_objects_read_back_and_logged(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="drivers")
    params = tmp_path / "vendor.txt"
    params.write_text("# the vendor's tuning of drive 2\n"
                      "0x2001 = 1500          ; current loop bandwidth, Hz\n"
                      "0x2002:00 = 30000\n"
                      "0x60FE:02 = 0x10000    ; digital outputs' bit mask (sub-index in hex)\n"
                      "0x6072 = 4000          # arrowd writes 0x6072 itself: not applied\n")
    rig = Rig(with_drive_at(network(3), 1, dcf=str(params)), start=False)
    try:
        rig.frames()
        rig.master.start()
        drive = rig.plant.drives[1]
        assert drive.get(0x2001) == 1500 and drive.get(0x2002) == 30000
        assert drive.get(0x60FE, 2) == 0x10000 and drive.get(0x60FE, 1) == 0
        assert drive.get(0x6072) == 3250                       # the configuration's max force stays
        assert rig.plant.drives[0].get(0x2001) == 2000         # drive 1 has no parameter file
        # order on the bus: arrowd's own objects, then the file's, each download then its upload
        sdo = [m for m in rig.frames() if m.arbitration_id == 0x602]
        downloads = [int.from_bytes(m.data[1:3], "little") for m in sdo if m.data[0] & 0xE0 == 0x20]
        assert downloads[-3:] == [0x2001, 0x2002, 0x60FE] and downloads[0] == 0x6060
        last = sdo[-1]
        assert last.data[0] == 0x40 and int.from_bytes(last.data[1:3], "little") == 0x60FE   # read back
        assert last.data[3] == 2
        lines = [r.getMessage() for r in caplog.records]
        assert "node 2: 0x2001:00 (Current loop bandwidth) = 1500" in lines
        assert "node 2: 0x2002:00 (Motor pole pitch) = 30000" in lines
        assert any(ln.startswith("node 2: 0x60FE:02 (") and ln.endswith(" = 65536") for ln in lines), lines
        assert ("node 2: 0x6072:00 (Max torque) = 4000 in vendor.txt not applied: arrowd's "
                "configuration writes 3250") in lines
        assert rig.master.nmt_state == ["OPERATIONAL"] * 3
    finally:
        rig.close()


def test_a_bad_value_is_refused_in_one_line_naming_node_and_object(tmp_path):
    params = tmp_path / "vendor.txt"
    params.write_text("0x2001 = 6000\n")                # the drive's limit is 5000 Hz
    rig = Rig(with_drive_at(network(2), 0, dcf=str(params)), start=False)
    try:
        with pytest.raises(SdoAbortError) as err:
            rig.master.start()
        assert str(err.value) == ("node 1: SDO abort 0x06090031 (Value of parameter written too high) "
                                  "writing 0x2001:00 (Current loop bandwidth) = 6000 from vendor.txt")
        assert rig.plant.drives[0].get(0x2001) == 2000
    finally:
        rig.close()


def test_dump_of_a_drive_reads_back_with_canopen_and_applies_as_its_dcf(tmp_path):
    params = tmp_path / "vendor.txt"
    params.write_text("0x2001 = 1200\n")
    rig = Rig(with_drive_at(network(2), 0, dcf=str(params)))
    try:
        n, refused = rig.master.dump_drive(0, tmp_path / "q1.dcf")
    finally:
        rig.close()
    readable = sum(1 for v in _variables(canopen.import_od(DEFAULT_EDS, 1)) if v.readable)
    assert n == readable and refused == []
    od = canopen.import_od(str(tmp_path / "q1.dcf"), 1)
    assert od_value(od, 0x2001) == 1200 and od_value(od, 0x6072) == 3250
    assert od_value(od, 0x1018, 1) == 0xA77 and od_value(od, 0x1018, 4) == 0x41520001
    assert od_value(od, 0x607D, 1) == -13500000                   # signed values survive
    assert od_value(od, 0x1008) == "ARROW sim drive"              # a segmented upload
    assert od_value(od, 0x1A00, 2) == 0x60640020
    # that DCF, given to a fresh drive 2, brings its vendor parameter with it
    rig = Rig(with_drive_at(network(2), 1, dcf=str(tmp_path / "q1.dcf")))
    try:
        assert rig.plant.drives[1].get(0x2001) == 1200
        assert rig.master.nmt_state == ["OPERATIONAL"] * 2
    finally:
        rig.close()


def _variables(od):
    return list(variables(od))


# ------------------------------------------------------------------ configuration
def test_configuration_reads_identity_and_parameter_files(tmp_path):
    (tmp_path / "q2.txt").write_text("0x2001 = 1500\n")
    cfg = tmp_path / "cell.yaml"
    cfg.write_text(f"include: {ROOT / 'config' / 'arrow.yaml'}\n"
                   "drives:\n"
                   "  axes:\n"
                   + "".join(f"    - {{name: q{i}, node_id: {i}, bus: arrow0}}\n" for i in (1, 3, 4, 5, 6))
                   + "    - {name: q2, node_id: 2, bus: arrow0, dcf: q2.txt,\n"
                     "       identity: {vendor_id: 0x00000A77, revision: 0x00010000}}\n")
    net = network_settings(load_config(cfg))
    q2 = [d for d in net.drives if d.name == "q2"][0]
    assert q2.identity == ((1, 0xA77), (3, 0x10000)) and q2.dcf == str(tmp_path / "q2.txt")
    assert all(d.identity == () and d.dcf is None for d in net.drives if d.name != "q2")


@pytest.mark.parametrize("line,message", [
    ("0x2001 1500", r"q2.txt:2: expected '0xIIII = value' or '0xIIII:SS = value' \(SS in hex\), "
                    r"got '0x2001 1500'"),
    ("0x6099:1x = 5", r"q2.txt:2: expected '0xIIII = value' or '0xIIII:SS = value'"),
    ("0x1016:0B = 5", r"q2.txt:2: 0x1016:0B is not in the drive's EDS"),
    ("0x2003 = 1", r"q2.txt:2: 0x2003:00 is not in the drive's EDS \(arrow-drive.eds\)"),
    ("0x2001 = fast", r"q2.txt:2: 0x2001:00 \(Current loop bandwidth\): 'fast' is not a valid value of its type"),
    ("0x6041 = 6", r"q2.txt:2: 0x6041:00 \(Statusword\) is not writable \(ro\)"),
])
def test_bad_parameter_file_stops_check_naming_config_file_line_and_object(tmp_path, line, message):
    (tmp_path / "q2.txt").write_text(f"# header\n{line}\n")
    cfg = tmp_path / "cell.yaml"
    cfg.write_text(f"include: {ROOT / 'config' / 'arrow.yaml'}\ndrives:\n  defaults:\n    dcf: q2.txt\n")
    with pytest.raises(ConfigError, match=rf"cell.yaml:4: drives.defaults.dcf: .*{message}"):
        load_config(cfg)
    p = subprocess.run([sys.executable, "-m", "arrowd", "--config", str(cfg), "--check"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and re.search(message, p.stderr), p.stderr


def test_missing_parameter_file_and_bad_identity_key_are_config_errors(tmp_path):
    cfg = tmp_path / "cell.yaml"
    cfg.write_text(f"include: {ROOT / 'config' / 'arrow.yaml'}\ndrives:\n  defaults:\n    dcf: nope.dcf\n")
    with pytest.raises(ConfigError, match=r"cell.yaml:4: drives.defaults.dcf: no such parameter file: .*nope.dcf"):
        load_config(cfg)
    cfg.write_text(f"include: {ROOT / 'config' / 'arrow.yaml'}\ndrives:\n  defaults:\n"
                   "    identity: {vendor: 3}\n")
    with pytest.raises(ConfigError, match=r"cell.yaml:4: drives.defaults.identity.vendor: unknown key"):
        load_config(cfg)


# ------------------------------------------------------------------ arrowd --dump-drives
def test_dump_drives_of_the_six_simulated_drives_reads_back_with_canopen(tmp_path):
    out = tmp_path / "dump"
    p = subprocess.run([sys.executable, "-m", "arrowd", "--config", str(ROOT / "config" / "sim.yaml"),
                        "--dump-drives", str(out)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    files = sorted(out.iterdir())
    assert [f.name for f in files] == [f"q{i}-node{i}.dcf" for i in range(1, 7)]
    readable = sum(1 for v in _variables(canopen.import_od(DEFAULT_EDS, 1)) if v.readable)
    for i, f in enumerate(files, start=1):
        assert f"{f}: {readable} objects" in p.stdout
        od = canopen.import_od(str(f), i)
        assert od.node_id == i
        assert od_value(od, 0x1018, 4) == 0x41520000 + i           # each drive's own serial number
        assert od_value(od, 0x1000) == 0x00020192 and od_value(od, 0x6502) == 0x220
        assert od_value(od, 0x1400, 1) == 0x200 + i                 # as booted: before arrowd's configuration
        assert od_value(od, 0x6060) == 10 and od_value(od, 0x2001) == 2000


def test_dump_drives_names_a_drive_that_does_not_boot(tmp_path):
    cfg = tmp_path / "cell.yaml"
    # a virtual bus, no plant; buses.boot_wait_s as shipped (a service's indefinite wait): a
    # one-shot dump waits no longer than boot_timeout_ms for a drive never powered
    cfg.write_text(f"include: {ROOT / 'config' / 'arrow.yaml'}\n")
    p = subprocess.run([sys.executable, "-m", "arrowd", "--config", str(cfg), "--dump-drives",
                        str(tmp_path / "dump")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    assert re.search(r"arrowd: no boot-up within 2 s after NMT reset node from q1 \(node 1\)", p.stderr), p.stderr


# ------------------------------------------------------------------ a fault's 0x603F and 0x1001
def test_a_drive_fault_reads_and_reports_error_code_and_register(caplog):
    caplog.set_level(logging.INFO)
    cyc, plant, hw = plant_cycle()
    enable_and_hold(cyc, plant)
    hw.plant.drives[1]._fault(0x5000, 0x01, emcy=False)      # drive 2: a hardware fault, no EMCY
    run_until(cyc, lambda c: c.state == "fault", 10)
    assert cyc.fault.kind == "drive_fault" and cyc.fault.drive == 2
    want = ("node 2 (q2): drive fault: 0x603F error code 0x5000 (Device Hardware), "
            "0x1001 error register 0x01 (generic)")
    run_until(cyc, lambda c: any(r.getMessage() == want for r in caplog.records), 20)
    assert not hw.master.fault_inquiries.pending


def test_a_fault_while_disabled_is_latched_with_its_error_code():
    cyc, plant, hw = plant_cycle()
    hw.plant.drives[4]._fault(0x8612, 0x21, emcy=False)     # drive 5, drives off: no statusword check
    run_until(cyc, lambda c: c.state == "fault", 20)
    f = cyc.fault
    assert f.kind == "drive_fault" and f.drive == 5
    assert f.values["code"] == "0x8612" and f.values["register"] == "0x21"
    assert "0x603F error code 0x8612 (reference limit (software position limit))" in f.message
    assert "0x1001 error register 0x21 (generic, device profile)" in f.message


def test_a_fault_inquiry_without_reply_reports_what_it_lacks():
    rig = Rig(network(2))
    try:
        m = rig.master
        m.fault_inquiries.TIMEOUT_S = 0.01
        rig.plant.drives[0].on_nmt(bytes([0x02, 1]), rig.dyn.t)          # node 1 STOPPED: no SDO answers
        m.inquire_fault(0)
        events = []
        for _ in range(200):
            rig.cycle([0x06] * 2)
            events += [e for e in m.poll_events() if e.kind == "drive_fault"]
            if events:
                break
        assert len(events) == 1 and events[0].node_id == 1
        assert events[0].message == ("drive q1 (node 1): drive fault: 0x603F error code not read, 0x1001 "
                                     "error register not read; no SDO reply within 0.01 s")
    finally:
        rig.close()

