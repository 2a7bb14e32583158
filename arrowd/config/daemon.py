"""The daemon's sections: ``loop`` (the cycle), ``safety`` (limits and reactions), ``homing`` and
``daemon`` (socket, files)."""

from __future__ import annotations

from dataclasses import dataclass

from arrowd.config.reader import Section


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float
    pacing: str                  #: "realtime" or "lockstep"
    spin_s: float                #: spin this long before each deadline (real time)
    priority: int                #: SCHED_FIFO priority, 0 = leave the policy alone
    cpus: tuple[int, ...]        #: CPU affinity of the cycle process; empty = leave alone
    lock_memory: bool            #: mlockall, each page locked when first touched (arrowd.realtime.lock_all_memory)
    idle_latency_us: int | None  #: /dev/cpu_dma_latency request while the cycle runs; None: leave alone
    soft_plant: str              #: "in_process": the simulated robot runs inside the cycle process
    telemetry_rows: int          #: ring rows (cycles) between the cycle and the writer (16384: 3.3 s at 5 kHz, drained every 10 ms)
    status_every: int            #: cycles between updates of the shared status block
    command_every: int           #: cycles between polls of the command pipe
    feedback_timeout_s: float    #: how long a cycle waits for TPDOs not in yet (the SYNC went out a period ago)
    numba_cache_dir: str | None = None  #: where numba keeps compiled kernels; None: beside the sources
    #: lockstep with the plant in its own process: the cycle waits for the plant's TPDOs, this long
    #: at most (an upper bound for a stuck plant, never a deadline a slow machine can miss)
    lockstep_timeout_s: float = 10.0
    start_timeout_s: float = 60.0       #: the cycle process's start-up (imports, kernels, drives' boot)
    reply_timeout_s: float = 5.0        #: the cycle's answer to a request from the supervisor

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def feedback_wait_s(self) -> float:
        """How long a cycle waits for TPDOs not in yet: ``feedback_timeout_us`` against the clock,
        ``lockstep_timeout_ms`` in lockstep with the plant in another process (in lockstep the
        answer to the SYNC is what the cycle waits for, however long it takes)."""
        if self.pacing == "lockstep" and self.soft_plant == "none":
            return self.lockstep_timeout_s
        return self.feedback_timeout_s


@dataclass(frozen=True)
class SafetyConfig:
    following_error_m: float             #: window at rest
    following_error_per_speed_s: float   #: added window per m/s of desired speed (LinuxCNC style)
    saturation_time_s: float             #: force saturation sustained this long is a fault
    feedback_missing_cycles: int         #: this many cycles in a row without a TPDO is a fault
    overrun_limit: int                   #: this many overruns ...
    overrun_window_cycles: int           #: ... within this many cycles is a fault
    max_joint_speed_m_s: float
    max_joint_accel_m_s2: float
    stop_decel_m_s2: float               #: controlled stop: deceleration of the reference
    start_tolerance_m: float             #: a trajectory's first sample must be this close to the pose
    max_trajectory_s: float = 3600.0     #: longest trajectory (prepared in blocks: memory does not grow)
    max_samples: int = 1_000_000         #: most samples a `run` or an `upload` may give (~104 B each)
    #: a joint reading the others contradict by more than this (the normalized redundancy residual
    #: of arrowd.safety) is an inconsistent encoder
    encoder_residual_m: float = 5e-5
    #: ... for this many cycles in a row: a frozen or slipped encoder stays inconsistent, a single
    #: TPDO that answered the SYNC before (late by a period: CANopen PDOs carry no SYNC counter
    #: here) does not
    encoder_residual_cycles: int = 3


@dataclass(frozen=True)
class HomingConfig:
    search_speed_m_s: float
    latch_speed_m_s: float
    backoff_m: float
    #: a cap on the search's travel past its first switch edge, within which every other switch
    #: must change; unset: none (where the robot's geometry puts the edges bounds it, docs/real-cell.md)
    max_travel_m: float | None
    timeout_s: float
    accel_m_s2: float
    #: duration of the planned move to X0 after homing, and the shortest one of a homed robot's move
    #: to X0 before its search
    home_move_s: float
    #: speed of the clear phase, the search and the moves between the latch pass's edges (at least
    #: the search speed)
    approach_speed_m_s: float = 0.05
    #: a cap on the clear's or the search's travel to its first switch edge; unset: none (the
    #: workspace, the rail travel and the robot's geometry bound it, docs/real-cell.md)
    range_m: float | None = None
    #: average joint speed of a homed robot's planned move to X0 before its search (the largest
    #: carriage travel over it gives the move's duration, at least ``home_move_s``)
    pre_search_speed_m_s: float = 0.1


