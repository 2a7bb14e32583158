"""The live publisher: telemetry rows as they are drained (the supervisor's writer thread calls
:meth:`LivePublisher.on_rows`) turned into the live channels' messages at ``live.rate_hz``, logged
to every channel set attached (the live server's context, an MCAP recording's), and the daemon's
log lines at INFO and above on ``/arrow/log`` (:class:`LiveLogHandler`).

Logging a message hands it to the SDK, which queues it for each client and drops what a slow
client cannot take: nothing here waits for a client.  The cycle's process is never touched.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Callable

import numpy as np

from arrowd.live.channels import (
    ESTIMATES_EVERY_S,
    JSON_SCHEMAS,
    STATE_EVERY_S,
    LiveChannels,
    RowMessages,
    log_message,
    scene_fixed,
    wire,
)
from arrowd.live.geometry import (
    RunningRms,
    attachments,
    measured_poses,
    robot_drawing,
    yaw_quaternion,
)
from arrowd.live.wire import timestamp_field
from arrowd.telemetry.ring import ESTIMATE_NAMES

#: instants published together (80 ms at 250 Hz): what a viewer waits at most for the newest
BATCH = 20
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
        self.wire = wire(self.drawing)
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
        self._prev: np.ndarray | None = None     #: the last instant published
        self._pending: list[np.ndarray] = []     #: the rows kept, not published yet
        self._pending_rows = 0
        self._model_json = json.dumps(dict(zip(ESTIMATE_NAMES, model.theta_true.tolist())))
        #: ``/arrow/estimates``' Theta_hat object, a float's repr per name (its JSON)
        self._theta_format = "{{" + ", ".join(f'"{n}": {{!r}}' for n in ESTIMATE_NAMES) + "}}"
        #: the scene's fixed parts once a second (:func:`arrowd.live.channels.scene_fixed`)
        self._fixed_every = max(1, int(round(rate_hz)))
        #: ``/arrow/state`` on a change, and every this many instants (the live server's)
        self._state_every = max(1, int(round(rate_hz * STATE_EVERY_S)))
        self._state_sent: str | None = None
        #: ``/arrow/estimates`` every this many instants (the live server's)
        self._estimates_every = max(1, int(round(rate_hz * ESTIMATES_EVERY_S)))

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
            self._recording[1].close()
            self._recording = None
        if stream is not None:
            channels = LiveChannels(stream.context)
            self._recording = (stream, channels)
            self.attach(channels)

    # ------------------------------------------------------------------ rows
    def on_rows(self, rows: np.ndarray, first: int) -> None:
        """A drained block of rows (ring indices ``first``...): the running RMS_J over every row
        of a motion; every ``every``-th row kept, and the kept rows' live messages published once
        :data:`BATCH` of them are in (the numpy work is paid per batch, not per block)."""
        if not rows.shape[0] or not self._sets:       # no server, no recording: nothing to do
            return
        L = self.layout
        st = self.state()
        if st["state"] in MOTION_STATES and self._last_state != st["state"]:
            self.rms.reset()
        self._last_state = st["state"]
        if st["state"] in MOTION_STATES:
            self.rms.add(rows[:, L["qd"]], rows[:, L["q"]])
        self.last_t = float(rows[-1, L["t"]][0])
        kept = rows[(-first) % self.every::self.every]
        if kept.shape[0]:
            self._pending.append(kept)
            self._pending_rows += kept.shape[0]
        if self._pending_rows < BATCH:
            return
        block = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        self._pending, self._pending_rows = [], 0
        # only the sets something listens to: a server without clients costs nothing
        sets = [c for c in self._sets if c.subscribed()]
        if sets:
            self._publish(block, st, sets)
        self._prev = block[-1].copy()

    def _publish(self, sel: np.ndarray, st: dict, sets) -> None:
        L = self.layout
        if not np.isfinite(sel).all():      # JSON has no NaN: a value not finite is shown as 0
            sel = np.where(np.isfinite(sel), sel, 0.0)
        t = sel[:, L["t"]][:, 0]
        q, qd, xd, f = sel[:, L["q"]], sel[:, L["qd"]], sel[:, L["xd"]], sel[:, L["f"]]
        poses, ec = measured_poses(self.model, xd, qd, q)
        # velocity: the change over the last live period (the instant before it)
        before = np.vstack([sel[:1] if self._prev is None else self._prev[None, :], sel[:-1]])
        span = t - before[:, L["t"]][:, 0]
        qdot = np.where(span[:, None] > 0, (q - before[:, L["q"]]) / np.where(span > 0, span, 1.0)[:, None], 0.0)
        est, th, sg = sel[:, L["est"]].tolist(), sel[:, L["theta_hat"]].tolist(), sel[:, L["sigma_hat"]].tolist()
        state = json.dumps({"state": str(st["state"]), "controller": st.get("controller"),
                            "homed": bool(st.get("homed")), "fault": st.get("fault")})[1:]
        rms = f'"rms_j_m": {self.rms.rms_j_m!r}, "rms_rows": {self.rms.rows}}}'
        ecl, eql = ec.tolist(), (qd - q).tolist()
        d, w = self.drawing, self.wire
        # only the messages some sink listens to are encoded (a client's panels subscribe), a
        # batch at a time (arrowd.live.wire)
        need = {name: any(getattr(c, name).has_sinks() for c in sets)
                for name in ("joint_states", "tf", "scene")}
        need.update({topic: any(c.json[topic].has_sinks() for c in sets) for topic in JSON_SCHEMAS})
        n = sel.shape[0]
        tl = t.tolist()
        ts = [timestamp_field(tk) for tk in tl]
        none = [None] * n
        js = tf = scene = none
        if need["joint_states"] or need["tf"] or need["scene"]:
            quats = np.array([yaw_quaternion(th)[2:] for th in poses[:, 3].tolist()]).reshape(n, 2)
            quats_d = np.array([yaw_quaternion(th)[2:] for th in xd[:, 3].tolist()]).reshape(n, 2)
            js, tf, scene = w.batch(ts, q, qdot, f, poses, quats, attachments(d, poses), xd, quats_d)
            js, tf = (js if need["joint_states"] else none), (tf if need["tf"] else none)
        theta_format, model_json = self._theta_format, self._model_json
        changed = state != self._state_sent
        every_instant = any(c.every_instant for c in sets)
        self._state_sent = state
        for k in range(n):
            tk = tl[k]
            tr, e = repr(tk), ecl[k]
            # the JSON channels' texts (arrowd.live.channels.JSON_SCHEMAS), written directly: a
            # float's repr is its JSON
            texts = {}
            if need["/arrow/tracking"]:
                texts["/arrow/tracking"] = (
                    f'{{"t": {tr}, "e_q_m": {eql[k]!r}, "e_x_m": {e[0]!r}, "e_y_m": {e[1]!r}, '
                    f'"e_z_m": {e[2]!r}, "e_theta_rad": {e[3]!r}, ' + rms).encode()
            published = self.published
            estimates_due = published % self._estimates_every == 0
            if need["/arrow/estimates"] and (estimates_due or every_instant):
                texts["/arrow/estimates"] = (
                    f'{{"t": {tr}, "theta_hat": ' + theta_format.format(*est[k])
                    + f', "model": {model_json}, "l1_theta_hat": {th[k]!r}, "l1_sigma_hat": {sg[k]!r}}}'
                ).encode()
            state_due = (changed and k == 0) or published % self._state_every == 0
            if need["/arrow/state"] and (state_due or every_instant):
                texts["/arrow/state"] = (f'{{"t": {tr}, ' + state).encode()
            sparse = (() if estimates_due else ("/arrow/estimates",)) + (() if state_due else ("/arrow/state",))
            scenes = []
            if need["scene"]:
                scenes.append(scene[k])
                if self.published % self._fixed_every == 0:
                    scenes.append(scene_fixed(tk, d).encode())
            msgs = RowMessages(int(round(tk * 1e9)), js[k], tf[k], scenes, texts, sparse)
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
