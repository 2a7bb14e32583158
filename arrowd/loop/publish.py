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

_ROW_GROUPS = ("t", "q", "qd", "f", "fb", "ad", "ff", "xd", "theta_hat", "sigma_hat", "est",
               "compute_us", "latency_us", "cycle")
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
    """

    def __init__(self, status: StatusBlock, telemetry, n: int, status_every: int, dt: float):
        self.status = status
        self.telemetry = telemetry
        self.layout = TelemetryLayout(n)
        self.status_every = status_every
        self.dt = dt
        self._slices = tuple(self.layout.groups[g] for g in _ROW_GROUPS)
        #: the status header's number of a state and of a controller
        self.state_index = {s: STATES.index(s) for s in STATES}
        self.controller_index = {c: CONTROLLER_NAMES.index(c) for c in CONTROLLER_NAMES}

    def row_index(self, cycles: int) -> int:
        """Index in the telemetry ring of this cycle's row (written at the end of the cycle)."""
        return self.telemetry.write_count if self.telemetry is not None else cycles - 1

    def publish(self, cyc, latency_s: float, compute_s: float) -> None:
        st = self.status
        st.record_timing(compute_s, latency_s)
        if self.telemetry is not None:
            self._row(cyc, self.telemetry.slot(), compute_s, latency_s)
            self.telemetry.commit()
        self.publish_header(cyc)

    def publish_header(self, cyc) -> None:
        """The status header, every ``status_every`` cycles and in any cycle with an event."""
        if cyc.cycles % self.status_every and not cyc.events:
            return
        st = self.status
        ref = cyc.reference
        v = st.views
        st.begin()
        v["state"][0] = self.state_index[cyc.state]
        v["homed"][0] = cyc.homed
        v["controller"][0] = self.controller_index[cyc.controller_name]
        v["pose"][:] = ref.X_d if ref.mode in POSE_IS_REFERENCE else cyc.pose
        v["q"][:] = cyc.q
        v["force"][:] = cyc.force
        v["cycles"][0] = cyc.cycles
        v["overruns"][0] = cyc.overruns
        v["missed_feedback"][0] = cyc.missed_feedback
        v["rate_hz"][0] = 1.0 / self.dt
        v["t_s"][0] = cyc.cycles * self.dt
        progress = header_progress(ref)
        if progress is not None:
            v["progress_done"][0], v["progress_total"][0] = progress
        v["heartbeat"][0] = cyc.cycles
        v["offsets"][:] = cyc.offsets
        cyc.controller.estimates_into(v["theta_hat"], v["sigma_hat"], v["Theta_hat"])
        st.end()

    def _row(self, cyc, r, compute_s: float, latency_s: float) -> None:
        t, q, qd, f, fb, ad, ff, xd, th, sh, est, cu, lu, cy = self._slices
        ref = cyc.reference
        r[t] = cyc.cycles * self.dt
        r[q] = cyc.q
        r[qd] = ref.q_d
        r[f] = cyc.force
        out = cyc.out
        if out is not None:
            r[fb] = out.feedback_n
            r[ad] = out.adaptive_n
            r[ff] = out.feedforward_n
        else:
            r[fb] = 0.0
            r[ad] = 0.0
            r[ff] = 0.0
        r[xd] = ref.X_d
        cyc.controller.estimates_into(r[th], r[sh], r[est])
        r[cu] = compute_s * 1e6
        r[lu] = latency_s * 1e6
        r[cy] = cyc.cycles
