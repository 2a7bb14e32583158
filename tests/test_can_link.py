"""``arrowd --check`` and the links: ``ip -details -json link`` parsed (drivers.linkinfo), the load
planned with the bit rates a real CAN link has, a mismatch with the configuration a warning.  The
JSON is what iproute2 prints for a CAN FD controller and for a vcan (the vcan tier reads real ones)."""

import json
import subprocess
from dataclasses import replace

from arrowd.config import bus as busconf, load_config
from drivers.linkinfo import compare, parse_link, read_link
from drivers.settings import BusSettings

from conftest import ROOT

CAN0 = [{"ifindex": 3, "ifname": "can0", "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"], "mtu": 72,
         "link_type": "can", "linkinfo": {"info_kind": "can", "info_data": {
             "ctrlmode": ["FD"], "state": "ERROR-ACTIVE", "berr_counter": {"tx": 0, "rx": 0}, "restart_ms": 100,
             "bittiming": {"bitrate": 500000, "sample_point": "0.875", "tq": 25, "prop_seg": 34,
                           "phase_seg1": 35, "phase_seg2": 10, "sjw": 1, "brp": 2},
             "data_bittiming": {"bitrate": 2000000, "sample_point": "0.750"}, "clock": 80000000}}}]
VCAN0 = [{"ifindex": 2, "ifname": "vcan0", "flags": ["NOARP", "UP", "LOWER_UP"], "mtu": 16,
          "link_type": "can", "linkinfo": {"info_kind": "vcan"}}]
FD_BUS = BusSettings(name="bus1", interface="socketcan", channel="can0", bitrate=1_000_000, fd=True,
                     data_bitrate=5_000_000)


def test_a_can_fd_controllers_bit_timing():
    link = parse_link(json.dumps(CAN0))
    assert (link.kind, link.up, link.mtu, link.bitrate, link.data_bitrate, link.fd, link.state) == \
        ("can", True, 72, 500000, 2000000, True, "ERROR-ACTIVE")


def test_a_vcan_has_no_bit_timing():
    link = parse_link(json.dumps(VCAN0))
    assert (link.kind, link.bitrate, link.data_bitrate, link.fd) == ("vcan", None, None, False)
    assert compare(replace(FD_BUS, channel="vcan0", fd=False), link) == []


def test_mismatches_with_the_configuration_are_named():
    link = parse_link(json.dumps(CAN0))
    assert compare(FD_BUS, link) == [
        "bus 'bus1' (can0): the link runs at 500000 bit/s, the configuration says 1000000",
        "bus 'bus1' (can0): the link's data bit rate is 2000000 bit/s, the configuration says 5000000"]
    assert compare(replace(FD_BUS, bitrate=500000, data_bitrate=2000000), link) == []
    down = json.loads(json.dumps(CAN0))
    down[0]["flags"] = ["NOARP", "ECHO"]
    down[0]["linkinfo"]["info_data"]["state"] = "BUS-OFF"
    down[0]["linkinfo"]["info_data"]["ctrlmode"] = []
    assert compare(replace(FD_BUS, bitrate=500000, data_bitrate=2000000), parse_link(json.dumps(down))) == [
        "bus 'bus1' (can0): the interface is down",
        "bus 'bus1' (can0): configured for CAN FD, but the link is not in FD mode (MTU 72)",
        "bus 'bus1' (can0): the controller is BUS-OFF"]


def test_read_link_says_why_it_cannot():
    def missing(argv, **kw):
        return subprocess.CompletedProcess(argv, 1, "", 'Device "can7" does not exist.\n')

    assert read_link("can7", run=missing) == "no network interface 'can7' (Device \"can7\" does not exist.)"

    def garbage(argv, **kw):
        return subprocess.CompletedProcess(argv, 0, "[]", "")

    assert read_link("can0", run=garbage).startswith("not the JSON of `ip -details -json link show`")


def test_check_plans_with_the_links_bit_rates(monkeypatch):

    links = {f"can{k}": parse_link(json.dumps([dict(CAN0[0], ifname=f"can{k}")])) for k in range(6)}
    monkeypatch.setattr(busconf, "read_link", lambda name: links[name])   # bus.py's name for it
    text, rc = busconf.bus_load_report(load_config(ROOT / "config" / "cell-6bus-fd.yaml"))
    # at 500 kbit/s / 2 Mbit/s one drive per bus no longer fits 5 kHz: refused, with the warnings
    assert rc == 1
    assert "bus1  socketcan:can0  0.5/2 Mbit/s FD  1       3             307-356   154-179 % @ 5000 Hz" in text
    assert "warning: bus 'bus1' (can0): the link runs at 500000 bit/s, the configuration says 1000000" in text
    assert "bus 'bus6': planned with the link's 500000 bit/s / 2000000 bit/s" in text
