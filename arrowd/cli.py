"""``arrowctl``: the command-line client of arrowd.

``arrowctl [--socket PATH] [--json] COMMAND ...``; exit codes: 0 success, 1 refused or failed (the
daemon's reason on stderr), 2 usage error, 3 the daemon cannot be reached.

Commands that move (``home``, ``move``, ``run``) wait until the motion is over by polling
``status`` (the daemon's state leaves ``homing``/``running``), with a progress bar when stdout is a
terminal; ``--no-wait`` returns once the daemon accepted the command.  Ctrl-C while waiting sends
``stop``.  Only ``run`` and ``report`` import numpy (lazily), so the other commands start fast.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from arrowd import __version__
from arrowd.states import CONTROLLER_NAMES

DEFAULT_SOCKET = "/run/arrowd/arrowd.sock"
DEFAULT_CONFIG = "arrow.yaml"        #: the shipped robot (config/arrow.yaml in the repository)
#: daemon states during which a motion command is still in progress
WAIT_STATES = ("homing", "running")
POLL_S = 0.1
#: extra reply time for motion calls, in case a daemon answers only when the motion is over
HOMING_ALLOWANCE_S = 300.0
MOVE_ALLOWANCE_S = 30.0

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_UNREACHABLE = 0, 1, 2, 3


class CommandFailed(Exception):
    """A command refused or failed; the message goes to stderr, exit code 1."""

    def __init__(self, message: str, error: dict | None = None):
        super().__init__(message)
        self.error = error


# ------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="arrowctl", description="Client for the arrowd command socket.",
        epilog="exit codes: 0 success, 1 refused or failed, 2 usage error, 3 daemon unreachable")
    p.add_argument("--version", action="version", version=f"arrowctl {__version__}")
    p.add_argument("--socket", metavar="PATH",
                   default=os.environ.get("ARROWD_SOCKET", DEFAULT_SOCKET),
                   help=f"command socket (default: $ARROWD_SOCKET or {DEFAULT_SOCKET})")
    p.add_argument("--json", action="store_true", help="print replies as JSON")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for each reply (default 10)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    sub.add_parser("status", help="state, pose, fault and cycle figures")
    for name, text in (("enable", "enable the drives"), ("disable", "disable the drives"),
                       ("stop", "end the running motion with a smooth stop"),
                       ("estop", "quick-stop everything now"), ("reset", "clear a latched fault"),
                       ("estimates", "the controller's current estimates")):
        sub.add_parser(name, help=text)
    h = sub.add_parser("home", help="home the six carriages together")
    _wait_args(h)
    m = sub.add_parser("move", help="a planned move to a pose")
    for axis, unit in (("x", "m"), ("y", "m"), ("z", "m"), ("theta_deg", "deg")):
        m.add_argument(axis, type=float, metavar=axis.upper(), help=unit)
    m.add_argument("--duration", type=float, metavar="S", help="move time (default: the daemon's)")
    _wait_args(m)
    r = sub.add_parser("run", help="run a trajectory file (.csv samples or .yaml moves)")
    r.add_argument("file", metavar="FILE")
    r.add_argument("--approach", action="store_true",
                   help="prepend a planned move from the current pose to the first sample")
    r.add_argument("--record", metavar="OUT", help="record the run to OUT (.csv, .npz or .mat)")
    r.add_argument("--config", metavar="FILE", default=os.environ.get("ARROWD_CONFIG"),
                   help="check every sample against this robot before sending "
                        "(default: $ARROWD_CONFIG; the daemon checks again anyway)")
    _wait_args(r)
    c = sub.add_parser("controller", help="choose the controller (not while running)")
    c.add_argument("name", choices=CONTROLLER_NAMES)
    rec = sub.add_parser("record", help="start or stop recording telemetry")
    rec.add_argument("action", choices=("start", "stop"))
    rec.add_argument("path", nargs="?", metavar="OUT",
                     help="file for start (.csv, .npz or .mat), under the daemon's runs_dir")
    w = sub.add_parser("watch", help="a live view of the status")
    w.add_argument("--interval", type=float, default=0.5, metavar="S")
    w.add_argument("--count", type=int, default=0, metavar="N", help="stop after N refreshes")
    rp = sub.add_parser("report", help="RMS tracking errors of a recorded run (eqs. 25-28)")
    rp.add_argument("run_file", metavar="RUN_FILE")
    rp.add_argument("--config", metavar="FILE",
                    help="robot configuration (default: the one the run names, else the shipped arrow.yaml)")
    rp.add_argument("--plot", metavar="DIR", help="write PNG plots here (needs matplotlib)")
    return p


def _wait_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-wait", action="store_true", help="return once the daemon accepted it")


# ------------------------------------------------------------------ output helpers
def _print_json(obj: Any) -> None:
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


def _one_line(st: dict) -> str:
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


# ------------------------------------------------------------------ talking to the daemon
def _connect(args):
    from arrowd.server.client import Client

    return Client(args.socket, timeout=args.timeout)


def _call(client, method: str, params: dict | None = None, timeout: float | None = None) -> Any:
    from arrowd.server.errors import RpcError

    try:
        return client.call(method, params or {}, timeout=timeout)
    except RpcError as exc:
        raise CommandFailed(exc.message, {"code": exc.code, "message": exc.message,
                                          "data": exc.data}) from None


def _wait(client, args, label: str) -> dict:
    """Poll status until the state leaves homing/running; return the last status."""
    bar = Progress(label, sys.stdout.isatty() and not args.json)
    try:
        while True:
            st = _call(client, "status")
            bar.update(st)
            if st.get("state") not in WAIT_STATES:
                return st
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        bar.done()
        print("arrowctl: interrupted, stopping the motion", file=sys.stderr)
        try:
            _call(client, "stop")
        except CommandFailed as exc:
            print(f"arrowctl: stop: {exc}", file=sys.stderr)
        raise CommandFailed(f"{label} interrupted") from None
    finally:
        bar.done()


def _finish_motion(client, args, label: str, result: Any, need_homed: bool = False, after=None) -> int:
    if args.no_wait:
        return _emit(args, result, f"{label}: accepted")
    st = _wait(client, args, label)
    if after is not None:
        after(st)                         # what the end of the motion left (a recording) first
    fault = st.get("fault")
    ok = st.get("state") == "ready" and not fault and (st.get("homed", True) or not need_homed)
    if not ok:
        reason = (f"{fault.get('kind', 'fault')}: {fault.get('message', '')}" if fault
                  else f"ended in state {st.get('state')!r}")
        if args.json:
            _print_json({"result": result, "status": st})
        raise CommandFailed(f"{label} failed: {reason}")
    if args.json:
        _print_json({"result": result, "status": st})
    else:
        print(f"{label}: done ({st.get('state')})")
    return EXIT_OK


def _emit(args, result: Any, text: str | None = None) -> int:
    if args.json:
        _print_json(result)
    elif text is not None:
        print(text)
    return EXIT_OK


def _summary(result: Any) -> str:
    if isinstance(result, dict) and result:
        return ", ".join(f"{k} {v}" for k, v in result.items())
    return "ok" if result in (None, True, {}) else str(result)


# ------------------------------------------------------------------ commands
def cmd_simple(client, args) -> int:
    method = {"estimates": "get_estimates"}.get(args.command, args.command)
    result = _call(client, method)
    if args.json:
        return _emit(args, result)
    if args.command == "estimates" and isinstance(result, dict):
        for k, v in result.items():
            vals = (" ".join(f"{x:.6g}" if isinstance(x, (int, float)) else str(x) for x in v)
                    if isinstance(v, list) else str(v))
            print(f"{k:<12} {vals}")
        return EXIT_OK
    print(f"{args.command}: {_summary(result)}")
    return EXIT_OK


def cmd_status(client, args) -> int:
    st = _call(client, "status")
    if args.json:
        return _emit(args, st)
    print(format_status(st))
    return EXIT_OK


def cmd_home(client, args) -> int:
    result = _call(client, "home", timeout=args.timeout + HOMING_ALLOWANCE_S)
    return _finish_motion(client, args, "home", result, need_homed=True)


def cmd_move(client, args) -> int:
    params: dict[str, Any] = {"pose": [args.x, args.y, args.z, math.radians(args.theta_deg)]}
    if args.duration is not None:
        params["duration"] = args.duration
    result = _call(client, "move_to", params,
                   timeout=args.timeout + 2 * (args.duration or MOVE_ALLOWANCE_S))
    return _finish_motion(client, args, "move", result)


#: samples per ``upload`` request: about 0.3 MB of JSON, well inside the daemon's line limit
UPLOAD_CHUNK_SAMPLES = 1000


def cmd_run(client, args) -> int:
    from arrowd import trajfile

    model = None
    if args.config:
        from arrowd.errors import ArrowdError
        from arrowd.config import load_model

        try:
            model = load_model(args.config)
        except ArrowdError as exc:
            raise CommandFailed(str(exc)) from None
    try:
        traj = trajfile.load_trajectory(args.file, model)
    except trajfile.TrajectoryFileError as exc:
        raise CommandFailed(str(exc)) from None
    params = trajfile.to_run_params(traj)
    if "samples" in params and len(params["samples"]["t"]) > UPLOAD_CHUNK_SAMPLES:
        # longer than one request line may be: sent in pieces, then run by its token
        token = None
        for chunk in trajfile.chunk_params(params.pop("samples"), UPLOAD_CHUNK_SAMPLES):
            token = _call(client, "upload", {"samples": chunk} if token is None
                          else {"upload": token, "samples": chunk})["upload"]
        params["upload"] = token
    params["approach"] = bool(args.approach)
    out = None
    if args.record:
        out = Path(args.record).absolute()
        if out.suffix.lower() not in (".csv", ".npz", ".mat"):
            raise CommandFailed(f"--record {args.record}: must end in .csv, .npz or .mat")
        params["record"] = daemon_record_name(out)
    try:
        result = _call(client, "run", params, timeout=args.timeout + 2 * _duration_s(traj))
    except CommandFailed as exc:
        data = (exc.error or {}).get("data") or {}
        where = trajfile.locate(traj, data.get("index")) if isinstance(data, dict) else None
        if where:
            raise CommandFailed(f"{exc} ({where})", exc.error) from None
        raise
    if out is not None and args.no_wait and not args.json:
        print(f"run: recording to the daemon's {result.get('record')} (with --no-wait it stays there)")
    after = None if out is None else (lambda st: fetch_record(result, st, out))
    return _finish_motion(client, args, "run", result, after=after)


def daemon_record_name(out: Path) -> str:
    """The name ``run --record OUT`` asks the daemon to record to: a new file under its runs_dir
    (the daemon writes nowhere else), copied to OUT afterwards with this user's permissions."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    return f"arrowctl/{out.stem}-{stamp}-{os.getpid()}{out.suffix.lower()}"


