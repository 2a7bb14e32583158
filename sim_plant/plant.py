"""The software plant on CAN: six simulated CiA 402 drives joined to the robot dynamics.

:class:`SimPlant` owns one python-can bus per configured bus (the far end of the master's), hands
every frame to its drives and steps the dynamics:

- **lockstep**: once per SYNC on the first bus, by exactly one period, so a run is deterministic.
  :meth:`SimPlant.process_pending` drains the buses without blocking and reacts (SDO, NMT, RPDO,
  SYNC -> TPDOs + one step); a single-threaded loop calls it between its sends and its receives.
- **real time**: the same sequence on the wall clock.  At each SYNC on the first bus the RPDOs are
  latched and the TPDOs sent at once from the state at that instant (integrated during the previous
  period with the forces held then), and only then the dynamics integrate one period ahead with the
  forces just latched, so a TPDO answers its SYNC within the drives' own work, never after a
  dynamics step.  SYNCs that did not come (an overrun of the master) are caught up in whole periods
  of the wall clock; with no SYNC at all the drives' timers (heartbeats) still wake the plant and
  advance it.

:meth:`SimPlant.run_forever` is the stand-alone process (``arrow-sim``, :mod:`sim_plant.standalone`).
Frame I/O goes through two methods: :meth:`SimPlant._receive` (one frame as ``(can_id, data)``, or
None) and :meth:`SimPlant._sender` (what a drive calls to send).  On a bus with a raw socket
(``udp_can``, SocketCAN) both use the socket directly with SocketCAN's frame layout
(``drivers.frameports.RawFramePort``; sends queued in a :class:`sim_plant.rawbatch.RawBatch`), as the
master's cycle does; other buses go through python-can.

The drives are :class:`sim_plant.drivebank.BankDrive`: each SYNC of a bus is answered with one
call of the drive bank's kernel (:mod:`sim_plant.drivebank`).  On a raw bus :meth:`SimPlant._drain`
reads with one ``recvmmsg`` kernel (:class:`sim_plant.rawreceiver.RawReceiver`) that stores the
drives' RPDOs, answers the SYNCs in lockstep, and hands every other frame to ``_react``.

The dynamics object needs ``dt``, ``t``, ``step(force_n, brakes)``, ``measured_positions()`` and
``home_switches()`` (:class:`sim_plant.dynamics.RobotPlant`; its ``sample()`` is used when present).
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import Any

import can
import numpy as np

from arrowd.config.bus import network_settings
from arrowd.model import model_from_robot_config
from drivers.bus import CanPort
from drivers.frameports import RawFramePort
from drivers.master import DEFAULT_EDS
from drivers.settings import NetworkSettings
from sim_plant.drive_kernels import DRAIN_DIVERGED, DRAIN_OTHER, forces_step
from sim_plant.drivebank import BankDrive, DriveBank, step_context
from sim_plant.drives import SimDrive
from sim_plant.dynamics import PlantDiverged, RobotPlant, diverged  # noqa: F401  (PlantDiverged: re-exported)
from sim_plant.faults import FaultInjector, make_fault
from sim_plant.rawbatch import RawBatch
from sim_plant.rawreceiver import RawReceiver
from sim_plant.standalone import StandaloneLoop

__all__ = ["PlantDiverged", "SimPlant", "plant_from_config"]

#: SYNCs a port's receiving kernel may answer when no injected fault is due
_MAX_BUDGET = 1 << 62


class SimPlant(StandaloneLoop):
    """The drives of ``net`` on their buses, stepping ``dynamics``.

    :param buses: already-open python-can buses by bus name (in-process tests); the rest are opened.
    :param lockstep: step once per SYNC (True) or on the wall clock (False).
    :param record: a bus recording path per bus name (python-can's loggers, by suffix).
    """

    def __init__(self, dynamics: Any, net: NetworkSettings, *, buses: dict[str, can.BusABC] | None = None,
                 lockstep: bool = True, eds: str | None = None, record: dict[str, str] | None = None):
        self.dynamics = dynamics
        self.net = net
        self.lockstep = lockstep
        self.n = len(net.drives)
        buses = buses or {}
        record = record or {}
        self.ports: list[CanPort] = []
        self._closed = False
        try:
            for b in net.buses:
                if net.drives_on(b.name):
                    self.ports.append(CanPort(b, buses.get(b.name), record.get(b.name)))
        except BaseException:
            self.close()
            raise
        #: per port, its raw socket (None: python-can) and the frames queued on it
        self._raw: list[RawFramePort | None] = [RawFramePort.of(p) for p in self.ports]
        self._batches = [None if r is None else RawBatch(p) for r, p in zip(self._raw, self.ports)]
        self._any_raw = any(b is not None for b in self._batches)
        index = {p.name: k for k, p in enumerate(self.ports)}
        eds = eds or net.eds or DEFAULT_EDS
        self.drives: list[SimDrive] = []
        self._port_drives: list[list[SimDrive]] = [[] for _ in self.ports]
        #: per port, COB-ID -> (kind, drive): 1 SDO request, 2 master heartbeat, 3 RPDO
        self._tables: list[dict[int, tuple[int, SimDrive | None]]] = [{} for _ in self.ports]
        self._fixed: list[dict[int, tuple[int, SimDrive | None]]] = [{} for _ in self.ports]
        #: the drive bank (its kernels compiled here)
        ports_of: list[list[int]] = [[] for _ in self.ports]
        for j, d in enumerate(net.drives):
            ports_of[index[d.bus]].append(j)
        self.bank = DriveBank(self.n, ports_of)
        for d in net.drives:
            k = index[d.bus]
            drive = BankDrive(d, eds, self._sender(k), fd=self.ports[k].settings.fd,
                              bank=self.bank, index=len(self.drives))
            self.bank.attach(drive)
            drive.on_pdo_change = lambda k=k: self._route_rpdos(k)
            self.drives.append(drive)
            self._port_drives[k].append(drive)
            self._fixed[k][0x600 + d.node_id] = (1, drive)
        #: per raw port, the bank's receive side (None: frames read one by one)
        self._receivers: list[RawReceiver | None] = [
            None if r is None else RawReceiver(p.name, r.rx_socket)
            for r, p in zip(self._raw, self.ports)]
        for k in range(len(self.ports)):
            self._fixed[k][0x700 + net.master_node_id] = (2, None)
            self._route_rpdos(k)
        #: per port, whether its SYNCs are answered inside the receiving kernel (lockstep, the
        #: bank's receiver, compiled dynamics: RawReceiver.attach_sync)
        self._sync_in_kernel = [False] * len(self.ports)
        if lockstep and hasattr(dynamics, "compiled_sample_ready"):
            for k, rcv in enumerate(self._receivers):
                if rcv is not None and self._batches[k] is not None:
                    rcv.attach_sync(self.bank, self.bank._port_drives[k], self._batches[k], dynamics)
                    self._sync_in_kernel[k] = True
        self._force = np.zeros(self.n)
        self._brakes = np.ones(self.n, dtype=bool)
        self._steps_due = 0
        self._t0 = time.monotonic()
        self._deadline = 0.0
        self.syncs = 0
        #: SYNCs answered inside a port's receiving kernel (of ``syncs`` and the other ports')
        self.syncs_in_kernel = 0
        self.frames = 0
        self._started = False
        self._bus_off = [False] * len(self.ports)
        self._jammed = np.zeros(self.n, dtype=bool)
        self._any_jam = False
        #: (drive index, file) of the drives powered off until the file exists (power_off)
        self._power_on_files: list[tuple[int, str]] = []
        #: the bank's forces and the compiled dynamics' steps in one kernel call (_step)
        self._step_ctx = None
        if hasattr(dynamics, "compiled_step_ready"):
            self._step_ctx = step_context(self.bank, self._force, self._brakes, self._jammed, dynamics)
        cfg = getattr(dynamics, "cfg", None)
        self.faults = FaultInjector(self, getattr(cfg, "faults", ()))
        self._next_fault = self.faults.next_sync

    # ------------------------------------------------------------------ frame I/O (the seam)
    def _receive(self, k: int, timeout: float | None) -> tuple[int, bytes] | None:
        """One frame from port k as ``(can_id, data)``, waiting up to ``timeout`` s (0: none
        waiting -> None).  On a raw socket ``can_id`` keeps SocketCAN's flags, so an extended,
        remote or error frame never matches a COB-ID."""
        raw = self._raw[k]
        if raw is not None:
            f = raw.recv(timeout if timeout is not None else self.STOP_POLL_S)
            if f is None:
                return None
            cid, buf, off, n = f
            return cid, bytes(buf[off:off + n])
        msg = self.ports[k].recv(timeout)
        return None if msg is None else (msg.arbitration_id, msg.data)

    def _sender(self, k: int):
        """What the drives of port k call to send a frame (a ``can.Message``, serialised before the
        call returns: TPDO frames are packed in place).  On a raw socket the frame is packed into
        the port's :class:`~sim_plant.rawbatch.RawBatch` and goes out with the others of the same frame handling, in
        one ``sendmmsg`` (:meth:`_flush`): the six TPDOs of a SYNC cost one system call."""
        if self._raw[k] is None:
            return self.ports[k].send
        return self._batches[k].add

    def _flush(self) -> None:
        """Send what the drives queued on the raw sockets."""
        for b in self._batches:
            if b is not None and b.count:
                b.flush()

    def _route_rpdos(self, k: int) -> None:
        """Rebuild port k's COB-ID table (a drive's PDOs changed): SDO and heartbeat first, then
        each RPDO to the first drive that maps it, as the frames were dispatched before."""
        table = dict(self._fixed[k])
        for d in self._port_drives[k]:
            for cob in d.rpdo_cobs():
                table.setdefault(cob, (3, d))
        self._tables[k] = table
        self.bank.routes_changed = True

    # ------------------------------------------------------------------ clock
    @property
    def t(self) -> float:
        """Plant time, s: simulated time in lockstep, wall time since start in real time."""
        return self.dynamics.t if self.lockstep else time.monotonic() - self._t0

    def start(self) -> None:
        """Power on: every drive sends its boot-up."""
        self._t0 = time.monotonic()
        self._deadline = 0.0
        self.faults.apply_power_on()
        self._next_fault = self.faults.next_sync
        for d in self.drives:
            d.boot(self.t)
        if self._any_raw:
            self._flush()
        self._started = True

    # ------------------------------------------------------------------ injected faults (sim_plant.faults)
    def add_fault(self, kind: str, drive: int = 0, at: float | None = None, **extra) -> None:
        """Inject a fault as a ``plant.faults`` entry would (same checks); ``at`` None: at the
        next SYNC."""
        fault = make_fault(kind, drive, 0.0 if at is None else at, **extra)
        self.faults.schedule(fault, self.syncs if at is None else None)
        self._next_fault = self.faults.next_sync

    def clear_faults(self) -> None:
        """Undo every injected fault (buses back on, jams released, drives' faults cleared; a
        payload stays, and a drive's latched FAULT waits for its reset as always)."""
        for d in self.drives:
            d.clear_faults()
            d.mute(False)
        self._bus_off = [False] * len(self.ports)
        self._jammed[:] = False
        self._any_jam = False
        self._power_on_files.clear()

    def port_of(self, drive_index: int) -> int:
        """The port (bus) index of drive ``drive_index`` (0-based)."""
        d = self.drives[drive_index]
        return next(k for k, ds in enumerate(self._port_drives) if d in ds)

    def bus_off(self, k: int) -> None:
        """Port k loses every frame, both ways."""
        self._bus_off[k] = True
        for d in self._port_drives[k]:
            d.mute()

    def power_off(self, i: int, until_file: str | None = None) -> None:
        """Drive i is off (muted: it sends and answers nothing) until ``until_file`` exists
        (checked at each :meth:`process_pending` and each pass of the stand-alone loop; never
        without a file), then it powers on: its boot-up message, as after a power-on."""
        self.drives[i].mute()
        if until_file is not None:
            self._power_on_files.append((i, until_file))

    def _power_on_due(self) -> None:
        for i, path in [e for e in self._power_on_files if os.path.exists(e[1])]:
            self._power_on_files.remove((i, path))
            d = self.drives[i]
            d.mute(False)
            d.on_nmt(bytes([0x81, d.node_id]), self.t)   # a power-on: the drive's own boot
        if self._any_raw:
            self._flush()

    def jam(self, i: int, force_n: float) -> None:
        """Carriage i stuck where it is (``RobotPlant.jam``): its drive's force goes into the stop."""
        self._jammed[i] = True
        self._any_jam = True
        self.dynamics.jam(i, force_n)

    def run_alone(self, seconds: float) -> None:
        """Lockstep: advance ``seconds`` of plant time with no master on the bus (the daemon died):
        the drives keep their last command until their watch of the master's heartbeat (0x1016)
        fires and 0x6007 decides; heartbeats and EMCYs still go out."""
        if not self.lockstep:
            raise RuntimeError("run_alone is for a lockstep plant (a real-time one runs on its own)")
        for _ in range(int(round(seconds / self.dynamics.dt))):
            self._drain(self.t)
            self._step(1)
            self._tick(self.t)

    # ------------------------------------------------------------------ frames
    def _frame(self, k: int, cid: int, data, now: float) -> None:
        """React to one frame of port k (what the drives send in answer goes out at once)."""
        self._react(k, cid, data, now)
        if self._any_raw:
            self._flush()

    def _react(self, k: int, cid: int, data, now: float) -> None:
        self.frames += 1
        if self._bus_off[k]:
            if cid == 0x080 and k == 0:        # lost, but the plant's time goes on in lockstep
                self.syncs += 1
                self._steps_due += 1 if self.lockstep else 0
            return
        if cid == 0x080:
            if not self.lockstep and k == 0:
                self._advance(now)
            self._on_sync(k, now)
            return
        if cid == 0x000:
            self._deadline = 0.0           # timers may have moved: recompute before waiting
            for d in self._port_drives[k]:
                d.on_nmt(data, now)
            return
        entry = self._tables[k].get(cid)
        if entry is not None:
            kind, drive = entry
            if kind == 3:
                drive.on_rpdo(cid, data)   # type: ignore[union-attr]
                return
            self._deadline = 0.0
            if kind == 1:
                drive.on_sdo(data)   # type: ignore[union-attr]
            else:
                for d in self._port_drives[k]:
                    d.on_master_heartbeat(now)

    def _on_sync(self, k: int, now: float) -> None:
        if k == 0 and self.syncs >= self._next_fault:     # this SYNC's index is self.syncs
            self.faults.apply_due(self.syncs)
            self._next_fault = self.faults.next_sync
        dyn = self.dynamics
        measured, switches, ok = self.bank.sample(dyn)
        if not ok:
            raise diverged(dyn)
        self.bank.sync(k, dyn.dt, measured, switches, self._batches[k])
        if k == 0:
            self.syncs += 1
            self._steps_due += 1           # the period after this SYNC, with the forces just latched

    def _step(self, n: int = 1) -> None:
        """n plant steps with the drives' present forces and brakes."""
        ctx = self._step_ctx
        if ctx is not None and self.dynamics.compiled_step_ready():     # one kernel call
            done = forces_step(ctx, self._any_jam, n)
            self.dynamics.advanced(abs(done))
            if done < 0:
                raise diverged(self.dynamics)
            return
        self.bank.forces(self._force, self._brakes)
        if self._any_jam:
            self._brakes |= self._jammed
        step = self.dynamics.step
        for _ in range(n):
            step(self._force, self._brakes)

    def _advance(self, now: float) -> None:
        """Real time: step the dynamics up to ``now`` in whole periods (nothing while they are
        ahead: each SYNC integrates its period right after its TPDOs)."""
        dyn = self.dynamics
        n = int((now - dyn.t) / dyn.dt + 1e-9)
        if n > 0:
            self._step(n)

    def _drain(self, now: float) -> None:
        """Handle every frame waiting on every port; the answers go out together at the end."""
        react = self._react
        for k in range(len(self.ports)):
            rcv = self._receivers[k] if self._receivers else None
            if rcv is not None:                  # the bank's: recvmmsg, RPDOs stored in the kernel
                bank = self.bank
                in_kernel = self._sync_in_kernel[k]
                while True:
                    if bank.routes_changed:
                        bank.routes_changed = False
                        for j, r in enumerate(self._receivers):
                            if r is not None:
                                r.route(self._tables[j], self._port_drives[j])
                    if in_kernel:                # and the SYNCs _on_sync would answer with the bank
                        off = self._bus_off[k]
                        syncs = not off and rcv.sync_ready()
                        budget = (min(self._next_fault - self.syncs, _MAX_BUDGET) if k == 0
                                  else _MAX_BUDGET)
                        more = rcv.drain_syncing(bank, off, syncs, int(budget))
                        n = rcv.synced()
                        if n:
                            self.syncs_in_kernel += n
                            if k == 0:
                                self.syncs += n
                                self._steps_due += n
                        if more == DRAIN_DIVERGED:
                            self.frames += rcv.handled()
                            raise diverged(self.dynamics)
                    else:
                        more = rcv.drain(bank, self._bus_off[k])
                    self.frames += rcv.handled()
                    if more != DRAIN_OTHER:
                        break
                    cid, data = rcv.other()
                    react(k, cid, data, now)
                continue
            while True:
                f = self._receive(k, 0.0)
                if f is None:
                    break
                react(k, f[0], f[1], now)
        if self._any_raw:
            self._flush()

    def _tick(self, now: float) -> None:
        for d in self.drives:
            d.tick(now)
        if self._any_raw:
            self._flush()

    def process_pending(self) -> int:
        """Handle every frame waiting on the buses without blocking; in lockstep step the dynamics
        once per SYNC seen. Returns the number of frames handled."""
        if not self._started:
            self.start()
        if self._power_on_files:
            self._power_on_due()
        before = self.frames
        self._drain(self.t)
        if self._steps_due:
            self._step(self._steps_due)
            self._steps_due = 0
        now = self.t
        if not self.lockstep:
            self._advance(now)
        if now >= self._deadline:
            self._tick(now)
            self._deadline = self._next_deadline(now)
        return self.frames - before

    poll = process_pending

    def close(self) -> None:
        """Close the buses (and recordings); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for p in self.ports:
            p.close()

    def __enter__(self) -> "SimPlant":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def plant_from_config(cfg: Any, *, lockstep: bool = True, channels: list[str] | None = None,
                      interface: str | None = None, seed: int | None = None,
                      record: str | None = None, buses: dict[str, can.BusABC] | None = None) -> SimPlant:
    """A :class:`SimPlant` for an arrowd configuration (``arrowd.config.load_config``): the
    ``buses``/``drives`` sections, ``loop.rate_hz`` and the ``plant`` section for the dynamics.

    ``channels``/``interface`` override the configured buses' (one channel per bus, in order);
    ``record`` records the first bus.
    """
    net = network_settings(cfg)
    # buses[].record is the master's (the daemon's) recording; the plant records only with ``record``
    net = replace(net, buses=tuple(replace(b, record=None) for b in net.buses))
    if channels or interface:
        new = []
        for k, b in enumerate(net.buses):
            ch = channels[k] if channels and k < len(channels) else b.channel
            new.append(replace(b, channel=ch, interface=interface or b.interface))
        net = replace(net, buses=tuple(new))
    model = model_from_robot_config(cfg.robot)
    dyn = RobotPlant(model, cfg.plant, dt=1.0 / net.cycle_rate_hz, seed=seed)
    rec = {net.buses[0].name: record} if record else None
    return SimPlant(dyn, net, lockstep=lockstep, record=rec, buses=buses)
