"""arrowctl's commands that talk to the daemon, but for ``run`` (``arrowd.cli.run``): one function
each, ``cmd_NAME(client, args) -> exit code``."""

from __future__ import annotations

import json
import math
import sys
import time
from typing import Any

from arrowd.cli.calls import UsageError, call, finish_motion
from arrowd.cli.output import EXIT_OK, emit, format_status, one_line, summary

#: extra reply time for motion calls, in case a daemon answers only when the motion is over
HOMING_ALLOWANCE_S = 300.0
MOVE_ALLOWANCE_S = 30.0


def cmd_simple(client, args) -> int:
    method = {"estimates": "get_estimates"}.get(args.command, args.command)
    result = call(client, method)
    if args.json:
        return emit(args, result)
    if args.command == "estimates" and isinstance(result, dict):
        for k, v in result.items():
            vals = (" ".join(f"{x:.6g}" if isinstance(x, (int, float)) else str(x) for x in v)
                    if isinstance(v, list) else str(v))
            print(f"{k:<12} {vals}")
        return EXIT_OK
    print(f"{args.command}: {summary(result)}")
    return EXIT_OK


def cmd_status(client, args) -> int:
    st = call(client, "status")
    if args.json:
        return emit(args, st)
    print(format_status(st))
    return EXIT_OK


def cmd_home(client, args) -> int:
    result = call(client, "home", timeout=args.timeout + HOMING_ALLOWANCE_S)
    return finish_motion(client, args, "home", result, need_homed=True)


def cmd_move(client, args) -> int:
    params: dict[str, Any] = {"pose": [args.x, args.y, args.z, math.radians(args.theta_deg)]}
    if args.duration is not None:
        params["duration"] = args.duration
    result = call(client, "move_to", params,
                  timeout=args.timeout + 2 * (args.duration or MOVE_ALLOWANCE_S))
    return finish_motion(client, args, "move", result)


def cmd_controller(client, args) -> int:
    result = call(client, "set_controller", {"name": args.name})
    return emit(args, result, f"controller: {args.name}")


def cmd_record(client, args) -> int:
    params: dict[str, Any] = {"action": args.action}
    if args.action == "start":
        if not args.path:
            raise UsageError("record start needs a file: arrowctl record start OUT.csv")
        params["path"] = args.path        # a name under the daemon's runs_dir (or a path inside it)
    result = call(client, "record", params)
    return emit(args, result, f"record {args.action}: {summary(result)}")


def cmd_watch(client, args) -> int:
    tty = sys.stdout.isatty() and not args.json
    n = 0
    try:
        while True:
            st = call(client, "status")
            if args.json:
                print(json.dumps(st, sort_keys=True), flush=True)
            elif tty:
                sys.stdout.write("\x1b[H\x1b[2J" + time.strftime("%H:%M:%S  arrowd ")
                                 + args.socket + "\n\n" + format_status(st) + "\n")
                sys.stdout.flush()
            else:
                print(time.strftime("%H:%M:%S ") + one_line(st), flush=True)
            n += 1
            if args.count and n >= args.count:
                return EXIT_OK
            time.sleep(args.interval)
    except KeyboardInterrupt:
        return EXIT_OK
