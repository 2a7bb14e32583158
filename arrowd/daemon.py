"""``arrowd``: the controller daemon's entry point (foreground, logs to stderr, systemd style).

This module imports only the standard library and arrowd's light modules at its top: numpy,
numba and the rest (the configuration, the supervisor, commissioning with ``canopen``) are
imported by the command that needs them, after ``OPENBLAS_NUM_THREADS`` is set (a BLAS worker
thread costs the cycle latency) and after :func:`arrowd.heap.give_freed_memory_back` (before any
thread), and so that ``--version`` and ``--print-config`` answer at once.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from multiprocessing import resource_tracker

from arrowd import __version__
from arrowd.errors import ArrowdError
from arrowd.heap import give_freed_memory_back
from arrowd.logsetup import configure_logging
from arrowd.plugins import soft_plant_builder
from arrowd.realtime import keep_off_cpus
from arrowd.rtcheck.report import warn_unready
from arrowd.signalsafe import in_finalizer


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="arrowd", description="ARROW real-time controller daemon "
                                "(extended L1 adaptive control over CANopen CiA 402).")
    p.add_argument("--version", action="version", version=f"arrowd {__version__}")
    p.add_argument("--config", metavar="FILE", help="configuration file (YAML; required but for --print-config)")
    p.add_argument("--check", action="store_true",
                   help="validate the configuration, print the model at the home pose and each "
                        "bus's load, and exit (non-zero when a bus cannot carry the cycle)")
    p.add_argument("--rt-check", action="store_true",
                   help="report whether this machine is ready for the configuration's real-time cycle "
                        "(kernel, CPUs, idle states, limits, CAN interfaces, service) and exit "
                        "(non-zero when a check fails; docs/cell-pc.md)")
    p.add_argument("--precompile", action="store_true",
                   help="compile every kernel the configuration needs into numba's cache "
                        "(loop.numba_cache_dir) and exit, so that a start loads them (non-zero "
                        "naming the kernel that fails; default config: the shipped arrow.yaml)")
    p.add_argument("--socket", metavar="PATH", help="command socket path (overrides the config)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--print-config", nargs="?", const="", metavar="NAME",
                   help="write the shipped configuration NAME (e.g. arrow.yaml) to stdout, to start a "
                        "cell's own; without NAME list the shipped ones")
    p.add_argument("--dump-drives", metavar="DIR",
                   help="boot the drives of --config, read every readable object of each and write one "
                        "DCF per drive into DIR, then exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", title="commands (without one: run the daemon)")
    lt = sub.add_parser("latency-test", help="the cycle's pacer and settings with an empty cycle: "
                        "wake-up latency, overruns and the margin left (docs/cell-pc.md)",
                        description="Run the daemon's pacer at the configuration's rate with an "
                        "empty cycle, under the cycle process's settings, beside a reference thread "
                        "without them; print the wake-up latency and the margin left in the cycle's "
                        "budget (the period minus the cycle's measured work).")
    lt.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                    help="configuration whose loop section to test (default: the shipped arrow.yaml)")
    lt.add_argument("--seconds", type=float, default=20.0, help="how long (default 20)")
    lt.add_argument("--json", metavar="FILE", help="write the figures to FILE")
    lt.add_argument("--cycle-cost", metavar="FILE",
                    help="the cycle's work from this bench/cycle_cost.py --json file")
    lt.add_argument("--work-us", type=float, metavar="US", help="the cycle's work (p99, us) as given")
    sc = sub.add_parser("scan", help="list every node that answers on a bus (NMT state, device type, "
                        "identity, name, modes), matched against the configured drives (docs/real-cell.md)",
                        description="Scan a bus with canopen's scanner and SDO (nothing is written to "
                        "any node); with --config, match each node against the configured drives.")
    sc.add_argument("--bus", metavar="NAME", help="a SocketCAN interface (can0), or with --config the "
                    "configured bus of that name (default: every configured bus)")
    sc.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                    help="the configuration whose buses to scan (its soft plant answers when configured)")
    sc.add_argument("--write-config", metavar="FILE",
                    help="write a drives: section for the CiA 402 nodes found (identity filled in) to FILE")
    sc.add_argument("--wait", type=float, default=0.3, metavar="S",
                    help="seconds to gather answers (windows of it, until one brings no new node) and "
                         "per SDO reply (default 0.3)")
    return p


def _config_or_shipped(path: str | None):
    """The configuration at ``path``, or the shipped arrow.yaml (``--rt-check``, ``latency-test``)."""
    from arrowd import shipped
    from arrowd.config import load_config  # numpy: heavy (see the module's text)

    return load_config(path if path is not None else shipped.path("arrow.yaml"))


def rt_check(config_path: str | None) -> int:
    from arrowd.rtcheck.report import rt_check_main

    try:
        cfg = _config_or_shipped(config_path)
    except ArrowdError as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    return rt_check_main(cfg)


def latency_test(args) -> int:
    from arrowd.rtcheck.latency import latency_test_main

    if args.seconds <= 0:
        print("arrowd: latency-test: --seconds must be above 0", file=sys.stderr)
        return 2
    try:
        cfg = _config_or_shipped(args.config)
        return latency_test_main(cfg, args.seconds, args.json, args.cycle_cost, args.work_us)
    except (ArrowdError, ValueError) as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1


def check(config_path: str) -> int:
    # numpy, the model and the bus budget: heavy (see the module's text)
    from arrowd.config import load_config
    from arrowd.config.bus import bus_load_report, extra_columns_line, network_settings
    from arrowd.model import model_from_robot_config
    from arrowd.report import model_summary

    try:
        cfg = load_config(config_path)
        model = model_from_robot_config(cfg.robot)
        if cfg.loop.soft_plant != "none":   # a configured soft plant some installed package provides
            soft_plant_builder(cfg)
        if cfg.buses is not None or cfg.drives is not None:   # the daemon's own validation of its drives
            network_settings(cfg)
    except ArrowdError as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    print(f"{config_path}: configuration valid")
    print(model_summary(model))
    if (columns := extra_columns_line(cfg)) is not None:     # the drives' extra TPDO objects
        print(columns)
    try:
        text, rc = bus_load_report(cfg)
    except ArrowdError as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    print(text, file=sys.stderr if rc else sys.stdout)
    return rc


class StoppedEarly(Exception):
    """A stop signal while the configuration was read: nothing to undo yet."""


class StopSignals:
    """The handler of SIGTERM, SIGINT and SIGHUP: before the supervisor exists (reading the
    configuration, importing numpy and numba) :class:`StoppedEarly`; then the supervisor's
    ``request_stop`` (a start abandoned, the controlled stop, or, the second time, the quick stop).
    Handlers run in the main thread, between two of its Python steps."""

    def __init__(self, log: logging.Logger):
        self.log = log
        self.supervisor = None
        self.early = False               #: a stop noted before the supervisor existed

    def __call__(self, signum, frame) -> None:
        self.log.info("%s received", signal.Signals(signum).name)
        if self.supervisor is None:
            self.early = True
            if not in_finalizer(frame):  # raised there it would be printed and lost
                raise StoppedEarly("stopped while reading the configuration")
            return
        self.supervisor.request_stop(in_finalizer(frame))


def _start_resource_tracker_ignoring_sighup() -> None:
    """multiprocessing's resource tracker (it unlinks the shared memory of a process that dies)
    ignores SIGINT and SIGTERM but not SIGHUP: sent to the process group, SIGHUP killed it and
    the shared memory's clean-up failed.  Started here with SIGHUP ignored, which it inherits."""
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        resource_tracker.ensure_running()
    finally:
        signal.signal(signal.SIGHUP, old)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.print_config is not None:
        from arrowd.commissioning import print_config  # canopen: heavy

        return print_config(args.print_config)
    if args.command == "latency-test":
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        return latency_test(args)
    if args.command == "scan":
        from arrowd.scan import scan_main  # canopen: heavy

        return scan_main(args.bus, getattr(args, "config", None), args.write_config, args.wait)
    if args.rt_check:
        return rt_check(args.config)
    if args.precompile:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        from arrowd import shipped
        from arrowd.precompile import precompile_main  # numpy, numba: after the environment

        return precompile_main(args.config or str(shipped.path("arrow.yaml")))
    if args.config is None:
        parser.error("the following arguments are required: --config")
    if args.check:
        return check(args.config)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    give_freed_memory_back()              # before any thread: see arrowd.heap
    configure_logging(getattr(logging, args.log_level))
    if args.dump_drives is not None:
        from arrowd.commissioning import dump_drives_main  # canopen: heavy

        return dump_drives_main(args.config, args.dump_drives)
    log = logging.getLogger("arrowd")
    # SIGHUP (the terminal or the session going away, or sent to the whole process group) is a
    # controlled stop like SIGTERM: there is no configuration reload, and a cell expects the robot
    # stopped and the drives disabled rather than a daemon killed mid-motion.  The handlers are in
    # place before the configuration is read: a stop at any stage of the start ends the daemon
    # (StopSignals), exit 0.
    signals = StopSignals(log)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signals)
    try:
        # numpy, numba: after the environment (the module's text)
        from arrowd.supervisor import Supervisor
        from arrowd.supervisor.lifecycle import StartStopped

        sup = Supervisor(args.config, args.socket)
        if signals.early:                # noted inside a finalizer: not raised there
            raise StoppedEarly("stopped while reading the configuration")
        signals.supervisor = sup
    except StoppedEarly:
        log.info("stopped")
        return 0
    except ArrowdError as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    if sup.cfg.loop.pacing == "realtime":  # one WARNING per problem of this machine (docs/cell-pc.md)
        warn_unready(sup.cfg)
    _start_resource_tracker_ignoring_sighup()
    try:
        sup.start()
    except StartStopped as exc:
        log.info("%s: the start-up ends here", exc)
        sup.stop()
        log.info("stopped")
        return 0
    except (ArrowdError, RuntimeError, OSError) as exc:
        log.error("start-up failed: %s", exc)
        sup.stop()
        log.info("stopped: the start-up cannot go on")
        return 1
    if sup.cfg.loop.pacing == "realtime":  # the supervisor's threads leave the cycle's CPUs to it
        keep_off_cpus(list(sup.cfg.loop.cpus))
    try:
        sup.serve_forever()
    finally:
        sup.stop()
    log.info("stopped")
    return sup.exit_code


if __name__ == "__main__":
    sys.exit(main())
