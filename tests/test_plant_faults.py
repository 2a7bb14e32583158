"""``plant.faults``: the checks of the list (errors name file, line and key), the test API, each
kind's effect on one simulated drive frame by frame, and sim_plant's independence of the controller."""

import subprocess
import sys

import pytest

from arrowd.errors import ConfigError
from sim_plant.config import PlantFault

from cyclehelp import sim_config


def _faults(text: str):
    return sim_config("plant:\n  faults:\n" + text).plant.faults


def test_faults_parse_sorted_by_time_with_their_keys():
    f = _faults("    - {at: 2.0, drive: 3, kind: encoder_jump, metres: 0.005}\n"
                "    - {at: 0.5, drive: 1, kind: tpdo_drop, count: 20}\n"
                "    - {at: 1.0, kind: payload, kg: 5}\n"
                "    - {at: 1.5, drive: 6, kind: emcy, code: 0x2310}\n")
    assert [x.kind for x in f] == ["tpdo_drop", "payload", "emcy", "encoder_jump"]
    assert f[0] == PlantFault(at_s=0.5, drive=1, kind="tpdo_drop", count=20)
    assert (f[1].drive, f[1].kg) == (0, 5.0)
    assert f[2].code == 0x2310 and f[3].metres == 0.005


@pytest.mark.parametrize("entry, message", [
    ("{at: 1, drive: 3, kind: explode}", r"plant\.faults\[0\]\.kind: .*explode"),
    ("{at: 1, kind: emcy}", r"plant\.faults\[0\]\.drive: missing required key"),
    ("{at: 1, drive: 7, kind: emcy}", r"plant\.faults\[0\]\.drive: must be at most 6, got 7"),
    ("{at: -1, drive: 1, kind: emcy}", r"plant\.faults\[0\]\.at: must be at least 0"),
    ("{drive: 1, kind: emcy}", r"plant\.faults\[0\]\.at: missing required key"),
    ("{at: 1, drive: 1, kind: tpdo_drop}", r"tpdo_drop takes exactly one of 'count' and 'rate'"),
    ("{at: 1, drive: 1, kind: tpdo_drop, count: 3, rate: 0.5}", r"exactly one of 'count' and 'rate'"),
    ("{at: 1, drive: 1, kind: tpdo_drop, rate: 1.5}", r"\.rate: must be at most 1.0"),
    ("{at: 1, drive: 1, kind: encoder_jump}", r"\.metres: missing required key"),
    ("{at: 1, drive: 1, kind: encoder_jump, metres: 0}", r"\.metres: must not be 0"),
    ("{at: 1, drive: 1, kind: heartbeat_stop, metres: 1}", r"\.metres: not a key of kind 'heartbeat_stop'"),
    ("{at: 1, kind: payload}", r"\.kg: missing required key"),
    ("{at: 1, drive: 2, kind: emcy, code: 12}", r"\.code: must be at least 4096"),
])
def test_a_bad_fault_entry_is_refused_naming_file_line_and_key(entry, message):
    with pytest.raises(ConfigError, match=message) as info:
        _faults(f"    - {entry}\n")
    assert ".yaml:" in str(info.value)                         # file and line


def test_faults_must_be_a_list_of_mappings():
    with pytest.raises(ConfigError, match=r"plant\.faults: expected a list of mappings"):
        sim_config("plant:\n  faults: emcy\n")


def test_add_fault_checks_as_the_config_does():
    from sim_plant.faults import make_fault

    assert make_fault("blocked", 2, at=0.3) == PlantFault(at_s=0.3, drive=2, kind="blocked")
    with pytest.raises(ConfigError, match=r"fault\.count: expected an integer"):
        make_fault("tpdo_drop", 2, count="many")
    with pytest.raises(ConfigError, match=r"fault\.kind"):
        make_fault("meltdown", 2)


