"""arrowctl's calls to the daemon: one call, its error reply as :class:`CommandFailed`, and a motion
followed to its end.

Commands that move (``home``, ``move``, ``run``) wait until the motion is over by polling
``status`` (the daemon's state leaves ``homing``/``running``), with a progress bar when stdout is a
terminal; ``--no-wait`` returns once the daemon accepted the command.  Ctrl-C while waiting sends
``stop``.
"""

from __future__ import annotations

import sys
import time
from typing import Any

from arrowd.cli.output import EXIT_OK, Progress, emit, print_json
from arrowd.server.client import Client
from arrowd.server.errors import RpcError

#: daemon states during which a motion command is still in progress
WAIT_STATES = ("homing", "running")
POLL_S = 0.1


class CommandFailed(Exception):
    """A command refused or failed; the message goes to stderr, exit code 1."""

    def __init__(self, message: str, error: dict | None = None):
        super().__init__(message)
        self.error = error


class UsageError(Exception):
    """A command line argparse could not refuse; the usage goes to stderr, exit code 2."""


def connect(args) -> Client:
    return Client(args.socket, timeout=args.timeout)


def call(client, method: str, params: dict | None = None, timeout: float | None = None) -> Any:
    return reply(client, None, method, params, timeout)


def reply(client, rid: int | None, method: str, params: dict | str | None = None,
          timeout: float | None = None) -> Any:
    """The reply to request ``rid`` sent before (``client.send``), or with ``rid`` None to
    ``method`` called now; an error reply as :class:`CommandFailed`."""
    try:
        if rid is None:
            return client.call(method, params or {}, timeout=timeout)
        return client.reply(rid, method, timeout=timeout)
    except RpcError as exc:
        raise CommandFailed(exc.message, {"code": exc.code, "message": exc.message,
                                          "data": exc.data}) from None


def wait(client, args, label: str) -> dict:
    """Poll status until the state leaves homing/running; return the last status."""
    bar = Progress(label, sys.stdout.isatty() and not args.json)
    try:
        while True:
            st = call(client, "status")
            bar.update(st)
            if st.get("state") not in WAIT_STATES:
                return st
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        bar.done()
        print("arrowctl: interrupted, stopping the motion", file=sys.stderr)
        try:
            call(client, "stop")
        except CommandFailed as exc:
            print(f"arrowctl: stop: {exc}", file=sys.stderr)
        raise CommandFailed(f"{label} interrupted") from None
    finally:
        bar.done()


def finish_motion(client, args, label: str, result: Any, need_homed: bool = False, after=None) -> int:
    if args.no_wait:
        return emit(args, result, f"{label}: accepted")
    st = wait(client, args, label)
    if after is not None:
        after(st)                         # what the end of the motion left (a recording) first
    fault = st.get("fault")
    ok = st.get("state") == "ready" and not fault and (st.get("homed", True) or not need_homed)
    if not ok:
        reason = (f"{fault.get('kind', 'fault')}: {fault.get('message', '')}" if fault
                  else f"ended in state {st.get('state')!r}")
        if args.json:
            print_json({"result": result, "status": st})
        raise CommandFailed(f"{label} failed: {reason}")
    if args.json:
        print_json({"result": result, "status": st})
    else:
        print(f"{label}: done ({st.get('state')})")
    return EXIT_OK
