"""``arrowctl``: the command-line client of arrowd."""

from __future__ import annotations

import argparse
import sys

from arrowd import __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="arrowctl", description="Client for the arrowd command socket.")
    p.add_argument("--version", action="version", version=f"arrowctl {__version__}")
    p.add_argument("--socket", metavar="PATH", default="/run/arrowd/arrowd.sock")
    p.add_argument("--json", action="store_true", help="print raw JSON replies")
    p.add_argument("command", nargs="?", help="status, enable, disable, home, move, run, ...")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command is None:
        build_parser().print_usage(sys.stderr)
        return 2
    print(f"arrowctl: cannot reach arrowd at {args.socket}", file=sys.stderr)
    return 3


if __name__ == "__main__":
    sys.exit(main())
