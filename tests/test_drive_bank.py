"""The drive bank's kernel (sim_plant.drive_kernels.sync_drives, the one implementation of a
simulated drive's SYNC) against its Python oracle (tests/oracles/sim_drive.py), frame by frame.

One closed-loop lockstep run of the daemon's cycle on the in-process soft plant, done both ways,
gives the same frames byte for byte and the same q and force in every cycle, through homing, the
reference trajectory, disable and enable, an emergency stop (quick stop), a drive fault and its
reset, TPDOs dropped by count and at a rate, and a drive muted.  The kernel's run is done twice:
its SYNCs answered inside the receiving kernel (``drive_kernels.drain_port``, the lockstep
default) and by ``SimPlant._on_sync``.  On a python-can bus the same against the oracle for every
402 path, PDO layouts (several RPDOs in any order of reception, eight objects in one TPDO), a
frozen encoder and the injected faults' columns; and the drops and the freeze held to their
definitions directly."""

import struct
from dataclasses import replace

import can
import numpy as np
import pytest

from arrowd.canopen_hw import CanopenHardware
from arrowd.config import load_model
from arrowd.loop.cycle import Cycle
from arrowd.trajectory import plan_moves, reference_trajectory
from drivers import PdoSettings
from drivers.cia402 import State

from cyclehelp import OPEN, QUICK_HOMING, run_until, sim_config
from oracles import sim_drive as oracle


def _drives(monkeypatch, kernel: bool) -> None:
    """The plants built from now on: the drive bank's kernel (``kernel``) or the oracle."""
    if not kernel:
        oracle.install(monkeypatch)


#: drive 3's statusword and position by SDO at the end (the object dictionary's live values)
SDO_DRIVE = 2


def _scenario(monkeypatch, kernel: bool, syncs_in_kernel: bool = True) -> dict:
    _drives(monkeypatch, kernel)
    cfg = sim_config(QUICK_HOMING)
    model = load_model(cfg)
    hw = CanopenHardware.from_config(cfg, model, seed=7)
    plant = hw.plant
    assert all(isinstance(d, oracle.OracleDrive) is not kernel for d in plant.drives)
    assert plant._sync_in_kernel == [True]
    if not syncs_in_kernel:
        plant._sync_in_kernel = [False]
    frames: list[bytes] = []          # every frame the plant sent, in order, as the socket got it
    cycle_frames: list[int] = []      # frames sent so far, at the end of each cycle
    for batch in plant._batches:
        assert batch is not None       # the lockstep pair: the raw path
        flush = batch.flush

        def recording_flush(batch=batch, flush=flush):
            lengths = batch._iov_len
            for k in range(batch.count):
                frames.append(batch.rows[k, :int(lengths[k])].tobytes())
            flush()
        batch.flush = recording_flush
    cyc = Cycle(cfg, model, hw)
    OPEN.append(cyc)
    cyc.open()
    q_rows, force_rows, true_q = [], [], []
    step = cyc.step

    def stepped():
        step()
        q_rows.append(cyc.q.copy())
        force_rows.append(cyc.force.copy())
        true_q.append(plant.dynamics.q.copy())
        cycle_frames.append(len(frames))
        cyc.replies.clear()
        cyc.events.clear()
    cyc.step = stepped

    def until(pred, n):
        run_until(cyc, pred, n)
        assert pred(cyc), (cyc.state, cyc.fault)

    until(lambda c: c.state == "disabled", 10)
    cyc.submit("home")                                              # homing (mode 6, method 37)
    until(lambda c: c.state == "ready" and c.homed, 200000)
    X0, moves, rests = reference_trajectory()
    cyc.submit("run", trajectory=plan_moves(model, cyc.pose.copy(), moves, cyc.dt, **rests))
    for _ in range(4000):                                           # CST under extended L1
        cyc.step()
    assert cyc.state == "running"
    plant.add_fault("tpdo_drop", drive=5, count=2)                  # two SYNCs unanswered
    for _ in range(20):
        cyc.step()
    plant.add_fault("tpdo_drop", drive=2, rate=0.2)                 # bridged, no fault
    for _ in range(60):
        cyc.step()
    plant.clear_faults()
    plant.drives[3].mute()                                          # one SYNC's TPDOs lost
    cyc.step()
    plant.drives[3].mute(False)
    for _ in range(5):
        cyc.step()
    assert cyc.state == "running", cyc.fault
    cyc.submit("stop")
    until(lambda c: c.state == "ready", 20000)
    cyc.submit("disable")
    until(lambda c: c.state == "disabled", 2000)
    cyc.submit("enable")
    until(lambda c: c.state == "ready", 2000)
    cyc.submit("estop")                                             # quick stop to every drive
    for _ in range(200):
        cyc.step()
    states_after_estop = [d.state for d in plant.drives]
    cyc.submit("reset")
    until(lambda c: c.state == "disabled", 2000)
    cyc.submit("enable")
    until(lambda c: c.state == "ready", 2000)
    plant.add_fault("emcy", drive=4, code=0x5000)                   # a drive fault (FAULT, EMCY)
    until(lambda c: c.state == "fault", 2000)
    for _ in range(200):
        cyc.step()
    cyc.submit("reset")                                             # 0x80 edge: fault reset
    until(lambda c: c.state == "disabled", 2000)
    cyc.submit("enable")
    until(lambda c: c.state == "ready", 2000)
    for _ in range(500):
        cyc.step()
    sdo = (hw.master.read_object(SDO_DRIVE, 0x6041), hw.master.read_object(SDO_DRIVE, 0x6064))
    d = plant.drives[SDO_DRIVE]
    live = (d.statusword, d.position_counts)
    out = {"frames": frames, "cycle_frames": cycle_frames, "q": np.array(q_rows),
           "force": np.array(force_rows), "true_q": np.array(true_q), "sdo": sdo, "live": live,
           "states_after_estop": states_after_estop,
           "drives": [(dr.state, dr.controlword, dr.error_code, dr.error_register, dr.homed,
                       dr.position_counts, dr._velocity, dr._sync_count, dr.force_n, dr.braked)
                      for dr in plant.drives],
           "syncs_in_kernel": plant.syncs_in_kernel, "syncs": plant.syncs}
    cyc.shutdown()
    OPEN.remove(cyc)
    return out


