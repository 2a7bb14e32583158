"""``make demo``: the paper's comparison on the soft plant, through the daemon as a user drives it.

Starts ``arrowd`` on the shipped ``sim.yaml`` (``config/sim.yaml`` in the repository: the built-in
soft plant, lockstep over a virtual CAN bus)
with its socket in a temporary directory, homes, runs the reference trajectory
(the shipped ``examples/reference.yaml``, 9.6 s) with extended L1, with extended L1 + friction and then with
L1, records the runs, prints their RMS_J, RMS_T and RMS_R (eqs. 25-28, computed as ``arrowctl
report`` does) side by side with the improvements over L1, writes PNG plots when matplotlib is there, and stops the daemon with SIGTERM.
It runs from an installed wheel in any directory.

``python -m arrowd.demo [--out DIR] [--config FILE] [--moves N]``; everything goes to DIR (default
``runs/demo``): the three runs (``.npz``), ``plots/``, ``arrowd.log``, and with the ``live`` extra
``demo-live.yaml`` (the config with the live view on a free port: the demo prints its address to
open in Foxglove or Lichtblick, docs/live.md).  Exit code 0 when all went well.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from arrowd import shipped
from arrowd.cli.report import plot_run
from arrowd.config import load_config, load_model
from arrowd.metrics import cartesian_errors, improvement_pct, tracking_rms_paper_units
from arrowd.server.client import Client, Unreachable
from arrowd.telemetry import load_run
from arrowd.trajectory import files, parse

#: the shipped soft-plant configuration and reference trajectory (in the tree: config/, examples/)
CONFIG = shipped.path("sim.yaml")
REFERENCE = shipped.path("reference.yaml", "examples")
#: how much longer than the config's loop.start_timeout_s (the cycle process's start, the
#: kernels' compilation on a first start included) the demo waits for the socket: the supervisor's
#: own start around it (the trajectory kernel, the socket)
START_MARGIN_S = 120.0
MOTION_TIMEOUT_S = 600.0
RUNS = (("extended_l1", "extended L1"), ("extended_l1_friction", "extended L1 + friction"), ("l1", "L1"))
SETTLE_S = 2.0          #: simulated seconds a controller holds X0 before its run


class DemoError(Exception):
    pass


class Progress:
    """A bar rewritten in place on a terminal; a line every 20 % otherwise."""

    def __init__(self, label: str):
        self.label = label
        self.tty = sys.stdout.isatty()
        self.t0 = time.monotonic()
        self.last_step = -1

    def update(self, frac: float | None, note: str = "") -> None:
        elapsed = time.monotonic() - self.t0
        if self.tty:
            if frac is None:
                text = f"\r  {self.label:<22} {note} {elapsed:5.1f} s   "
            else:
                n = int(30 * max(0.0, min(1.0, frac)))
                text = f"\r  {self.label:<22} [{'#' * n}{'-' * (30 - n)}] {100 * frac:5.1f} %  {elapsed:5.1f} s "
            sys.stdout.write(text)
            sys.stdout.flush()
            return
        step = int(5 * frac) if frac is not None else int(elapsed / 5)
        if step > self.last_step:
            self.last_step = step
            what = f"{100 * frac:3.0f} %" if frac is not None else note
            print(f"  {self.label:<22} {what}  ({elapsed:.0f} s)", flush=True)

    def done(self, text: str) -> None:
        elapsed = time.monotonic() - self.t0
        if self.tty:
            sys.stdout.write("\r" + " " * 78 + "\r")
        print(f"  {self.label:<22} {text} ({elapsed:.1f} s)", flush=True)


# ------------------------------------------------------------------ the daemon
def start_daemon(config: Path, socket_path: str, out: Path) -> subprocess.Popen:
    log = open(out / "arrowd.log", "wb")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(config),
                             "--socket", socket_path], cwd=out, env=env, stdout=log,
                            stderr=subprocess.STDOUT)
    log.close()
    return proc


def live_config(config: Path, out: Path) -> Path:
    """``config`` with the live view on a free port (``live``: docs/live.md) when the SDK is
    installed (the ``live`` extra), else ``config`` itself."""
    if importlib.util.find_spec("foxglove") is None:
        return config
    path = out / "demo-live.yaml"
    path.write_text(f"include: {config}\nlive:\n  enabled: true\n  port: 0\n")
    return path


def wait_serving(proc: subprocess.Popen, socket_path: str, out: Path, timeout_s: float):
    """The daemon's client once it answers ``status``; the daemon exiting first, or ``timeout_s``
    passing, is a DemoError naming its log."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DemoError(f"arrowd exited with code {proc.returncode}; see {out / 'arrowd.log'}")
        if os.path.exists(socket_path):
            try:
                client = Client(socket_path, timeout=30)
                client.call("status")
                return client
            except (Unreachable, OSError):
                pass
        time.sleep(0.2)
    raise DemoError(f"arrowd did not answer within {timeout_s:.0f} s; see {out / 'arrowd.log'}")