def fetch_record(result: dict, st: dict, out: Path) -> None:
    """Copy the daemon's recording of this run to ``out`` (through ``OUT.part``: an existing OUT
    is replaced whole or not at all); ``result`` then names OUT, and the daemon's file."""
    import shutil

    theirs = result.get("record") if isinstance(result, dict) else None
    last = st.get("last_record") or {}
    if not theirs or last.get("path") != theirs:
        raise CommandFailed(f"the run was not recorded (last recording: {last.get('path')})")
    if last.get("error"):
        raise CommandFailed(f"recording {theirs}: {last['error']}")
    tmp = out.with_name(out.name + ".part")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(theirs, tmp)
        os.replace(tmp, out)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise CommandFailed(f"cannot copy the recording {theirs} to {out}: {exc.strerror or exc} "
                            f"(the daemon's copy stays)") from None
    result["record"] = str(out)
    result["daemon_record"] = theirs


def _duration_s(traj) -> float:
    if traj.kind == "samples":
        return float(traj.t[-1] - traj.t[0])
    return float(sum(m["duration"] + m.get("rest", 1.0) for m in traj.moves))


def cmd_controller(client, args) -> int:
    result = _call(client, "set_controller", {"name": args.name})
    return _emit(args, result, f"controller: {args.name}")


