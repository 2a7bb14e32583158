"""The master and the soft plant in this process, each on its own SocketCAN sockets of a vcan (every
frame crosses the kernel; vcan3, as vcan0 is the two-process cell's): CAN FD on vcans with MTU 72 (``config/cell-6bus-fd.yaml``'s framing),
kernel filters, error frames, candump against the master's own recording, a link set down under a
running cycle."""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import replace

import numpy as np
import pytest

from vcanhelp import HERE_CONFIG, ROOT, ip, vcan_interface

pytestmark = pytest.mark.vcan

#: upper bound for the plant's answer to a SYNC (it runs in this thread: normally already in)
ANSWER_S = 10.0
CYCLES = 200


def rig(config, channels: list[str], record: dict | None = None, power_on: bool = True):
    """(master, plant): the configured drives on ``channels`` (one per bus, socketcan), lockstep;
    the plant powered on (its drives' boot-ups sent) unless ``power_on`` is False."""
    from arrowd.config import load_config
    from arrowd.config.bus import network_settings
    from drivers import Master
    from sim_plant.plant import plant_from_config

    cfg = load_config(config)
    plant = plant_from_config(cfg, lockstep=True, channels=channels, interface="socketcan")
    net = network_settings(cfg)
    net = replace(net, buses=tuple(replace(b, interface="socketcan", channel=ch)
                                   for b, ch in zip(net.buses, channels)))
    try:
        master = Master(net, pump=plant.process_pending, clock=lambda: plant.t, record=record)
    except BaseException:
        plant.close()
        raise
    if power_on:
        plant.start()
    return master, plant


def cycle(master, plant, cw, force):
    master.send_commands(cw, force)
    master.send_sync()
    plant.process_pending()
    return master.collect_feedback(time.monotonic() + ANSWER_S)


def raw_socket(channel: str, fd: bool = False) -> socket.socket:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    if fd:
        s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
    s.bind((channel,))
    return s


def test_can_fd_on_six_vcans_with_mtu_72_in_the_6bus_framing():
    from contextlib import ExitStack

    from drivers import State
    from drivers.canframe import CANFD_BRS, CANFD_MTU, FD_HEADER

    channels = [f"vcanfd{k}" for k in range(6)]
    with ExitStack() as links:
        for ch in channels:
            links.enter_context(vcan_interface(ch, 72))
        sniff = raw_socket(channels[2], fd=True)           # bus3: drive q3 (node 3)
        sniff.settimeout(0.0)
        master, plant = rig(ROOT / "config" / "cell-6bus-fd.yaml", channels)
        try:
            assert master.raw_path == {f"bus{k + 1}": True for k in range(6)}
            assert master.codec.batched == [True] * 6
            master.start()
            master.enable()
            assert master.states() == [State.OPERATION_ENABLED] * 6
            while True:                                    # what the sniffer saw so far
                try:
                    sniff.recv(CANFD_MTU)
                except BlockingIOError:
                    break
            cw = np.full(6, 0x0F, dtype=np.uint16)
            fresh = 0
            for _ in range(CYCLES):
                fresh += int(cycle(master, plant, cw, np.full(6, 15.0)).fresh.sum())
            seen = {}
            while True:
                try:
                    buf = sniff.recv(CANFD_MTU)
                except BlockingIOError:
                    break
                cid, length, flags = FD_HEADER.unpack_from(buf)
                seen.setdefault(cid, set()).add((len(buf), length, bool(flags & CANFD_BRS)))
            master.disable()
        finally:
            master.close()
            plant.close()
            sniff.close()
    assert fresh == 6 * CYCLES
    # the feedback TPDO (statusword, position, digital inputs: 12 bytes) and the RPDO as CAN FD
    # frames with bit-rate switch; SYNC stays a classic frame
    assert seen[0x183] == {(CANFD_MTU, 12, True)}
    assert seen[0x203] == {(CANFD_MTU, 4, True)}
    assert seen[0x080] == {(16, 0, False)}


