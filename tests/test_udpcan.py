"""udp_can (drivers.udpcan) in the host namespace: what needs no multicast, the refusal to open
where the group is not routed to lo, and the launcher of tests/test_udpcan_ns.py, which runs inside
a private network namespace this test creates (multicast never in the host namespace)."""

from __future__ import annotations

import pytest

from drivers import canframe as cf
from drivers.udpcan import (
    UDP_HEADER,
    UdpCanBus,
    compile_filter,
    loopback_route_problem,
    resolve_channel,
)

from conftest import ROOT
from nshelp import run_in_namespace


def test_channels_resolve_to_groups_on_this_host():
    assert resolve_channel("239.1.2.3", 43114) == ("239.1.2.3", 43114)
    assert resolve_channel("239.1.2.3:5000", 43114) == ("239.1.2.3", 5000)
    g, port = resolve_channel("arrow0", 43114)
    assert g.startswith("239.74.") and port == 43114
    assert resolve_channel("arrow0", 1) == (g, 1) and resolve_channel("arrow1", 1)[0] != g
    with pytest.raises(ValueError, match="not an IPv4 multicast"):
        resolve_channel("10.0.0.1", 1)


def test_socket_filter_program():
    prog = compile_filter(cf.exact_filters([0x181, 0x701]), own_port=40000, fd=False, error_frames=True)
    # own datagrams, sizes, error frames pass, two filters, drop
    assert prog[:3] == [(0x28, 0, 0, 0), (0x15, 0, 1, 40000), (0x06, 0, 0, 0)]
    assert (0x15, 1, 0, UDP_HEADER + cf.CAN_MTU) in prog
    assert prog[-1] == (0x06, 0, 0, 0) and len(prog) == 3 + 3 + 2 + 2 + 2 * 4 + 1
    assert all(jt <= 2 and jf <= 1 for _, jt, jf, _ in prog)         # every jump local
    # an FD bus takes 72-byte frames as well; no filters: every frame of a valid size
    fd_all = compile_filter(None, own_port=None, fd=True, error_frames=False)
    assert fd_all[-1] == (0x06, 0, 0, 0xFFFFFFFF) and (0x15, 1, 0, UDP_HEADER + cf.CANFD_MTU) in fd_all
    with pytest.raises(ValueError, match="do not fit"):
        compile_filter(cf.exact_filters(range(0x400)) * 2, own_port=None, fd=False, error_frames=False)


def test_refuses_to_open_where_multicast_is_not_routed_to_lo():
    group, port = resolve_channel("arrow0", UdpCanBus.DEFAULT_PORT)
    if loopback_route_problem(group, port) is None:
        pytest.skip("this namespace routes multicast to lo")
    import can
    with pytest.raises(can.CanInitializationError, match="private network namespace"):
        UdpCanBus(channel="arrow0")
    from drivers.bus import open_bus
    from drivers.errors import BusUnavailableError
    from drivers.settings import BusSettings
    with pytest.raises(BusUnavailableError, match="bus 'b0'.*not to lo"):
        open_bus(BusSettings("b0", interface="udp_can", channel="arrow0"))


def test_pyproject_registers_the_python_can_plugin():
    import tomllib
    entry = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["can.interface"]
    assert entry == {"udp_can": "drivers.udpcan:UdpCanBus"}


def test_udp_can_in_a_private_network_namespace():
    """Runs tests/test_udpcan_ns.py inside ``unshare -n`` with 224.0.0.0/4 routed to lo."""
    run_in_namespace("test_udpcan_ns.py")
