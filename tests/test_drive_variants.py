"""arrow-sim configured as other drives (tests/edsvariants.py): each through the master's start-up,
the daemon's validation or the daemon's cycle to its outcome: started (and homed), or refused
with one line naming node, object and values.

- a read-only 0x6076 is read and compared with ``rated_force_n``, never written;
- a CST-only drive without homing objects starts with ``homing_method: null`` and is refused,
  naming the key, without it (at ``--check`` and start-up alike: one validation);
- another vendor's drive (node ids 21-26, 0.5 um per count, 150 N rated, its position factor and
  0x607E) starts and homes through the cycle;
- an SDO abort during configuration names object, value and meaning, and resets the drives;
- ``--check``: a 10-byte TPDO on classic CAN is one line naming the PDO, udp_multicast has no wire.
"""

from __future__ import annotations

import logging
import re
from dataclasses import replace

import pytest
from edsvariants import cst_only, read_only_rated_torque, vendor_drive
from test_can_support import Rig, network

from arrowd import daemon
from arrowd.config.bus import network_settings
from arrowd.errors import ConfigError
from drivers import SdoAbortError
from drivers.errors import CommissioningError
from drivers.settings import PdoSettings

from cyclehelp import QUICK_HOMING, plant_cycle, run_until, sim_config


@pytest.fixture(scope="module")
def eds_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("eds")
    return {"ro": read_only_rated_torque(d / "ro-6076.eds"), "cst": cst_only(d / "cst-only.eds"),
            "vendor": vendor_drive(d / "vendor.eds")}


def net_with(n: int, eds: str | None = None, **kw):
    """test_can_support's network of ``n`` drives with every drive's ``kw`` changed."""
    net = network(n)
    return replace(net, eds=eds, drives=tuple(replace(d, **kw) for d in net.drives))


def drives_yaml(eds: str, extra_defaults: str = "", first_node: int = 1) -> str:
    axes = "\n".join(f"    - {{name: q{k}, node_id: {first_node + k - 1}, bus: arrow0}}" for k in range(1, 7))
    return (f"drives:\n  eds: {eds}\n  defaults:\n    counts_per_m: 1.0e7\n    rated_force_n: 200.0\n"
            f"    max_force_n: 650.0\n    homing_method: 37\n"
            f"    rpdos: [{{number: 1, objects: [0x6040, 0x6071]}}]\n"
            f"    tpdos: [{{number: 1, objects: [0x6041, 0x6064]}}, {{number: 2, objects: [0x60FD]}}]\n"
            f"{extra_defaults}  axes:\n{axes}\n")


# ------------------------------------------------------------------ read-only 0x6076
def test_a_read_only_rated_torque_that_matches_is_read_not_written(eds_dir, caplog):
    caplog.set_level(logging.INFO, logger="drivers")
    rig = Rig(net_with(2, eds_dir["ro"], rated_force_n=150.0, max_force_n=450.0))
    try:
        assert rig.master.nmt_state == ["OPERATIONAL"] * 2
        lines = [r.getMessage() for r in caplog.records]
        assert "node 1: 0x6076:00 (Motor rated torque) = 150000 (ro, as configured)" in lines
        assert not [ln for ln in lines if re.match(r"node \d: 0x6076:00 \(Motor rated torque\) = \d+$", ln)]
        assert all(index != 0x6076 for index, *_ in rig.master.configuration(0))
    finally:
        rig.close()


def test_a_read_only_rated_torque_that_differs_is_refused_naming_both_values(eds_dir, caplog):
    caplog.set_level(logging.INFO, logger="drivers")
    rig = Rig(replace(network(2), eds=eds_dir["ro"]), start=False)     # rated_force_n 200 N
    try:
        with pytest.raises(CommissioningError) as err:
            rig.master.start()
        assert str(err.value) == ("node 1: 0x6076:00 (Motor rated torque) is ro and holds 150000; "
                                  "rated_force_n of q1 = 200.0 gives 200000")
        # nothing written before the comparison refused, and the drives reset: as found
        assert not [r for r in caplog.records if r.getMessage().startswith("node 1: 0x")]
        assert rig.master.nmt_state != ["OPERATIONAL"] * 2
        assert rig.plant.drives[0].node.data_store == {}
    finally:
        rig.close()