def test_kernel_filters_keep_other_cob_ids_extended_and_remote_frames_from_the_cycle():
    from drivers.canframe import CAN_EFF_FLAG, CAN_FRAME, CAN_RTR_FLAG

    with vcan_interface("vcan3", 16):
        other = raw_socket("vcan3")
        master, plant = rig(HERE_CONFIG / "cell.yaml", ["vcan3"])
        try:
            master.start()
            master.enable()
            cw = np.full(6, 0x0F, dtype=np.uint16)
            fb = cycle(master, plant, cw, np.zeros(6))
            before = fb.position_m.copy()
            status = fb.statusword.copy()
            bogus = struct.pack("<Hi", 0x0008, 123_456_789) + b"\0\0"    # FAULT, 12 m
            foreign = [0x187,                        # node 7's TPDO1: not a drive of this master
                       0x181 | CAN_EFF_FLAG,         # extended 0x00000181: drive 1's TPDO1's low bits
                       0x181 | CAN_RTR_FLAG,         # a remote request for it
                       0x1ABCDEF0 | CAN_EFF_FLAG]
            for _ in range(20):
                for cid in foreign:
                    other.send(CAN_FRAME.pack(cid, 8, bogus))
                # nothing of them is queued on the master's socket: the kernel dropped them
                assert master.codec.drain() == 0
                fb = cycle(master, plant, cw, np.zeros(6))
                assert fb.fresh.all()
            np.testing.assert_allclose(fb.position_m, before, atol=1e-4)
            assert np.array_equal(fb.statusword, status)
            assert master.stale_frames == 0 and master.bad_frames == 0 and master.codec.error_frames == 0
            master.disable()
        finally:
            master.close()
            plant.close()
            other.close()


def test_error_frames_reach_the_master_as_its_buss_events():
    from drivers.canerror import (
        CAN_ERR_BUSOFF,
        CAN_ERR_CRTL,
        CAN_ERR_CRTL_RX_WARNING,
        CAN_ERR_LOSTARB,
    )
    from drivers.canframe import CAN_ERR_FLAG, CAN_FRAME

    with vcan_interface("vcan3", 16):
        other = raw_socket("vcan3")
        master, plant = rig(HERE_CONFIG / "cell.yaml", ["vcan3"])
        try:
            master.start()
            other.send(CAN_FRAME.pack(CAN_ERR_FLAG | CAN_ERR_LOSTARB, 8, bytes(8)))    # filtered out
            other.send(CAN_FRAME.pack(CAN_ERR_FLAG | CAN_ERR_CRTL, 8, bytes([0, CAN_ERR_CRTL_RX_WARNING]) + bytes(6)))
            other.send(CAN_FRAME.pack(CAN_ERR_FLAG | CAN_ERR_BUSOFF, 8, bytes(8)))
            cycle(master, plant, np.zeros(6, dtype=np.uint16), np.zeros(6))
            events = master.poll_bus_events()
            drive_events = master.poll_events()
        finally:
            master.close()
            plant.close()
            other.close()
    assert [(e.severity, e.bus, e.message) for e in events] == [
        ("warning", "arrow0", "bus 'arrow0' (vcan3): receive error warning"),
        ("fault", "arrow0", "bus 'arrow0' (vcan3): bus-off")]
    assert [e.kind for e in drive_events] == []                # not an EMCY of a drive
    assert master.codec.error_frames == 2                      # lost arbitration never came


