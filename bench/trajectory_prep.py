#!/usr/bin/env python3
"""Trajectory preparation: time to check a whole trajectory, time to first motion, peak memory.

For moves (a YAML file of point-to-point moves) and sample files (CSV, 50 samples per second with
velocities and accelerations) of 2 s, 60 s and 600 s, each case in a fresh process (its peak
resident memory is then the case's own), with the daemon's own code (``config/sim.yaml``):

- ``prepare_s``: the whole trajectory prepared and checked in blocks (IK, Jacobians, Y_d, R, every
  limit), as the supervisor does when it cannot check ahead of the motion; ``x_real_time`` is the
  trajectory's duration over that time;
- ``start_s``: from reading the file to the ring of the first blocks ready for the cycle, with the
  daemon's start rule (``trajectory.start_budget_s``, ``ahead_margin``): what a run request waits
  before the robot moves (the socket and the pipe add milliseconds);
- ``peak_mb``: the process's peak resident memory over the whole case: the file, the start, then
  every block of the trajectory through the ring (a consumer that takes each block as soon as it
  is written, so the producer runs flat out), then the whole check.

- with ``--daemon``: the same files through a real ``arrowd`` on the soft plant (``config/sim.yaml``,
  homed first; sample files uploaded in chunks as arrowctl does, ``upload_s``, then run with an
  approach): ``start_s`` from the ``run`` request to its reply (the robot is moving then), and
  the peak resident memory of the supervisor and the cycle process (``VmHWM``) after a few seconds
  of the motion, as ``daemon_peak_mb`` (sum of both; the libraries both map, numpy, scipy, numba and
  LLVM, count twice there), and ``daemon_pss_mb``: their proportional set size at that moment
  (shared pages counted once);
- with ``--lock-memory``: a daemon whose cycle locks its memory (``loop.lock_memory``, a cell's
  setting; the cycle paced by the clock), idle 3 s after the drives are up, then homed and running
  each file as ``--daemon`` does: ``daemon_pss_mb``, ``cycle_rss_mb`` and ``cycle_locked_mb``, what
  the cycle holds resident and locked (``Locked`` of its smaps_rollup; ``VmLck`` counts whole locked
  mappings, touched or not), and the state the run was in when measured;
- with ``--command`` (or ``--only-command``, without the cases above): what a user waits for,
  ``arrowctl run FILE --approach --no-wait`` as a process against a daemon on the soft plant
  (``config/sim.yaml``, homed once), ``--repeat`` times per file (each run stopped, the next one
  approaching from there): ``moving_s`` from the command's start to the daemon's state
  ``running`` (polled every 5 ms on a connection of its own), ``reply_s`` to arrowctl's exit,
  ``arrowctl_cpu_s`` the CPU time arrowctl used (what a loaded machine does not inflate); the
  median of each, every figure, and the load average at the end; ``--compare-tree DIR``: the
  arrowctl of another checkout too, alternated run by run (a before and after in one sitting).

    bench/trajectory_prep.py [--durations 2 60 600] [--daemon] [--lock-memory] [--command]
                             [--only-command] [--repeat 5] [--compare-tree DIR]
                             [--kinds moves samples] [--json FILE]

A benchmark: prints figures, never fails on a time.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _moves(duration_s: float):
    """Point-to-point moves across the workspace (1.0 s each, 0.25 s rests), at least ``duration_s``."""
    rng = np.random.default_rng(1)
    out, t = [], 0.0
    while t < duration_s - 0.25:
        x, y, z, th = rng.uniform([-0.25, -0.05, -0.34, -0.2], [0.25, 0.05, -0.26, 0.2])
        out.append((float(x), float(y), float(z), float(np.degrees(th))))
        t += 1.25
    return out


def write_case(kind: str, duration_s: float, directory: Path) -> Path:
    from arrowd.config import load_config, load_model
    from arrowd.trajectory import Move
    from arrowd.trajectory.plan import moves_plan

    targets = _moves(duration_s)
    if kind == "moves":
        p = directory / f"moves_{duration_s:g}s.yaml"
        lines = ["moves:"] + [f"  - {{to: [{x:.4f}, {y:.4f}, {z:.4f}, {th:.3f}], duration: 1.0, rest: 0.25}}"
                              for x, y, z, th in targets]
        p.write_text("\n".join(lines) + "\n")
        return p
    cfg = load_config(ROOT / "config" / "sim.yaml")
    model = load_model(cfg)
    X0 = np.array(model.home_pose)
    plan = moves_plan(X0, [Move((x, y, z, float(np.radians(th))), 1.0, 0.25) for x, y, z, th in targets],
                      0.02)
    t, X, Xd, Xdd = plan.cartesian(0, plan.n_samples)
    p = directory / f"samples_{duration_s:g}s.csv"
    with open(p, "w") as f:
        f.write("t,x,y,z,theta,vx,vy,vz,vtheta,ax,ay,az,atheta\n")
        for row in np.column_stack([t, X, Xd, Xdd]):
            f.write(",".join(f"{v:.9g}" for v in row) + "\n")
    return p


def run_case(path: str) -> dict:
    """One case in this process (see the module)."""
    from arrowd.config import load_config, load_model
    from arrowd.trajectory import files
    from arrowd.trajectory.check import check_limits
    from arrowd.trajectory.plan import moves_plan, samples_plan
    from arrowd.trajectory.stream import TrajectoryStreamer

    cfg = load_config(ROOT / "config" / "sim.yaml")
    model = load_model(cfg)
    dt = cfg.loop.period_s
    tc = cfg.trajectory
    X0 = np.array(model.home_pose)

    def check(blk, k0, before, after):
        check_limits(model, blk, cfg.safety, cfg.control.force_limit_n, k0, hold_before=before,
                     hold_after=after)

    def streamer(plan, budget):
        return TrajectoryStreamer(model, plan, check, block_samples=tc.block_samples(dt), slots=tc.slots,
                                  start_budget_s=budget, ahead_margin=tc.ahead_margin)

    def plan_of(traj):
        if traj.kind == "moves":
            return moves_plan(X0, traj.to_moves(), dt)
        return samples_plan(traj, dt, X0, 1.0)

    from arrowd.trajectory.stream import warm_up

    warm_up(model)                                   # as the supervisor does before it serves
    plan_of(files.load_trajectory(path))          # imports and first calls out of the figures
    t0 = time.perf_counter()
    traj = files.load_trajectory(path, model)
    plan = plan_of(traj)
    st = streamer(plan, tc.start_budget_s)
    report = st.prepare()
    start_s = time.perf_counter() - t0
    # every block through the ring: a consumer that leaves each block as soon as the next is in
    while True:
        did = st.step()
        if did is None:
            break
        st.ring.header[3] = max(st.next_ring_block - 1, 0)
    st.close()
    whole = streamer(plan, float("inf"))
    t1 = time.perf_counter()
    whole.prepare()
    prepare_s = time.perf_counter() - t1
    whole.close()
    duration = plan.duration_s
    return {"duration_s": round(duration, 3), "samples": plan.n_samples, "prepare_s": round(prepare_s, 3),
            "x_real_time": round(duration / prepare_s, 1), "start_s": round(start_s, 3),
            "checked_ahead": report.ahead, "checked_before_start_s": round(report.checked * dt, 2),
            "peak_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def _vm(pid: int, key: str, where: str = "status") -> float:
    """A ``kB`` field of /proc/PID/status (or smaps_rollup), in MiB."""
    for line in Path(f"/proc/{pid}/{where}").read_text().splitlines():
        if line.startswith(key + ":"):
            return float(line.split()[1]) / 1024
    return 0.0


def _daemon_memory(pid: int) -> dict:
    """Both processes' memory now: VmHWM of each, PSS of both, the cycle's resident and locked."""
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    mb = {"supervisor": _vm(pid, "VmHWM")}
    pss = _vm(pid, "Pss", "smaps_rollup")
    out = {"supervisor_pss_mb": round(pss, 1)}
    for k in kids:           # the cycle process, not multiprocessing's tracker
        if b"resource_tracker" not in Path(f"/proc/{k}/cmdline").read_bytes():
            mb["cycle"] = _vm(int(k), "VmHWM")
            out["cycle_pss_mb"] = round(_vm(int(k), "Pss", "smaps_rollup"), 1)
            pss += out["cycle_pss_mb"]
            out["cycle_rss_mb"] = round(_vm(int(k), "VmRSS"), 1)
            out["cycle_locked_mb"] = round(_vm(int(k), "Locked", "smaps_rollup"), 1)
    out.update(daemon_peak_mb=round(sum(mb.values()), 1), daemon_pss_mb=round(pss, 1),
               processes_mb={k: round(v, 1) for k, v in mb.items()})
    return out


@contextlib.contextmanager
def _daemon(config: Path, tmp: str):
    """``arrowd --config config`` in ``tmp``, up with its drives disabled: (process, client)."""
    from arrowd.server.client import Client

    sock = str(Path(tmp) / "arrowd.sock")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    log = open(Path(tmp) / "arrowd.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(config), "--socket", sock],
                            cwd=tmp, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 300
        while not os.path.exists(sock):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"arrowd did not start: {(Path(tmp) / 'arrowd.log').read_text()[-2000:]}")
            time.sleep(0.2)
        with Client(sock, timeout=600) as c:
            while c.call("status")["state"] != "disabled":
                time.sleep(0.2)
            yield proc, c
    finally:
        proc.send_signal(15)
        proc.wait(120)
        log.close()


def locked_daemon_memory(paths: dict) -> dict:
    """A daemon whose cycle locks its memory (``loop.lock_memory``, a cell's setting; mlockall is a
    real-time setting, so the cycle is paced by the clock, the soft plant in its process; the
    overrun and feedback faults off, windows of 20 mm following error and 5 mm redundancy
    residual: this cycle with its
    plant overruns every period and tracks loosely, and what is measured is memory): its memory
    3 s after the drives are up (state ``disabled``, as ``idle``), then each file of ``paths`` run
    as :func:`daemon_cases` runs them (``moving``: the memory after 3 s of each motion)."""
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "locked.yaml"
        config.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\nloop:\n  pacing: realtime\n"
                          "  lock_memory: true\nsafety:\n  overrun_limit: 1000000\n"
                          "  feedback_missing_cycles: 1000000\n  following_error_m: 0.02\n"
                          "  encoder_residual_m: 0.005\n")
        with _daemon(config, tmp) as (proc, c):
            time.sleep(3.0)
            return {"idle": _daemon_memory(proc.pid), "moving": _run_cases(proc, c, paths)}


def daemon_cases(paths: dict) -> dict:
    """Each moves file through a real daemon (see the module); one daemon, homed once."""
    with tempfile.TemporaryDirectory() as tmp:
        with _daemon(ROOT / "config" / "sim.yaml", tmp) as (proc, c):
            return _run_cases(proc, c, paths)


def _run_cases(proc, c, paths: dict, motion_s: float = 3.0) -> dict:
    """Home, then each file of ``paths`` run for ``motion_s`` and stopped: start, upload and the
    memory during the motion, per file."""
    from arrowd.cli.run import send_trajectory
    from arrowd.trajectory import files

    out = {}
    c.call("home", {"wait": True})
    for name, path in paths.items():
        traj = files.load_trajectory(path)
        t0 = time.perf_counter()
        params = send_trajectory(c, traj)          # as arrowctl sends a file read whole
        params["approach"] = traj.kind == "samples"
        upload_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        reply = c.call("run", params)
        start_s = time.perf_counter() - t0
        t_end = time.monotonic() + motion_s
        while time.monotonic() < t_end:
            time.sleep(0.2)
        memory = _daemon_memory(proc.pid)
        st = c.call("status")
        memory.update(state=st["state"], fault=(st.get("fault") or {}).get("kind"))
        c.call("stop")
        while c.call("status")["state"] not in ("ready", "fault"):
            time.sleep(0.1)
        out[name] = {"start_s": round(start_s, 3), "upload_s": round(upload_s, 3),
                     "prepare": reply.get("prepare"), **memory}
    return out


def _arrowctl() -> list[str]:
    """The ``arrowctl`` command of this interpreter (its console script, else ``-m arrowd.cli``)."""
    script = Path(sys.executable).with_name("arrowctl")
    return [str(script)] if script.exists() else [sys.executable, "-m", "arrowd.cli"]


def _timed_run(c, path: Path, env: dict, poll_s: float) -> tuple[float, float, float]:
    """One ``arrowctl run PATH --approach --no-wait`` (see :func:`command_cases`), then stopped:
    (moving_s, reply_s, arrowctl's CPU s)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    cmd = subprocess.Popen(_arrowctl() + ["--socket", c.path, "--timeout", "60", "run", str(path),
                                          "--approach", "--no-wait"],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t_moving = None
    while t_moving is None:
        if c.call("status")["state"] == "running":
            t_moving = time.perf_counter() - t0
        elif cmd.poll() is not None and cmd.returncode != 0:
            raise SystemExit(f"arrowctl run {path}: {cmd.stderr.read().decode()}")
        else:
            time.sleep(poll_s)
    cmd.communicate(timeout=120)
    t_reply = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)         # arrowctl's: it was waited for
    if cmd.returncode != 0:
        raise SystemExit(f"arrowctl run {path}: exit {cmd.returncode}")
    c.call("stop")
    while c.call("status")["state"] not in ("ready", "fault"):
        time.sleep(0.05)
    return t_moving, t_reply, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime


def command_cases(paths: dict, repeat: int = 5, poll_s: float = 0.005,
                  compare_tree: Path | None = None) -> dict:
    """``arrowctl run FILE --approach --no-wait`` against a daemon on the soft plant
    (``config/sim.yaml``, homed once), ``repeat`` times per file: ``moving_s`` from the command's
    start (the process spawned) to the daemon's state ``running`` (polled every ``poll_s`` on a
    connection of its own), ``reply_s`` to arrowctl's exit (the ``run`` reply printed),
    ``arrowctl_cpu_s`` its CPU time; each run is then stopped and the next one approaches from
    where it stopped.  The median of each; a first run before them writes arrowctl's bytecode
    cache (an installed package has it) and is not counted.  ``compare_tree``: the arrowctl of
    that checkout too (its ``arrowd`` first on the path), alternated run by run with this one's
    against the same daemon, as ``NAME (COMPARE_TREE)``."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    env.pop("PYTHONDONTWRITEBYTECODE", None)      # an installed arrowctl has its bytecode cached
    trees = {"": env}
    if compare_tree is not None:
        trees[f" ({compare_tree})"] = dict(env, PYTHONPATH=str(Path(compare_tree).resolve()))
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        with _daemon(ROOT / "config" / "sim.yaml", tmp) as (proc, c):
            c.call("home", {"wait": True})
            for name, path in paths.items():
                runs: dict[str, list] = {tag: [] for tag in trees}
                for k in range(repeat + 1):           # the first run caches bytecode: not counted
                    for tag, tree_env in trees.items():
                        figures = _timed_run(c, path, tree_env, poll_s)
                        if k:
                            runs[tag].append(figures)
                for tag, figures in runs.items():
                    moving, reply, cpu = (list(col) for col in zip(*figures))
                    out[name + tag] = {"moving_s": round(float(np.median(moving)), 3),
                                       "reply_s": round(float(np.median(reply)), 3),
                                       "arrowctl_cpu_s": round(float(np.median(cpu)), 3),
                                       "moving_s_all": [round(v, 3) for v in moving],
                                       "reply_s_all": [round(v, 3) for v in reply],
                                       "arrowctl_cpu_s_all": [round(v, 3) for v in cpu],
                                       "repeat": repeat,
                                       "load_average": [round(v, 2) for v in os.getloadavg()]}
    return out


def write_json(path: str, cases: dict, argv) -> None:
    """The figures as JSON, with the command that printed them, the date and the commit."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()
    args = argv if argv is not None else sys.argv[1:]
    Path(path).write_text(json.dumps({"bench": "bench/trajectory_prep.py " + " ".join(args),
                                      "date": datetime.date.today().isoformat(),
                                      "commit": commit, **cases}, indent=2) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--durations", type=float, nargs="+", default=[2.0, 60.0, 600.0])
    ap.add_argument("--kinds", nargs="+", choices=("moves", "samples"), default=["moves", "samples"],
                    help="the files: YAML moves, CSV samples (default both)")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--daemon", action="store_true", help="also the moves through a real daemon")
    ap.add_argument("--lock-memory", action="store_true",
                    help="also a daemon whose cycle locks its memory (loop.lock_memory, a cell's setting), idle")
    ap.add_argument("--command", action="store_true",
                    help="also `arrowctl run` of each sample file through a real daemon, from the command's start")
    ap.add_argument("--repeat", type=int, default=5, help="runs per file with --command (the median is printed)")
    ap.add_argument("--only-command", action="store_true",
                    help="only --command, on the sample files (no in-process cases)")
    ap.add_argument("--compare-tree", metavar="DIR", type=Path,
                    help="with --command: also the arrowctl of that checkout, alternated with this one's")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(args.case)))
        return 0
    cases, moves = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind in args.kinds:
            for d in args.durations:
                path = write_case(kind, d, Path(tmp))
                moves[f"{kind}_{d:g}s"] = path
                if args.only_command:
                    cases[f"{kind}_{d:g}s"] = {"file_mb": round(path.stat().st_size / 2 ** 20, 2)}
                    continue
                env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
                out = subprocess.run([sys.executable, __file__, "--case", str(path)], env=env,
                                     capture_output=True, text=True, check=True).stdout
                res = json.loads(out.strip().splitlines()[-1])
                res["file_mb"] = round(path.stat().st_size / 2 ** 20, 2)
                cases[f"{kind}_{d:g}s"] = res
        command = (command_cases(moves, args.repeat, compare_tree=args.compare_tree)
                   if args.command or args.only_command else {})
        daemon = daemon_cases(moves) if args.daemon and not args.only_command else {}
        locked = locked_daemon_memory(moves) if args.lock_memory and not args.only_command else None
    if command:
        print(f"arrowctl run FILE --approach --no-wait against arrowd (config/sim.yaml, homed), the median "
              f"of {args.repeat}: moving_s from the command's start to the state running, reply_s to "
              f"arrowctl's exit")
        for name, r in command.items():
            print(f"{name:16s} moving_s {r['moving_s']:.3f}  reply_s {r['reply_s']:.3f}  arrowctl CPU "
                  f"{r['arrowctl_cpu_s']:.3f} s (all {r['moving_s_all']}; "
                  f"load average {r['load_average']})")
            cases.setdefault(name, {})["command"] = r
    if args.only_command:
        if args.json:
            write_json(args.json, cases, argv)
        return 0
    print("trajectory preparation (config/sim.yaml, 5 kHz; each case in a fresh process)")
    print(f"{'case':16s} {'samples':>9s} {'prepare_s':>9s} {'x RT':>6s} {'start_s':>8s} {'ahead':>6s} "
          f"{'peak_mb':>8s} {'file_mb':>8s}")
    for name, r in cases.items():
        print(f"{name:16s} {r['samples']:9d} {r['prepare_s']:9.3f} {r['x_real_time']:6.1f} {r['start_s']:8.3f} "
              f"{str(r['checked_ahead']):>6s} {r['peak_mb']:8.1f} {r['file_mb']:8.2f}")
    if daemon:
        print("through arrowd (config/sim.yaml, homed; start_s: run request to reply, memory: VmHWM after "
              "3 s of motion, supervisor + cycle process)")
        for name, r in daemon.items():
            p = r["prepare"] or {}
            print(f"{name:16s} start_s {r['start_s']:.3f} (upload {r['upload_s']:.3f})  checked ahead "
                  f"{p.get('checked_ahead')}  "
                  f"daemon_peak_mb {r['daemon_peak_mb']:.1f} {r['processes_mb']}, "
                  f"PSS of both now {r['daemon_pss_mb']:.1f}")
            cases[name]["daemon"] = r
    if locked:
        idle = locked["idle"]
        print(f"arrowd with loop.lock_memory (the cycle paced by the clock), 3 s after the drives are up: PSS "
              f"of both {idle['daemon_pss_mb']:.1f} MB, cycle resident {idle.get('cycle_rss_mb')} MB, "
              f"of which locked {idle.get('cycle_locked_mb')} MB; after 3 s of each motion:")
        for name, r in locked["moving"].items():
            print(f"{name:16s} start_s {r['start_s']:.3f}  PSS of both {r['daemon_pss_mb']:.1f} MB, cycle "
                  f"resident {r.get('cycle_rss_mb')} MB, of which locked {r.get('cycle_locked_mb')} MB "
                  f"(state {r['state']}{', fault ' + r['fault'] if r['fault'] else ''})")
        cases["lock_memory"] = locked
    if args.json:
        write_json(args.json, cases, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