def cmd_record(client, args) -> int:
    params: dict[str, Any] = {"action": args.action}
    if args.action == "start":
        if not args.path:
            raise UsageError("record start needs a file: arrowctl record start OUT.csv")
        params["path"] = args.path        # a name under the daemon's runs_dir (or a path inside it)
    result = _call(client, "record", params)
    return _emit(args, result, f"record {args.action}: {_summary(result)}")


def cmd_watch(client, args) -> int:
    tty = sys.stdout.isatty() and not args.json
    n = 0
    try:
        while True:
            st = _call(client, "status")
            if args.json:
                print(json.dumps(st, sort_keys=True), flush=True)
            elif tty:
                sys.stdout.write("\x1b[H\x1b[2J" + time.strftime("%H:%M:%S  arrowd ")
                                 + args.socket + "\n\n" + format_status(st) + "\n")
                sys.stdout.flush()
            else:
                print(time.strftime("%H:%M:%S ") + _one_line(st), flush=True)
            n += 1
            if args.count and n >= args.count:
                return EXIT_OK
            time.sleep(args.interval)
    except KeyboardInterrupt:
        return EXIT_OK


def cmd_report(args) -> int:
    """RMS_J, RMS_T, RMS_R of a run file (no daemon needed)."""
    import numpy as np

    from arrowd.errors import ArrowdError
    from arrowd.metrics import cartesian_errors, tracking_rms_paper_units
    from arrowd.config import load_model
    from arrowd.telemetry import load_run

    try:
        run = load_run(args.run_file)
    except (OSError, ValueError) as exc:
        raise CommandFailed(f"{args.run_file}: cannot read the run: {exc}") from None
    for group in ("q", "qd", "xd"):
        if group not in run:
            raise CommandFailed(f"{args.run_file}: the run has no {group} columns")
    config = args.config or run.meta.get("config")
    if not config or not os.path.exists(config):
        if args.config:
            raise CommandFailed(f"{args.config}: no such configuration file")
        from arrowd.shipped import path as shipped_path

        config = str(shipped_path(DEFAULT_CONFIG))
    try:
        model = load_model(config)
    except (ArrowdError, OSError) as exc:
        raise CommandFailed(str(exc)) from None
    n = len(run["t"])
    if n == 0:
        raise CommandFailed(f"{args.run_file}: the run has no rows")
    rms = tracking_rms_paper_units(model, run["xd"], run["qd"], run["q"])
    out: dict[str, Any] = dict(rms)
    out.update({"rows": n, "duration_s": float(run["t"][-1] - run["t"][0]),
                "dropped_rows": run.meta.get("dropped_rows", 0), "fault": run.meta.get("fault"),
                "controller": run.meta.get("controller"), "config": config})
    if "est" in run and np.any(run["est"] != 0):      # Theta_hat: the extended controllers' runs only
        names = _estimate_names(run)
        out["estimates_final"] = dict(zip(names, run["est"][-1, :len(names)].tolist()))
        out["estimates_model"] = dict(zip(names, model.theta_true.tolist()))
    if args.plot:
        out["plots"] = _plots(args.plot, run, model, cartesian_errors, np)
    if args.json:
        _print_json(out)
        return EXIT_OK
    print(f"run         {args.run_file}: {n} rows, {out['duration_s']:.3f} s, "
          f"controller {out['controller'] or '?'}, dropped rows {out['dropped_rows']}")
    if out["fault"]:
        print(f"fault       {out['fault']}")
    print(f"RMS_J (26)  {rms['rms_j_mm']:.4f} mm")
    print(f"RMS_T (27)  {rms['rms_t_mm']:.4f} mm")
    print(f"RMS_R (28)  {rms['rms_r_deg']:.4g} deg")
    if "estimates_final" in out:
        model_values = out["estimates_model"]
        print("estimates   " + ", ".join(
            f"{_ESTIMATE_LABELS[k][0]} {v:.4g} {_ESTIMATE_LABELS[k][1]}"
            + (f" (model {model_values[k]:.4g})" if k in model_values else "")
            for k, v in out["estimates_final"].items()))
    for p in out.get("plots", []):
        print(f"plot        {p}")
    return EXIT_OK


