"""The request handlers: the command socket's methods (``rpc_*``), registered on the server.

Nothing here runs in the cycle: a handler checks its parameters and the state, then queues a
request for the cycle and waits (briefly) for its reply.  Long operations (``home``, ``run``) return
once accepted; with ``wait: true`` the handler blocks until they end (another client's ``status``
still answers).  A ``run`` takes its trajectory through :mod:`arrowd.trajectory` one step at a
time: parse, plan, check, stream.
"""

from __future__ import annotations

import logging

import numpy as np

from arrowd.errors import KinematicsError, TrajectoryError
from arrowd.server import Failed, FaultActive, InvalidParams, StateRefused, TrajectoryRefused
from arrowd.states import BUSY, CONTROLLER_NAMES, LATCHED, DaemonState as S, motion_refusal
from arrowd.trajectory import parse
from arrowd.trajectory.check import check_reachable, check_reachable_chunk, size_refusal
from arrowd.trajectory.plan import move_to_plan, run_plan
from arrowd.trajectory.uploads import UploadError

log = logging.getLogger("arrowd")


class RequestHandlers:
    """The supervisor's RPC methods (a part of :class:`arrowd.supervisor.Supervisor`: a run is
    checked and streamed by :class:`arrowd.supervisor.runs.Runs`)."""

    def _register(self) -> None:
        s = self.server
        # status reads shared memory only: answered in the I/O thread, never queued; stop and
        # estop have a pool of their own; every command that moves or powers the robot is logged
        # with the caller's pid, uid and gid
        s.register("status", self.rpc_status, params=(), inline=True, readonly=True)
        s.register("enable", lambda req: self._request("enable"), params=(), audit=True)
        s.register("disable", lambda req: self._request("disable"), params=(), audit=True)
        s.register("home", self.rpc_home, params=("wait",), audit=True)
        s.register("move_to", self.rpc_move_to, params=("pose", "duration", "wait", "record"),
                   audit=True)
        s.register("upload", self.rpc_upload, params=("samples", "upload"), audit=True)
        s.register("run", self.rpc_run,
                   params=("samples", "moves", "upload", "record", "approach", "wait"), audit=True)
        s.register("stop", lambda req: self._request("stop"), params=(), priority=True, audit=True)
        s.register("estop", lambda req: self._request("estop"), params=(), priority=True,
                   audit=True)
        s.register("reset", self.rpc_reset, params=(), audit=True)
        s.register("set_controller", self.rpc_set_controller, params=("name",), audit=True)
        s.register("get_estimates", lambda req: self._request("estimates"), params=(),
                   readonly=True)
        s.register("record", self.rpc_record, params=("action", "path"), audit=True)

    def rpc_status(self, req) -> dict:
        snap = self.status_block.snapshot()
        state = self.state
        progress = None
        if state in BUSY and snap["progress_total"]:
            progress = {"done": int(snap["progress_done"]), "total": int(snap["progress_total"])}
        out = {
            "state": state,
            "homed": bool(snap["homed"]),
            "controller": snap["controller_name"],
            "pose": snap["pose"],
            "pose_measured": self._measured_pose(snap),
            "q": snap["q"],
            "force_n": snap["force"],
            "fault": self.fault,
            "progress": progress,
            "recording": self.writer.recording,
            "recording_error": self.writer.error,
            "last_record": self.last_record,
            "last_flight_record": self.last_flight_record,
            "cycle": {"rate_hz": snap["rate_hz"], "cycles": int(snap["cycles"]),
                      "overruns": int(snap["overruns"]),
                      "missed_feedback": int(snap["missed_feedback"]),
                      "compute_us": snap["compute_us"], "latency_us": snap["latency_us"],
                      "pacing": self.cfg.loop.pacing},
            "telemetry_dropped_rows": int(self.ring.lost) if hasattr(self.ring, "lost") else 0,
            "live": self.live_server.address if self.live_server is not None else None,
            "awaiting_drives": list(self.awaiting_drives),
        }
        columns = getattr(self, "drive_objects", None)       # absent on a bare test supervisor
        if columns:
            out["drive_objects"] = drive_object_values(columns, snap["extras"])
        return out

    def _measured_pose(self, snap: dict) -> list | None:
        """Forward kinematics of the measured joints (the status block's q), from the desired pose
        as the first guess; None before homing (q is then relative to unknown offsets) or when
        the measured joints fit no pose.  Computed here, per status request, never in the cycle (an
        iterative solve), and kept for as long as q does not change."""
        if not snap["homed"]:
            return None
        key = tuple(snap["q"])
        cached = self._fk_cache
        if cached is not None and cached[0] == key:    # at rest the encoders do not change: no work
            return cached[1]
        try:
            X = self.model.forward_kinematics(np.asarray(snap["q"]), guess=np.asarray(snap["pose"]))
        except KinematicsError:
            X = None
        pose = X.tolist() if X is not None and np.all(np.isfinite(X)) else None
        self._fk_cache = (key, pose)
        return pose

    def _wait_done(self, busy: S, timeout: float) -> dict:
        state = self._wait_state(lambda st: st != busy, timeout)
        if state == busy:
            raise Failed(f"still {busy} after {timeout:.0f} s")
        if state in LATCHED:
            f = self.fault or {}
            raise Failed(f"{busy} ended in {state}: {f.get('message', 'estop')}", data={"fault": f})
        return self.rpc_status(None)

    def rpc_home(self, req) -> dict:
        wait = req.bool("wait", False)
        self._refuse_latched()
        result = self._request("home")
        self._wait_state(lambda st: st == S.HOMING, 2.0)
        if wait:
            return self._wait_done(S.HOMING, self.cfg.homing.timeout_s + 30.0)
        return result

    def _current_pose(self) -> np.ndarray:
        return np.array(self.status_block.snapshot()["pose"])

    def _refuse_latched(self) -> None:
        if self.state in LATCHED:
            why = (self.fault or {}).get("message", self.state)
            raise FaultActive(f"a fault is latched ({why}): reset first")

    def _check_can_move(self) -> None:
        """The cycle's own rule (``arrowd.states.motion_refusal``), checked before any planning."""
        self._refuse_latched()
        why = motion_refusal(self.state, bool(self.status_block.snapshot()["homed"]))
        if why is not None:
            raise StateRefused(why)

    def rpc_move_to(self, req) -> dict:
        pose = req.pose("pose")
        duration = req.float("duration", 2.0, above=0.0)
        wait = req.bool("wait", False)
        record = req.str("record", None)
        why = size_refusal(self.cfg.safety, duration_s=duration)
        if why is not None:              # before planning: preparation grows with the duration
            raise InvalidParams(f"parameter 'duration': {why}", "duration")
        self._check_can_move()
        violations = self.model.pose_violations(np.asarray(pose, dtype=float))
        if violations:                  # name the target, not a sample of the planned move
            limit, message = violations[0]
            raise TrajectoryRefused(f"target pose refused: {message}", data={"limit": limit})
        try:
            plan = move_to_plan(self._current_pose(), pose, duration, self.dt)
        except TrajectoryError as exc:
            raise TrajectoryRefused(str(exc)) from exc
        streamer = self._check_plan(plan)
        return self._stream_run(streamer, record, wait, {"method": "move_to", "pose": pose})

    def rpc_upload(self, req) -> dict:
        """Append a chunk of samples to an upload (a new one without ``upload``): see
        :mod:`arrowd.trajectory.uploads`; ``run {upload: TOKEN}`` runs it."""
        token = req.str("upload", None)
        first = self.uploads.count(token)
        try:
            cols = parse.params_to_columns(req.raw("samples"), first=first)
        except parse.TrajectoryFileError as exc:
            raise InvalidParams(str(exc), "samples") from exc
        try:
            check_reachable_chunk(cols, self.model, first)   # the run does not check them again
        except TrajectoryError as exc:
            raise TrajectoryRefused(str(exc), data=refusal_data(exc)) from exc
        try:
            token, n = self.uploads.append(token, cols)
        except UploadError as exc:
            raise InvalidParams(str(exc), "upload") from exc
        return {"upload": token, "samples": n}

    def rpc_run(self, req) -> dict:
        """A trajectory run: parse (the samples, moves or upload given; each sample or move target
        reachable, named as given), plan (from the pose the robot holds), check (the stream's
        start check of the planned samples), stream."""
        has_s, has_m, has_u = req.has("samples"), req.has("moves"), req.has("upload")
        if has_s + has_m + has_u != 1:
            raise InvalidParams("give exactly one of 'samples', 'moves' and 'upload'", "samples")
        record = req.str("record", None)
        approach = req.bool("approach", False)
        wait = req.bool("wait", False)
        if not has_u:                    # an upload's size was bounded as it came
            self._check_size(req, "moves" if has_m else "samples")
        self._check_can_move()
        start = self._current_pose()
        try:
            given = self._parse_run(req, has_m, has_u)
            if not has_u:                          # an upload's chunks were checked as they came
                check_reachable(given, self.model)  # names the given sample or move, not the plan's
            plan = run_plan(self.model, given, start, self.dt, approach=approach)
        except TrajectoryError as exc:
            raise TrajectoryRefused(str(exc), data=refusal_data(exc)) from exc
        streamer = self._check_plan(plan)
        return self._stream_run(streamer, record, wait, {"method": "run"})

    def _parse_run(self, req, has_m: bool, has_u: bool) -> parse.Samples | parse.Moves:
        """The trajectory a ``run`` gives, parsed: its moves, its samples, or the upload it names.
        :raises TrajectoryError: malformed (the column or move and the index named)."""
        if has_m:
            return parse.params_to_moves(req.raw("moves"))
        if not has_u:
            return parse.params_to_samples(req.raw("samples"))
        try:
            cols = self.uploads.take(req.str("upload"))
        except UploadError as exc:
            raise InvalidParams(str(exc), "upload") from exc
        self._check_size_of({"t": [float(cols["t"][0]), float(cols["t"][-1])]}, "upload")
        return parse.columns_to_samples(cols, "upload")

    def _check_size(self, req, name: str) -> None:
        """Refuse (-32602 naming ``name``) a ``run`` whose given samples or planned duration exceed
        ``safety.max_samples`` / ``max_trajectory_s``, before anything is built from it."""
        self._check_size_of(req.raw(name), name)

    def _check_size_of(self, raw, name: str) -> None:
        why = None
        try:
            sampled = name in ("samples", "upload")
            t = raw.get("t") if sampled and isinstance(raw, dict) else None
            if isinstance(t, str):                 # a binary column (parse.columns_to_params)
                t = parse.binary_column(t, f"{name}.t")
            if isinstance(t, (list, np.ndarray)):
                why = size_refusal(self.cfg.safety, samples=len(t))
                ends = (t[0], t[-1]) if len(t) >= 2 else ()
                if why is None and ends and all(isinstance(v, (int, float)) for v in ends):
                    why = size_refusal(self.cfg.safety, duration_s=float(t[-1]) - float(t[0]))
            elif name == "moves" and isinstance(raw, list):
                why = size_refusal(self.cfg.safety, samples=len(raw), what="moves")
                if why is None:
                    total = sum(float(m.get("duration", 0.0))
                                + float(0.25 if m.get("rest") is None else m["rest"])
                                for m in raw if isinstance(m, dict))
                    why = size_refusal(self.cfg.safety, duration_s=total)
        except (TypeError, ValueError, TrajectoryError):
            return                       # malformed: the full check names what is wrong
        if why is not None:
            raise InvalidParams(f"parameter {name!r}: {why}", name)

    def rpc_reset(self, req) -> dict:
        if self._process is None or not self._process.is_alive():
            log.info("reset: restarting the cycle process")
            self._start_cycle()
            self.fault = None
            return {"state": self.state, "restarted": True}
        result = self._request("reset")
        self.fault = None
        return result

    def rpc_set_controller(self, req) -> dict:
        name = req.str("name", choices=CONTROLLER_NAMES)
        return self._request("set_controller", {"name": name})

    def rpc_record(self, req) -> dict:
        action = req.str("action", choices=("start", "stop"))
        if action == "start":
            path = self._record_path(req.str("path"), "path")
            if self.writer.recording:
                raise StateRefused("already recording")
            meta = {"method": "record", "config": self.config_path,
                    "config_sha256": self.config_sha256, "dt": self.dt}
            self._start_recording(path, meta, "path")
            return {"recording": True, "path": str(path)}
        req.str("path", None)
        if not self.writer.recording:
            raise StateRefused("not recording")
        result = self.writer.stop()
        self.last_record = result.to_json()
        if result.error:
            raise Failed(f"recording {result.path}: {result.error}", data=self.last_record)
        return self.last_record


def refusal_data(exc: TrajectoryError) -> dict | None:
    """A refusal's ``data``: the index and limit of the given sample or move it names, so that
    arrowctl can name the file's line."""
    data = {k: getattr(exc, k) for k in ("index", "limit") if getattr(exc, k, None) is not None}
    return data or None


def drive_object_values(columns, values) -> dict:
    """``status``'s ``drive_objects``: per drive, each extra TPDO object's latest value under its
    EDS ParameterName (``columns``: :func:`drivers.settings.extra_columns`; ``values``: the status
    block's, in that order): an integer for the integer types, a float for REAL32, None before
    the first TPDO that carries it."""
    out: dict[str, dict] = {}
    for (drive, _, code, name, _), v in zip(columns, values, strict=False):
        out.setdefault(drive, {})[name] = None if v != v else (float(v) if code == "f" else int(v))
    return out