@pytest.fixture(scope="module")
def runs():
    mp = pytest.MonkeyPatch()
    try:
        out = {False: _scenario(mp, False)}
        mp.undo()                                          # the oracle's patches off
        out[True] = _scenario(mp, True)
        out["on_sync"] = _scenario(mp, True, syncs_in_kernel=False)
    finally:
        mp.undo()
    return out


def test_the_bank_sends_the_frames_of_the_oracle_byte_for_byte(runs):
    ref, bank = runs[False], runs[True]
    assert len(ref["frames"]) > 150000
    assert ref["cycle_frames"] == bank["cycle_frames"]
    first = next((k for k, (a, b) in enumerate(zip(ref["frames"], bank["frames"])) if a != b), None)
    assert first is None, (f"frame {first} differs: reference {ref['frames'][first].hex()}, "
                           f"bank {bank['frames'][first].hex()}")
    assert ref["frames"] == bank["frames"]


def test_the_syncs_answered_in_the_receiving_kernel_are_those_of_on_sync(runs):
    kernel, python = runs[True], runs["on_sync"]
    assert kernel["syncs_in_kernel"] > 12000
    assert kernel["syncs_in_kernel"] >= kernel["syncs"] - 10     # all but the injected faults' own
    assert python["syncs_in_kernel"] == 0
    assert kernel["cycle_frames"] == python["cycle_frames"]
    assert kernel["frames"] == python["frames"]
    for key in ("q", "force", "true_q"):
        assert np.array_equal(kernel[key], python[key]), key
    assert kernel["drives"] == python["drives"]


def test_the_bank_gives_the_same_q_and_force_in_every_cycle(runs):
    ref, bank = runs[False], runs[True]
    assert ref["q"].shape[0] > 12000
    assert np.ptp(ref["true_q"], axis=0).max() > 0.05                 # the robot moved
    assert np.array_equal(ref["q"], bank["q"])
    assert np.array_equal(ref["force"], bank["force"])
    assert np.array_equal(ref["true_q"], bank["true_q"])
    assert ref["drives"] == bank["drives"]
    assert ref["states_after_estop"] == bank["states_after_estop"]
    assert all(s is State.QUICK_STOP_ACTIVE for s in ref["states_after_estop"])


def test_the_oracle_answered_every_sync_in_python(runs):
    assert runs[False]["syncs_in_kernel"] == 0
    assert runs[False]["syncs"] == runs[True]["syncs"] > 12000


