"""The cycle process: owns the buses (and, for the soft plant, the simulated robot) and runs the
cycle under its pacer.  It talks to the supervisor only through shared memory (status block,
telemetry ring, trajectories) and one pipe of small messages, polled every ``command_every`` cycles.

The messages are the dataclasses of ``arrowd.loop.messages``.  At its top this module imports the
standard library and light modules only: a spawned cycle process starts here, and numpy and the
cycle are imported by :func:`cycle_main` once ``OPENBLAS_NUM_THREADS`` is set (a BLAS worker thread
costs the cycle latency) and numba's cache directory is configured (``arrowd.control.jit``: before
any kernel module is imported).
"""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import signal
import traceback

from arrowd.errors import ArrowdError
from arrowd.logsetup import configure_logging
from arrowd.loop.messages import Event, Exit, Reply, Request, Shutdown, Up
from arrowd.signalsafe import in_finalizer
from arrowd.states import BUSY, EventTopic, ReferenceMode

log = logging.getLogger("arrowd.cycle")

#: simulated seconds (cycles / rate) a stop may take before the drives are quick-stopped anyway
STOP_LIMIT_S = 20.0
#: once the reference is at rest, the drives hold until every joint is slower than this...
SETTLE_SPEED_M_S = 2e-4
#: ...or this long (s of cycles), then they are disabled
SETTLE_LIMIT_S = 0.5


class SupervisorGone(Exception):
    """The pipe to the supervisor closed, or this process was re-parented: nobody supervises it."""


class StartAbandoned(Exception):
    """SIGTERM before the cycle runs (compiling, building the hardware, commissioning the
    drives): the start-up is given up where it is, the hardware closed, the drives disabled."""


class StopSignals:
    """What SIGTERM asks of the cycle process, by when it comes.

    Before the cycle runs (``starting``) the first SIGTERM abandons the start-up at once
    (:class:`StartAbandoned`, raised in the main thread where the handler runs: a compile or a
    drive's configuration does not go on to its end).  Once it runs, the first SIGTERM (or the
    supervisor's ``Shutdown``) is the controlled stop, and a second shortens it to the quick stop.
    """

    def __init__(self) -> None:
        self.starting = True
        self.requested = False
        self.quick = False
        self._abandon = False              #: noted in a finalizer, for :meth:`go_on` to raise

    def __call__(self, signum=None, frame=None) -> None:
        if self.starting:
            self.starting = False          # a second SIGTERM during the clean-up does not raise
            self.requested = True
            if in_finalizer(frame):        # raised there it would be printed and lost
                self._abandon = True
                return
            raise StartAbandoned("SIGTERM during start-up")
        if self.requested:
            self.quick = True
        self.requested = True

    def go_on(self) -> None:
        """Between two stages of the start: :class:`StartAbandoned` for a SIGTERM whose handler
        ran inside a finalizer (:func:`arrowd.signalsafe.in_finalizer`)."""
        if self._abandon:
            self._abandon = False
            raise StartAbandoned("SIGTERM during start-up")


def _at_rest(cycle) -> bool:
    """Nothing moves the reference: holding, or no reference at all; and no homing or run."""
    return cycle.reference.mode in (ReferenceMode.HOLD, ReferenceMode.NONE) and cycle.state not in BUSY


#: the cycle process's name (``/proc/PID/comm``, what ps and top show), however it was started
PROCESS_NAME = "arrowd-cycle"


