"""``arrowctl``: the command-line client of arrowd.

``arrowctl [--socket PATH] [--json] COMMAND ...``; exit codes: 0 success, 1 refused or failed (the
daemon's reason on stderr), 2 usage error, 3 the daemon cannot be reached.

Commands that move (``home``, ``move``, ``run``) wait until the motion is over by polling
``status`` (the daemon's state leaves ``homing``/``running``), with a progress bar when stdout is a
terminal; ``--no-wait`` returns once the daemon accepted the command.  Ctrl-C while waiting sends
``stop``.  Only ``run`` and ``report`` import numpy (their modules are imported when they are
called), so the other commands start fast.

The parts: ``parser`` (the command line), ``output`` (what is printed, the exit codes), ``calls``
(a call to the daemon, a motion followed to its end), ``commands`` (the daemon's commands),
``run`` and ``report``.
"""

from __future__ import annotations

import sys

from arrowd.cli.calls import CommandFailed, UsageError, connect
from arrowd.cli.commands import (
    cmd_controller,
    cmd_home,
    cmd_move,
    cmd_record,
    cmd_simple,
    cmd_status,
    cmd_watch,
)
from arrowd.cli.output import EXIT_FAILED, EXIT_UNREACHABLE, EXIT_USAGE, print_json
from arrowd.cli.parser import build_parser
from arrowd.server.client import Unreachable


def _cmd_run(client, args) -> int:
    from arrowd.cli.run import cmd_run  # arrowctl starts without numpy: run.py only for a run

    return cmd_run(client, args)


COMMANDS = {
    "status": cmd_status, "enable": cmd_simple, "disable": cmd_simple, "stop": cmd_simple,
    "estop": cmd_simple, "reset": cmd_simple, "estimates": cmd_simple, "home": cmd_home,
    "move": cmd_move, "run": _cmd_run, "controller": cmd_controller, "record": cmd_record,
    "watch": cmd_watch,
}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "report":
            # arrowctl starts without numpy: report.py (numpy, the model) only for a report
            from arrowd.cli.report import cmd_report

            return cmd_report(args)
        if args.command == "export":
            from arrowd.cli.export import cmd_export  # numpy, the model, rosbags: only for export

            return cmd_export(args)
        try:
            client = connect(args)
        except Unreachable as exc:
            print(f"arrowctl: {exc}", file=sys.stderr)
            return EXIT_UNREACHABLE
        try:
            return COMMANDS[args.command](client, args)
        except Unreachable as exc:
            print(f"arrowctl: {exc}", file=sys.stderr)
            return EXIT_UNREACHABLE
        finally:
            client.close()
    except UsageError as exc:
        parser.print_usage(sys.stderr)
        print(f"arrowctl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CommandFailed as exc:
        if args.json and exc.error:
            print_json({"error": exc.error})
        print(f"arrowctl: {args.command}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except BrokenPipeError:
        return EXIT_FAILED