def stop_daemon(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        return -9


def wait_motion(client, busy: str, bar: Progress) -> dict:
    """Poll status until the state leaves ``busy``; the final status (DemoError unless ready)."""
    deadline = time.monotonic() + MOTION_TIMEOUT_S
    while True:
        st = client.call("status")
        if st["state"] != busy:
            break
        prog = st.get("progress") or {}
        frac = prog["done"] / prog["total"] if prog.get("total") else None
        bar.update(frac, st["state"])
        if time.monotonic() > deadline:
            raise DemoError(f"still {busy} after {MOTION_TIMEOUT_S:.0f} s")
        time.sleep(0.25)
    if st["state"] != "ready" or st.get("fault"):
        f = st.get("fault") or {}
        raise DemoError(f"{busy} ended in state {st['state']}: {f.get('kind')}: {f.get('message')}")
    return st


def hold_cycles(client, seconds: float, bar: Progress) -> None:
    """Wait until the cycle counter has advanced by ``seconds`` of simulated time."""
    st = client.call("status")
    rate, c0 = st["cycle"]["rate_hz"], st["cycle"]["cycles"]
    need = int(round(seconds * rate))
    deadline = time.monotonic() + MOTION_TIMEOUT_S
    while (done := client.call("status")["cycle"]["cycles"] - c0) < need:
        bar.update(done / need)
        if time.monotonic() > deadline:
            raise DemoError(f"the cycle did not advance {seconds:g} s in {MOTION_TIMEOUT_S:.0f} s")
        time.sleep(0.1)


# ------------------------------------------------------------------ the runs
def evaluate(path: Path):
    """(run, model, rms) as ``arrowctl report`` computes them."""
    run = load_run(path)
    model = load_model(run.meta.get("config") or CONFIG)
    return run, model, tracking_rms_paper_units(model, run["xd"], run["qd"], run["q"])


def table(results: dict) -> str:
    """RMS figures of L1, extended L1 (the paper's) and extended L1 with friction, each extended
    controller's improvement over L1."""
    l1 = results["l1"]["rms"]
    ext, fri = results["extended_l1"]["rms"], results["extended_l1_friction"]["rms"]
    rows = [("RMS_J (26)", "rms_j_mm", "mm", "{:.4f}"), ("RMS_T (27)", "rms_t_mm", "mm", "{:.4f}"),
            ("RMS_R (28)", "rms_r_deg", "deg", "{:.3e}")]
    lines = [f"  {'':<16}{'L1':>12}{'extended L1':>14}{'improvement':>14}{'+ friction':>14}{'improvement':>14}",
             f"  {'-' * 84}"]
    for label, key, unit, fmt in rows:
        lines.append(f"  {label + ' ' + unit:<16}{fmt.format(l1[key]):>12}{fmt.format(ext[key]):>14}"
                     f"{improvement_pct(l1[key], ext[key]):>12.1f} %{fmt.format(fri[key]):>14}"
                     f"{improvement_pct(l1[key], fri[key]):>12.1f} %")
    return "\n".join(lines)


def write_plots(out: Path, results: dict) -> list[Path]:
    try:                        # matplotlib is optional (the plot extra): no plots without it
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    written: list[Path] = []
    for name, r in results.items():
        written += [Path(p) for p in plot_run(str(out / "plots" / name), r["run"], r["model"])]
    # both controllers on one figure: the joint error norm and the Cartesian position error norm
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for name, label in RUNS:
        r = results[name]
        run, model = r["run"], r["model"]
        t = run["t"] - run["t"][0]
        eq = np.linalg.norm(run["qd"] - run["q"], axis=1) * 1e3
        ec = cartesian_errors(model, run["xd"], run["qd"], run["q"])
        axes[0].plot(t, eq, linewidth=0.7, label=f"{label} (RMS_J {r['rms']['rms_j_mm']:.4f} mm)")
        axes[1].plot(t, np.linalg.norm(ec[:, :3], axis=1) * 1e3, linewidth=0.7,
                     label=f"{label} (RMS_T {r['rms']['rms_t_mm']:.4f} mm)")
    axes[0].set_ylabel("||e_q|| (mm)")
    axes[1].set_ylabel("||e_t|| (mm)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle("Reference trajectory on the soft plant: L1 against the extended controllers")
    fig.tight_layout()
    path = out / "plots" / "comparison.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m arrowd.demo", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/demo", metavar="DIR",
                   help="runs, plots and the daemon's log go here (default runs/demo)")
    p.add_argument("--config", default=str(CONFIG), metavar="FILE", help="daemon configuration")
    p.add_argument("--moves", default=str(REFERENCE), metavar="FILE",
                   help="trajectory file to run (default examples/reference.yaml)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t_start = time.monotonic()
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    traj = files.load_trajectory(args.moves)
    params = parse.to_run_params(traj)
    sockdir = tempfile.mkdtemp(prefix="arrowd-demo-")
    socket_path = os.path.join(sockdir, "arrowd.sock")
    what = ("the reference trajectory" if Path(args.moves).resolve() == REFERENCE.resolve()
            else Path(args.moves).name)
    print(f"arrowd demo: {what} ({args.moves}) with extended L1, extended L1 + friction and L1")
    print(f"  config {args.config}, socket {socket_path}, output {out}")
    start_timeout_s = load_config(args.config).loop.start_timeout_s + START_MARGIN_S
    proc = start_daemon(live_config(Path(args.config).absolute(), out), socket_path, out)
    client = None
    rc = 1
    results: dict = {}
    try:
        bar = Progress("starting arrowd")
        client = wait_serving(proc, socket_path, out, start_timeout_s)
        st = client.call("status")
        bar.done(f"{st['state']}, pid {proc.pid}, {st['cycle']['pacing']} at "
                 f"{st['cycle']['rate_hz']:.0f} Hz")
        if st.get("live"):
            print(f"  live view {st['live']}: open it in Foxglove or Lichtblick (docs/live.md; "
                  "layout docs/arrowd-layout.json)", flush=True)

        bar = Progress("homing")
        client.call("home")
        st = wait_motion(client, "homing", bar)
        p = st["pose"]
        bar.done(f"{st['state']} at x {p[0]:+.4f} y {p[1]:+.4f} z {p[2]:+.4f} m, "
                 f"theta {math.degrees(p[3]):+.3f} deg")

        for name, label in RUNS:
            client.call("set_controller", {"name": name})
            # the new controller takes over at rest; let it settle for a fixed simulated time so
            # that each run starts from the same state whatever the wall clock did meanwhile
            bar = Progress(f"{label} holds X0")
            hold_cycles(client, SETTLE_S, bar)
            bar.done(f"{SETTLE_S:g} s (simulated)")
            path = out / f"{name}.npz"
            bar = Progress(f"run, {label}")
            # the daemon records only under its runs_dir (DIR/runs here): a new name there, then
            # the file is moved to DIR
            res = client.call("run", dict(params, record=f"demo-{name}-{os.getpid()}-{time.time_ns()}.npz"))
            st = wait_motion(client, "running", bar)
            rec = st.get("last_record") or {}
            if rec.get("path") != res.get("record") or rec.get("error") or not os.path.exists(rec["path"]):
                raise DemoError(f"the run with {label} was not recorded: {rec}")
            os.replace(rec["path"], path)
            bar.done(f"{rec['rows']} rows of {res['samples']} samples, "
                     f"{rec['dropped_rows']} dropped -> {path.name}")
            run, model, rms = evaluate(path)
            results[name] = {"run": run, "model": model, "rms": rms, "rows": rec["rows"]}
            print(f"  {'':<22} RMS_J {rms['rms_j_mm']:.4f} mm, RMS_T {rms['rms_t_mm']:.4f} mm, "
                  f"RMS_R {rms['rms_r_deg']:.3e} deg", flush=True)

        client.close()
        client = None
        bar = Progress("stopping arrowd")
        code = stop_daemon(proc)
        if code != 0:
            raise DemoError(f"arrowd exited with code {code} after SIGTERM; see {out / 'arrowd.log'}")
        bar.done("exit code 0")

        print()
        print(f"Tracking on {what} ({results['l1']['rows']} cycles at "
              f"{1 / results['l1']['run'].meta['dt']:.0f} Hz, soft plant over CAN, arrowd.metrics):")
        print(table(results))
        names = ("m_as", "m_ap", "m_p", "I_p")
        for name, label in RUNS[:2]:
            th = results[name]["run"]["est"][-1]
            true = results[name]["model"].theta_true
            friction = (f", viscous {th[4]:.3g} N s/m, Coulomb {th[5]:.3g} N"
                        if name == "extended_l1_friction" else "")
            print(f"  {label}'s Theta_hat at the end: "
                  + ", ".join(f"{n} {v:.3g} / {t:.3g}" for n, v, t in zip(names, th, true))
                  + " (estimate / model)" + friction)
        plots = write_plots(out, results)
        print()
        for name, _ in RUNS:
            print(f"run file    {out / (name + '.npz')}   (arrowctl report FILE --plot DIR)")
        if plots:
            print(f"plots       {out / 'plots'}: comparison.png, and in "
                  + " and ".join(f"{n}/" for n, _ in RUNS)
                  + " joint_errors, cartesian_errors, forces, estimates (.png)")
        else:
            print("plots       none: matplotlib is not installed (pip install 'arrowd[plot]')")
        print(f"daemon log  {out / 'arrowd.log'}")
        print(f"done in {time.monotonic() - t_start:.0f} s")
        rc = 0
    except DemoError as exc:
        print(f"\narrowd demo: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("\narrowd demo: interrupted", file=sys.stderr)
        rc = 130
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            stop_daemon(proc)
        try:
            os.rmdir(sockdir)
        except OSError:
            pass
    return rc


if __name__ == "__main__":
    sys.exit(main())
