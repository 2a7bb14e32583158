"""Oracle: the cycle's telemetry row and status header in numpy, from the cycle's state after a
step (``arrowd.loop.steady``'s row and header kernels are held to them)."""

from __future__ import annotations

import numpy as np

from arrowd.loop.publish import POSE_IS_REFERENCE, header_progress
from arrowd.loop.shared import LAYOUT
from arrowd.telemetry import DRIVE_OBJECTS

_ROW_GROUPS = ("t", "q", "qd", "f", "fb", "ad", "ff", "xd", "theta_hat", "sigma_hat", "est", "cycle")


def row(cyc) -> np.ndarray:
    """The row of the cycle's last step, its timing columns (compute_us, latency_us) NaN."""
    layout = cyc.publisher.layout
    r = np.full(layout.width, np.nan)
    t, q, qd, f, fb, ad, ff, xd, th, sh, est, cy = (layout.groups[g] for g in _ROW_GROUPS)
    ref = cyc.reference
    r[t] = cyc.cycles * cyc.dt
    r[q] = cyc.q
    r[qd] = ref.q_d
    r[f] = cyc.force
    out = cyc.out
    for sl, part in ((fb, "feedback_n"), (ad, "adaptive_n"), (ff, "feedforward_n")):
        r[sl] = 0.0 if out is None else getattr(out, part)
    r[xd] = ref.X_d
    cyc.controller.estimates_into(r[th], r[sh], r[est])
    if DRIVE_OBJECTS in layout.groups:          # the drives' extra TPDO objects, as decoded
        g = layout.groups[DRIVE_OBJECTS]
        r[g] = cyc.fb.extras[:g.stop - g.start]
    r[cy] = cyc.cycles
    return r


def header(cyc, previous: np.ndarray) -> np.ndarray:
    """The status header after the cycle's last step wrote it, from the one before it
    (``previous``: the progress fields keep their values when none is shown; the sequence word
    advanced by two, the timing count by one)."""
    h = previous.copy()
    v = {k: h[o:o + n] for k, (o, n) in LAYOUT.items()}
    ref = cyc.reference
    pub = cyc.publisher
    v["seq"][0] += 2.0
    v["state"][0] = pub.state_index[cyc.state]
    v["homed"][0] = cyc.homed
    v["controller"][0] = pub.controller_index[cyc.controller_name]
    v["pose"][:] = ref.X_d if ref.mode in POSE_IS_REFERENCE else cyc.pose
    v["q"][:] = cyc.q
    v["force"][:] = cyc.force
    v["cycles"][0] = cyc.cycles
    v["overruns"][0] = cyc.overruns
    v["missed_feedback"][0] = cyc.missed_feedback
    v["rate_hz"][0] = 1.0 / cyc.dt
    v["t_s"][0] = cyc.cycles * cyc.dt
    progress = header_progress(ref)
    if progress is not None:
        v["progress_done"][0], v["progress_total"][0] = progress
    v["heartbeat"][0] = cyc.cycles
    v["offsets"][:] = cyc.offsets
    cyc.controller.estimates_into(v["theta_hat"], v["sigma_hat"], v["Theta_hat"])
    v["timing_count"][0] += 1
    return h
