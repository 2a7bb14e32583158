"""arrowctl's command line: every command, argument and option, and their help."""

from __future__ import annotations

import argparse
import os

from arrowd import __version__
from arrowd.server import DEFAULT_SOCKET
from arrowd.states import CONTROLLER_NAMES


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="arrowctl", description="Client for the arrowd command socket.",
        epilog="exit codes: 0 success, 1 refused or failed, 2 usage error, 3 daemon unreachable")
    p.add_argument("--version", action="version", version=f"arrowctl {__version__}")
    p.add_argument("--socket", metavar="PATH",
                   default=os.environ.get("ARROWD_SOCKET", DEFAULT_SOCKET),
                   help=f"command socket (default: $ARROWD_SOCKET or {DEFAULT_SOCKET})")
    p.add_argument("--json", action="store_true", help="print replies as JSON")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for each reply (default 10)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    sub.add_parser("status", help="state, pose, fault and cycle figures")
    for name, text in (("enable", "enable the drives"), ("disable", "disable the drives"),
                       ("stop", "end the running motion with a smooth stop"),
                       ("estop", "quick-stop everything now"), ("reset", "clear a latched fault"),
                       ("estimates", "the controller's current estimates")):
        sub.add_parser(name, help=text)
    h = sub.add_parser("home", help="home the six carriages together")
    _wait_args(h)
    m = sub.add_parser("move", help="a planned move to a pose")
    for axis, unit in (("x", "m"), ("y", "m"), ("z", "m"), ("theta_deg", "deg")):
        m.add_argument(axis, type=float, metavar=axis.upper(), help=unit)
    m.add_argument("--duration", type=float, metavar="S", help="move time (default: the daemon's)")
    _wait_args(m)
    r = sub.add_parser("run", help="run a trajectory file (.csv samples or .yaml moves)")
    r.add_argument("file", metavar="FILE")
    r.add_argument("--approach", action="store_true",
                   help="prepend a planned move from the current pose to the first sample")
    r.add_argument("--record", metavar="OUT", help="record the run to OUT (.csv, .npz, .mat or .mcap)")
    r.add_argument("--config", metavar="FILE", default=os.environ.get("ARROWD_CONFIG"),
                   help="check every sample against this robot before sending "
                        "(default: $ARROWD_CONFIG; the daemon checks again anyway)")
    _wait_args(r)
    c = sub.add_parser("controller", help="choose the controller (not while running)")
    c.add_argument("name", choices=CONTROLLER_NAMES)
    rec = sub.add_parser("record", help="start or stop recording telemetry")
    rec.add_argument("action", choices=("start", "stop"))
    rec.add_argument("path", nargs="?", metavar="OUT",
                     help="file for start (.csv, .npz, .mat or .mcap), under the daemon's runs_dir")
    w = sub.add_parser("watch", help="a live view of the status")
    w.add_argument("--interval", type=float, default=0.5, metavar="S")
    w.add_argument("--count", type=int, default=0, metavar="N", help="stop after N refreshes")
    rp = sub.add_parser("report", help="RMS tracking errors of a recorded run (eqs. 25-28)")
    rp.add_argument("run_file", metavar="RUN_FILE")
    rp.add_argument("--config", metavar="FILE",
                    help="robot configuration (default: the one the run names, else the shipped arrow.yaml)")
    rp.add_argument("--plot", metavar="DIR", help="write PNG plots here (needs matplotlib)")
    ex = sub.add_parser("export", help="a recorded run as a ROS 2 bag (rosbag2, MCAP storage)")
    ex.add_argument("run_file", metavar="RUN_FILE", help="a run file (.npz, .csv, .mat, .mcap)")
    ex.add_argument("--ros2", metavar="DIR", required=True,
                    help="write the bag here (a new directory): /joint_states and /tf")
    ex.add_argument("--rate", type=float, default=100.0, metavar="HZ",
                    help="messages per second on each topic (default 100)")
    ex.add_argument("--config", metavar="FILE",
                    help="robot configuration (default: the one the run names, else the shipped arrow.yaml)")
    return p


def _wait_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-wait", action="store_true", help="return once the daemon accepted it")