@dataclass(frozen=True)
class DaemonConfig:
    socket: str
    runs_dir: str
    socket_mode: int
    socket_group: str | None = None      #: the socket file's group (name or gid); None: the daemon's
    readonly_group: str | None = None    #: members may call status, subscribe, get_estimates only
    max_clients: int = 256               #: connections served at once (past it: status/stop/estop only)
    max_line_bytes: int = 1 << 20        #: longest request line (a longer one gets -32600)
    flight_recorder_s: float = 3.0       #: telemetry kept for a fault (runs_dir/flight/), s; 0: off


def parse_loop(sec: Section) -> LoopConfig:
    cpus = sec.raw("cpus", [])
    if not isinstance(cpus, list) or not all(isinstance(c, int) and c >= 0 for c in cpus):
        raise sec.error("cpus", f"expected a list of CPU numbers, got {cpus!r}")
    cfg = LoopConfig(
        rate_hz=sec.float("rate_hz", 5000.0, minval=100.0, maxval=20000.0),
        pacing=sec.str("pacing", "realtime", choices=("realtime", "lockstep")),
        spin_s=sec.float("spin_us", 80.0, minval=0.0) * 1e-6,
        priority=sec.int("priority", 80, minval=0, maxval=99),
        cpus=tuple(cpus),
        lock_memory=sec.bool("lock_memory", True),
        idle_latency_us=sec.int("idle_latency_us", None, minval=0),
        soft_plant=sec.str("soft_plant", "none", choices=("none", "in_process")),
        telemetry_rows=sec.int("telemetry_rows", 1 << 14, minval=1024, maxval=1 << 24),
        status_every=sec.int("status_every", 25, minval=1),
        command_every=sec.int("command_every", 5, minval=1),
        feedback_timeout_s=sec.float("feedback_timeout_us", 50.0, above=0.0) * 1e-6,
        numba_cache_dir=sec.str("numba_cache_dir", None),
        lockstep_timeout_s=sec.float("lockstep_timeout_ms", 10000.0, above=0.0) * 1e-3,
        start_timeout_s=sec.float("start_timeout_s", 60.0, above=0.0),
        reply_timeout_s=sec.float("reply_timeout_s", 5.0, above=0.0),
    )
    # the supervisor hears of a request, and sees the status, only this often: a command must
    # reach the cycle within 50 ms (estop, stop), the status within 100 ms
    for key, every, limit_s in (("command_every", cfg.command_every, 0.05),
                                ("status_every", cfg.status_every, 0.1)):
        if every / cfg.rate_hz > limit_s:
            raise sec.error(key, f"{every} cycles at {cfg.rate_hz:g} Hz are {every / cfg.rate_hz * 1e3:.4g} ms; "
                                 f"at most {limit_s * 1e3:.0f} ms ({int(limit_s * cfg.rate_hz)} cycles)")
    sec.check_unused()
    return cfg


def parse_safety(sec: Section) -> SafetyConfig:
    cfg = SafetyConfig(
        following_error_m=sec.float("following_error_m", 0.002, above=0.0),
        following_error_per_speed_s=sec.float("following_error_per_speed_s", 0.005, minval=0.0),
        saturation_time_s=sec.float("saturation_time_s", 0.05, above=0.0),
        feedback_missing_cycles=sec.int("feedback_missing_cycles", 5, minval=1),
        overrun_limit=sec.int("overrun_limit", 250, minval=1),
        overrun_window_cycles=sec.int("overrun_window_cycles", 5000, minval=1),
        max_joint_speed_m_s=sec.float("max_joint_speed_m_s", 2.0, above=0.0),
        max_joint_accel_m_s2=sec.float("max_joint_accel_m_s2", 40.0, above=0.0),
        stop_decel_m_s2=sec.float("stop_decel_m_s2", 4.0, above=0.0),
        start_tolerance_m=sec.float("start_tolerance_m", 0.001, above=0.0),
        max_trajectory_s=sec.float("max_trajectory_s", 3600.0, above=0.0, maxval=7 * 86400.0),
        max_samples=sec.int("max_samples", 1_000_000, minval=2, maxval=10_000_000),
        encoder_residual_m=sec.float("encoder_residual_m", 5e-5, above=0.0),
        encoder_residual_cycles=sec.int("encoder_residual_cycles", 3, minval=1),
    )
    sec.check_unused()
    return cfg