def test_an_sdo_read_gives_the_live_statusword_and_position(runs):
    for mode in (False, True):
        sdo, live = runs[mode]["sdo"], runs[mode]["live"]
        assert sdo == live
        assert sdo[0] & 0x6F == 0x27                # OPERATION ENABLED
    assert runs[False]["sdo"] == runs[True]["sdo"]


# ---------------------------------------------------------------------- frame by frame, python-can
#: PDO mappings of the frame-by-frame runs (CAN FD, TPDOs, RPDOs): the project's, the real-time
#: cell's one CAN FD frame per drive (config/sim-rt.yaml), the torque actual value in a third TPDO
#: every third SYNC (not the velocity: a homing's jump of 0x6064 overflows the oracle's INTEGER32
#: 0x606C), and the target torque and the controlword in two RPDOs (the target torque's first)
MAPPINGS = {
    "project": (False, None, None),
    "one_fd_frame": (True, (PdoSettings(1, (0x6041, 0x6064, 0x60FD)),), None),
    "torque_every_3": (False, (PdoSettings(1, (0x6041, 0x6064)), PdoSettings(2, (0x60FD,)),
                               PdoSettings(3, (0x6077,), every=3)), None),
    "two_rpdos": (False, None, (PdoSettings(1, (0x6071,)), PdoSettings(2, (0x6040,)))),
}


def _p402_frames(monkeypatch, kernel: bool, mapping: str):
    """The master's state walks and cyclic frames against the drives on a python-can ``virtual``
    bus (the bank's python-can path), with every 402 path the cycle above does not take: homing
    in mode 6 (method 37), the software position limit, a following error in mode 6, over-current,
    quick stop options 2 and 0 (to SWITCH ON DISABLED), a parameter written by SDO, TPDOs dropped at a
    rate, a frozen encoder and a muted drive."""
    from test_can_support import Rig, network

    from sim_plant.drives import SimDrive

    monkeypatch.setattr(SimDrive, "OVERCURRENT_TIME_S", 0.01)
    fd, tpdos, rpdos = MAPPINGS[mapping]
    net = network(tpdos=tpdos, **({"rpdos": rpdos} if rpdos else {}))
    if fd:
        net = replace(net, buses=tuple(replace(b, fd=True) for b in net.buses))
    _drives(monkeypatch, kernel)
    rig = Rig(net=net, start=False)
    m, plant, dyn = rig.master, rig.plant, rig.dyn
    assert all(isinstance(d, oracle.OracleDrive) is not kernel for d in plant.drives)
    frames, q = [], []
    n = m.n
    cw = np.full(n, 0x0F, dtype=np.uint16)

    def spy():
        for f in rig.frames():
            frames.append((f.arbitration_id, bytes(f.data), f.is_fd))

    def cycles(k, force=None):
        for _ in range(k):
            rig.cycle(cw, force)
            q.append(dyn.q.copy())
        spy()

    try:
        m.start()
        m.enable()
        cycles(50)
        cycles(80, force=np.full(n, 700.0))                    # saturated 16 ms: over-current
        spy()
        m.enable()                                              # fault reset, enable again
        cycles(20)
        m.home_on_current_position(dyn.q.tolist())              # mode 6, method 37, back to mode 10
        cycles(20)
        for i in range(n):                                      # limits 2 mm around where it is
            counts = int(round(dyn.measured_positions()[i] * 1e7))
            m.write_object(i, 0x607D, 1, counts - 20000)
            m.write_object(i, 0x607D, 2, counts + 20000)
        cycles(300, force=np.linspace(-60.0, 60.0, n))          # the outer drives leave their window
        for i in range(n):
            m.write_object(i, 0x607D, 1, -13500000)
            m.write_object(i, 0x607D, 2, 13500000)
        m.enable()
        cycles(10)
        m.write_object(2, 0x6060, 0, 6)                         # drive 3 to homing mode, held
        m.write_object(2, 0x6065, 0, 1000)
        cycles(10)
        plant.add_fault("encoder_jump", drive=3, metres=0.001)  # 10000 counts: following error
        cycles(10)
        m.write_object(2, 0x6060, 0, 10)
        m.write_object(1, 0x605A, 0, 2)                         # drive 2: quick stop, then SOD
        m.write_object(3, 0x605A, 0, 0)                         # drive 4: straight to SOD
        m.enable()
        cycles(10)
        cw[:] = 0x02                                            # quick stop to all
        cycles(10)
        cw[:] = 0x0F
        m.enable()
        plant.add_fault("tpdo_drop", drive=5, rate=0.3)
        plant.add_fault("position_freeze", drive=6)
        plant.drives[0].mute()                                  # its over-current EMCY lost too
        cycles(100, force=np.full(n, 5.0))
        plant.clear_faults()
        cycles(50, force=np.full(n, -5.0))
        m.disable()
        cycles(10)
        spy()
        drives = [(d.state, d.error_code, d.error_register, d.homed, d.position_counts, d.mode)
                  for d in plant.drives]
    finally:
        rig.close()
    return frames, np.array(q), plant.syncs, drives


