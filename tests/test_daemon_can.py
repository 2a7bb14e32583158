"""The daemon's cycle over CAN (CiA 402 driver, simulated drives, plant) in lockstep: homing, the
reference trajectory against the bench, faults reported by the drives, and SIGTERM."""

import os
import signal
import subprocess
import sys
import time

import numpy as np

from conftest import ROOT
from cyclehelp import assert_no_further_motion, assume_homed, plant_cycle, reply, run_until

sys.path.insert(0, str(ROOT / "bench"))


def can_cycle(extra: str = ""):
    cyc, plant, hw = plant_cycle(extra)
    return cyc, hw, plant


def test_homing_then_reference_trajectory_over_can_matches_the_bench():
    import paper_table

    from arrowd.metrics import rms_j
    from arrowd.trajectory import plan_moves, reference_trajectory

    cyc, hw, plant = can_cycle()
    try:
        assert np.max(np.abs(plant.encoder_offsets_m)) > 1e-3
        cyc.submit("home")
        run_until(cyc, lambda c: c.state in ("ready", "fault"), 80000)
        assert cyc.state == "ready", cyc.fault
        res = cyc.cfg.plant.encoder_resolution_m
        np.testing.assert_allclose(cyc.offsets, -plant.encoder_offsets_m, atol=res)
        np.testing.assert_allclose(plant.X, cyc.model.home_pose, atol=2e-5)

        start, moves, rests = reference_trajectory()
        traj = plan_moves(cyc.model, cyc.pose, moves, cyc.dt, **rests)
        rid = cyc.submit("run", trajectory=traj)
        N = len(traj)
        Q = np.empty((N, 6))
        Qd = np.empty((N, 6))
        for k in range(N):
            Q[k] = plant.q                 # the state this cycle's SYNC samples
            cyc.step()
            Qd[k] = cyc.reference.q_d
        assert reply(cyc, rid)[1]
        run_until(cyc, lambda c: c.state == "ready", 10)
        np.testing.assert_array_equal(Qd, traj.q)       # every sample ran, in order
        rms_daemon = rms_j(traj.q, Q)
        snap = cyc.status.snapshot()
    finally:
        cyc.shutdown()
    bench = paper_table.simulate("extended_l1", cyc.cfg.control, cyc.cfg.plant, cyc.model,
                                 plan_moves(cyc.model, start, moves, cyc.dt, **rests))
    rms_bench = rms_j(traj.q, bench["Q"])
    print(f"\nRMS_J: daemon over CAN {rms_daemon * 1e3:.5f} mm, bench {rms_bench * 1e3:.5f} mm; "
          f"cycle compute {snap['compute_us']}")
    assert abs(rms_daemon - rms_bench) <= 0.2 * rms_bench
    assert snap["missed_feedback"] == 0 and snap["overruns"] == 0


def enabled_can_cycle(extra: str = ""):
    cyc, hw, plant = can_cycle(extra)
    assume_homed(cyc, plant)
    cyc.submit("enable")
    run_until(cyc, lambda c: c.state == "ready", 200)
    return cyc, hw, plant


def test_lost_drive_heartbeat_is_a_fault_with_quick_stop():
    cyc, hw, plant = enabled_can_cycle()
    try:
        hw.plant.drives[4]._hb_period_s = 0.0        # drive 5 stops its heartbeat
        n = run_until(cyc, lambda c: c.state == "fault", 2000)
        assert cyc.fault.kind == "heartbeat_lost" and cyc.fault.drive == 5
        timeout_cycles = cyc.cfg.sections["drives"][4].heartbeat_timeout_ms * 1e-3 / cyc.dt \
            if isinstance(cyc.cfg.sections["drives"], (list, tuple)) else 150e-3 / cyc.dt
        assert n <= timeout_cycles + 300               # within the timeout plus one heartbeat period
        assert cyc.drive_request == "quick_stop"
        cyc.step()
        cyc.step()
        assert all(d.braked for d in hw.plant.drives)
        assert_no_further_motion(cyc, plant, settle=1500)
    finally:
        cyc.shutdown()


def test_emcy_from_a_drive_is_a_fault_naming_drive_and_code(monkeypatch):
    from sim_plant.drives import SimDrive

    monkeypatch.setattr(SimDrive, "OVERCURRENT_TIME_S", 0.002)
    # drives that saturate at 150 N (the controller's limit with them: a drive's max_force_n below
    # control.force_limit_n is refused at load) and a heavy payload
    cyc, hw, plant = enabled_can_cycle("drives:\n  defaults:\n    max_force_n: 150.0\n"
                                       "control:\n  force_limit_n: 150.0\n")
    try:
        plant.add_payload(15.0)           # drive 2 needs ~180 N to hold: it saturates
        run_until(cyc, lambda c: c.state == "fault", 500)
        assert cyc.fault.kind in ("emcy", "drive_fault"), cyc.fault
        events = [e.payload for e in cyc.events if e.topic == "fault"]
        assert events[0]["kind"] == "emcy"
        assert "over-current" in events[0]["message"]
        assert events[0]["values"]["code"] == "0x2310"
        assert cyc.drive_request == "quick_stop"
        assert_no_further_motion(cyc, plant, settle=1500, tol=2e-5)
    finally:
        cyc.shutdown()