# ------------------------------------------------------------------ CST only, no homing objects
def test_a_cst_only_drive_is_refused_naming_the_key_at_check_and_start_up(eds_dir, capsys, tmp_path):
    cfg = sim_config(drives_yaml(eds_dir["cst"]))
    with pytest.raises(ConfigError) as err:
        network_settings(cfg)
    lines = str(err.value).splitlines()
    assert len(lines) == 6 * 5                  # 0x6098, 0x6099:01, 0x6099:02, 0x609A, 0x607C per drive
    assert re.fullmatch(r".+\.yaml:\d+: drives\.axes\[0\] \(q1\): node 1: 0x6098:00 \(homing method\) is not in "
                        r"the drive's EDS \(cst-only\.eds\); homing_method of q1 needs it \(homing_method: "
                        r"null leaves out 0x6098, 0x6099, 0x609A, 0x607C\)", lines[0]), lines[0]
    path = tmp_path / "cst.yaml"
    path.write_text(open(cfg.source).read())
    assert daemon.main(["--config", str(path), "--check"]) == 1
    out = capsys.readouterr()
    assert "configuration valid" not in out.out and "Traceback" not in out.err
    assert out.err.startswith("arrowd: ") and "0x6098:00 (homing method) is not in the drive's EDS" in out.err


def test_a_cst_only_drive_with_homing_method_null_starts_and_homes(eds_dir):
    cyc, plant, hw = plant_cycle(drives_yaml(eds_dir["cst"]).replace("homing_method: 37", "homing_method: null")
                                 + QUICK_HOMING)
    writes = [index for index, *_ in hw.master.configuration(0)]
    assert not {0x6098, 0x6099, 0x609A, 0x607C} & set(writes)
    cyc.submit("home")
    run_until(cyc, lambda c: c.state in ("ready", "fault"), 60000)
    assert cyc.state == "ready", cyc.fault


# ------------------------------------------------------------------ another vendor's drive
VENDOR = ("    rated_force_n: 150.0\n    max_force_n: 650.0\n    counts_per_m: 2.0e6\n"
          "    homing_method: null\n    polarity: normal\n")


def test_another_vendors_drive_starts_and_homes_through_the_cycle(eds_dir, caplog):
    caplog.set_level(logging.INFO, logger="drivers")
    extra = drives_yaml(eds_dir["vendor"], first_node=21).replace(
        "    counts_per_m: 1.0e7\n    rated_force_n: 200.0\n    max_force_n: 650.0\n    homing_method: 37\n", VENDOR)
    cyc, plant, hw = plant_cycle(extra + "plant:\n  encoder:\n    resolution_m: 5.0e-7\n" + QUICK_HOMING)
    lines = [r.getMessage() for r in caplog.records]
    assert "node 21: position factor (0x608F/0x6091/0x6092/0x60A8) = 2e+06 counts per metre, as configured" in lines
    assert "node 26: 0x607E:00 (Polarity) = 0" in lines
    assert "node 23: 0x6076:00 (Motor rated torque) = 150000 (ro, as configured)" in lines
    cyc.submit("home")
    run_until(cyc, lambda c: c.state in ("ready", "fault"), 60000)
    assert cyc.state == "ready", cyc.fault


def test_counts_per_m_against_the_position_factor_is_refused_naming_both(eds_dir):
    net = net_with(1, eds_dir["vendor"], rated_force_n=150.0, max_force_n=450.0, homing_method=None)
    rig = Rig(net, start=False)     # counts_per_m 1e7, the drive 2e6
    try:
        with pytest.raises(CommissioningError) as err:
            rig.master.start()
        assert str(err.value) == ("node 1: 0x608F/0x6091/0x6092/0x60A8 (position factor) give 2e+06 counts "
                                  "per metre; counts_per_m of q1 = 1e+07")
    finally:
        rig.close()


# ------------------------------------------------------------------ an abort during configuration
def test_an_sdo_abort_names_object_value_and_meaning_and_resets_the_drives():
    rig = Rig(net_with(2, max_force_n=200.0 * 6), start=False)      # 0x6072 = 6000 > its HighLimit
    try:
        with pytest.raises(SdoAbortError) as err:
            rig.master.start()
        assert str(err.value) == ("node 1: SDO abort 0x06090031 (Value of parameter written too high) writing "
                                  "0x6072:00 (Max torque) = 6000")
        rig.master._drain()
        assert rig.plant.drives[0].node.data_store == {}            # reset: its own boot's values
    finally:
        rig.close()


# ------------------------------------------------------------------ --check
def test_a_ten_byte_tpdo_on_classic_can_is_one_config_line_naming_the_pdo(tmp_path, capsys):
    path = tmp_path / "ten.yaml"
    path.write_text(open(sim_config(
        "drives:\n  defaults:\n    tpdos: [{number: 1, objects: [0x6041, 0x6064, 0x606C]}, "
        "{number: 2, objects: [0x60FD]}]\n").source).read())
    assert daemon.main(["--config", str(path), "--check"]) == 1
    out = capsys.readouterr()
    assert "configuration valid" not in out.out and "Traceback" not in out.err
    lines = out.err.strip().splitlines()
    assert len(lines) == 6
    assert re.fullmatch(r"arrowd: .+:\d+: drives\.axes\[0\] \(q1\): node 1: TPDO 1 maps 10 bytes \(0x6041, 0x6064, "
                        r"0x606C\); a classic CAN frame on bus 'arrow0' carries at most 8 \(fd: true on the bus "
                        r"carries 64\)", lines[0]), lines[0]