#: Theta_hat's names in a report (SI) -> (label, unit); the model knows the first four
_ESTIMATE_LABELS = {"m_as": ("m_as", "kg"), "m_ap": ("m_ap", "kg"), "m_p": ("m_p", "kg"),
                    "I_p": ("I_p", "kg m^2"), "viscous_n_s_per_m": ("viscous", "N s/m"),
                    "coulomb_n": ("coulomb", "N")}


def _estimate_names(run) -> tuple[str, ...]:
    """The names of a run's Theta_hat columns: the paper's four, and the friction pair when the
    run adapted it (extended_l1_friction)."""
    import numpy as np

    from arrowd.model import FRICTION_NAMES, THETA_NAMES

    est = run["est"]
    return THETA_NAMES + FRICTION_NAMES if est.shape[1] > 4 and np.any(est[:, 4:] != 0) else THETA_NAMES


def _plots(directory: str, run, model, cartesian_errors, np) -> list[str]:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CommandFailed("--plot needs matplotlib: pip install 'arrowd[plot]'") from None
    os.makedirs(directory, exist_ok=True)
    t = run["t"]
    eq = (run["qd"] - run["q"]) * 1e3
    ec = cartesian_errors(model, run["xd"], run["qd"], run["q"])
    figs = []

    def save(name, series, ylabel):
        fig, ax = plt.subplots(figsize=(9, 4))
        for label, y in series:
            ax.plot(t, y, label=label, linewidth=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
        fig.tight_layout()
        path = os.path.join(directory, name)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        figs.append(path)

    save("joint_errors.png", [(f"e_q{i + 1}", eq[:, i]) for i in range(eq.shape[1])], "joint error (mm)")
    save("cartesian_errors.png", [("e_x (mm)", ec[:, 0] * 1e3), ("e_y (mm)", ec[:, 1] * 1e3),
                                  ("e_z (mm)", ec[:, 2] * 1e3), ("e_theta (mdeg)", np.degrees(ec[:, 3]) * 1e3)],
         "Cartesian error")
    if "f" in run:
        save("forces.png", [(f"f{i + 1}", run["f"][:, i]) for i in range(run["f"].shape[1])], "force (N)")
    if "est" in run and np.any(run["est"] != 0):      # Theta_hat: the extended controllers' runs only
        names = _estimate_names(run)
        save("estimates.png", [(f"{_ESTIMATE_LABELS[n][0]}_hat", run["est"][:, i]) for i, n in enumerate(names)]
             + [(f"{n} model", np.full_like(t, v)) for n, v in zip(names, model.theta_true)],
             "estimate (kg, kg m^2" + (", N s/m, N)" if len(names) > 4 else ")"))
    elif "theta_hat" in run and "sigma_hat" in run:   # L1's own estimates (output units)
        n_j = run["theta_hat"].shape[1]
        save("estimates.png", [(f"theta_hat{i + 1}", run["theta_hat"][:, i]) for i in range(n_j)]
             + [(f"sigma_hat{i + 1}", run["sigma_hat"][:, i]) for i in range(n_j)],
             "L1 estimate (output units)")
    return figs


class UsageError(Exception):
    pass


COMMANDS = {
    "status": cmd_status, "enable": cmd_simple, "disable": cmd_simple, "stop": cmd_simple,
    "estop": cmd_simple, "reset": cmd_simple, "estimates": cmd_simple, "home": cmd_home,
    "move": cmd_move, "run": cmd_run, "controller": cmd_controller, "record": cmd_record,
    "watch": cmd_watch,
}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "report":
            return cmd_report(args)
        from arrowd.server.client import Unreachable

        try:
            client = _connect(args)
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
            _print_json({"error": exc.error})
        print(f"arrowctl: {args.command}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except BrokenPipeError:
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
