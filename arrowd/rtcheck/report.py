"""The readiness report: every check's finding, one line each (``arrowd --rt-check``), and the
problems as WARNING lines when the daemon starts with real-time pacing."""

from __future__ import annotations

import logging

from arrowd.rtcheck.checks import Finding, Needs, run_checks
from arrowd.rtcheck.view import read_view

log = logging.getLogger("arrowd.rtcheck")


def findings(needs: Needs, root: str = "/") -> list[Finding]:
    return run_checks(read_view(root, tuple(name for name, _ in needs.can)), needs)


def report_text(found: list[Finding]) -> str:
    failed = sum(f.ok is False for f in found)
    verdict = ("ready: every check passed" if not failed else
               f"not ready: {failed} of {sum(f.ok is not None for f in found)} checks failed")
    return "\n".join([f.line() for f in found] + [verdict])


def rt_check_main(cfg, root: str = "/") -> int:
    """``arrowd --rt-check``: print the report; 1 when a check failed."""
    found = findings(Needs.from_config(cfg), root)
    print(report_text(found))
    return 1 if any(f.ok is False for f in found) else 0


def warn_unready(cfg) -> list[Finding]:
    """One WARNING line per failed check (the daemon's start-up, real-time pacing)."""
    problems = [f for f in findings(Needs.from_config(cfg)) if f.ok is False]
    for f in problems:
        log.warning("not ready for real time: %s", f.line()[5:])
    return problems
