"""``arrow-sim``: the soft plant as a process of its own."""

from __future__ import annotations

import argparse
import sys

from arrowd import __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="arrow-sim", description="Simulated ARROW with six CiA 402 drives.")
    p.add_argument("--version", action="version", version=f"arrow-sim {__version__}")
    p.add_argument("--config", required=True, metavar="FILE")
    p.add_argument("--channel", default="arrow0")
    p.add_argument("--interface", default="virtual")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from arrowd.config import load_config
    from arrowd.errors import ArrowdError

    try:
        load_config(args.config)
    except ArrowdError as exc:
        print(f"arrow-sim: {exc}", file=sys.stderr)
        return 1
    print("arrow-sim: the simulated drives are not built yet", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
