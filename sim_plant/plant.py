"""The software plant on CAN: six simulated CiA 402 drives joined to the robot dynamics.

:class:`SimPlant` owns one python-can bus per configured bus (the far end of the master's), hands
every frame to its drives and steps the dynamics:

- **lockstep**: once per SYNC on the first bus, by exactly one period, so a run is deterministic.
  :meth:`SimPlant.process_pending` drains the buses without blocking and reacts (SDO, NMT, RPDO,
  SYNC -> TPDOs + one step); a single-threaded loop calls it between its sends and its receives.
- **real time**: the dynamics step on the wall clock; SYNC only samples and applies PDOs.

:meth:`SimPlant.run_forever` is the stand-alone process (``arrow-sim``). The dynamics object needs
``dt``, ``t``, ``step(force_n, brakes)``, ``measured_positions()`` and ``home_switches()``
(:class:`sim_plant.dynamics.RobotPlant`).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import can
import numpy as np

from drivers.bus import CanPort
from drivers.master import DEFAULT_EDS
from drivers.settings import NetworkSettings
from sim_plant.drives import SimDrive
from sim_plant.dynamics import PlantDiverged, diverged

__all__ = ["PlantDiverged", "SimPlant", "plant_from_config"]


class SimPlant:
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
        index = {p.name: k for k, p in enumerate(self.ports)}
        eds = eds or net.eds or DEFAULT_EDS
        self.drives: list[SimDrive] = []
        self._port_drives: list[list[SimDrive]] = [[] for _ in self.ports]
        self._port_index: list[list[int]] = [[] for _ in self.ports]
        self._tables: list[dict[int, tuple[int, SimDrive | None]]] = [{} for _ in self.ports]
        for d in net.drives:
            k = index[d.bus]
            drive = SimDrive(d, eds, self.ports[k].send, fd=self.ports[k].settings.fd)
            self.drives.append(drive)
            self._port_drives[k].append(drive)
            self._port_index[k].append(len(self.drives) - 1)
            self._tables[k][0x600 + d.node_id] = (1, drive)
        for k in range(len(self.ports)):
            self._tables[k][0x700 + net.master_node_id] = (2, None)
        self._force = np.zeros(self.n)
        self._brakes = np.ones(self.n, dtype=bool)
        self._steps_due = 0
        self._t0 = time.monotonic()
        self.syncs = 0
        self.frames = 0
        self._started = False

    # ------------------------------------------------------------------ clock
    @property
    def t(self) -> float:
        """Plant time, s: simulated time in lockstep, wall time since start in real time."""
        return self.dynamics.t if self.lockstep else time.monotonic() - self._t0

    def start(self) -> None:
        """Power on: every drive sends its boot-up."""
        self._t0 = time.monotonic()
        for d in self.drives:
            d.boot(self.t)
        self._started = True

    # ------------------------------------------------------------------ frames
    def _handle(self, k: int, msg: can.Message, now: float) -> None:
        cid = msg.arbitration_id
        self.frames += 1
        if cid == 0x080:
            for d in self._port_drives[k]:
                d.latch()
            self._on_sync(k, now)
            return
        if cid == 0x000:
            for d in self._port_drives[k]:
                d.on_nmt(msg.data, now)
            return
        entry = self._tables[k].get(cid)
        if entry is not None:
            kind, drive = entry
            if kind == 1:
                drive.on_sdo(msg.data)   # type: ignore[union-attr]
            else:
                for d in self._port_drives[k]:
                    d.on_master_heartbeat(now)
            return
        for d in self._port_drives[k]:
            if d.handles_rpdo(cid):
                d.on_rpdo(cid, msg.data)
                return

    def _on_sync(self, k: int, now: float) -> None:
        dyn = self.dynamics
        sample = getattr(dyn, "sample", None)
        if sample is not None:
            measured, switches, ok = sample()
        else:
            m = dyn.measured_positions()
            measured, switches, ok = m.tolist(), dyn.home_switches().tolist(), bool(np.isfinite(m).all())
        if not ok:
            raise diverged(dyn)
        dt = dyn.dt
        for d, i in zip(self._port_drives[k], self._port_index[k]):
            d.on_sync(now, dt, measured[i], switches[i])
        if k == 0:
            self.syncs += 1
            if self.lockstep:
                self._steps_due += 1

    def _step(self) -> None:
        for i, d in enumerate(self.drives):
            self._force[i] = d.force_n
            self._brakes[i] = d.braked
        self.dynamics.step(self._force, self._brakes)

    def process_pending(self) -> int:
        """Handle every frame waiting on the buses without blocking; in lockstep step the dynamics
        once per SYNC seen. Returns the number of frames handled."""
        if not self._started:
            self.start()
        before = self.frames
        now = self.t
        for k, port in enumerate(self.ports):
            while True:
                msg = port.recv(0.0)
                if msg is None:
                    break
                self._handle(k, msg, now)
        while self._steps_due:
            self._steps_due -= 1
            self._step()
        now = self.t
        for d in self.drives:
            d.tick(now)
        return self.frames - before

    poll = process_pending

    def run_forever(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """The stand-alone plant: block on the first bus, handle frames, and in real time step the
        dynamics on the wall clock. Returns when ``stop`` is set or after ``duration_s``."""
        if not self._started:
            self.start()
        end = None if duration_s is None else time.monotonic() + duration_s
        first = self.ports[0]
        dyn = self.dynamics
        while not (stop is not None and stop.is_set()) and not (end is not None and time.monotonic() > end):
            msg = first.recv(min(dyn.dt, 0.001) if not self.lockstep else 0.05)
            if msg is not None:
                self._handle(0, msg, self.t)
            self.process_pending()
            if not self.lockstep:
                while dyn.t + dyn.dt <= self.t:
                    self._step()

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
                      record: str | None = None, buses: dict[str, can.BusABC] | None = None,
                      compiled: bool = True) -> SimPlant:
    """A :class:`SimPlant` for an arrowd configuration (``arrowd.config.load_config``): the
    ``buses``/``drives`` sections, ``loop.rate_hz`` and the ``plant`` section for the dynamics.

    ``channels``/``interface`` override the configured buses' (one channel per bus, in order);
    ``record`` records the first bus; ``compiled`` steps the dynamics with the numba kernels.
    """
    from dataclasses import replace

    from arrowd.config.bus import network_settings
    from arrowd.model import model_from_robot_config
    from sim_plant.dynamics import RobotPlant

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
    dyn = RobotPlant(model, cfg.plant, dt=1.0 / net.cycle_rate_hz, seed=seed, compiled=compiled)
    rec = {net.buses[0].name: record} if record else None
    return SimPlant(dyn, net, lockstep=lockstep, record=rec, buses=buses)
