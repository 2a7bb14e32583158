"""Captured command output in docs/ and the README is the real output: each block marked
``<!-- output of: COMMAND -->`` is compared with what COMMAND prints now, and every ``$ arrowctl``
line of a console block is a command arrowctl accepts."""

from __future__ import annotations

import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from arrowd.demo import table

from conftest import ROOT

BIN = Path(sys.executable).parent
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
MARKED = re.compile(r"<!-- output of: (.+?) -->\n```console\n\$ (.+?)\n(.*?)```", re.S)
CONSOLE = re.compile(r"```console\n(.*?)```", re.S)


def marked_blocks() -> list[tuple[str, str, str]]:
    return [(f"{p.name}: {m.group(1)}", m.group(1), m.group(3))
            for p in DOCS for m in MARKED.finditer(p.read_text())]


def run(command: str) -> str:
    argv = shlex.split(command)
    env = dict(os.environ, COLUMNS="100", NO_COLOR="1")
    env.pop("ARROWD_SOCKET", None)
    r = subprocess.run([str(BIN / argv[0])] + argv[1:], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=120)
    out = (r.stdout + r.stderr).rstrip("\n")
    return out + (f"\n[exit {r.returncode}]" if r.returncode else "") + "\n"


def cli(name: str):
    """arrowctl's ``name`` (build_parser, format_status) wherever the client keeps it."""
    for module in ("arrowd.cli", "arrowd.cli.parser", "arrowd.cli.output"):
        try:
            found = getattr(importlib.import_module(module), name, None)
        except ImportError:
            continue
        if found is not None:
            return found
    raise AssertionError(f"arrowctl has no {name}")


def test_the_docs_carry_the_help_of_every_command():
    commands = {c for _, c, _ in marked_blocks()}
    assert {"arrowctl --help", "arrowd --help"} <= commands


@pytest.mark.parametrize("where,command,captured", marked_blocks(), ids=[b[0] for b in marked_blocks()])
def test_captured_output_is_the_real_output(where, command, captured):
    assert run(command) == captured, f"{where}: the captured output is stale; paste the real one"


def test_every_arrowctl_line_in_the_docs_is_a_valid_command():
    parser = cli("build_parser")()
    bad = []
    for p in DOCS:
        for block in CONSOLE.findall(p.read_text()):
            for line in block.splitlines():
                if not line.startswith("$ arrowctl "):
                    continue
                argv = shlex.split(line[2:].split("  #")[0])[1:]
                if "mpc" in argv or "--help" in argv:    # the documented usage error, the help
                    continue
                try:
                    parser.parse_args(argv)
                except SystemExit:
                    bad.append(f"{p.name}: {line}")
    assert not bad, "\n".join(bad)


def test_captured_status_lines_are_lines_arrowctl_prints():
    format_status = cli("format_status")
    status = {"state": "ready", "homed": True, "controller": "l1", "pose": [0, 0, -0.3, 0],
              "pose_measured": [0, 0, -0.3, 0], "fault": {"kind": "emcy", "drive": 3, "message": "m"},
              "progress": {"done": 1, "total": 2},
              "awaiting_drives": [{"name": "q3", "node": 3, "bus": "can2"}],
              "cycle": {"rate_hz": 5000.0, "cycles": 1, "overruns": 0, "missed_feedback": 0,
                        "compute_us": {"p50": 1, "p99": 2, "max": 3}, "latency_us": {"p50": 1, "p99": 2, "max": 3}}}
    labels = {line[:12] for line in format_status(status).splitlines()}
    shape = {line[:12]: re.sub(r"[-+]?\d+(\.\d+)?", "N", line) for line in format_status(status).splitlines()}
    wrong = []
    for p in DOCS:
        for block in CONSOLE.findall(p.read_text()):
            lines = block.splitlines()
            for i, line in enumerate(lines):
                if line.strip() != "$ arrowctl status":
                    continue
                for out in lines[i + 1:]:
                    if out.startswith(("$", "arrowctl:", "[exit")):
                        break
                    ok = out[:12] in labels and (out[:12] not in ("pose        ", "measured    ")
                                                 or re.sub(r"[-+]?\d+(\.\d+)?", "N", out) == shape[out[:12]])
                    if not ok:
                        wrong.append(f"{p.name}: {out}")
    assert not wrong, "status lines arrowctl no longer prints so:\n" + "\n".join(wrong)


def test_the_demos_table_in_the_readme_is_the_table_the_demo_prints():
    """The README's captured end of ``make demo``: its table, rebuilt by the demo's own ``table``
    from the figures it shows, is the same text (layout, columns, the improvements)."""
    text = (ROOT / "README.md").read_text()
    block = next(b for b in CONSOLE.findall(text) if "Tracking on the reference trajectory" in b)
    lines = block.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Tracking on")) + 1
    shown = lines[start:start + 5]
    keys = {"RMS_J": "rms_j_mm", "RMS_T": "rms_t_mm", "RMS_R": "rms_r_deg"}
    results = {name: {"rms": {}} for name in ("l1", "extended_l1", "extended_l1_friction")}
    for line in shown[2:]:
        cells = line.split()
        values = [float(c) for c in cells if re.fullmatch(r"[-+]?\d+(\.\d+)?(e[-+]\d+)?", c)]
        key = keys[cells[0]]
        results["l1"]["rms"][key], results["extended_l1"]["rms"][key] = values[0], values[1]
        results["extended_l1_friction"]["rms"][key] = values[3]
    rebuilt, pct = table(results), re.compile(r"(-?\d+\.\d) %")
    # the improvements come from the unrounded figures: equal to a rounding of the ones shown
    assert pct.sub("N %", "\n".join(shown)) == pct.sub("N %", rebuilt)
    for a, b in zip(pct.findall("\n".join(shown)), pct.findall(rebuilt)):
        assert abs(float(a) - float(b)) < 0.5, (a, b)
