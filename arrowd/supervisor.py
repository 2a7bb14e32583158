"""The supervising process: command socket, trajectory preparation, telemetry files, sd_notify.

It starts the cycle process (``arrowd.loop.process``) and talks to it through the status block,
the telemetry ring and a pipe.  Nothing here runs in the cycle; RPC handlers queue requests for the
cycle and wait (briefly) for its reply.  Long operations (``home``, ``run``) return once accepted;
with ``wait: true`` the handler blocks until they end (another client's ``status`` still answers).
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import multiprocessing as mp
import os
import threading
import time
from pathlib import Path

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.loop.messages import Event, Exit, Reply, Request, Shutdown, Up
from arrowd.loop.shared import StatusBlock
from arrowd.states import (BUSY, CONTROLLER_NAMES, LATCHED, DaemonState as S, FaultKind, FaultReaction,
                           motion_refusal)
from arrowd.server import (Failed, FaultActive, InvalidParams, Server, StateRefused,
                           TrajectoryRefused)
from arrowd.server.lock import CellLock, InheritedFd
from arrowd.telemetry import TelemetryLayout, TelemetryRing, TelemetryWriter

log = logging.getLogger("arrowd")

SHUTDOWN_TIMEOUT_S = 30.0
TELEMETRY_EVERY = 50          #: publish every 50th telemetry row (100 Hz at 5 kHz) to subscribers


def config_in_use(path: str | Path) -> tuple[str, str]:
    """The text of a configuration file with the files it includes (the included first, each
    headed by its path) and its SHA-256: what the daemon logs at start and records in run files."""
    import yaml

    parts: list[str] = []
    p = Path(path)
    for _ in range(6):                      # arrowd.config.reader allows 4 levels of include
        text = p.read_text()
        parts.insert(0, f"# --- {p}\n{text}")
        try:
            inc = (yaml.safe_load(text) or {}).get("include")
        except yaml.YAMLError:
            inc = None
        if not isinstance(inc, str):
            break
        from arrowd.shipped import resolve           # as arrowd.config.reader finds an include

        found = resolve(inc, p)
        if found is None:
            break
        p = found
    text = "".join(t if t.endswith("\n") else t + "\n" for t in parts)
    return text, hashlib.sha256(text.encode()).hexdigest()


class Supervisor:
    def __init__(self, config_path: str, socket_path: str | None = None):
        from arrowd.config import load_config, load_model
        from arrowd.sdnotify import Notifier

        self.config_path = str(config_path)
        self.cfg = load_config(config_path)
        self.config_text, self.config_sha256 = config_in_use(config_path)
        self.model = load_model(self.cfg)
        self.dt = self.cfg.loop.period_s
        self.socket_path = socket_path or self.cfg.daemon.socket
        self.runs_dir = Path(self.cfg.daemon.runs_dir).absolute()   # record paths are reported absolute
        self.layout = TelemetryLayout(self.model.n_joints)
        self.notifier = Notifier()
        self._ids = itertools.count(1)
        self._waiting: dict[int, list] = {}
        self._lock = threading.Lock()
        self._state_cv = threading.Condition()
        self.state = "init"
        self.fault: dict | None = None
        self.last_record: dict | None = None
        self.last_flight_record: str | None = None     #: the flight recorder's file of the last fault
        self._run_record: dict | None = None
        self._process: mp.Process | None = None
        self._conn = None
        self._stopping = threading.Event()
        self._stopped = threading.Event()
        self._reader_thread: threading.Thread | None = None
        self._exit_info: dict | None = None
        self._streams: list[threading.Event] = []     #: stop events of the trajectory producers
        from arrowd.uploads import Uploads

        #: sampled trajectories sent in pieces (arrowd.uploads)
        self.uploads = Uploads(max_samples=self.cfg.safety.max_samples)
        self.server: Server | None = None
        self.lock = CellLock(self.socket_path)
        self.writer = None
        #: the exit code main returns: 1 when the command socket's thread died (a deaf daemon
        #: must not go on moving a robot nobody can stop)
        self.exit_code = 0

    def _make_server(self) -> Server:
        """The command socket as configured (``daemon.*``), its path checked: nothing bound yet."""
        from arrowd.errors import ConfigError
        from arrowd.server.access import group_id

        d = self.cfg.daemon
        try:
            server = Server(self.socket_path, mode=d.socket_mode,
                            group=group_id(d.socket_group, "daemon.socket_group"),
                            readonly_gid=group_id(d.readonly_group, "daemon.readonly_group"),
                            max_clients=d.max_clients, max_line_bytes=d.max_line_bytes)
        except ValueError as exc:
            raise ConfigError(f"{self.config_path}: daemon: {exc}") from None
        server.check_path()
        return server

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        log.info("config %s, sha256 %s:\n%s", self.config_path, self.config_sha256, self.config_text)
        # one daemon per cell, decided before anything else exists: a second daemon stops here
        # (CellLocked), before its cycle process could configure (NMT-reset) any drive
        self.lock.acquire()
        log.info("holding %s", self.lock.path)
        server = self._make_server()      # the socket's path and settings, checked before the bus
        if self.cfg.control.compiled:
            self._warm_up_preparation()
        self.status_block = StatusBlock()
        self.ring = TelemetryRing.create(self.layout, capacity=self.cfg.loop.telemetry_rows)
        # the writer's thread starts once the cycle process exists (it may be forked: no thread yet)
        self.writer = TelemetryWriter(self.ring, self.layout, on_rows=self._on_rows,
                                      flight_rows=int(round(self.cfg.daemon.flight_recorder_s / self.dt)),
                                      flight_dir=self.runs_dir / "flight")
        self._start_cycle()
        self.server = server
        self._register()
        self.server.start()
        threading.Thread(target=self._progress_loop, name="arrowd-progress", daemon=True).start()
        log.info("serving on %s", self.socket_path)
        self.notifier.ready(f"state {self.state}")

    def _warm_up_preparation(self) -> None:
        """The trajectory kernel compiled (or loaded from the cache) before the first run request
        (it took about a second in the first request)."""
        from arrowd.control.jit import configure_cache
        from arrowd.streaming import warm_up

        try:
            configure_cache(self.cfg.loop.numba_cache_dir)
        except RuntimeError:            # numba already set up in this process (tests)
            pass
        log.info("trajectory kernel ready in %.2f s", warm_up(self.model))

    def cycle_start_method(self) -> str:
        """How the cycle process starts: ``fork`` when this process has no other thread yet (the
        daemon's start) and the cycle will not lock its memory, else ``spawn`` (a restart after
        ``reset``, a supervisor inside a test's process, ``loop.lock_memory``).

        Forked, the cycle shares the supervisor's pages of numba, LLVM, numpy and scipy (measured:
        both processes 329 -> 272 MB PSS).  A locking cycle is spawned: it locks each page as it
        first touches it (``arrowd.realtime.lock_all_memory``), and forked, every page it writes
        there (Python writes a reference count on each object it touches) would be copied in its
        first cycles: in the real-time cell that start overran 55 % of its first 650-1150 cycles,
        twice, where the spawned cycle's overran 8-26 % in the same hour."""
        if (threading.active_count() == 1 and not self.cfg.loop.lock_memory
                and "fork" in mp.get_all_start_methods()):
            return "fork"
        return "spawn"

    def _start_cycle(self) -> None:
        import gc

        from arrowd.loop.process import cycle_main

        method = self.cycle_start_method()
        ctx = mp.get_context(method)
        parent, child = ctx.Pipe()
        self._conn = parent
        self._exit_info = None
        common = (self.config_path, self.status_block.name, self.ring.name, child,
                  logging.getLogger().level or logging.INFO)
        if method == "fork":
            # what exists now is shared with the child; frozen, no collection touches (copies) it
            gc.collect()
            gc.freeze()
            # the lock: the same open file, inherited; our end of the pipe: closed in the child
            target, args = _forked_cycle_main, (parent, *common, self.lock.fd)
        else:
            target, args = cycle_main, (*common, InheritedFd(self.lock.fd))
        self._process = ctx.Process(target=target, name="arrowd-cycle", args=args)
        self._process.start()
        child.close()
        log.info("cycle process %d started (%s)", self._process.pid, method)
        if self.writer is not None and not self.writer.started:
            self.writer.start_thread()
        start_s = self.cfg.loop.start_timeout_s          # loop.start_timeout_s: a slow machine needs more
        deadline = time.monotonic() + start_s
        while time.monotonic() < deadline:
            if parent.poll(0.1):
                msg = parent.recv()
                if isinstance(msg, Up):
                    for w in msg.info.get("warnings", []):
                        log.warning("cycle: %s", w)
                    self.lock.note(os.getpid(), msg.info.get("pid", self._process.pid))
                    break
                if isinstance(msg, Exit):
                    tb = msg.info.get("traceback")
                    raise RuntimeError(f"the cycle process failed to start: {msg.info.get('error')}"
                                       + (f"\n{tb}" if tb else ""))
                self._handle_message(msg)
            elif not self._process.is_alive():
                raise RuntimeError(f"the cycle process exited during start-up (code {self._process.exitcode})")
        else:
            raise RuntimeError(f"the cycle process did not start within {start_s:g} s "
                               "(loop.start_timeout_s)")
        self._reader_thread = threading.Thread(target=self._reader, name="arrowd-pipe", daemon=True)
        self._reader_thread.start()
        self._wait_state(lambda s: s not in (S.INIT, S.CONFIGURED), start_s)

    def stop(self) -> None:
        """Controlled stop of motion, drives disabled, cycle process joined, socket removed."""
        if self._stopping.is_set():
            # a second caller (main's finally after the SIGTERM thread began) waits for the first:
            # returning at once let the process exit before the drives were disabled and the
            # socket and shared memory were removed
            self._stopped.wait(SHUTDOWN_TIMEOUT_S + 15)
            return
        self._stopping.set()
        self.notifier.stopping()
        log.info("stopping: ending motion and disabling the drives")
        try:
            if self._process is not None and self._process.is_alive():
                self._send(Shutdown())
                self._process.join(SHUTDOWN_TIMEOUT_S)
                if self._process.is_alive():
                    log.error("the cycle process did not stop in %.0f s; terminating it", SHUTDOWN_TIMEOUT_S)
                    self._process.terminate()
                    self._process.join(5)
            # the cycle's last events (trajectory_done: a recording to write) are handled by the
            # pipe reader; it ends at the exit message or EOF.  Without this join the process
            # could exit while the reader was still writing the run file (it never appeared).
            if self._reader_thread is not None:
                self._reader_thread.join(SHUTDOWN_TIMEOUT_S)
        finally:
            try:
                if self.server is not None:
                    self.server.stop()
                if self.writer is not None:
                    if self.writer.recording:
                        self.writer.stop()
                    self.writer.close()
                    self.ring.close()
                    self.status_block.close(unlink=True)
            finally:
                # last: the cell is free only once the cycle process is gone (it shares the lock)
                if self._process is None or not self._process.is_alive():
                    self.lock.release()
                self._stopped.set()

    def serve_forever(self) -> None:
        """Block until stop() is called (by a signal handler) or the cycle process dies."""
        interval = self.notifier.watchdog_interval_s or 1.0
        last_beat = -1.0
        while not self._stopping.wait(min(interval, 0.5)):
            if self.server is not None and not self.server.running:
                # never expected (every client error is contained), but a deaf daemon must not
                # go on: no estop could reach it and the watchdog would stay happy
                log.critical("the command socket's thread ended (%r): stopping the robot and exiting",
                             self.server.exception)
                self.exit_code = 1
                return
            beat = self.status_block.views["heartbeat"][0]
            if beat != last_beat:
                self.notifier.watchdog()
                last_beat = beat
            if self._process is not None and not self._process.is_alive() and not self._stopping.is_set():
                self._cycle_died()

    # ------------------------------------------------------------------ pipe
    def _send(self, msg) -> None:
        with self._lock:
            self._conn.send(msg)

    def _reader(self) -> None:
        conn = self._conn
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            try:
                self._handle_message(msg)
            except Exception:  # noqa: BLE001 - keep reading
                log.exception("handling %r", type(msg).__name__)
            if isinstance(msg, Exit):
                break

    def _handle_message(self, msg) -> None:
        if isinstance(msg, Reply):
            slot = self._waiting.get(msg.id)
            if slot is not None:
                slot[1] = (msg.ok, msg.result)
                slot[0].set()
        elif isinstance(msg, Event):
            self._on_event(msg.topic, msg.payload)
        elif isinstance(msg, Exit):
            self._exit_info = msg.info
            if "error" in msg.info:
                log.error("cycle process failed: %s\n%s", msg.info["error"], msg.info.get("traceback", ""))

    def _on_event(self, topic: str, payload: dict) -> None:
        if self._streams and self._run_ended(topic, payload):
            self._end_streams()
        if topic == "state":
            with self._state_cv:
                self.state = payload["state"]
                self._state_cv.notify_all()
            self.notifier.status(f"state {self.state}")
            if self.server is not None:
                self.server.notify("state", payload)
            if payload["state"] == S.DISABLED and payload.get("previous") in LATCHED:
                self.fault = None
        elif topic == "fault":
            self.fault = {k: payload.get(k) for k in ("kind", "drive", "message")}
            log.error("FAULT %s (drive %s): %s", payload.get("kind"), payload.get("drive"), payload.get("message"))
            result, flight = self.writer.on_fault(self.fault, payload.get("row_index"))
            if result is not None:
                self.last_record = result.to_json()
                log.info("recording flushed on fault: %s (%d rows)", result.path, result.rows)
            if flight is not None:
                self.last_flight_record = str(flight)
            self._run_record = None
            if self.server is not None:
                self.server.notify("fault", self.fault)
        elif topic == "trajectory_done":
            rec = self._run_record
            if rec is not None and self.writer.recording:
                result = self.writer.stop(until_index=payload.get("row_index"))
                self.last_record = result.to_json()
                self._run_record = None
            if self.server is not None:
                self.server.notify("progress", {"done": True, **payload})
        elif topic == "home_move":
            threading.Thread(target=self._home_move, args=(payload,), name="arrowd-home-move",
                             daemon=True).start()
        elif topic == "homed":
            log.info("homed: offsets %s", np.round(payload["offsets_m"], 7).tolist())
            if self.server is not None:
                self.server.notify("progress", {"homed": True, **payload})

    def _home_move(self, payload: dict) -> None:
        """The last step of homing: the planned move from where the switches left the robot to X0."""
        from arrowd.planner import move_to_plan

        try:
            plan = move_to_plan(payload["pose"], self.model.home_pose, payload["duration_s"], self.dt)
            self._start_stream(plan, {"state": "homing"})
        except Exception as exc:  # noqa: BLE001 - homing must not hang silently
            if self.state != S.HOMING:
                return                          # stopped meanwhile: nothing to finish
            log.error("the move to the home pose failed: %s", exc)
            try:
                self._request("abort_homing", {"message": f"cannot move to the home pose: {exc}"})
            except Exception:  # noqa: BLE001
                log.exception("abort_homing")

    # ------------------------------------------------------------------ trajectories in blocks
    def _check_block(self, block, first_sample: int, hold_before: bool, hold_after: bool) -> None:
        from arrowd.planner import check_limits

        check_limits(self.model, block, self.cfg.safety, self.cfg.control.force_limit_n, first_sample,
                     hold_before=hold_before, hold_after=hold_after, compiled=self.cfg.control.compiled)

    def _prepare_stream(self, plan):
        """A streamer for ``plan`` with its start check done (:mod:`arrowd.streaming`).
        :raises TrajectoryError: refused before anything moved."""
        from arrowd.streaming import TrajectoryStreamer

        tc = self.cfg.trajectory
        streamer = TrajectoryStreamer(self.model, plan, self._check_block,
                                      block_samples=tc.block_samples(self.dt), slots=tc.slots,
                                      start_budget_s=tc.start_budget_s, ahead_margin=tc.ahead_margin,
                                      compiled=self.cfg.control.compiled)
        try:
            streamer.prepare()
        except BaseException:
            streamer.close()
            raise
        return streamer

    def _start_stream(self, plan_or_streamer, params: dict, before_run=None) -> dict:
        """Send the run to the cycle with the ring of ``plan``'s first blocks, then keep filling it
        from a thread until the run ends (:meth:`_end_streams`)."""
        streamer = plan_or_streamer
        if not hasattr(streamer, "ring"):
            streamer = self._prepare_stream(plan_or_streamer)
        ring = streamer.ring
        stop = threading.Event()            # before the run: its end may come before the reply
        with self._lock:
            self._streams.append(stop)
        try:
            result = self._request("run", {"ring": ring.descriptor(), **params})
        except BaseException:
            with self._lock:
                self._streams.remove(stop)
            streamer.close()
            raise
        try:
            ring.shm.unlink()               # the cycle has it mapped: the name is not needed any more
        except FileNotFoundError:
            pass

        def body():
            try:
                streamer.run(stop, self._refused_while_running)
            finally:
                with self._lock:
                    if stop in self._streams:
                        self._streams.remove(stop)
                streamer.ring.close(unlink=False)

        threading.Thread(target=body, name="arrowd-trajectory", daemon=True).start()
        result["prepare"] = streamer.report.to_json()
        return result

    def _refused_while_running(self, exc: TrajectoryError) -> None:
        try:
            self._request("refuse_run", {"message": f"trajectory refused while running: {exc}"})
        except Exception:  # noqa: BLE001 - the block never reaches the ring: the cycle stops anyway
            log.exception("refuse_run")

    @staticmethod
    def _run_ended(topic: str, payload: dict) -> bool:
        """Does this event end the running trajectory (its producer may stop)?"""
        if topic == "trajectory_done":
            return True
        if topic == "state":
            return payload["state"] not in (*BUSY, S.FAULT)
        if topic == "fault":
            try:
                return FaultKind(payload.get("kind")).reaction is FaultReaction.QUICK_STOP
            except ValueError:
                return True
        return False

    def _end_streams(self) -> None:
        with self._lock:
            for stop in self._streams:
                stop.set()

    def _cycle_died(self) -> None:
        info = self._exit_info or {}
        message = info.get("error") or f"the cycle process exited (code {self._process.exitcode})"
        if self.state != S.FAULT or not self.fault or self.fault.get("kind") != FaultKind.CYCLE_PROCESS_DIED:
            self._on_event("fault", {"kind": str(FaultKind.CYCLE_PROCESS_DIED), "drive": None,
                                     "message": message})
            self._on_event("state", {"state": str(S.FAULT), "previous": self.state})

    def _request(self, method: str, params: dict | None = None, timeout: float | None = None):
        if self._process is None or not self._process.is_alive():
            raise FaultActive("the cycle process is not running (see the fault); reset restarts it")
        if timeout is None:
            timeout = self.cfg.loop.reply_timeout_s
        rid = next(self._ids)
        slot = [threading.Event(), None]
        self._waiting[rid] = slot
        try:
            self._send(Request(rid, method, params or {}))
            if not slot[0].wait(timeout):
                raise Failed(f"the cycle did not answer {method!r} within {timeout:.0f} s")
        finally:
            self._waiting.pop(rid, None)
        ok, result = slot[1]
        if ok:
            return result
        code = result.get("code")
        if code == "trajectory":
            raise TrajectoryRefused(result["message"], data=result.get("data"))
        if self.state in LATCHED and code == "refused":
            raise FaultActive(result["message"])
        raise StateRefused(result["message"])

    def _wait_state(self, pred, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        with self._state_cv:
            while not pred(self.state):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._state_cv.wait(left)
            return self.state

    # ------------------------------------------------------------------ telemetry
    def _on_rows(self, rows: np.ndarray, first: int) -> None:
        if self.server is None:
            return
        L = self.layout
        start = (-first) % TELEMETRY_EVERY
        for row in rows[start::TELEMETRY_EVERY]:
            self.server.notify("telemetry", {"t": float(row[L["t"]][0]), "q": row[L["q"]].tolist(),
                                             "qd": row[L["qd"]].tolist(), "f": row[L["f"]].tolist()})

    def _progress_loop(self) -> None:
        while not self._stopping.wait(0.2):
            if self.server is not None and self.state in BUSY:
                snap = self.status_block.snapshot()
                self.server.notify("progress", {"state": self.state, "done": snap["progress_done"],
                                                "total": snap["progress_total"]})

    def _record_path(self, path: str, param: str) -> Path:
        """Where a recording asked for as ``path`` goes: a new file under ``daemon.runs_dir``
        (relative paths are taken from there).  Refused with -32602 naming ``param``: another
        extension, a ``..``, a path or a symlink leading out of runs_dir, an existing file.  Nothing
        is created for a refused path; missing directories under runs_dir are made for a good one."""
        p = Path(path)
        if p.suffix.lower() not in (".csv", ".npz", ".mat"):
            raise InvalidParams(f"parameter {param!r}: {path!r} must end in .csv, .npz or .mat", param)
        if ".." in p.parts:
            raise InvalidParams(f"parameter {param!r}: {path!r}: '..' is not allowed in a record path", param)
        root = self.runs_dir.resolve()
        full = p if p.is_absolute() else self.runs_dir / p
        try:
            rel = full.relative_to(self.runs_dir)
        except ValueError:
            try:
                rel = full.relative_to(root)
            except ValueError:
                raise InvalidParams(f"parameter {param!r}: {path!r} is outside the daemon's runs "
                                    f"directory {root}", param) from None
        target = root / rel
        # every existing component must stay inside runs_dir once symlinks are followed
        if not target.parent.resolve().is_relative_to(root) or \
                (os.path.lexists(target) and os.path.islink(target)):
            raise InvalidParams(f"parameter {param!r}: {path!r} leads out of the daemon's runs "
                                f"directory {root} (a symlink)", param)
        if os.path.lexists(target):
            raise InvalidParams(f"parameter {param!r}: {target} exists (a recording never replaces a file)",
                                param)
        return target

    def _start_recording(self, target: Path, meta: dict, param: str) -> None:
        """Open the recording (its directories under runs_dir first); refusals as RPC errors."""
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            if not target.parent.resolve().is_relative_to(self.runs_dir.resolve()):
                raise InvalidParams(f"parameter {param!r}: {target} leads out of the runs directory", param)
            self.writer.start(target, meta)
        except FileExistsError as exc:
            raise InvalidParams(f"parameter {param!r}: {exc}", param) from None
        except OSError as exc:
            raise Failed(f"cannot record to {target}: {exc.strerror or exc}") from None

    # ------------------------------------------------------------------ RPC methods
    def _register(self) -> None:
        s = self.server
        # status reads shared memory only: answered in the I/O thread, never queued; stop and
        # estop have a pool of their own; every command that moves or powers the robot is logged
        # with the caller's pid, uid and gid
        s.register("status", self.rpc_status, params=(), inline=True, readonly=True)
        s.register("enable", lambda req: self._request("enable"), params=(), audit=True)
        s.register("disable", lambda req: self._request("disable"), params=(), audit=True)
        s.register("home", self.rpc_home, params=("wait",), audit=True)
        s.register("move_to", self.rpc_move_to, params=("pose", "duration", "wait", "record"), audit=True)
        s.register("upload", self.rpc_upload, params=("samples", "upload"), audit=True)
        s.register("run", self.rpc_run, params=("samples", "moves", "upload", "record", "approach", "wait"),
                   audit=True)
        s.register("stop", lambda req: self._request("stop"), params=(), priority=True, audit=True)
        s.register("estop", lambda req: self._request("estop"), params=(), priority=True, audit=True)
        s.register("reset", self.rpc_reset, params=(), audit=True)
        s.register("set_controller", self.rpc_set_controller, params=("name",), audit=True)
        s.register("get_estimates", lambda req: self._request("estimates"), params=(), readonly=True)
        s.register("record", self.rpc_record, params=("action", "path"), audit=True)

    def rpc_status(self, req) -> dict:
        snap = self.status_block.snapshot()
        state = self.state
        progress = None
        if state in BUSY and snap["progress_total"]:
            progress = {"done": int(snap["progress_done"]), "total": int(snap["progress_total"])}
        return {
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
                      "overruns": int(snap["overruns"]), "missed_feedback": int(snap["missed_feedback"]),
                      "compute_us": snap["compute_us"], "latency_us": snap["latency_us"],
                      "pacing": self.cfg.loop.pacing},
            "telemetry_dropped_rows": int(self.ring.lost) if hasattr(self.ring, "lost") else 0,
        }

    def _measured_pose(self, snap: dict) -> list | None:
        """Forward kinematics of the measured joints (the status block's q), from the desired pose
        as the first guess; None before homing (q is then relative to unknown offsets) or when
        the measured joints fit no pose.  Computed here, per status request, not in the cycle
        (about 1 ms; kept for as long as q does not change)."""
        from arrowd.errors import KinematicsError

        if not snap["homed"]:
            return None
        key = tuple(snap["q"])
        cached = getattr(self, "_fk_cache", None)
        if cached is not None and cached[0] == key:    # at rest the encoders do not change: no work
            return cached[1]
        try:
            X = self.model.forward_kinematics(np.asarray(snap["q"]), guess=np.asarray(snap["pose"]))
        except KinematicsError:
            X = None
        pose = X.tolist() if X is not None and np.all(np.isfinite(X)) else None
        self._fk_cache = (key, pose)
        return pose

    def _wait_done(self, busy: str, timeout: float) -> dict:
        state = self._wait_state(lambda st: st != busy, timeout)
        if state == busy:
            raise Failed(f"still {busy} after {timeout:.0f} s")
        if state in LATCHED:
            f = self.fault or {}
            raise Failed(f"{busy} ended in {state}: {f.get('message', 'estop')}", data={"fault": f})
        return self.rpc_status(None)

    def rpc_home(self, req) -> dict:
        wait = req.bool("wait", False)
        if self.state in LATCHED:
            raise FaultActive(f"a fault is latched ({(self.fault or {}).get('message', self.state)}): reset first")
        result = self._request("home")
        self._wait_state(lambda st: st == "homing", 2.0)
        if wait:
            return self._wait_done("homing", self.cfg.homing.timeout_s + 30.0)
        return result

    def _current_pose(self) -> np.ndarray:
        return np.array(self.status_block.snapshot()["pose"])

    def _check_can_move(self) -> None:
        """The cycle's own rule (``arrowd.states.motion_refusal``), checked before any planning."""
        if self.state in LATCHED:
            raise FaultActive(f"a fault is latched ({(self.fault or {}).get('message', self.state)}): reset first")
        why = motion_refusal(self.state, bool(self.status_block.snapshot()["homed"]))
        if why is not None:
            raise StateRefused(why)

    def _submit_plan(self, plan, record: str | None, wait: bool, meta: dict) -> dict:
        try:
            streamer = self._prepare_stream(plan)
        except TrajectoryError as exc:
            raise TrajectoryRefused(str(exc)) from exc
        try:
            rec_path = self._record_path(record, "record") if record else None
            if rec_path is not None:
                # armed before the cycle starts the trajectory, trimmed to its first row below: started
                # after the reply, the writer had already drained (and lost) the first rows
                if self.writer.recording:
                    self.last_record = self.writer.stop().to_json()
                self._start_recording(rec_path, dict(meta, config=self.config_path,
                                                     config_sha256=self.config_sha256, dt=self.dt,
                                                     controller=self.status_block.snapshot()["controller_name"]),
                                      "record")
                self._run_record = {"path": str(rec_path)}
        except BaseException:
            streamer.close()                   # a refused record path leaves no shared block
            raise
        try:
            result = self._start_stream(streamer, {})
        except BaseException:
            if rec_path is not None:
                self._run_record = None
                self.writer.cancel()
            raise
        if rec_path is not None:
            self.writer.keep_from(result.get("row_index"))
            result["record"] = str(rec_path)
        if wait:
            self._wait_state(lambda st: st == "running", 1.0)
            status = self._wait_done("running", plan.n_samples * self.dt * 10 + 60)
            status["record"] = self.last_record if rec_path else None
            return status
        return result

    def rpc_move_to(self, req) -> dict:
        from arrowd.planner import move_to_plan, size_refusal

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
        return self._submit_plan(plan, record, wait, {"method": "move_to", "pose": pose})

    def rpc_upload(self, req) -> dict:
        """Append a chunk of samples to an upload (a new one without ``upload``): see
        :mod:`arrowd.uploads`; ``run {upload: TOKEN}`` runs it."""
        from arrowd import trajfile
        from arrowd.uploads import UploadError

        token = req.str("upload", None)
        try:
            cols = trajfile.params_to_columns(req.raw("samples"), first=self.uploads.count(token))
            token, n = self.uploads.append(token, cols)
        except trajfile.TrajectoryFileError as exc:
            raise InvalidParams(str(exc), "samples") from exc
        except UploadError as exc:
            raise InvalidParams(str(exc), "upload") from exc
        return {"upload": token, "samples": n}

    def rpc_run(self, req) -> dict:
        from arrowd import trajfile
        from arrowd.planner import approach_duration, moves_plan, samples_plan
        from arrowd.uploads import UploadError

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
            if has_m:
                moves = trajfile.params_to_moves(req.raw("moves"))
                trajfile.check_reachable(moves, self.model)   # names the move, not a grid sample
                plan = moves_plan(start, moves.to_moves(), self.dt)
            else:
                if has_u:
                    try:
                        cols = self.uploads.take(req.str("upload"))
                    except UploadError as exc:
                        raise InvalidParams(str(exc), "upload") from exc
                    self._check_size_of({"t": [float(cols["t"][0]), float(cols["t"][-1])]}, "upload")
                    samples = trajfile.columns_to_samples(cols, "upload")
                    del cols                   # (copied into the samples: not kept through the start)
                else:
                    samples = trajfile.params_to_samples(req.raw("samples"))
                trajfile.check_reachable(samples, self.model)  # names the given sample
                T = approach_duration(self.model, start, samples.X[0]) if approach else None
                plan = samples_plan(samples, self.dt, start if approach else None, T)
        except TrajectoryError as exc:
            # index/limit of the given sample or move, so that arrowctl can name the file's line
            data = {k: getattr(exc, k) for k in ("index", "limit") if getattr(exc, k, None) is not None}
            raise TrajectoryRefused(str(exc), data=data or None) from exc
        return self._submit_plan(plan, record, wait, {"method": "run"})

    def _check_size(self, req, name: str) -> None:
        """Refuse (-32602 naming ``name``) a ``run`` whose given samples or planned duration exceed
        ``safety.max_samples`` / ``max_trajectory_s``, before anything is built from it."""
        self._check_size_of(req.raw(name), name)

    def _check_size_of(self, raw, name: str) -> None:
        from arrowd.planner import size_refusal

        why = None
        try:
            if name in ("samples", "upload") and isinstance(raw, dict) and isinstance(raw.get("t"), list):
                t = raw["t"]
                why = size_refusal(self.cfg.safety, samples=len(t))
                if why is None and len(t) >= 2 and all(isinstance(v, (int, float)) for v in (t[0], t[-1])):
                    why = size_refusal(self.cfg.safety, duration_s=float(t[-1]) - float(t[0]))
            elif name == "moves" and isinstance(raw, list):
                why = size_refusal(self.cfg.safety, samples=len(raw), what="moves")
                if why is None:
                    total = sum(float(m.get("duration", 0.0))
                                + float(0.25 if m.get("rest") is None else m["rest"])
                                for m in raw if isinstance(m, dict))
                    why = size_refusal(self.cfg.safety, duration_s=total)
        except (TypeError, ValueError):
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
            self._start_recording(path, {"method": "record", "config": self.config_path,
                                         "config_sha256": self.config_sha256, "dt": self.dt}, "path")
            return {"recording": True, "path": str(path)}
        req.str("path", None)
        if not self.writer.recording:
            raise StateRefused("not recording")
        result = self.writer.stop()
        self.last_record = result.to_json()
        if result.error:
            raise Failed(f"recording {result.path}: {result.error}", data=self.last_record)
        return self.last_record


def _forked_cycle_main(supervisor_end, *args) -> None:
    """The cycle process when forked: what it inherited of the supervisor's and is not its own goes
    first (the supervisor's end of the pipe, else the cycle would never read the pipe's end when
    the supervisor dies; the root logger's handlers, so that ``cycle_main`` installs its own, tagged
    ``arrowd[cycle]``), then ``cycle_main``."""
    from arrowd.loop.process import cycle_main

    supervisor_end.close()
    root = logging.getLogger()
    for handler in root.handlers[:]:
        root.removeHandler(handler)
    cycle_main(*args)
