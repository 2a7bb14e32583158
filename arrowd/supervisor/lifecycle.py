"""The cycle process's lifecycle: start (forked or spawned, up within ``loop.start_timeout_s``),
the controlled stop, the restart after a ``reset``, and the pipe (messages to the cycle, the
reader of its replies and events, the requests waiting for their reply).

The cycle process (``arrowd.loop.process``) owns the buses and runs nothing else; the supervisor
talks to it through the status block, the telemetry ring and this pipe.

A stop may come at any stage of the start (:meth:`CycleLifecycle.request_stop`, from the
daemon's signal handler): a compile in this process is abandoned where it is, any other stage
ends at its next step, and :meth:`CycleLifecycle.stop` then terminates a cycle process that has
not reported up yet (it abandons its own compile or commissioning and closes the hardware).  A
second stop request while stopping shortens the cycle's controlled stop to its quick stop.

Drives powered on late (``buses.boot_wait_s``): the cycle process, waiting on the bus for their
boot-ups, reports the drives it awaits (an ``awaiting_drives`` event); the supervisor then serves
the socket and sends READY=1 with a STATUS naming them, while the start goes on (state
``awaiting_drives``; requests that need the drives are refused until the cycle is up).  The cycle
process keeps the wait's limit; a stop ends the start as at any other stage.
"""

from __future__ import annotations

import gc
import logging
import multiprocessing as mp
import os
import signal
import threading
import time

from arrowd.control.jit import configure_cache
from arrowd.errors import ConfigError
from arrowd.loop.messages import Event, Exit, Reply, Request, Shutdown, Up
from arrowd.loop.process import cycle_main
from arrowd.loop.shared import StatusBlock
from arrowd.server import Failed, FaultActive, StateRefused, TrajectoryRefused
from arrowd.server.lock import InheritedFd, shm_name, sweep_stale_blocks
from arrowd.states import CONTROLLER_NAMES, LATCHED, DaemonState as S, EventTopic as T, ReplyCode
from arrowd.telemetry import TelemetryRing, TelemetryWriter
from arrowd.trajectory.stream import warm_up

log = logging.getLogger("arrowd")

SHUTDOWN_TIMEOUT_S = 30.0
#: how long a cycle process still starting has, once terminated, to close its hardware and exit
#: before it is killed (it abandons a compile at its next Python step)
ABANDON_TIMEOUT_S = 10.0
#: how far each EXTEND_TIMEOUT_USEC moves systemd's start timeout while start-up compiles
EXTEND_S = 30.0


class StartStopped(Exception):
    """A stop was requested (a signal) during the start: the start ends where it is."""


