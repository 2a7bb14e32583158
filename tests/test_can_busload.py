"""Bus load against docs/CANOPEN.md's budget table, and ``arrowd --check``."""

import subprocess
import sys
from pathlib import Path

import pytest

from arrowd.config import load_config
from arrowd.config.bus import network_settings
from drivers import BusSettings, DriveSettings, NetworkSettings, PdoSettings, network_load
from drivers.busload import classic_frame_bits

ROOT = Path(__file__).resolve().parent.parent


def net(buses: int, per_bus: int, fd: bool) -> NetworkSettings:
    b = tuple(BusSettings(f"b{i}", "socketcan", f"can{i}", fd=fd) for i in range(buses))
    tp = (PdoSettings(1, (0x6041, 0x6064, 0x6077)),)     # the table's 8-byte TPDO
    d = tuple(DriveSettings(f"q{j + 1}", j + 1, f"b{j // per_bus}", tpdos=tp) for j in range(buses * per_bus))
    return NetworkSettings(b, d, master_heartbeat_ms=20)


@pytest.mark.parametrize("buses,per_bus,fd,low,high", [
    (1, 6, False, 700, 840), (2, 3, False, 1300, 1600), (6, 1, False, 3500, 4200),
    (2, 3, True, 2700, 3100), (6, 1, True, 6200, 7200)])
def test_budget_table(buses, per_bus, fd, low, high):
    load = network_load(net(buses, per_bus, fd))[0]
    # "about": within 3 % of the table's range ends (heartbeats take a little)
    assert load.max_rate_hz == pytest.approx(low, rel=0.03)
    assert load.max_rate_best_hz == pytest.approx(high, rel=0.03)


def test_classic_frame_lengths():
    assert classic_frame_bits(0) == 47 and classic_frame_bits(8) == 111
    assert classic_frame_bits(0, worst=True) == 55 and classic_frame_bits(8, worst=True) == 135


def test_check_refuses_an_overloaded_bus_with_the_highest_rate(tmp_path):
    text = (ROOT / "config" / "arrow.yaml").read_text()
    text = text.replace("{name: arrow0, interface: virtual, channel: arrow0,",
                        "{name: arrow0, interface: socketcan, channel: can0,")
    text = text.replace("eds: arrow-drive.eds", f"eds: {ROOT / 'config' / 'arrow-drive.eds'}")
    cfg = tmp_path / "one-bus.yaml"
    cfg.write_text(text)
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--config", str(cfg), "--check"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 1
    # 19 frames per cycle on 1 Mbit/s: 525 Hz worst case
    assert "the highest feasible cycle rate is 525 Hz" in r.stderr


@pytest.mark.parametrize("name,rc", [("arrow.yaml", 0), ("cell-6bus-fd.yaml", 0)])
def test_check_shipped_configs(name, rc):
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--config", f"config/{name}", "--check"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == rc, r.stderr
    assert "frames/cycle" in r.stdout


def test_udp_can_has_no_wire_and_is_never_refused():
    """udp_can carries frames as datagrams on loopback: its load is shown, not enforced."""


    loads = network_load(network_settings(load_config(ROOT / "config" / "sim-rt.yaml")))
    (b,) = loads
    assert b.load_worst > 1.0 and not b.limited and not b.over
