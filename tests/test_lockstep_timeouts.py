"""A lockstep cell any machine can run: with the plant in its own process the cycle waits for the
plant's TPDOs, the heartbeats count plant time (SYNCs sent times the period), and the start-up
timeouts are configuration.  (The vcan tier runs that cell in a guest ten times slower than here.)"""

import pytest

from cyclehelp import sim_config


def test_the_cycle_waits_for_the_plants_tpdos_only_in_lockstep_across_processes():
    cross = sim_config("loop: {soft_plant: none, lockstep_timeout_ms: 2500}\n")
    assert cross.loop.feedback_wait_s == 2.5
    in_process = sim_config("loop: {feedback_timeout_us: 30}\n")        # sim.yaml: in_process
    assert in_process.loop.feedback_wait_s == pytest.approx(30e-6)
    rt = sim_config("loop: {pacing: realtime, soft_plant: none, feedback_timeout_us: 20}\n")
    assert rt.loop.feedback_wait_s == pytest.approx(20e-6)


def test_start_up_timeouts_are_configuration():
    cfg = sim_config("loop: {start_timeout_s: 300, reply_timeout_s: 40}\n"
                     "buses: {sdo_timeout_ms: 1500, boot_timeout_ms: 9000, state_timeout_ms: 4000}\n")
    assert (cfg.loop.start_timeout_s, cfg.loop.reply_timeout_s) == (300.0, 40.0)
    from arrowd.config.bus import network_settings
    from drivers import Master

    net = network_settings(cfg)
    assert (net.sdo_timeout_s, net.boot_timeout_s, net.state_timeout_s) == (1.5, 9.0, 4.0)
    with Master(net) as m:                                   # a virtual bus: nothing answers
        assert (m.SDO_TIMEOUT_S, m.BOOT_TIMEOUT_S, m.STATE_TIMEOUT_S) == (1.5, 9.0, 4.0)
        assert m.sdo[0].client.RESPONSE_TIMEOUT == 1.5                  # per SDO reply
    defaults = network_settings(sim_config())
    with Master(defaults) as m:
        assert (m.SDO_TIMEOUT_S, m.BOOT_TIMEOUT_S, m.STATE_TIMEOUT_S) == (0.3, 2.0, 1.0)


def test_bad_timeouts_are_refused_naming_the_key():
    from arrowd.errors import ConfigError

    with pytest.raises(ConfigError, match=r"loop\.lockstep_timeout_ms: must be above 0"):
        sim_config("loop: {lockstep_timeout_ms: 0}\n")
    with pytest.raises(ConfigError, match=r"buses\.sdo_timeout_ms"):
        sim_config("buses: {sdo_timeout_ms: -1}\n")


def test_lockstep_across_processes_counts_plant_time_for_the_heartbeats():
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_model

    cfg = sim_config("loop: {soft_plant: none}\n")          # the plant would be arrow-sim
    hw = CanopenHardware.from_config(cfg, load_model(cfg))
    try:
        assert hw.plant is None
        m = hw.master
        assert m.clock() == 0.0
        for _ in range(250):
            m.send_sync()
        assert m.clock() == pytest.approx(250 * cfg.loop.period_s)     # 50 ms of plant time
    finally:
        hw.close()
