"""A drive that reboots while the daemon runs (a power glitch: its boot-up message, back in
PRE-OPERATIONAL with its own defaults): the fault ``drive_rebooted`` from the boot-up frame itself,
within the heartbeat timeout; the cycle goes on answering; ``reset`` re-commissions that drive,
and only then can it be enabled again."""

from __future__ import annotations

import pytest

from cyclehelp import OPEN, enable_and_hold, plant_cycle, reply, run_until


@pytest.fixture(scope="module")
def rebooted():
    """One cycle on the soft plant, enabled and holding, whose drive q3 rebooted: (cycle,
    hardware, plant, cycles from the reboot to the fault)."""
    cyc, plant, hw = plant_cycle()
    OPEN.remove(cyc)                          # this module's, not closed after each test
    enable_and_hold(cyc, plant)
    rid = cyc.submit("inject", kind="reboot", drive=3)
    n = run_until(cyc, lambda c: c.state == "fault", 2000)
    assert reply(cyc, rid)[1]
    yield cyc, hw, plant, n
    cyc.shutdown()


def test_a_reboot_is_the_named_fault_drive_rebooted_within_the_heartbeat_timeout(rebooted):
    cyc, hw, _plant, n = rebooted
    assert cyc.fault.kind == "drive_rebooted" and cyc.fault.drive == 3, cyc.fault
    assert cyc.fault.message.startswith("drive q3 (node 3) rebooted (boot-up message)")
    timeout_cycles = hw.master.drives[2].heartbeat_timeout_ms * 1e-3 / cyc.dt
    assert n < timeout_cycles
    assert cyc.drive_request == "quick_stop"
    assert hw.master.rebooted() == [2]


def test_the_cycle_answers_while_the_drive_is_down_and_reset_re_commissions_it(rebooted):
    cyc, hw, _, _ = rebooted
    refused = cyc.submit("enable")
    run_until(cyc, lambda c: any(r.id == refused for r in c.replies), 10)
    assert not reply(cyc, refused)[1]                  # a fault is latched: not before the reset
    rid = cyc.submit("reset")
    run_until(cyc, lambda c: any(r.id == rid for r in c.replies), 10)
    assert reply(cyc, rid)[1], reply(cyc, rid)
    assert hw.master.rebooted() == []
    assert hw.master.nmt_state == ["OPERATIONAL"] * 6
    assert hw.plant.drives[2].get(0x1017) == hw.master.drives[2].heartbeat_ms     # configured again
    run_until(cyc, lambda c: c.state == "disabled", 50)
    rid = cyc.submit("enable")
    run_until(cyc, lambda c: c.state in ("ready", "fault"), 500)
    assert cyc.state == "ready", cyc.fault
    for _ in range(1000):                              # and it stays up: heartbeat, TPDOs
        cyc.step()
    assert cyc.state == "ready", cyc.fault