@pytest.mark.parametrize("mapping", list(MAPPINGS))
def test_the_bank_on_a_python_can_bus_sends_the_frames_of_the_oracle(monkeypatch, mapping):
    ref_frames, ref_q, ref_syncs, ref_drives = _p402_frames(monkeypatch, False, mapping)
    monkeypatch.undo()
    frames, q, syncs, drives = _p402_frames(monkeypatch, True, mapping)
    assert ref_syncs == syncs > 600
    assert any(fd for _, _, fd in ref_frames) is MAPPINGS[mapping][0]
    emcy = sorted({(cid, data[:2]) for cid, data, _ in ref_frames if 0x81 <= cid <= 0x86})
    codes = {int.from_bytes(c, "little") for _, c in emcy}
    assert {0x2310, 0x8612, 0x8611, 0x0000} <= codes, [hex(c) for c in codes]
    assert any(cid == 0x183 and int.from_bytes(d[:2], "little") & 0x1400 == 0x1400
               for cid, d, _ in ref_frames)                     # homing attained seen in a TPDO
    first = next((k for k, (a, b) in enumerate(zip(ref_frames, frames)) if a != b), None)
    assert first is None, (first, ref_frames[first], frames[first])
    assert len(frames) == len(ref_frames) > 5000
    assert np.array_equal(q, ref_q)
    assert drives == ref_drives


# ---------------------------------------------------------------------- PDO layouts, python-can
#: the eight objects of the layout run's TPDO 3 (one CAN FD frame, 18 bytes)
EIGHT = (0x6041, 0x6064, 0x6077, 0x60FD, 0x6061, 0x1001, 0x603F, 0x6040)