def _drive():
    """One simulated drive of a one-drive bank, operational and enabled in mode 10, sending into a
    list; and its SYNC (the bank's kernel) at a measured position."""
    import numpy as np

    from arrowd.config.bus import network_settings
    from drivers.master import DEFAULT_EDS
    from sim_plant.drivebank import BankDrive, DriveBank

    net = network_settings(sim_config())
    sent = []
    bank = DriveBank(1, [[0]])
    d = BankDrive(net.drives[0], DEFAULT_EDS, sent.append, bank=bank, index=0)
    bank.attach(d)
    d.boot(0.0)
    d.on_nmt(bytes([0x01, 0]), 0.0)
    d.mode = 10
    for cw in (0x06, 0x07, 0x0F):
        d._apply_controlword(cw)
    sent.clear()

    def sync(q, switch=False):
        bank.sync(0, 2e-4, np.array([q]), np.array([switch]), None)
    return d, sent, sync


def _tpdos(sent):
    return [m for m in sent if 0x180 <= m.arbitration_id < 0x500]


def test_tpdo_drop_count_leaves_exactly_that_many_syncs_unanswered():
    d, sent, sync = _drive()
    d.drop_tpdos(count=3)
    answered = []
    for k in range(6):
        sent.clear()
        sync(0.001 * k)
        answered.append(len(_tpdos(sent)) > 0)
    assert answered == [False, False, False, True, True, True]


def test_tpdo_drop_rate_drops_the_syncs_its_generator_draws_below_the_rate():
    import random

    d, sent, sync = _drive()
    d.drop_tpdos(rate=0.3, rng=random.Random(1003))
    answered, expected, rng = [], [], random.Random(1003)
    for _ in range(1500):                       # past the generator's 624 words: a twist
        sent.clear()
        sync(0.001)
        answered.append(len(_tpdos(sent)) > 0)
        expected.append(rng.random() >= 0.3)
    assert answered == expected
    assert 0.2 < answered.count(False) / len(answered) < 0.4
    d.clear_faults()
    sent.clear()
    sync(0.001)
    assert _tpdos(sent)


def test_a_muted_drive_sends_nothing_and_again_once_unmuted():
    d, sent, sync = _drive()
    d.mute()
    sync(0.001)
    d.inject_emcy(0x5000)
    sync(0.001)
    assert sent == [] and d.state.name == "FAULT"
    d.mute(False)
    sync(0.001)
    assert _tpdos(sent)


def test_position_freeze_and_encoder_jump_change_what_the_tpdo_says():
    import struct

    d, sent, sync = _drive()

    def position(q):
        sent.clear()
        sync(q)
        tp1 = next(m for m in _tpdos(sent) if m.arbitration_id == 0x181)
        return struct.unpack_from("<Hi", tp1.data)[1]

    assert position(0.0010) == 10000
    d.freeze_position()
    assert position(0.0020) == 10000 and position(0.0030) == 10000
    d.jump_position(0.001)
    assert position(0.0040) == 20000                        # a jump moves the held reading
    d.clear_faults()
    assert position(0.0030) == 30000
    d.jump_position(0.005)
    assert position(0.0030) == 80000
    d.clear_faults()
    assert position(0.0030) == 30000


def test_heartbeat_stop_silences_only_the_heartbeat_and_emcy_faults_the_drive():
    from drivers.cia402 import State

    d, sent, sync = _drive()
    d.heartbeat_silent = True
    d.tick(10.0)
    assert not [m for m in sent if m.arbitration_id == 0x701]
    sync(0.0)
    assert _tpdos(sent)
    sent.clear()
    d.inject_emcy(0x4310)
    emcy = [m for m in sent if m.arbitration_id == 0x081]
    assert len(emcy) == 1 and emcy[0].data[:3] == bytes([0x10, 0x43, 0x09])   # code, register temp|generic
    sync(0.0)
    assert d.state is State.FAULT and d.braked


def test_sim_plant_never_imports_the_controller():
    code = ("import sys, sim_plant.plant, sim_plant.faults, sim_plant.cli, sim_plant.dynamics\n"
            "bad = sorted(m for m in sys.modules if m.startswith(('arrowd.control', 'arrowd.loop', "
            "'arrowd.supervisor', 'arrowd.safety', 'arrowd.homing')))\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