def test_inject_is_the_soft_plants_request_and_injects_a_fault_at_the_next_sync():
    cyc, hw, plant = enabled_can_cycle()
    try:
        rid = cyc.submit("inject", kind="emcy", drive=3, code=0x4310)
        run_until(cyc, lambda c: c.state == "fault", 200)
        assert reply(cyc, rid) == (rid, True, {"kind": "emcy", "drive": 3})
        assert cyc.fault.kind == "emcy" and cyc.fault.drive == 3, cyc.fault
        events = [e.payload for e in cyc.events if e.topic == "fault"]
        assert events[0]["values"]["code"] == "0x4310"
        bad = cyc.submit("inject", kind="melt", drive=1)
        cyc.step()
        _, ok, err = reply(cyc, bad)
        assert not ok and err["code"] == "refused" and "plant.faults" not in err["message"] \
            and "kind" in err["message"], err
    finally:
        cyc.shutdown()


def test_real_drives_have_no_inject_request():
    """Without a soft plant the hardware adds no request: ``inject`` is an unknown method."""
    from types import SimpleNamespace

    from arrowd.canopen_hw import CanopenHardware
    from arrowd.loop.requests import RequestHandlers

    hw = CanopenHardware(SimpleNamespace(n=6, feedback=SimpleNamespace(position_m=None, home_switch=None,
                                                                          extras=None)))
    assert hw.extra_requests() == {}
    handlers = RequestHandlers(SimpleNamespace(hw=hw))
    assert "inject" not in handlers.table and "enable" in handlers.table


def _bus_log(log_path):
    """(last RPDO1 controlword per node, positions per node from TPDO1 while the node was still
    commanded enabled) from a candump log."""
    last, enabled_pos, cw_now = {}, {}, {}
    for line in open(log_path):
        parts = line.split()
        if len(parts) < 3 or "#" not in parts[2]:
            continue
        can_id, data = parts[2].split("#")
        cid = int(can_id, 16)
        payload = bytes.fromhex(data)
        if 0x201 <= cid <= 0x206:
            cw_now[cid - 0x200] = last[cid - 0x200] = int.from_bytes(payload[:2], "little")
        if 0x181 <= cid <= 0x186 and cw_now.get(cid - 0x180) == 0x000F:
            enabled_pos.setdefault(cid - 0x180, []).append(int.from_bytes(payload[2:6], "little", signed=True))
    return last, enabled_pos


def test_sigterm_during_motion_stops_and_disables(tmp_path):
    from arrowd.server import Client

    sock = tmp_path / "d.sock"
    log = tmp_path / "bus.log"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\n"
                   f"buses:\n  channels:\n    - {{name: arrow0, interface: virtual, channel: arrow0, "
                   f"bitrate: 1000000, fd: false, record: {log}}}\n"
                   f"daemon:\n  runs_dir: {tmp_path}\n")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(cfg), "--socket", str(sock)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=str(tmp_path))
    try:
        deadline = time.monotonic() + 60
        while not sock.exists():
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        c = Client(str(sock))
        q0 = np.array(c.call("status")["q"])
        c.call("home")
        deadline = time.monotonic() + 60
        while True:                                   # wait until the carriages move at search speed
            st = c.call("status")
            if st["state"] == "homing" and np.max(np.abs(np.array(st["q"]) - q0)) > 0.002:
                break
            assert time.monotonic() < deadline, st
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = out.decode()
    assert proc.returncode == 0, text
    assert "homing -> disabled" in text
    last, enabled_pos = _bus_log(log)
    assert sorted(last) == [1, 2, 3, 4, 5, 6]
    assert all(cw == 0x0000 for cw in last.values()), last       # disable voltage at the end
    for node, p in enabled_pos.items():
        p = np.array(p)
        speed = np.abs(np.diff(p)) * 1e-7 / 0.0002                # m/s from 0.1 um counts
        assert speed[:-50].max() > 0.004, f"node {node} never moved at the search speed"
        # decelerated to rest before the drives were disabled (the brakes' settling comes after)
        assert speed[-20:].max() < 5e-4, f"node {node} still moving when disabled: {speed[-20:]}"
