"""The cycle's last phase: the timing rings and the status block, and one telemetry row per cycle.

Nothing here allocates per cycle: the status block and the telemetry ring are preallocated shared
memory, written in place (``arrowd.loop.shared``, ``arrowd.telemetry``).  The status header is
rewritten every ``status_every`` cycles, and in any cycle that produced an event, so a state change
is visible in ``status`` before the supervisor hears of it.
"""

from __future__ import annotations

from arrowd.loop.shared import CONTROLLER_NAMES, STATES, StatusBlock
from arrowd.states import ReferenceMode
from arrowd.telemetry import TelemetryLayout

#: the reference modes whose status shows the reference's pose X_d (else the cycle's pose)
POSE_IS_REFERENCE = (ReferenceMode.TRAJECTORY, ReferenceMode.STOPPING, ReferenceMode.HOLD)


def header_progress(ref) -> tuple[float, float] | None:
    """The status header's (progress_done, progress_total) for reference ``ref``: samples of a
    trajectory or its stop, percent of homing; None shows none (the fields keep their values)."""
    if ref.moving:
        return ref.k, ref.total
    if ref.mode is ReferenceMode.HOMING:
        return ref.homing.progress * 100, 100
    return None


class Publisher:
    """Writes what a cycle did where the supervisor reads it.

    :param status: the shared status block
    :param telemetry: a :class:`arrowd.telemetry.TelemetryRing` (producer side) or None
    :param n: number of joints
    :param status_every: cycles between rewrites of the status header
    :param extra: the row's extra groups (``arrowd.telemetry.drive_object_groups``: the drives'
        extra TPDO objects, also kept in the status block)
    """

    def __init__(self, status: StatusBlock, telemetry, n: int, status_every: int, dt: float,
                 extra: list[tuple[str, list[str]]] | None = None):
        self.status = status
        self.telemetry = telemetry
        self.layout = TelemetryLayout(n, extra or ())
        #: the drives' extra TPDO objects the cycle carries into the row and the status block
        self.n_extras = sum(len(cols) for _, cols in extra or ())
        self.status_every = status_every
        self.dt = dt
        #: the status header's number of a state and of a controller
        self.state_index = {s: STATES.index(s) for s in STATES}
        self.controller_index = {c: CONTROLLER_NAMES.index(c) for c in CONTROLLER_NAMES}

    def row_index(self, cycles: int) -> int:
        """Index in the telemetry ring of this cycle's row (written at the end of the cycle)."""
        return self.telemetry.write_count if self.telemetry is not None else cycles - 1

    def publish(self, cyc, latency_s: float, compute_s: float) -> None:
        """The cycle's timing, its telemetry row and, when due, the status header: the kernel of
        the steady path (``arrowd.loop.steady.steady_publish``) on the context of the controller
        that commanded (the homing controller's while homing; the configured controller's
        estimates are shown either way)."""
        steady = cyc.steady
        out = cyc.out
        if out is not None and out is cyc.homing_controller.out:
            ctx = steady.homing_context(cyc.controller_name)
        else:
            ctx = steady.context(cyc.controller_name)
        steady.publish(cyc, ctx, compute_s, latency_s, out is not None)
