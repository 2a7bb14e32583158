"""Helpers for the CAN tests (no tests here): a stand-in for the robot dynamics, settings, a
master and a simulated plant on one ``virtual`` channel."""

from __future__ import annotations

import itertools
from dataclasses import replace

import can
import numpy as np

from drivers import BusSettings, DriveSettings, Master, NetworkSettings, PdoSettings
from sim_plant.plant import SimPlant

_channels = itertools.count()


class Carriages:
    """Six free carriages of 10 kg each (a stand-in for sim_plant.dynamics.RobotPlant)."""

    def __init__(self, n: int = 6, dt: float = 2e-4, mass_kg: float = 10.0):
        self.n, self.dt, self.t, self.mass_kg = n, dt, 0.0, mass_kg
        self.q = np.linspace(-0.3, 0.3, n)
        self.qdot = np.zeros(n)
        self.encoder_offsets_m = np.full(n, 0.01)
        self.switch_m = np.zeros(n)
        self.last_force = np.zeros(n)
        self.last_brakes = np.ones(n, dtype=bool)

    def step(self, force_n, brakes=None):
        f = np.array(force_n, dtype=float)
        brakes = np.zeros(self.n, dtype=bool) if brakes is None else np.asarray(brakes, dtype=bool)
        f[brakes] = 0.0
        self.last_force, self.last_brakes = f, brakes.copy()
        self.qdot = np.where(brakes, 0.0, self.qdot + f / self.mass_kg * self.dt)
        self.q = self.q + self.qdot * self.dt
        self.t += self.dt

    def measured_positions(self):
        return self.q + self.encoder_offsets_m

    def home_switches(self):
        return self.q > self.switch_m


def network(n: int = 6, channel: str | None = None, tpdos=None, **drive_kw) -> NetworkSettings:
    channel = channel or f"test-can-{next(_channels)}"
    bus = BusSettings(name="can0", interface="virtual", channel=channel)
    tp = tpdos or (PdoSettings(1, (0x6041, 0x6064)), PdoSettings(2, (0x60FD,)))
    drives = tuple(DriveSettings(name=f"q{i + 1}", node_id=i + 1, bus="can0", counts_per_m=1e7,
                                 rated_force_n=200.0, max_force_n=650.0, tpdos=tp, **drive_kw)
                   for i in range(n))
    return NetworkSettings(buses=(bus,), drives=drives, cycle_rate_hz=5000.0, master_heartbeat_ms=20)


class Rig:
    """Master and plant on one virtual channel, lockstep in one thread (the master pumps the plant)."""

    def __init__(self, net: NetworkSettings | None = None, dynamics=None, start: bool = True,
                 **kw):
        self.net = net or network(**kw)
        self.dyn = dynamics or Carriages(len(self.net.drives), dt=1.0 / self.net.cycle_rate_hz)
        ch = self.net.buses[0].channel
        self.plant_bus = can.Bus(interface="virtual", channel=ch)
        self.master_bus = can.Bus(interface="virtual", channel=ch)
        self.spy = can.Bus(interface="virtual", channel=ch)     # sees every frame of both ends
        self.plant = SimPlant(self.dyn, self.net, buses={"can0": self.plant_bus})
        self.master = Master(self.net, buses={"can0": self.master_bus}, pump=self.plant.process_pending,
                             clock=lambda: self.dyn.t)
        self.master.SDO_TIMEOUT_S = 0.2
        self.plant.start()
        if start:
            self.master.start()

    def frames(self) -> list[can.Message]:
        out = []
        while (m := self.spy.recv(0.0)) is not None:
            out.append(m)
        return out

    def cycle(self, cw, force_n=None):
        """One daemon cycle in lockstep: SYNC, plant, feedback, commands."""
        m = self.master
        m.send_sync()
        self.plant.process_pending()
        fb = m.collect_feedback(0.0)
        m.send_commands(np.asarray(cw, dtype=np.uint16),
                        np.zeros(m.n) if force_n is None else np.asarray(force_n, dtype=float))
        return fb

    def close(self):
        self.master.close()
        self.plant.close()
        self.spy.shutdown()


def with_drive(net: NetworkSettings, **kw) -> NetworkSettings:
    return replace(net, drives=tuple(replace(d, **kw) for d in net.drives))
