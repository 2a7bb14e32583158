"""``arrowd``: the controller daemon's entry point."""

from __future__ import annotations

import argparse
import sys

from arrowd import __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="arrowd", description="ARROW real-time controller daemon "
                                "(extended L1 adaptive control over CANopen CiA 402).")
    p.add_argument("--version", action="version", version=f"arrowd {__version__}")
    p.add_argument("--config", required=True, metavar="FILE", help="configuration file (YAML)")
    p.add_argument("--check", action="store_true",
                   help="validate the configuration, print the model at the home pose and exit")
    p.add_argument("--socket", metavar="PATH", help="command socket path (overrides the config)")
    return p


def check(config_path: str) -> int:
    from arrowd.config import load_config
    from arrowd.errors import ArrowdError
    from arrowd.model import model_from_robot_config
    from arrowd.report import model_summary

    try:
        cfg = load_config(config_path)
        model = model_from_robot_config(cfg.robot)
    except ArrowdError as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    print(f"{config_path}: configuration valid")
    print(model_summary(model))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.check:
        return check(args.config)
    print("arrowd: the daemon's cycle is not built yet; use --check", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