def parse_homing(sec: Section) -> HomingConfig:
    cfg = HomingConfig(
        search_speed_m_s=sec.float("search_speed_m_s", 0.005, above=0.0),
        latch_speed_m_s=sec.float("latch_speed_m_s", 0.0004, above=0.0),
        backoff_m=sec.float("backoff_m", 0.0004, above=0.0),
        max_travel_m=sec.float("max_travel_m", None, above=0.0),
        timeout_s=sec.float("timeout_s", 60.0, above=0.0),
        accel_m_s2=sec.float("accel_m_s2", 0.5, above=0.0),
        home_move_s=sec.float("home_move_s", 1.0, above=0.0),
        approach_speed_m_s=sec.float("approach_speed_m_s", HomingConfig.approach_speed_m_s, above=0.0),
        range_m=sec.float("range_m", None, above=0.0),
        pre_search_speed_m_s=sec.float("pre_search_speed_m_s", HomingConfig.pre_search_speed_m_s, above=0.0),
    )
    if cfg.latch_speed_m_s > cfg.search_speed_m_s:
        raise sec.error("latch_speed_m_s", f"must not exceed search_speed_m_s ({cfg.search_speed_m_s})")
    if cfg.approach_speed_m_s < cfg.search_speed_m_s:
        raise sec.error("approach_speed_m_s", f"must not be below search_speed_m_s ({cfg.search_speed_m_s})")
    if cfg.range_m is not None and cfg.max_travel_m is not None and cfg.range_m < cfg.max_travel_m:
        raise sec.error("range_m", f"must not be below max_travel_m ({cfg.max_travel_m})")
    sec.check_unused()
    return cfg


def parse_daemon(sec: Section) -> DaemonConfig:
    mode = sec.str("socket_mode", "0660")
    try:
        mode_int = int(mode, 8)
    except ValueError:
        raise sec.error("socket_mode", f"expected an octal mode such as '0660', got {mode!r}") from None
    if not 0 <= mode_int <= 0o777 or mode.strip().startswith(("-", "+")):
        raise sec.error("socket_mode", f"expected permission bits from '0000' to '0777', got {mode!r}")
    if mode_int & 0o002:
        raise sec.error("socket_mode", f"{mode!r} lets every user on the machine command the robot; "
                                       "the socket may never be world-writable (e.g. '0660': owner and group)")
    if not mode_int & 0o600 == 0o600:
        raise sec.error("socket_mode", f"{mode!r} does not let the daemon's own user read and write it "
                                       "(needs 0600 at least)")
    groups = {}
    for key in ("socket_group", "readonly_group"):
        value = sec.raw(key, None)
        if value is not None and not (isinstance(value, str) and value) and not (
                isinstance(value, int) and not isinstance(value, bool) and value >= 0):
            raise sec.error(key, f"expected a group name or number, got {value!r}")
        groups[key] = None if value is None else str(value)
    cfg = DaemonConfig(socket=sec.str("socket", "/run/arrowd/arrowd.sock"),
                       runs_dir=sec.str("runs_dir", "/var/lib/arrowd/runs"), socket_mode=mode_int,
                       max_clients=sec.int("max_clients", 256, minval=1, maxval=10000),
                       max_line_bytes=sec.int("max_line_bytes", 1 << 20, minval=1024),
                       flight_recorder_s=sec.float("flight_recorder_s", 3.0, minval=0.0, maxval=600.0),
                       **groups)
    sec.check_unused()
    return cfg
