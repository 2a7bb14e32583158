"""docs/cell-pc.md shows what the commands print: each ``<!-- report of: TREE with CONFIG -->``
block is the readiness report on the files of TREE for CONFIG, and each ``<!-- figures of: FILE
-->`` table holds the figures of that latency test's JSON.  (``arrowd latency-test --help`` is
checked with every captured help, tests/test_docs_cli.py.)"""

from __future__ import annotations

import json
import re

from arrowd.config import load_config
from arrowd.rtcheck.checks import Needs
from arrowd.rtcheck.report import findings, report_text

from conftest import ROOT

PAGE = ROOT / "docs/cell-pc.md"
REPORT = re.compile(r"<!-- report of: (\S+) with (\S+) -->\n```console\n\$ arrowd --rt-check .*?\n(.*?)```", re.S)
FIGURES = re.compile(r"<!-- figures of: (\S+) -->\n((?:\|.*\n)+)")


def latency_table(res: dict) -> str:
    """The page's table of one latency test's figures."""
    def lat(part):
        x = part["latency_us"]
        return f"{x['p50']:.1f} / {x['p99']:.1f} / {x['p999']:.1f} / {x['max']:.1f}"

    def stall(part):
        return f"{part['longest_stall']['us']:.1f} us at {part['longest_stall']['at_s']:.3f} s"

    ref = res["reference"]
    rows = [("figure", "the cycle (its settings)", "the reference (none, no spin)"), ("---",) * 3,
            ("wake-up latency p50 / p99 / p99.9 / max, us", lat(res), lat(ref)),
            (f"cycles (of {res['expected_cycles']} deadlines)", str(res["samples"]), str(ref["samples"])),
            ("overruns (deadlines skipped)", f"{res['overruns']} ({res['skipped_deadlines']})",
             f"{ref['overruns']} ({ref['skipped_deadlines']})"),
            ("longest stall", stall(res), stall(ref)),
            ("budget", f"{res['period_us']:g} us - {res['work_us']:g} us of the cycle's work = "
                       f"{res['budget_us']:g} us", ""),
            ("verdict", res["verdict_text"], "")]
    return "".join("| " + " | ".join(r) + " |\n" for r in rows)


def test_the_pages_reports_are_the_reports_on_those_files():
    blocks = REPORT.findall(PAGE.read_text())
    assert len(blocks) == 2
    for tree, config, shown in blocks:
        needs = Needs.from_config(load_config(ROOT / config))
        assert report_text(findings(needs, str(ROOT / tree))) + "\n" == shown, f"{tree}: stale"


def test_the_pages_latency_figures_are_those_of_the_saved_run():
    tables = FIGURES.findall(PAGE.read_text())
    assert len(tables) == 1
    for path, shown in tables:
        res = json.loads((ROOT / path).read_text())
        assert shown == latency_table(res)
        assert res["config"] in res["bench"] and f"--seconds {res['seconds']:g}" in res["bench"]