def _name_process(name: str) -> None:
    """prctl(PR_SET_NAME): this process's name as ps, top and /proc/PID/comm show it (a forked
    cycle would otherwise look like its supervisor)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(15, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass                      # not Linux: the name is cosmetic


def build_hardware(cfg, model):
    """The Hardware the configuration names: CANopen drives, with the soft plant in this process
    when ``loop.soft_plant: in_process``."""
    from arrowd.canopen_hw import CanopenHardware  # numpy, canopen: heavy (the module's text)

    return CanopenHardware.from_config(cfg, model)


def _compile(cfg) -> float:
    """Compile (or load from numba's cache) every kernel the cycle and an in-process plant use,
    before the drives are brought up: nothing compiles inside a cycle.  Returns the seconds taken."""
    from arrowd.control.jit import (  # numpy (the package): the module's text
        configure_cache,
        warm_up,
    )

    configure_cache(cfg.loop.numba_cache_dir)
    seconds = warm_up()
    log.info("numba kernels ready in %.2f s", seconds)
    return seconds


def cycle_main(config_path: str, status_name: str, ring_name: str, conn, log_level: int = logging.INFO,
               lock_fd: int | None = None) -> None:
    """The cycle process.  ``lock_fd``: the supervisor's cell lock (``arrowd.server.lock``), the
    same open file, held here until this process exits (so no second daemon starts while this one
    still stops the robot after its supervisor died).

    Stopping: SIGTERM or a ``Shutdown`` message is a controlled stop (a run or homing decelerates
    along its path, a fault's stop completes), the drives hold until the robot is still
    (SETTLE_SPEED_M_S, at most SETTLE_LIMIT_S) and then they are disabled; SIGINT and SIGHUP
    are ignored (the supervisor decides: it gets them too when they go to the process group).  A
    supervisor that dies (the pipe closes, or this process is re-parented) is noticed at the next
    poll and treated the same way: controlled stop, drives disabled, exit; no orphan cycles on.
    A stop that takes longer than STOP_LIMIT_S of cycles quick-stops the drives, and so does a
    second SIGTERM during the stop.  SIGTERM before the cycle runs abandons the start-up
    (:class:`StopSignals`): the compile left unfinished, the hardware closed, exit."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    _name_process(PROCESS_NAME)
    configure_logging(log_level, "arrowd[cycle]")
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # the supervisor decides how to stop
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    parent = os.getppid()
    stop = StopSignals()
    signal.signal(signal.SIGTERM, stop)
    cycle = hw = None
    try:
        # numpy and the cycle, after the environment above (the module's text)
        from arrowd.config import load_config, load_model
        from arrowd.hardware import DriveRequest
        from arrowd.loop.cycle import Cycle
        from arrowd.loop.pacing import make_pacer
        from arrowd.loop.shared import StatusBlock
        from arrowd.realtime import apply_realtime_settings, freeze_gc
        from arrowd.telemetry import TelemetryRing
        from arrowd.trajectory.ring import RingTrajectory
        from drivers.settings import extra_columns

        cfg = load_config(config_path)
        warm_s = _compile(cfg)
        stop.go_on()
        model = load_model(cfg)
        logging.getLogger("canopen").setLevel(logging.WARNING)
        status = StatusBlock(name=status_name, extras=len(extra_columns(cfg.drives.drives)) if cfg.drives else 0)
        ring = TelemetryRing.attach(ring_name, producer=True)
        hw = build_hardware(cfg, model)
        stop.go_on()
        # drives powered on late: the supervisor serves the socket meanwhile and lists them
        hw.on_awaiting_drives = lambda drives: conn.send(Event(EventTopic.AWAITING_DRIVES, {"drives": drives}))
        cycle = Cycle(cfg, model, hw, status=status, telemetry=ring)
        cycle.plan_home_move_in_cycle = False        # the supervisor plans it: no stall in the cycle
        lc = cfg.loop
        warnings = []
        if lc.pacing == "realtime":       # before the drives start: they watch our heartbeat from then on
            warnings = apply_realtime_settings(lc.priority, list(lc.cpus), lc.lock_memory, lc.idle_latency_us)
        pacer = make_pacer(lc.pacing, lc.period_s, lc.spin_s)
        freeze_gc()
        stop.go_on()
        cycle.open()
        stop.go_on()
        stop.starting = False            # from here SIGTERM is the controlled stop
        conn.send(Up({"pid": os.getpid(), "warnings": warnings, "pacing": lc.pacing,
                      "warm_up_s": warm_s}))
        gc_every = int(10.0 * lc.rate_hz)       # at most one collection per 10 s of cycles
        next_gc = gc_every
        shms = {}
        shm_of_request = {}
        refused = set()
        pending_ids = {}
        every = lc.command_every
        shutting_down = False
        orphan = False
        stop_by = 0
        settle_by = None
        pacer.start()
        overran = False
        while True:
            latency = pacer.wait()
            cycle.step(latency, overran)
            overran = pacer.finish()
            if cycle.cycles % every:
                continue
            if not orphan:
                try:
                    if os.getppid() != parent:
                        raise SupervisorGone(f"re-parented to pid {os.getppid()}")
                    _exchange(conn, cycle, stop, shms, shm_of_request, refused, pending_ids,
                              RingTrajectory, Request, Reply, Shutdown)
                except SupervisorGone as exc:
                    orphan = stop.requested = True
                    log.error("the supervisor is gone (%s): stopping the robot (state %s, "
                              "reference %s, max joint speed %.4f m/s), then disabling the drives",
                              exc, cycle.state, cycle.reference.mode, float(abs(cycle.qdot).max()))
            if shms:
                _release_finished(cycle, shms, refused)
            if cycle.cycles >= next_gc and cycle.hw.request is not DriveRequest.ENABLED:
                # the collector is off in the cycle; with the drives off a pause costs nothing,
                # so reclaim reference cycles here (never while the drives carry the robot)
                gc.collect()
                next_gc = cycle.cycles + gc_every
            if stop.requested and not shutting_down:
                shutting_down = True
                stop_by = cycle.cycles + int(STOP_LIMIT_S * lc.rate_hz)
                cycle.submit("stop")
            if shutting_down:
                if _at_rest(cycle):
                    if settle_by is None:
                        settle_by = cycle.cycles + int(SETTLE_LIMIT_S * lc.rate_hz)
                    if float(abs(cycle.qdot).max()) < SETTLE_SPEED_M_S or cycle.cycles >= settle_by:
                        break
                if stop.quick:
                    log.warning("a second SIGTERM while stopping: quick stop")
                    cycle.hw.quick_stop()
                    break
                if cycle.cycles >= stop_by:
                    log.error("the stop did not come to rest within %.0f s: quick stop", STOP_LIMIT_S)
                    cycle.hw.quick_stop()
                    break
        log.info("disabling the drives at cycle %d: state %s, reference %s, max joint speed %.6f m/s%s",
                 cycle.cycles, cycle.state, cycle.reference.mode, float(abs(cycle.qdot).max()),
                 " (no supervisor)" if orphan else "")
        if not orphan:
            try:
                conn.send(Exit({"cycles": cycle.cycles, "state": str(cycle.state)}))
            except OSError:
                pass
    except StartAbandoned as exc:
        log.info("start-up abandoned (%s): closing the hardware", exc)
        try:
            conn.send(Exit({"abandoned": str(exc)}))
        except OSError:
            pass
    except Exception as exc:  # noqa: BLE001 - reported to the supervisor, then the drives go off
        from drivers.errors import CanopenError  # canopen: heavy (the module's text)

        expected = isinstance(exc, (ArrowdError, CanopenError))
        if expected:            # a bus that cannot open, a drive that does not boot: one clear line
            log.error("%s", exc)
        else:
            log.exception("cycle process failed")
        try:
            conn.send(Exit({"error": str(exc) if expected else f"{type(exc).__name__}: {exc}",
                            "traceback": "" if expected else traceback.format_exc()}))
        except Exception:  # noqa: BLE001
            pass
    finally:
        stop.starting = False
        if cycle is not None:
            cycle.shutdown()              # the drives disabled, the hardware closed
        elif hw is not None:
            hw.close()                    # built, no cycle yet: no drive was enabled


def _exchange(conn, cycle, stop, shms, shm_of_request, refused, pending_ids, RingTrajectory,
              Request, Reply, Shutdown) -> None:
    """The pipe's turn: take the supervisor's messages, send the cycle's events and replies.
    :raises SupervisorGone: the pipe is closed (EOF, or a send that finds nobody)."""
    try:
        while conn.poll():
            msg = conn.recv()
            if isinstance(msg, Shutdown):
                stop.requested = True
            elif isinstance(msg, Request):
                rid, method, params = msg.id, msg.method, msg.params
                if method == "run" and "ring" in params:
                    desc = params.pop("ring")
                    traj = RingTrajectory.attach(desc)
                    shms[desc["shm"]] = [traj, traj, False]
                    shm_of_request[rid] = desc["shm"]
                    params["trajectory"] = traj
                    del traj
                local = cycle.submit(method, **params)
                pending_ids[local] = rid
        # events first: the state a request entered (e.g. running) reaches the supervisor
        # before the reply, so a client that asks for status after the reply sees it
        while cycle.events:
            conn.send(cycle.events.popleft())
        while cycle.replies:
            r = cycle.replies.popleft()
            rid = pending_ids.pop(r.id, None)
            name = shm_of_request.pop(rid, None)
            if name is not None and not r.ok:
                refused.add(name)
            elif name is not None and name in shms:
                shms[name][2] = True          # started: release once the cycle moves on
            conn.send(Reply(rid, r.ok, r.result))
    except (EOFError, BrokenPipeError, ConnectionResetError) as exc:
        raise SupervisorGone(f"its pipe closed: {type(exc).__name__}") from None


def _release_finished(cycle, shms: dict, refused: set) -> None:
    """Unmap trajectory rings the cycle is done with.

    ``shms``: name -> [ring, trajectory, seen]; a ring is released once the cycle has run its
    trajectory (``seen``) and moved on, or its run request was refused.  Closing a block while a
    view into it is alive would leave dangling arrays (a crash), so the trajectory reference is
    dropped first and nothing else in the cycle keeps one.
    """
    for name in list(shms):
        entry = shms[name]
        if entry[1] is not None and entry[1] is cycle.reference.traj:
            entry[2] = True
            continue
        if not (entry[2] or name in refused):
            continue
        refused.discard(name)
        entry[1] = None
        try:
            entry[0].close()
        except BufferError:      # a view is still alive somewhere: try again later
            continue
        del shms[name]
