"""What arrowctl prints: the status as a block or one line, the progress bar, a reply as JSON or
as a line of text, and its exit codes."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

#: the exit codes of arrowctl
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_UNREACHABLE = 0, 1, 2, 3


def print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=True))


def _num(v: Any, fmt: str = "{:.1f}") -> str:
    return fmt.format(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def format_status(st: dict) -> str:
    lines = []
    homed = st.get("homed")
    state = str(st.get("state", "?"))
    lines.append(f"state       {state}" + ("" if homed is None else (" (homed)" if homed else " (not homed)")))
    if "controller" in st:
        lines.append(f"controller  {st['controller']}")
    for key, label, what in (("pose", "pose", "desired"), ("pose_measured", "measured", "from the joints")):
        pose = st.get(key)
        if isinstance(pose, list) and len(pose) == 4 and all(isinstance(v, (int, float)) for v in pose):
            lines.append(f"{label:<11} x {pose[0]:+.4f} m  y {pose[1]:+.4f} m  z {pose[2]:+.4f} m  "
                         f"theta {math.degrees(pose[3]):+.3f} deg  ({what})")
    fault = st.get("fault")
    if fault:
        drive = fault.get("drive")
        lines.append(f"fault       {fault.get('kind', '?')}" + (f" (drive {drive})" if drive else "")
                     + f": {fault.get('message', '')}")
    else:
        lines.append("fault       none")
    awaiting = st.get("awaiting_drives")
    if awaiting:
        lines.append("awaiting    " + ", ".join(f"{d.get('name', '?')} (node {d.get('node', '?')} on bus "
                                                f"{d.get('bus', '?')})" for d in awaiting))
    prog = st.get("progress")
    if isinstance(prog, dict) and prog.get("total"):
        lines.append(f"progress    {prog.get('done', 0)}/{prog['total']}")
    cyc = st.get("cycle")
    if isinstance(cyc, dict):
        lines.append(f"cycle       {_num(cyc.get('rate_hz'))} Hz, {cyc.get('cycles', '-')} cycles, "
                     f"{cyc.get('overruns', '-')} overruns, {cyc.get('missed_feedback', '-')} missed feedback")
        for key in ("compute_us", "latency_us"):
            d = cyc.get(key)
            if isinstance(d, dict):
                lines.append(f"{key:<11} p50 {_num(d.get('p50'))}  p99 {_num(d.get('p99'))}  "
                             f"max {_num(d.get('max'))}")
    return "\n".join(lines)


def one_line(st: dict) -> str:
    pose = st.get("pose") or []
    p = " ".join(f"{v:+.4f}" for v in pose[:3]) if len(pose) == 4 else "-"
    th = f"{math.degrees(pose[3]):+.2f}deg" if len(pose) == 4 else ""
    fault = st.get("fault")
    prog = st.get("progress") or {}
    extra = f" {prog.get('done')}/{prog.get('total')}" if prog.get("total") else ""
    return (f"{st.get('state', '?')}{extra} pose {p} {th}"
            + (f" fault {fault.get('kind')}: {fault.get('message')}" if fault else ""))


class Progress:
    """A one-line bar on a terminal (stdout a TTY); silent otherwise."""

    def __init__(self, label: str, enabled: bool):
        self.label = label
        self.enabled = enabled
        self.shown = False

    def update(self, st: dict) -> None:
        if not self.enabled:
            return
        prog = st.get("progress") or {}
        total, done = prog.get("total"), prog.get("done", 0)
        if isinstance(total, (int, float)) and total > 0:
            frac = max(0.0, min(1.0, done / total))
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            text = f"\r{self.label} [{bar}] {100 * frac:5.1f} %  {st.get('state', '')}   "
        else:
            text = f"\r{self.label} {st.get('state', '')}...   "
        sys.stdout.write(text)
        sys.stdout.flush()
        self.shown = True

    def done(self) -> None:
        if self.shown:
            self.shown = False
            sys.stdout.write("\n")
            sys.stdout.flush()


def summary(result: Any) -> str:
    if isinstance(result, dict) and result:
        return ", ".join(f"{k} {v}" for k, v in result.items())
    return "ok" if result in (None, True, {}) else str(result)


def emit(args, result: Any, text: str | None = None) -> int:
    if args.json:
        print_json(result)
    elif text is not None:
        print(text)
    return EXIT_OK