def test_udp_multicast_has_no_wire_and_its_load_is_not_applicable(tmp_path, capsys):
    path = tmp_path / "mc.yaml"
    path.write_text(open(sim_config(
        "loop:\n  soft_plant: none\nbuses:\n  channels:\n"
        "    - {name: arrow0, interface: udp_multicast, channel: 239.74.163.2, bitrate: 1000000}\n").source).read())
    assert daemon.main(["--config", str(path), "--check"]) == 0
    out = capsys.readouterr().out
    assert "not applicable (udp_multicast: a network transport, no wire)" in out
    assert "over 100 %" not in out


def test_pdo_objects_are_checked_against_the_eds(eds_dir):
    import canopen

    from drivers.netcheck import drive_problems

    net = network(1, tpdos=(PdoSettings(1, (0x6041, 0x6064)), PdoSettings(2, (0x60FD, 0x6077))))
    od = canopen.import_od(eds_dir["cst"])
    assert drive_problems(net.drives[0], net, od) == [
        "0x6098:00 (homing method) is not in the drive's EDS; homing_method of q1 needs it (homing_method: null "
        "leaves out 0x6098, 0x6099, 0x609A, 0x607C)",
        "0x6099:01 (homing speed, switch (counts/s)) is not in the drive's EDS; homing_speeds_m_s of q1 needs it "
        "(homing_method: null leaves out 0x6098, 0x6099, 0x609A, 0x607C)",
        "0x6099:02 (homing speed, zero (counts/s)) is not in the drive's EDS; homing_speeds_m_s of q1 needs it "
        "(homing_method: null leaves out 0x6098, 0x6099, 0x609A, 0x607C)",
        "0x609A:00 (homing acceleration (counts/s^2)) is not in the drive's EDS; homing_accel_m_s2 of q1 needs it "
        "(homing_method: null leaves out 0x6098, 0x6099, 0x609A, 0x607C)",
        "0x607C:00 (home offset (counts)) is not in the drive's EDS; home_offset_m of q1 needs it "
        "(homing_method: null leaves out 0x6098, 0x6099, 0x609A, 0x607C)",
    ]
    assert drive_problems(replace(net.drives[0], homing_method=None), net, od) == []


# ------------------------------------------------------------------ home switch and polarity
def test_a_home_switch_on_another_bit_active_low_homes(eds_dir):
    cyc, plant, hw = plant_cycle("drives:\n  defaults:\n    home_switch: {object: 0x60FD, bit: 5, active: low}\n"
                                 + QUICK_HOMING)
    run_until(cyc, lambda c: c.hw.master.feedback.digital_inputs.any(), 10)
    inputs = hw.master.feedback.digital_inputs
    switch = hw.master.feedback.home_switch
    assert all((int(v) & 0x20 == 0) == bool(on) for v, on in zip(inputs, switch))   # low: on
    assert not any(int(v) & 0x04 for v in inputs)
    cyc.submit("home")
    run_until(cyc, lambda c: c.state in ("ready", "fault"), 60000)
    assert cyc.state == "ready", cyc.fault


def test_polarity_without_0x607e_is_the_conversions_sign_and_a_bad_home_switch_is_refused():
    cfg = sim_config("drives:\n  defaults:\n    polarity: inverted\n")
    net = network_settings(cfg)                      # arrow-drive.eds has no 0x607E
    assert [d.direction for d in net.drives] == [-1] * 6 and {d.polarity for d in net.drives} == {None}
    with pytest.raises(ConfigError, match=r"drives\.defaults\.home_switch\.bit: .*31"):
        sim_config("drives:\n  defaults:\n    home_switch: {object: 0x60FD, bit: 40, active: low}\n")


def test_a_fixed_read_only_mapping_is_compared_once_with_its_final_value(tmp_path):
    import canopen
    from edsvariants import with_objects

    from drivers.configuration import plan

    def fixed(od):
        for sub in range(0, 9):
            od[0x1A00][sub].access_type = "ro"
    od = canopen.import_od(with_objects(tmp_path / "fixed.eds", fixed))
    net = network(1)
    p = plan(net.drives[0], net, od)
    compared = [(e.index, e.subindex, e.value) for e in p.compare]
    assert compared == [(0x1A00, 1, 0x60410010), (0x1A00, 2, 0x60640020), (0x1A00, 0, 2)]
    assert p.problems == [] and all(e.index != 0x1A00 for e in p.write)