class CycleLifecycle:
    """The supervisor's side of the cycle process (a part of :class:`arrowd.supervisor.Supervisor`:
    events go to :meth:`_on_event`, the server's methods are registered by :meth:`_register`)."""

    status_block: StatusBlock | None = None
    ring: TelemetryRing | None = None
    #: start() is under way; a compile in this process may be abandoned (a signal raises there)
    _starting = False
    _abandonable = False
    _stop_requested = False
    #: the cycle process reported Up (else a stop terminates it)
    _cycle_up = False
    #: a second stop request: the cycle's quick stop, once its controlled stop was asked for
    _quick = False
    _shutdown_sent = False
    #: the drives the cycle process still awaits at start-up (``buses.boot_wait_s``): name, node, bus
    awaiting_drives: tuple[dict, ...] = ()
    _unserved = None                 #: the command socket, until it is served

    def request_stop(self, in_finalizer: bool = False) -> None:
        """A stop signal (called in the main thread, by the daemon's handler).  During the start:
        noted, and raised as :class:`StartStopped` where the start may be abandoned at once (a
        compile here); serving: the controlled stop, in a thread; while stopping already: the
        cycle's quick stop (its second SIGTERM).  ``in_finalizer``: the signal's handler runs
        inside an object's finalizer, where a raise would be lost: the request is only noted, for
        the start's next stage (:meth:`_go_on`)."""
        if self._stop_requested or self._stopping.is_set():
            log.warning("stop requested again while stopping: quick stop")
            self._quick = True
            if self._shutdown_sent:
                self._quicken()
            return
        self._stop_requested = True
        if self._starting:
            if self._abandonable and not in_finalizer:
                raise StartStopped("stopped while compiling")
            return
        threading.Thread(target=self.stop, name="arrowd-stop", daemon=True).start()

    def _quicken(self) -> None:
        """The cycle's second SIGTERM (its first stop request was the Shutdown message)."""
        proc = self._process
        if proc is not None and proc.is_alive():
            os.kill(proc.pid, signal.SIGTERM)

    def _go_on(self, stage: str) -> None:
        """Between two stages of the start: :class:`StartStopped` when a stop was requested."""
        if self._stop_requested:
            raise StartStopped(f"stopped {stage}")

    def start(self) -> None:
        """Lock, socket checked, trajectory kernel, shared memory, the cycle process up, serving;
        :class:`StartStopped` when a stop was requested meanwhile (``stop()`` then cleans up)."""
        self._starting = True
        try:
            self._start_stages()
        finally:
            self._starting = False
        # a request noted after the last stage's check (serving already): nobody else acts on it
        self._go_on("as the start ended")

    def _start_stages(self) -> None:
        log.info("config %s, sha256 %s:\n%s", self.config_path, self.config_sha256,
                 self.config_text)
        # one daemon per cell, decided before anything else exists: a second daemon stops here
        # (CellLocked), before its cycle process could configure (NMT-reset) any drive
        self.lock.acquire()
        log.info("holding %s", self.lock.path)
        # holding the lock, no other daemon of this socket lives: what such a daemon left in
        # shared memory (killed whole, nobody unlinked it) goes before ours exists
        sweep_stale_blocks(self.socket_path)
        server = self._make_server()      # the socket's path and settings, checked before the bus
        self._go_on("before compiling")
        self._warm_up_preparation()
        self._go_on("after compiling")
        self.status_block = StatusBlock(create_as=shm_name(self.socket_path, "status"),
                                        extras=len(self.drive_objects))
        self.ring = TelemetryRing.create(self.layout, capacity=self.cfg.loop.telemetry_rows,
                                         name=shm_name(self.socket_path, "telemetry"))
        # the writer's thread starts once the cycle process exists (it may be forked: no thread yet)
        flight_rows = int(round(self.cfg.daemon.flight_recorder_s / self.dt))
        self.writer = TelemetryWriter(self.ring, self.layout, on_rows=self._on_rows,
                                      flight_rows=flight_rows, flight_dir=self.runs_dir / "flight")
        self._unserved = server
        self._start_cycle()
        self._go_on("after the cycle's start")
        if self.server is None:
            self._serve()
        else:                            # served since the cycle reported drives it awaited
            self.notifier.status(f"state {self.state}")

    def _serve(self) -> None:
        """The live view, the command socket served, READY=1: at the end of the start, or as soon
        as the cycle process reports drives it awaits (a cabinet may be powered hours later)."""
        self._start_live()               # after the fork: the SDK's threads stay out of the cycle
        self.server = self._unserved
        self._register()
        self.server.start()
        threading.Thread(target=self._progress_loop, name="arrowd-progress", daemon=True).start()
        log.info("serving on %s", self.socket_path)
        self.notifier.ready(self._awaiting_text() or f"state {self.state}")

    def _on_awaiting(self, drives: list[dict]) -> None:
        """The cycle process's report of the drives it still awaits at start-up (``[]``: every
        one has booted, commissioning goes on): the state, and systemd's STATUS naming them."""
        self.awaiting_drives = tuple(drives)
        if drives and self.state != S.AWAITING_DRIVES:
            self._on_event(T.STATE, {"state": str(S.AWAITING_DRIVES), "previous": str(self.state)})
        elif not drives and self.state == S.AWAITING_DRIVES:
            self._on_event(T.STATE, {"state": str(S.INIT), "previous": str(S.AWAITING_DRIVES)})
        self.notifier.status(self._awaiting_text() or "every drive has booted: commissioning")

    def _awaiting_names(self) -> str:
        """``q3 (node 3 on bus arrow0), ...``: the drives awaited ("" when none is)."""
        return ", ".join(f"{d['name']} (node {d['node']} on bus {d['bus']})" for d in self.awaiting_drives)

    def _awaiting_text(self) -> str:
        """systemd's STATUS while drives are awaited: ``awaiting drives: q3 (node 3 on bus
        arrow0)``, or "" when none is."""
        return f"awaiting drives: {self._awaiting_names()}" if self.awaiting_drives else ""

    def _start_live(self) -> None:
        """The live channels' publisher when the SDK is installed (an MCAP recording logs them
        too), and the live server with ``live.enabled`` (docs/live.md)."""
        try:
            from arrowd.live.publisher import LiveLogHandler, LivePublisher  # the optional SDK
            from arrowd.live.server import LiveServer
        except ImportError:
            if self.cfg.live.enabled:
                raise ConfigError(f"{self.config_path}: live.enabled: the live view needs the "
                                  "foxglove-sdk package: pip install 'arrowd[live]'") from None
            return
        self.live = LivePublisher(self.model, self.cfg.robot, self.layout, self.dt,
                                  self.cfg.live.rate_hz, self._live_state)
        if self.cfg.live.enabled:
            self.live_server = LiveServer(self.cfg.live, self.config_path)
            self.live.attach(self.live_server.start())
            log.info("live view on %s (Foxglove or Lichtblick: open a connection to it)",
                     self.live_server.address)
        self._live_log = LiveLogHandler(self.live)
        logging.getLogger("arrowd").addHandler(self._live_log)

    def _live_state(self) -> dict:
        """The payload of ``/arrow/state``: read from the status block's words, never the
        snapshot (its percentiles are a status request's work, not every live period's)."""
        views = self.status_block.views
        return {"state": self.state, "controller": CONTROLLER_NAMES[int(views["controller"][0])],
                "homed": bool(views["homed"][0]), "fault": self.fault}

    def _stop_live(self) -> None:
        handler = getattr(self, "_live_log", None)
        if handler is not None:
            logging.getLogger("arrowd").removeHandler(handler)
        if self.live_server is not None:
            self.live_server.stop()

    def _warm_up_preparation(self) -> None:
        """The model's trajectory kernel compiled (or loaded from the cache) before the first run
        request, which would otherwise wait for it."""
        try:
            configure_cache(self.cfg.loop.numba_cache_dir)
        except RuntimeError:            # numba already set up in this process (tests)
            pass
        log.info("compiling the trajectory kernel (or loading it from numba's cache)")
        self.notifier.status("compiling the trajectory kernel")
        self._abandonable = True
        try:
            with self.notifier.extending(EXTEND_S):
                seconds = warm_up(self.model)
        finally:
            self._abandonable = False
        log.info("trajectory kernel ready in %.2f s", seconds)

    def cycle_start_method(self) -> str:
        """How the cycle process starts: ``fork`` when this process has no other thread yet (the
        daemon's start) and the cycle will not lock its memory, else ``spawn`` (a restart after
        ``reset``, a supervisor inside a test's process, ``loop.lock_memory``).

        Forked, the cycle shares the supervisor's pages of numba, LLVM, numpy and scipy.  A
        locking cycle is spawned: it locks each page as it first touches it
        (``arrowd.realtime.lock_all_memory``), and forked, every page it writes there (Python
        writes a reference count on each object it touches) would be copied, and locked, in its
        first cycles, which then overrun."""
        if (threading.active_count() == 1 and not self.cfg.loop.lock_memory
                and "fork" in mp.get_all_start_methods()):
            return "fork"
        return "spawn"

    def _start_cycle(self) -> None:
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
        self._cycle_up = False
        self._process = ctx.Process(target=target, name="arrowd-cycle", args=args)
        self._process.start()
        child.close()
        log.info("cycle process %d started (%s)", self._process.pid, method)
        if self.writer is not None and not self.writer.started:
            self.writer.start_thread()
        start_s = self.cfg.loop.start_timeout_s          # a slow machine needs more
        deadline = time.monotonic() + start_s
        self.notifier.status("starting the cycle process (compiling or loading its kernels)")
        extend_at = beat_at = 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if self.awaiting_drives:     # the cycle process keeps buses.boot_wait_s itself
                deadline = now + start_s
            if self.server is not None and self.notifier.watchdog_interval_s and now >= beat_at:
                self.notifier.watchdog()  # READY=1 went out: systemd's watchdog runs
                beat_at = now + self.notifier.watchdog_interval_s
            if self._starting:
                self._go_on("while the cycle process started")
                if self.server is None and now >= extend_at:  # it may be compiling: systemd waits
                    self.notifier.extend_timeout(EXTEND_S)
                    extend_at = now + EXTEND_S / 3
            if parent.poll(0.1):
                msg = parent.recv()
                if isinstance(msg, Up):
                    self._cycle_up = True
                    for w in msg.info.get("warnings", []):
                        log.warning("cycle: %s", w)
                    self.lock.note(os.getpid(), msg.info.get("pid", self._process.pid))
                    break
                if isinstance(msg, Exit):
                    tb = msg.info.get("traceback")
                    raise RuntimeError(f"the cycle process failed to start: {msg.info.get('error')}"
                                       + (f"\n{tb}" if tb else ""))
                self._handle_message(msg)
                if self.awaiting_drives and self._starting and self.server is None:
                    self._serve()
            elif not self._process.is_alive():
                raise RuntimeError("the cycle process exited during start-up "
                                   f"(code {self._process.exitcode})")
        else:
            raise RuntimeError(f"the cycle process did not start within {start_s:g} s "
                               "(loop.start_timeout_s)")
        self._reader_thread = threading.Thread(target=self._reader, name="arrowd-pipe", daemon=True)
        self._reader_thread.start()
        self._wait_state(lambda s: s not in (S.INIT, S.CONFIGURED) or self._stop_requested, start_s)

    def stop(self) -> None:
        """Controlled stop of motion, drives disabled, cycle process joined, socket removed."""
        if self._stopping.is_set():
            # a second caller (main's finally after the SIGTERM thread began) waits for the first:
            # returning at once let the process exit before the drives were disabled and the
            # socket and shared memory were removed
            self._stopped.wait(SHUTDOWN_TIMEOUT_S + 15)
            return
        self._stopping.set()
        self._stop_requested = True
        self.notifier.stopping()
        log.info("stopping: ending motion and disabling the drives")
        try:
            proc = self._process
            if proc is not None and proc.is_alive() and not self._cycle_up:
                # still starting (compiling, commissioning): SIGTERM abandons that start
                log.info("the cycle process %d is still starting: ending its start", proc.pid)
                proc.terminate()
                proc.join(ABANDON_TIMEOUT_S)
                if proc.is_alive():
                    log.error("the cycle process did not end its start in %.0f s; killing it",
                              ABANDON_TIMEOUT_S)
                    proc.kill()
                    proc.join(5)
            elif proc is not None and proc.is_alive():
                self._send(Shutdown())
                self._shutdown_sent = True
                if self._quick:                 # asked for while this thread began the stop
                    self._quicken()
                proc.join(SHUTDOWN_TIMEOUT_S)
                if proc.is_alive():
                    log.error("the cycle process did not stop in %.0f s; terminating it",
                              SHUTDOWN_TIMEOUT_S)
                    proc.terminate()
                    proc.join(5)
            # the cycle's last events (trajectory_done: a recording to write) are handled by the
            # pipe reader; it ends at the exit message or EOF.  Without this join the process
            # could exit while the reader was still writing the run file (it never appeared).
            if self._reader_thread is not None:
                self._reader_thread.join(SHUTDOWN_TIMEOUT_S)
        finally:
            try:
                if self.server is not None:
                    self.server.stop()
                self._stop_live()
                if self.writer is not None:
                    if self.writer.recording:
                        self.writer.stop()
                    self.writer.close()
                if self.ring is not None:
                    self.ring.close()
                if self.status_block is not None:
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
                log.critical("the command socket's thread ended (%r): stopping the robot and "
                             "exiting", self.server.exception)
                self.exit_code = 1
                return
            beat = self.status_block.views["heartbeat"][0]
            if beat != last_beat:
                self.notifier.watchdog()
                last_beat = beat
            gone = self._process is not None and not self._process.is_alive()
            if gone and not self._stopping.is_set():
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
        elif isinstance(msg, Event) and msg.topic == T.AWAITING_DRIVES:
            self._on_awaiting(msg.payload["drives"])
        elif isinstance(msg, Event):
            self._on_event(msg.topic, msg.payload)
        elif isinstance(msg, Exit):
            self._exit_info = msg.info
            if "error" in msg.info:
                log.error("cycle process failed: %s\n%s", msg.info["error"],
                          msg.info.get("traceback", ""))

    def _request(self, method: str, params: dict | None = None, timeout: float | None = None):
        if self._starting and not self._cycle_up:      # served early: drives still awaited
            awaiting = self._awaiting_names()
            raise StateRefused("the drives are not all up yet: "
                               + (f"awaiting {awaiting}" if awaiting else "commissioning them"))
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
        if code == ReplyCode.TRAJECTORY:
            raise TrajectoryRefused(result["message"], data=result.get("data"))
        if self.state in LATCHED and code == ReplyCode.REFUSED:
            raise FaultActive(result["message"])
        raise StateRefused(result["message"])

    def _wait_state(self, pred, timeout: float) -> S:
        """Until ``pred(state)`` or ``timeout``; in slices, so that a predicate on something other
        than the state (a stop requested by a signal, whose handler notifies nobody) is seen."""
        deadline = time.monotonic() + timeout
        with self._state_cv:
            while not pred(self.state):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._state_cv.wait(min(left, 0.2))
            return self.state


def _forked_cycle_main(supervisor_end, *args) -> None:
    """The cycle process when forked: what it inherited of the supervisor's and is not its own goes
    first (the supervisor's end of the pipe, else the cycle would never read the pipe's end when
    the supervisor dies; the root logger's handlers, so that ``cycle_main`` installs its own, tagged
    ``arrowd[cycle]``), then ``cycle_main``."""
    supervisor_end.close()
    root = logging.getLogger()
    for handler in root.handlers[:]:
        root.removeHandler(handler)
    cycle_main(*args)