def _layout_frames(monkeypatch, kernel: bool):
    """Drives on a CAN FD python-can bus with the target torque and the controlword in two RPDOs
    (0x200 + n, 0x300 + n), a third RPDO of the mode (switching it, or refused) and the target torque
    (0x400 + n), and TPDO 3 of eight objects (0x380 + n); RPDOs sent in every order, twice in a
    SYNC, shorter than their mapping, through enable, saturation and over-current, a fault reset,
    a quick stop, with a muted drive, drops by rate and by count and a frozen encoder."""
    from test_can_support import Rig, network

    from sim_plant.drives import SimDrive

    monkeypatch.setattr(SimDrive, "OVERCURRENT_TIME_S", 0.004)
    net = network(rpdos=(PdoSettings(1, (0x6071,)), PdoSettings(2, (0x6040,))))
    net = replace(net, buses=tuple(replace(b, fd=True) for b in net.buses))
    _drives(monkeypatch, kernel)
    rig = Rig(net=net, start=False)
    m, plant, dyn, spy = rig.master, rig.plant, rig.dyn, rig.spy
    assert all(isinstance(d, oracle.OracleDrive) is not kernel for d in plant.drives)
    n = m.n
    frames, q = [], []

    def send(cid, data):
        spy.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    def sync(rpdos=()):
        for cid, data in rpdos:
            send(cid, data)
        send(0x080, b"")
        plant.process_pending()
        q.append(dyn.q.copy())
        frames.extend((f.arbitration_id, bytes(f.data), f.is_fd) for f in rig.frames())

    try:
        m.start()
        m.nmt(0x80)                                         # pre-operational: map the PDOs
        plant.process_pending()
        for i in range(n):
            nid = i + 1
            m.write_object(i, 0x1402, 1, 0x400 + nid)
            m.write_object(i, 0x1602, 0, 0)
            m.write_object(i, 0x1602, 1, 0x60600008)
            m.write_object(i, 0x1602, 2, 0x60710010)
            m.write_object(i, 0x1602, 0, 2)
            m.write_object(i, 0x1802, 1, 0x80000000 | (0x380 + nid))
            m.write_object(i, 0x1A02, 0, 0)
            for k, index in enumerate(EIGHT):
                m.write_object(i, 0x1A02, k + 1, index << 16 | (8 if index in (0x6061, 0x1001) else
                                                                 32 if index in (0x6064, 0x60FD) else 16))
            m.write_object(i, 0x1A02, 0, len(EIGHT))
            m.write_object(i, 0x1802, 2, 1)
            m.write_object(i, 0x1802, 1, 0x380 + nid)
            # RPDO 4 the digital outputs 0x60FE:01, TPDO 4 them and the bit mask 0x60FE:02, both
            # held as written (the RPDO's value once applied, the dictionary's before and for :02)
            m.write_object(i, 0x1403, 1, 0x500 + nid)
            m.write_object(i, 0x1603, 0, 0)
            m.write_object(i, 0x1603, 1, 0x60FE0120)
            m.write_object(i, 0x1603, 0, 1)
            m.write_object(i, 0x60FE, 2, 0x5500 + nid)
            m.write_object(i, 0x1803, 1, 0x80000000 | (0x480 + nid))
            m.write_object(i, 0x1A03, 0, 0)
            m.write_object(i, 0x1A03, 1, 0x60FE0120)
            m.write_object(i, 0x1A03, 2, 0x60FE0220)
            m.write_object(i, 0x1A03, 0, 2)
            m.write_object(i, 0x1803, 2, 1)
            m.write_object(i, 0x1803, 1, 0x480 + nid)
        m.nmt(0x01)
        plant.process_pending()
        frames.extend((f.arbitration_id, bytes(f.data), f.is_fd) for f in rig.frames())

        def cw(nid, word):
            return 0x300 + nid, word.to_bytes(2, "little")

        def tq(nid, permille):
            return 0x200 + nid, permille.to_bytes(2, "little", signed=True)

        def mode_tq(nid, permille, length=3, mode=10):
            return 0x400 + nid, (bytes([mode]) + permille.to_bytes(2, "little", signed=True))[:length]

        ids = range(1, n + 1)
        for word in (0x06, 0x07, 0x0F):
            sync([cw(nid, word) for nid in ids])
        for k in range(200):
            if k == 40:
                plant.drives[1].mute()                      # drive 2: nothing reaches the bus
                plant.add_fault("tpdo_drop", drive=3, rate=0.4)
                plant.add_fault("position_freeze", drive=4)
                plant.add_fault("tpdo_drop", drive=5, count=7)
            if k == 80:
                plant.clear_faults()
            frames_k = []
            for nid in ids:
                pattern = (k + nid) % 5
                if 100 <= k < 130:                          # saturated: over-current (EMCY)
                    frames_k += [tq(nid, 3300 if nid % 2 else -3300)]
                elif pattern == 0:
                    frames_k += [tq(nid, 40 * nid), cw(nid, 0x0F)]
                elif pattern == 1:
                    frames_k += [cw(nid, 0x0F), tq(nid, -30 * nid)]
                elif pattern == 2:                          # the later RPDO's torque applies; the
                    # RPDO's mode switches the drive as an SDO download does: homing mode a while
                    frames_k += [mode_tq(nid, -50, mode=6 if 30 <= k < 45 else 10), tq(nid, 25)]
                elif pattern == 3:                          # twice: the second, in the first's place
                    frames_k += [tq(nid, 700), mode_tq(nid, 10, length=2), tq(nid, 650)]
                else:                                       # a mode the drive lacks: refused, kept
                    frames_k += [tq(nid, 15), mode_tq(nid, 700, mode=1)]
            if k in (60, 135):                              # fault reset (0x80 edge), then enable
                frames_k += [cw(nid, 0x80) for nid in ids]
            if k in (61, 136):
                frames_k += [cw(nid, 0x06) for nid in ids]
            if k in (62, 137):
                frames_k += [cw(nid, 0x07) for nid in ids]
            if k in (20, 150):
                frames_k += [cw(1, 0x02)]                   # drive 1: quick stop
            if k >= 10 and k % 7 == 3:                      # the outputs, now and then
                frames_k += [(0x500 + nid, (k << 16 | nid).to_bytes(4, "little")) for nid in ids]
            sync(frames_k)
        drives = [(d.state, d.error_code, d.error_register, d.position_counts, d.target_torque,
                   d.controlword) for d in plant.drives]
    finally:
        rig.close()
    return frames, np.array(q), drives


