"""The live publisher: telemetry rows as they are drained (the supervisor's writer thread calls
:meth:`LivePublisher.on_rows`) turned into the live channels' messages at ``live.rate_hz``, logged
to every channel set attached (the live server's context, an MCAP recording's), and the daemon's
log lines at INFO and above on ``/arrow/log`` (:class:`LiveLogHandler`).

Logging a message hands it to the SDK, which queues it for each client and drops what a slow
client cannot take: nothing here waits for a client.  The cycle's process is never touched.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable

import numpy as np

from arrowd.live.channels import (
    LiveChannels,
    RowMessages,
    frame_transforms,
    joint_states,
    log_message,
    scene_update,
)
from arrowd.live.geometry import RunningRms, measured_poses, robot_drawing
from arrowd.telemetry.ring import ESTIMATE_NAMES

#: states whose start begins a new running RMS_J
MOTION_STATES = ("running", "homing")


class LivePublisher:
    """The live channels of a daemon's robot (``model``, its ``robot`` section ``robot_config``),
    fed with telemetry rows of ``layout`` at period ``dt``; ``state()`` gives the daemon's state,
    controller, homed and fault (the payload of ``/arrow/state``)."""

    def __init__(self, model, robot_config, layout, dt: float, rate_hz: float,
                 state: Callable[[], dict]):
        self.model = model
        self.drawing = robot_drawing(robot_config)
        self.layout = layout
        self.dt = dt
        self.every = max(1, int(round(1.0 / (dt * rate_hz))))   #: rows per live message
        self.state = state
        self.rms = RunningRms(layout.n_joints)
        self.published = 0                   #: instants published
        self.last_t = 0.0                    #: the cycle's time of the newest row seen
        self._sets: list[LiveChannels] = []
        self._recording: tuple[object, LiveChannels] | None = None
        self._lock = threading.Lock()
        self._last_state: str | None = None
        self._prev: np.ndarray | None = None     #: the last row of the previous block
        self._theta_names = ESTIMATE_NAMES       #: the telemetry's est columns

    # ------------------------------------------------------------------ channel sets
    def attach(self, channels: LiveChannels) -> None:
        with self._lock:
            self._sets = [*self._sets, channels]

    def detach(self, channels: LiveChannels) -> None:
        with self._lock:
            self._sets = [c for c in self._sets if c is not channels]

    def follow_recording(self, stream) -> None:
        """Log into ``stream``'s context too (an :class:`~arrowd.telemetry.mcap.McapRun`; None:
        no recording): a new recording gets its own channel set, an ended one loses it."""
        current = self._recording[0] if self._recording is not None else None
        if stream is current:
            return
        if self._recording is not None:
            self.detach(self._recording[1])
            self._recording = None
        if stream is not None:
            channels = LiveChannels(stream.context)
            self._recording = (stream, channels)
            self.attach(channels)

    @property
    def active(self) -> bool:
        return bool(self._sets)

    # ------------------------------------------------------------------ rows
    def on_rows(self, rows: np.ndarray, first: int) -> None:
        """A drained block of rows (ring indices ``first``...): the running RMS_J over every row
        of a motion, the live messages of every ``every``-th."""
        sets = self._sets
        if not sets or not rows.shape[0]:
            self._prev = rows[-1].copy() if rows.shape[0] else self._prev
            return
        L = self.layout
        st = self.state()
        if st["state"] in MOTION_STATES and self._last_state != st["state"]:
            self.rms.reset()
        self._last_state = st["state"]
        if st["state"] in MOTION_STATES:
            self.rms.add(rows[:, L["qd"]], rows[:, L["q"]])
        self.last_t = float(rows[-1, L["t"]][0])
        start = (-first) % self.every
        picked = np.arange(start, rows.shape[0], self.every)
        if picked.size:
            self._publish(rows, picked, st, sets)
        self._prev = rows[-1].copy()

    def _publish(self, rows: np.ndarray, picked: np.ndarray, st: dict, sets) -> None:
        L = self.layout
        sel = rows[picked]
        t = sel[:, L["t"]][:, 0]
        q, qd, xd, f = sel[:, L["q"]], sel[:, L["qd"]], sel[:, L["xd"]], sel[:, L["f"]]
        poses, ec = measured_poses(self.model, xd, qd, q)
        qd_pose = xd
        # velocity: the change over the last live period (or what the rows give of it)
        back = np.maximum(picked - self.every, 0)
        q0, t0 = rows[back][:, L["q"]], rows[back][:, L["t"]][:, 0]
        if self._prev is not None:
            at_start = picked - self.every < 0
            q0[at_start] = self._prev[L["q"]]
            t0[at_start] = self._prev[L["t"]][0]
        span = t - t0
        qdot = np.where(span[:, None] > 0, (q - q0) / np.where(span > 0, span, 1.0)[:, None], 0.0)
        est, th, sg = sel[:, L["est"]], sel[:, L["theta_hat"]], sel[:, L["sigma_hat"]]
        model_values = dict(zip(self._theta_names, self.model.theta_true.tolist()))
        state = {"state": str(st["state"]), "controller": st.get("controller"),
                 "homed": bool(st.get("homed")), "fault": st.get("fault")}
        rms, rms_rows = self.rms.rms_j_m, self.rms.rows
        for k in range(sel.shape[0]):
            tk = float(t[k])
            e = qd[k] - q[k]
            payloads = {
                "/arrow/tracking": {"t": tk, "e_q_m": e.tolist(), "e_x_m": float(ec[k, 0]),
                                    "e_y_m": float(ec[k, 1]), "e_z_m": float(ec[k, 2]),
                                    "e_theta_rad": float(ec[k, 3]), "rms_j_m": rms,
                                    "rms_rows": rms_rows},
                "/arrow/estimates": {"t": tk,
                                     "theta_hat": dict(zip(self._theta_names, est[k].tolist())),
                                     "model": model_values, "l1_theta_hat": th[k].tolist(),
                                     "l1_sigma_hat": sg[k].tolist()},
                "/arrow/state": dict(state, t=tk),
            }
            msgs = RowMessages(tk, joint_states(tk, q[k], qdot[k], f[k]),
                               frame_transforms(tk, self.drawing, q[k], poses[k]),
                               scene_update(tk, self.drawing, q[k], poses[k], qd[k], qd_pose[k]),
                               payloads)
            for channels in sets:
                msgs.log_to(channels)
            self.published += 1

    def log_record(self, record: logging.LogRecord) -> None:
        """A log line on ``/arrow/log`` of every channel set, at the newest row's time."""
        sets = self._sets
        if not sets:
            return
        msg = log_message(self.last_t, record.levelno, record.getMessage(), record.name,
                          record.pathname, record.lineno)
        log_time = int(round(self.last_t * 1e9))
        for channels in sets:
            channels.log.log(msg, log_time=log_time)


class LiveLogHandler(logging.Handler):
    """The daemon's log lines (INFO and above) on ``/arrow/log``."""

    def __init__(self, publisher: LivePublisher):
        super().__init__(logging.INFO)
        self.publisher = publisher

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.publisher.log_record(record)
        except Exception:  # noqa: BLE001 - a log line never fails the daemon
            self.handleError(record)


__all__ = ["LivePublisher", "LiveLogHandler", "MOTION_STATES"]
