"""The optional ``plant`` section: the software plant's unmodelled effects (docs/PAPER.md, "What the
software plant must add") and the faults it injects.

The section is the soft plant's, so it is parsed here: ``arrowd.config.load_config`` calls
:func:`parse_plant` through the entry point this package registers (``arrowd.config_section``:
``plant``, :mod:`arrowd.plugins`), so its errors name file, line and key path as every section's do.

Every effect has an ``enabled`` switch; the defaults are docs/PAPER.md's table.  ``PlantConfig()`` without
arguments is the default plant (used when the section is absent).  Units in the key names.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arrowd.config.reader import Section


@dataclass(frozen=True)
class PlantConfig:
    seed: int = 1                                #: seeds the encoder noise and the random offsets
    initial_pose: np.ndarray | None = None       #: (4,) start pose; None: the robot's home pose X0
    substeps: int = 1                            #: RK4 steps per plant step (halving test: 2)
    # friction per rail, on each carriage
    viscous_enabled: bool = True
    viscous_n_s_per_m: float = 20.0
    coulomb_enabled: bool = True
    coulomb_force_n: float = 5.0
    coulomb_smoothing_m_s: float = 1.0e-3        #: F_c tanh(qdot / smoothing)
    # linear-motor force ripple: amplitude sin(2 pi q / period)
    ripple_enabled: bool = True
    ripple_amplitude_n: float = 2.0
    ripple_period_m: float = 0.024
    # current loop: first-order lag of the force behind the (quantised) command
    lag_enabled: bool = True
    lag_time_constant_s: float = 2.0e-4
    # force command quantisation: one drive unit = rated_force_n / 1000 (per mille of rated force)
    quantisation_enabled: bool = True
    rated_force_n: float = 200.0
    # encoder
    encoder_quantisation_enabled: bool = True
    encoder_resolution_m: float = 1.0e-7
    encoder_noise_counts: float = 0.0            #: std of Gaussian noise in counts, before quantising
    encoder_offsets_m: np.ndarray | None = None  #: (6,) given offsets; None: seeded random
    encoder_offset_range_m: float = 0.03         #: random offsets are uniform in +-range
    # home switches: the machine's robot.home_switch_m (docs/CONVENTIONS.md); only a model without that value
    # falls back to q_i(X0) + offset + step * i
    home_switch_offset_m: float = 0.010
    home_switch_step_m: float = 0.002
    # holding brakes of disabled drives: spring-damper toward the engage position, saturated
    brake_force_n: float = 300.0
    brake_stiffness_n_per_m: float = 1.0e6
    brake_damping_n_s_per_m: float = 5.0e3
    # payload step on the platform (0 kg: none)
    payload_kg: float = 0.0
    payload_at_s: float = 0.0
    # arrow-sim --realtime: its CPU affinity (empty: leave alone) and SCHED_FIFO priority (0: leave alone)
    realtime_cpus: tuple[int, ...] = ()
    realtime_priority: int = 0
    #: keep those CPUs from halting while idle: a SCHED_IDLE process spinning on each
    #: (``arrowd.realtime.start_idle_pollers``; a virtual machine's halted vCPU wakes late)
    realtime_idle_poll: bool = False
    #: faults injected by the soft plant (``sim_plant.faults``), in the order of their time
    faults: tuple["PlantFault", ...] = ()

    @property
    def force_quantum_n(self) -> float:
        return self.rated_force_n / 1000.0


#: the fault kinds of ``plant.faults`` and the extra keys each takes (docs/CANOPEN.md, "Fault injection")
FAULT_KINDS: dict[str, tuple[str, ...]] = {
    "emcy": ("code",),                 # the drive faults and sends its EMCY (code default 0x1000)
    "heartbeat_stop": (),              # the drive's heartbeat stops (its PDOs go on)
    "tpdo_drop": ("count", "rate"),    # the next `count` SYNCs unanswered, or each with probability `rate`
    "position_freeze": (),             # the position in the TPDO stays at its value at `at`
    "encoder_jump": ("metres",),       # the position jumps by `metres` (a miscount)
    "sdo_silent": ("count",),          # SDO requests go unanswered (after its first `count` answers)
    "bus_off": (),                     # every frame of the drive's bus lost, both ways
    "blocked": ("force_n",),           # the carriage jams where it is (a stop up to force_n, default 1e5 N)
    "payload": ("kg",),                # a mass added to the platform (no drive)
    "home_switch_dead": (),            # the drive's home switch never rises
    "reboot": (),                      # the drive resets itself (a power glitch): boot-up, PRE-OPERATIONAL, defaults
    "powered_off": ("until_file",),    # the drive is off (silent) until the file exists, then boots
}


@dataclass(frozen=True)
class PlantFault:
    """One injected fault: at plant time ``at_s`` (s after the first SYNC), on drive ``drive``
    (1-based; 0 for ``payload``), of ``kind`` with its extra values."""

    at_s: float
    drive: int
    kind: str
    code: int = 0x1000
    count: int = 0
    rate: float = 0.0
    metres: float = 0.0
    force_n: float = 1.0e5
    kg: float = 0.0
    until_file: str | None = None     #: powered_off: the drive powers on once this file exists


def parse_fault(sec: Section, n_drives: int = 6) -> PlantFault:
    """One entry of ``plant.faults`` (``{at, drive, kind, ...}``), every key checked."""
    kind = sec.str("kind", choices=FAULT_KINDS)
    at = sec.float("at", minval=0.0)
    if kind == "payload":
        drive = sec.int("drive", 0, minval=0, maxval=n_drives)
    else:
        drive = sec.int("drive", minval=1, maxval=n_drives)
    kw: dict = {}
    extra = FAULT_KINDS[kind]
    for key in sec.keys():
        if key not in ("kind", "at", "drive") and key not in extra:
            raise sec.error(key, f"not a key of kind {kind!r} (it takes "
                                 f"{', '.join(('at', 'drive') + extra)})")
    if kind == "emcy":
        kw["code"] = sec.int("code", 0x1000, minval=0x1000, maxval=0xFFFF)
    elif kind == "tpdo_drop":
        if sec.has("count") == sec.has("rate"):
            raise sec.error(None, "tpdo_drop takes exactly one of 'count' and 'rate'")
        if sec.has("count"):
            kw["count"] = sec.int("count", minval=1)
        else:
            kw["rate"] = sec.float("rate", above=0.0, maxval=1.0)
    elif kind == "sdo_silent" and sec.has("count"):
        kw["count"] = sec.int("count", minval=1)
    elif kind == "encoder_jump":
        kw["metres"] = sec.float("metres", minval=-1.0, maxval=1.0)
        if kw["metres"] == 0.0:
            raise sec.error("metres", "must not be 0")
    elif kind == "blocked":
        kw["force_n"] = sec.float("force_n", 1.0e5, above=0.0)
    elif kind == "payload":
        kw["kg"] = sec.float("kg", above=0.0)
    elif kind == "powered_off":
        kw["until_file"] = sec.str("until_file", None)
    sec.check_unused()
    return PlantFault(at_s=at, drive=drive, kind=kind, **kw)


def parse_plant(sec: Section) -> PlantConfig:
    """Parse the ``plant`` section; every key is optional and defaults to docs/PAPER.md's table."""
    d = PlantConfig()
    kw: dict = {}
    kw["seed"] = sec.int("seed", d.seed, minval=0)
    if sec.has("initial_pose") and sec.raw("initial_pose") is not None:
        kw["initial_pose"] = sec.vector("initial_pose", 4)
    else:
        sec.raw("initial_pose", None)
    kw["substeps"] = sec.int("substeps", d.substeps, minval=1, maxval=64)

    s = sec.section("viscous_friction", None)
    kw["viscous_enabled"] = s.bool("enabled", True)
    kw["viscous_n_s_per_m"] = s.float("n_s_per_m", d.viscous_n_s_per_m, minval=0.0)
    s.check_unused()
    s = sec.section("coulomb_friction", None)
    kw["coulomb_enabled"] = s.bool("enabled", True)
    kw["coulomb_force_n"] = s.float("force_n", d.coulomb_force_n, minval=0.0)
    kw["coulomb_smoothing_m_s"] = s.float("smoothing_m_s", d.coulomb_smoothing_m_s, above=0.0)
    s.check_unused()
    s = sec.section("force_ripple", None)
    kw["ripple_enabled"] = s.bool("enabled", True)
    kw["ripple_amplitude_n"] = s.float("amplitude_n", d.ripple_amplitude_n, minval=0.0)
    kw["ripple_period_m"] = s.float("period_m", d.ripple_period_m, above=0.0)
    s.check_unused()
    s = sec.section("current_loop", None)
    kw["lag_enabled"] = s.bool("enabled", True)
    kw["lag_time_constant_s"] = s.float("time_constant_s", d.lag_time_constant_s, above=0.0)
    s.check_unused()
    s = sec.section("force_quantisation", None)
    kw["quantisation_enabled"] = s.bool("enabled", True)
    kw["rated_force_n"] = s.float("rated_force_n", d.rated_force_n, above=0.0)
    s.check_unused()
    s = sec.section("encoder", None)
    kw["encoder_quantisation_enabled"] = s.bool("quantisation", True)
    kw["encoder_resolution_m"] = s.float("resolution_m", d.encoder_resolution_m, above=0.0)
    kw["encoder_noise_counts"] = s.float("noise_counts", d.encoder_noise_counts, minval=0.0)
    offsets = s.raw("offsets_m", "random")
    if offsets == "random":
        pass
    elif offsets == "zero":
        kw["encoder_offsets_m"] = np.zeros(6)
    elif isinstance(offsets, list):
        kw["encoder_offsets_m"] = s.vector("offsets_m", 6)
    else:
        raise s.error("offsets_m", f"expected 'random', 'zero' or a list of 6 numbers, got {offsets!r}")
    kw["encoder_offset_range_m"] = s.float("offset_range_m", d.encoder_offset_range_m, minval=0.0)
    s.check_unused()
    s = sec.section("brake", None)
    kw["brake_force_n"] = s.float("force_n", d.brake_force_n, above=0.0)
    kw["brake_stiffness_n_per_m"] = s.float("stiffness_n_per_m", d.brake_stiffness_n_per_m, above=0.0)
    kw["brake_damping_n_s_per_m"] = s.float("damping_n_s_per_m", d.brake_damping_n_s_per_m, minval=0.0)
    s.check_unused()
    s = sec.section("payload", None)
    kw["payload_kg"] = s.float("mass_kg", d.payload_kg, minval=0.0)
    kw["payload_at_s"] = s.float("at_s", d.payload_at_s, minval=0.0)
    s.check_unused()
    s = sec.section("realtime", None)
    cpus = s.raw("cpus", [])
    if not isinstance(cpus, list) or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0
                                             for c in cpus):
        raise s.error("cpus", f"expected a list of CPU numbers, got {cpus!r}")
    kw["realtime_cpus"] = tuple(cpus)
    kw["realtime_priority"] = s.int("priority", d.realtime_priority, minval=0, maxval=99)
    kw["realtime_idle_poll"] = s.bool("idle_poll", d.realtime_idle_poll)
    if kw["realtime_idle_poll"] and not kw["realtime_cpus"]:
        raise s.error("idle_poll", "needs the CPUs to poll: give plant.realtime.cpus")
    s.check_unused()
    faults = [parse_fault(f) for f in sec.sections("faults", [])]
    kw["faults"] = tuple(sorted(faults, key=lambda f: f.at_s))
    sec.check_unused()
    return PlantConfig(**kw)