def test_pdo_layouts_and_faults_on_a_python_can_bus_give_the_frames_of_the_oracle(monkeypatch):
    ref_frames, ref_q, ref_drives = _layout_frames(monkeypatch, False)
    monkeypatch.undo()
    frames, q, drives = _layout_frames(monkeypatch, True)
    eight = [d for cid, d, fd in ref_frames if 0x381 <= cid <= 0x386 and fd]
    assert len(eight) > 300 and {len(d) for d in eight} == {20}
    codes = {int.from_bytes(d[:2], "little") for cid, d, _ in ref_frames if 0x81 <= cid <= 0x86}
    assert {0x2310, 0x0000} <= codes, [hex(c) for c in codes]
    first = next((k for k, (a, b) in enumerate(zip(ref_frames, frames)) if a != b), None)
    assert first is None, (first, ref_frames[first], frames[first])
    assert len(frames) == len(ref_frames)
    assert np.array_equal(q, ref_q)
    assert np.ptp(ref_q, axis=0).max() > 1e-4                     # the carriages moved
    outputs = [struct.unpack("<II", d) for cid, d, _ in ref_frames if cid == 0x482]
    assert outputs[0] == (0, 0x5502) and outputs[-1] == (199 << 16 | 2, 0x5502), outputs[-1]
    modes = {d[12] for cid, d, _ in ref_frames if cid == 0x382}   # 0x6061 in TPDO 3
    assert modes == {6, 10}                                       # switched by RPDO, 1 refused
    assert drives == ref_drives


def _one_drive(eds=None):
    """A drive of a one-drive bank in PRE-OPERATIONAL, its frames into a list."""
    from arrowd.config.bus import network_settings
    from drivers.master import DEFAULT_EDS
    from sim_plant.drivebank import BankDrive, DriveBank

    net = network_settings(sim_config())
    sent = []
    bank = DriveBank(1, [[0]])
    d = BankDrive(net.drives[0], eds or DEFAULT_EDS, sent.append, bank=bank, index=0)
    bank.attach(d)
    d.boot(0.0)
    sent.clear()
    return d, sent


def _download(d, sent, index, sub, value, size=4):
    """An expedited SDO download of ``size`` bytes: the server's reply (abort code, or 0)."""
    sent.clear()
    cs = 0x23 | (4 - size) << 2
    d.on_sdo(bytes([cs, index & 0xFF, index >> 8, sub]) + value.to_bytes(size, "little") + bytes(4 - size))
    reply = sent[-1].data
    return int.from_bytes(reply[4:8], "little") if reply[0] == 0x80 else 0


def test_a_tpdo_mapping_of_an_object_the_drive_does_not_hold_live_is_refused_as_a_drive_does():
    d, sent = _one_drive()
    assert _download(d, sent, 0x1A00, 0, 0, size=1) == 0
    for entry in (0x60600008, 0x60710010, 0x60720010):      # mode, target torque, max torque
        assert _download(d, sent, 0x1A00, 1, entry) == 0x06040041
    assert _download(d, sent, 0x1A00, 1, 0x60770010) == 0       # torque actual: live
    assert _download(d, sent, 0x1600, 1, 0x60600008) == 0       # an RPDO may map it (the mode)


def test_an_eds_without_the_homing_objects_gives_a_drive_whose_sync_reads_them_as_0(tmp_path):
    """A drive without homing (a CST-only drive's EDS): the parameters its SYNC reads that the EDS
    lacks are 0 in the bank's row, as the object dictionary answers them."""
    from drivers.master import DEFAULT_EDS
    from sim_plant.drivebank import _PARAMS

    eds = tmp_path / "no-homing.eds"
    eds.write_text(open(DEFAULT_EDS).read().replace("[6098]", "[X6098]").replace("[607C]", "[X607C]"))
    d, _ = _one_drive(str(eds))
    row = dict(zip(_PARAMS, d._bank.par[0].tolist()))
    assert row[(0x6098, 0)] == 0 and row[(0x607C, 0)] == 0
    full, _ = _one_drive()
    assert full._bank.par[0].tolist()[:4] == d._bank.par[0].tolist()[:4]     # the others as the EDS has them
