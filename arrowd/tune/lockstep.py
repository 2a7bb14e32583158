"""One closed-loop run of a tuning study: the daemon's cycle on the cell's soft plant, in lockstep.

The run is the one ``make demo`` makes of each controller, without the daemon's processes around
it: the cycle (``arrowd.loop.cycle.Cycle``) over the cell's CiA 402 drives with the soft plant that
the config's ``loop.soft_plant`` names (``arrowd.canopen_hw``, found through ``arrowd.plugins``),
every frame over the in-process bus, one plant period per SYNC.  It homes, selects the controller,
holds X0 for ``SETTLE_S`` simulated seconds (the demo's settle), plans the trajectory as the
daemon's ``run`` does (``arrowd.trajectory.plan.run_plan`` from the pose the robot holds) and runs
it, and scores the telemetry rows of the run as ``arrowctl report`` does (``arrowd.metrics``).
Lockstep makes the run a function of the config alone: the same config gives the same figures on
any machine and under any load.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from arrowd.canopen_hw import CanopenHardware
from arrowd.config import load_model
from arrowd.loop.cycle import Cycle
from arrowd.metrics import tracking_rms_paper_units
from arrowd.telemetry import TelemetryLayout, TelemetryRing, drive_object_groups
from arrowd.trajectory import files
from arrowd.trajectory.plan import joint_block, run_plan

#: simulated seconds the controller holds X0 before the run (``arrowd.demo.SETTLE_S``)
SETTLE_S = 2.0
#: cycles between two reads of the telemetry ring (well inside its capacity)
READ_EVERY = 4096
RING_ROWS = 1 << 15


@dataclass
class RunResult:
    """The figures of one run; ``status`` "ok", or "fault" / "saturated" with ``reason``."""

    status: str
    reason: str = ""
    rms_j_mm: float = float("nan")
    rms_t_mm: float = float("nan")
    rms_r_deg: float = float("nan")
    peak_force_n: float = float("nan")
    samples: int = 0
    estimates: dict = field(default_factory=dict)   #: Theta_hat at the end, SI, by name

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class _Rows:
    """The telemetry rows of a run, drained from the ring as the cycle writes them."""

    def __init__(self, ring: TelemetryRing):
        self.ring = ring
        self.chunks: list[np.ndarray] = []
        self.first: int | None = None

    def drain(self) -> None:
        rows, first, lost = self.ring.read()
        if lost:
            raise RuntimeError(f"{lost} telemetry rows lost (read more often)")
        if rows.shape[0]:
            if self.first is None:
                self.first = first
            self.chunks.append(rows)

    def between(self, start: int, n: int) -> np.ndarray:
        rows = np.concatenate(self.chunks)
        k = start - self.first
        return rows[k:k + n]


def _step_until(cyc: Cycle, rows: _Rows, pred, max_cycles: int, what: str) -> None:
    for k in range(max_cycles):
        cyc.step()
        if k % READ_EVERY == READ_EVERY - 1:
            rows.drain()
        cyc.replies.clear()
        if pred(cyc) or cyc.state == "fault":
            return
    raise RuntimeError(f"{what}: not done in {max_cycles} cycles (state {cyc.state})")


def _fault_result(cyc: Cycle, during: str) -> RunResult:
    f = cyc.fault
    text = f"{f.kind}: {f.message}" if f is not None else f"state {cyc.state}"
    return RunResult("fault", f"fault during {during}: {text}")


def warm_up(cfg) -> None:
    """The cycle and the soft plant of ``cfg`` built and started as a run starts them, then shut
    down: every kernel a run calls loaded (from numba's cache), nothing run."""
    model = load_model(cfg)
    ring = TelemetryRing.create(TelemetryLayout(model.n_joints), capacity=RING_ROWS)
    rows = _Rows(ring)
    cyc = Cycle(cfg, model, CanopenHardware.from_config(cfg, model), telemetry=ring)
    try:
        cyc.open()
        _step_until(cyc, rows, lambda c: c.state == "disabled", int(round(1.0 / cyc.dt)), "start")
    finally:
        cyc.shutdown()
        ring.close()


def run_variation(cfg, controller: str, trajectory_paths) -> list[RunResult]:
    """Home once, then for each trajectory in turn: select ``controller``, settle, run it (as the
    demo makes its runs one after the other on one daemon); one :class:`RunResult` each.  A fault
    or a saturated force makes a run failed, with the reason; the runs after a fault are failed
    with the same reason."""
    model = load_model(cfg)
    given = [files.load_trajectory(p, model) for p in trajectory_paths]
    layout = TelemetryLayout(model.n_joints, drive_object_groups(cfg))
    ring = TelemetryRing.create(layout, capacity=RING_ROWS)
    rows = _Rows(ring)
    hw = CanopenHardware.from_config(cfg, model)
    cyc = Cycle(cfg, model, hw, telemetry=ring)
    hz = int(round(1.0 / cyc.dt))
    results: list[RunResult] = []
    try:
        cyc.open()
        _step_until(cyc, rows, lambda c: c.state == "disabled", hz, "start")
        cyc.submit("home")
        _step_until(cyc, rows, lambda c: c.state == "ready" and c.homed,
                    int((cfg.homing.timeout_s + 30.0) * hz), "homing")
        if cyc.state == "fault":
            failed = _fault_result(cyc, "homing")
            return [failed] * len(given)
        for traj_given in given:
            r = _one_run(cyc, rows, layout, model, controller, traj_given, hz)
            results.append(r)
            if r.status == "fault":
                results += [r] * (len(given) - len(results))
                break
    finally:
        cyc.shutdown()
        ring.close()
    return results


def _one_run(cyc: Cycle, rows: _Rows, layout, model, controller: str, given, hz: int) -> RunResult:
    cyc.submit("set_controller", name=controller)
    for _ in range(int(round(SETTLE_S * hz))):
        cyc.step()
    rows.drain()
    cyc.replies.clear()
    if cyc.state != "ready":
        return _fault_result(cyc, "the settle")
    plan = run_plan(model, given, cyc.pose.copy(), cyc.dt)
    traj = joint_block(model, plan, 0, plan.n_samples)
    cyc.events.clear()
    rid = cyc.submit("run", trajectory=traj)
    cyc.step()
    reply = next(r for r in cyc.replies if r.id == rid)
    if not reply.ok:
        return RunResult("fault", f"run refused: {reply.result.get('message')}")
    start = int(reply.result["row_index"])
    _step_until(cyc, rows, lambda c: c.state != "running", len(traj) + 10 * hz, "the run")
    if cyc.state == "fault":
        return _fault_result(cyc, "the run")
    rows.drain()
    run = rows.between(start, len(traj))
    est = cyc.controller.estimates()
    estimates = {str(n): float(v) for n, v in zip(est.get("Theta_names", ()),
                                                  est.get("Theta_hat", ()))}
    rms = tracking_rms_paper_units(model, run[:, layout["xd"]], run[:, layout["qd"]],
                                   run[:, layout["q"]])
    peak = float(np.max(np.abs(run[:, layout["f"]])))
    result = RunResult("ok", "", rms["rms_j_mm"], rms["rms_t_mm"], rms["rms_r_deg"], peak,
                       run.shape[0], estimates)
    limit = cyc.cfg.control.force_limit_n
    if peak >= limit * (1.0 - 1e-9):
        result.status = "saturated"
        result.reason = f"a force reached the limit of {limit:g} N (control.force_limit_n)"
    return result