def test_candump_log_reads_back_as_the_masters_own_recording(tmp_path):
    import can

    from vcanhelp import Proc

    out = tmp_path / "master.log"
    with vcan_interface("vcan3", 16):
        master, plant = rig(HERE_CONFIG / "cell.yaml", ["vcan3"], record={"arrow0": str(out)},
                            power_on=False)
        try:
            assert master.raw_path == {"arrow0": False}      # a recorded bus: python-can's path
            # candump ends by itself once the bus has been quiet for 10 s, after reading everything
            dump = Proc(["candump", "-l", "-T", "10000", "vcan3"], cwd=tmp_path)
            dump.wait_for("Logfile")                          # bound to vcan3, before the first frame
            plant.start()                                     # the drives' power-on boot-ups
            master.start()
            master.enable()
            cw = np.full(6, 0x0F, dtype=np.uint16)
            for k in range(100):
                cycle(master, plant, cw, np.full(6, 10.0 * np.sin(k / 10)))
            master.disable()
            plant.process_pending()                          # the answers to the last frames ...
            master.codec.drain()                             # ... read (and so recorded) too
        finally:
            master.close()
            plant.close()
        assert dump.p.wait(120) == 0, dump.output()
    logs = sorted(tmp_path.glob("candump-*.log"))
    assert len(logs) == 1

    def frames(path):
        with can.LogReader(str(path)) as reader:
            return [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd, bytes(m.data))
                    for m in reader]

    dumped, recorded = frames(logs[0]), frames(out)
    assert len(dumped) > 100 * 19
    assert sorted(dumped) == sorted(recorded)                  # the same frames ...
    # ... and each node's frames in the same order (across nodes the master logs a frame when it
    # reads it, candump in bus order)
    for cid in {f[0] for f in dumped}:
        assert [f for f in dumped if f[0] == cid] == [f for f in recorded if f[0] == cid], hex(cid)


def test_a_link_set_down_under_the_running_cycle_is_a_bus_error_fault():
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from arrowd.canopen_hw import CanopenHardware
    from arrowd.config import load_model
    from arrowd.loop.cycle import Cycle

    from cyclehelp import OPEN, assume_homed, run_until, sim_config

    with vcan_interface("vcan1", 16):
        cfg = sim_config("loop: {soft_plant: in_process}\n", base="../tests/vcan/cell-vcan1.yaml")
        model = load_model(cfg)
        hw = CanopenHardware.from_config(cfg, model, seed=7)
        cyc = Cycle(cfg, model, hw)
        OPEN.append(cyc)
        cyc.open()
        run_until(cyc, lambda c: c.state == "disabled", 50)
        assume_homed(cyc, hw.plant.dynamics)
        cyc.submit("enable")
        run_until(cyc, lambda c: c.state == "ready", 500)
        assert hw.master.raw_path == {"arrow0": True}
        ip("link", "set", "vcan1", "down")
        try:
            run_until(cyc, lambda c: c.state == "fault", 50)
        finally:
            ip("link", "set", "vcan1", "up")
        f = cyc.fault
        assert f.kind == "bus_error" and f.values == {"bus": "arrow0"}, f
        assert f.message.startswith("bus 'arrow0': ") and "Network is down" in f.message
        assert hw.request.value == "quick_stop"
        cyc.shutdown()


def test_check_reads_the_vcan_link():
    from dataclasses import replace

    from arrowd.config import load_config
    from arrowd.config.bus import bus_load_report

    def on_vcan3(cfg):
        buses = replace(cfg.buses, buses=tuple(replace(b, interface="socketcan", channel="vcan3")
                                               for b in cfg.buses.buses))
        return replace(cfg, sections=dict(cfg.sections, buses=buses))

    with vcan_interface("vcan3", 16):
        text, rc = bus_load_report(on_vcan3(load_config(ROOT / "config" / "vcan.yaml")))
        assert rc == 0, text                         # a vcan has no wire: shown, never refused
        assert "bus 'arrow0': vcan3 is a vcan link without bit timing (no wire" in text
        # FD framing (sim-rt.yaml's) on a vcan with MTU 16
        text, _ = bus_load_report(on_vcan3(load_config(ROOT / "config" / "sim-rt.yaml")))
        assert "warning: bus 'arrow0' (vcan3): configured for CAN FD, but the link is not in FD mode (MTU 16)" in text
