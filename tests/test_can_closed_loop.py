"""Closed loop over CAN: extended L1 through the CiA 402 driver against the simulated drives and the
plant, in lockstep on the in-process pair bus, against the same run without CAN (bench/paper_table.py's loop)."""

import sys
import time

import numpy as np

from conftest import ROOT

sys.path.insert(0, str(ROOT / "bench"))


def test_extended_l1_over_can_matches_the_run_without_can():
    import paper_table

    from arrowd.config import load_model
    from arrowd.config.bus import network_settings
    from arrowd.control import VelocityEstimator, make_controller
    from arrowd.metrics import rms_j
    from arrowd.trajectory import plan_moves, reference_trajectory
    from drivers.master import Master
    from sim_plant.plant import plant_from_config

    from cyclehelp import sim_config

    cfg = sim_config()
    model = load_model(cfg)
    dt = cfg.loop.period_s
    start, moves, rests = reference_trajectory(n_moves=2)       # the first 2.85 s
    traj = plan_moves(model, start, moves, dt, **rests)
    N = len(traj)

    # without CAN: the bench's loop (same plant, same seed, same controller)
    ref = paper_table.simulate("extended_l1", cfg.control, cfg.plant, model, traj)
    rms_plain = rms_j(traj.q, ref["Q"])

    # over CAN: the driver's cyclic path, the simulated drives and the plant in one thread, on the
    # in-process soft plant's bus (the two ends of an AF_UNIX pair carrying SocketCAN's frames:
    # the master's raw, batched path, as the daemon's cycle with its in-process plant has it)
    from drivers.pairbus import bus_pair

    net = network_settings(cfg)
    ends = {b.name: bus_pair(b.channel, fd=True) for b in net.buses if net.drives_on(b.name)}
    sim = plant_from_config(cfg, lockstep=True, buses={name: e[1] for name, e in ends.items()})
    master = Master(net, buses={name: e[0] for name, e in ends.items()}, pump=sim.process_pending,
                    clock=lambda: sim.t)
    plant = sim.dynamics
    try:
        sim.start()
        master.start()
        master.enable()
        offsets = plant.encoder_offsets_m                  # what homing finds
        ctrl = make_controller("extended_l1", cfg.control, dt, 6)
        vel = VelocityEstimator(dt, 6, cfg.control.velocity_cutoff_hz)
        Q = np.empty((N, 6))
        cw = np.full(6, 0x000F, dtype=np.uint16)
        t0 = time.perf_counter()
        for k in range(N):
            Q[k] = plant.q                 # the true state the SYNC below samples (t_k)
            master.send_sync()
            sim.process_pending()
            fb = master.collect_feedback(time.monotonic() + 0.01)
            assert fb.fresh.all(), f"cycle {k}: feedback missing from {np.flatnonzero(~fb.fresh) + 1}"
            assert np.all(fb.statusword & 0x6F == 0x27)
            qm = fb.position_m - offsets
            if k == 0:
                ctrl.reset(qm)
                vel.reset(qm)
            out = ctrl.step(qm, vel.update(qm), traj.q[k], traj.qdot[k], traj.qddot[k], traj.Y[k], traj.R[k])
            master.send_commands(cw, out.force_n)
        wall = time.perf_counter() - t0
        assert not [e for e in master.poll_events() if e.kind in ("emcy", "heartbeat_lost")]
    finally:
        master.close()
        sim.close()
    rms_can = rms_j(traj.q, Q)
    print(f"\nRMS_J without CAN {rms_plain * 1e3:.5f} mm, over CAN {rms_can * 1e3:.5f} mm; "
          f"{N * dt / wall:.3f} simulated s per wall s over CAN")
    assert rms_plain < 20e-6                       # a meaningful run: the tracking is good
    assert abs(rms_can - rms_plain) <= 0.2 * rms_plain
