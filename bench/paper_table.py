#!/usr/bin/env python3
"""The paper's comparison (Table 3) reproduced on the software plant, without CAN.

PD, L1, extended L1 and extended L1 with friction columns run at 5 kHz on docs/PAPER.md's reference
trajectory against
``sim_plant.dynamics.RobotPlant``; controller and plant are stepped in one loop with the cycle's
transport delay of docs/CONVENTIONS.md (measure at t_k, compute, the drives apply the previous cycle's force over
[t_k, t_k+1], the new one is kept for the next step).  The encoder offsets are taken as found by
homing (subtracted from the reading); velocity comes from the quantised positions through
``arrowd.control.VelocityEstimator``.

Prints Table 3 (RMS_J, RMS_T, RMS_R of eqs. 25-28 and extended L1's improvement over L1), the row of
Table 2's Xi, the row of extended L1 + friction and its improvement, the final Theta_hat of both
against the plant's true values, the RMS of the internal forces
(I - R) Gamma with and without the projection of eq. 24, the cost of one plant step plus controller
step, and simulated seconds per wall second.

    bench/paper_table.py [--config FILE] [--json FILE] [--payload KG --at S] [--plot DIR]
                         [--moves N] [--jobs N] [--substeps N] [--rt-norm MODE]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from arrowd.config import load_config, load_model  # noqa: E402
from arrowd.control import VelocityEstimator, make_controller  # noqa: E402
from arrowd.metrics import improvement_pct, tracking_rms_paper_units  # noqa: E402
from arrowd.model import FRICTION_NAMES, THETA_NAMES  # noqa: E402
from arrowd.trajectory import plan_moves, reference_trajectory  # noqa: E402
from sim_plant.dynamics import RobotPlant  # noqa: E402

DT = 1.0 / 5000.0
TABLE2_XI = np.array([1.0, 1.0, 1.0, 0.005])
PAPER = {"l1": (0.0496, 0.0343, 4.7e-3), "extended_l1": (0.0102, 0.0074, 1.2e-3)}

# set in main() before the worker pool forks, inherited by the workers
_CTX: dict = {}


def simulate(name: str, control_cfg, plant_cfg, model, traj, *, record_theta: bool = False) -> dict:
    """One closed-loop run; returns the true joint positions, commands and timing."""
    plant = RobotPlant(model, plant_cfg, DT, X0=traj.X[0])
    ctrl = make_controller(name, control_cfg, DT, model.n_joints)
    vel = VelocityEstimator(DT, model.n_joints, control_cfg.velocity_cutoff_hz)
    N = len(traj)
    n = model.n_joints
    Q = np.empty((N, n))
    F = np.empty((N, n))          # command sent (after projection and saturation)
    G = np.empty((N, n))          # the same before projection
    TH = np.empty((N, ctrl.n_params)) if record_theta else None
    offsets = plant.encoder_offsets_m          # what homing finds
    q0 = plant.measured_positions() - offsets
    ctrl.reset(q0)
    vel.reset(q0)
    pending = np.zeros(n)                      # the force the drives apply over the next step
    tq, tY, tR, tqd, tqdd = traj.q, traj.Y, traj.R, traj.qdot, traj.qddot
    t_ctrl = 0.0
    perf = time.perf_counter
    t_start = perf()
    for k in range(N):
        qm = plant.measured_positions() - offsets
        Q[k] = plant.q
        c0 = perf()
        qdot = vel.update(qm)
        out = ctrl.step(qm, qdot, tq[k], tqd[k], tqdd[k], tY[k], tR[k])
        t_ctrl += perf() - c0
        plant.step(pending)
        pending[:] = out.force_n
        F[k] = out.force_n
        np.add(out.feedback_n, out.adaptive_n, out=G[k])
        G[k] += out.feedforward_n
        if TH is not None:
            TH[k] = ctrl.estimates()["Theta_hat"]
    wall = perf() - t_start
    return {"Q": Q, "F": F, "G": G, "TH": TH, "wall_s": wall, "ctrl_us": t_ctrl / N * 1e6,
            "step_us": wall / N * 1e6, "estimates": ctrl.estimates()}


def _job(spec):
    key, name, ccfg, pcfg, record = spec
    return key, simulate(name, ccfg, pcfg, _CTX["model"], _CTX["traj"], record_theta=record)


def internal_rms_n(R: np.ndarray, F: np.ndarray) -> float:
    """RMS over samples of the 2-norm of the internal part (I - R) F."""
    internal = F - np.einsum("kij,kj->ki", R, F)
    return float(np.sqrt(np.mean(np.sum(internal ** 2, axis=1))))


def windowed_rms(e: np.ndarray, w: int) -> np.ndarray:
    """sqrt of the moving mean (window w samples, trailing) of sum_i e_i^2."""
    s = np.concatenate([[0.0], np.cumsum(np.sum(e * e, axis=1))])
    out = np.empty(e.shape[0])
    idx = np.arange(e.shape[0])
    lo = np.maximum(idx + 1 - w, 0)
    out[:] = np.sqrt((s[idx + 1] - s[lo]) / (idx + 1 - lo))
    return out


def payload_report(traj, Q, at_s: float) -> dict:
    """RMS_J before and after the step, and the time until the 20 ms windowed RMS is back under twice
    the level of the second before the step."""
    e = traj.q - Q
    t = traj.t
    before = (t >= at_s - 1.0) & (t < at_s)
    after = t >= at_s
    pre = float(np.sqrt(np.sum(np.mean(e[before] ** 2, axis=0))))
    post = float(np.sqrt(np.sum(np.mean(e[after] ** 2, axis=0))))
    wr = windowed_rms(e, int(round(0.02 / DT)))
    ka = int(np.argmax(after))
    peak_k = ka + int(np.argmax(wr[ka:ka + int(round(1.0 / DT))]))
    if wr[peak_k] < 2.0 * pre:
        rec = 0.0                     # never left the band
    else:
        below = np.flatnonzero(wr[peak_k:] < 2.0 * pre)
        rec = float(t[peak_k + below[0]] - at_s) if below.size else float("nan")
    return {"rms_j_before_mm": pre * 1e3, "rms_j_after_mm": post * 1e3,
            "peak_windowed_mm": float(wr[peak_k]) * 1e3, "peak_over_pre": float(wr[peak_k]) / pre,
            "recovery_s": rec}


def plots(directory: Path, traj, res: dict, theta_true) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    files = []
    fig, axes = plt.subplots(6, 1, sharex=True, figsize=(9, 11))
    for name, label in (("l1", "L1"), ("extended_l1", "extended L1")):
        e = (traj.q - res[name]["Q"]) * 1e3
        for i in range(6):
            axes[i].plot(traj.t, e[:, i], lw=0.6, label=label)
            axes[i].set_ylabel(f"e_q{i + 1} (mm)")
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Joint tracking errors (cf. the paper's Fig. 4)")
    fig.tight_layout()
    p = directory / "joint_errors.png"
    fig.savefig(p, dpi=110)
    files.append(str(p))
    plt.close(fig)
    TH = res["extended_l1"]["TH"]
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9, 8))
    for j, nm in enumerate(THETA_NAMES):
        axes[j].plot(traj.t, TH[:, j], lw=0.8, label="estimate")
        axes[j].axhline(theta_true[j], color="k", ls="--", lw=0.8, label="true")
        axes[j].set_ylabel(nm + (" (kg m^2)" if nm == "I_p" else " (kg)"))
    axes[0].legend(loc="lower right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Theta_hat of extended L1 (cf. the paper's Fig. 6)")
    fig.tight_layout()
    p = directory / "theta_hat.png"
    fig.savefig(p, dpi=110)
    files.append(str(p))
    plt.close(fig)
    return files


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "arrow.yaml"))
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--payload", type=float, default=0.0, metavar="KG")
    ap.add_argument("--at", type=float, default=5.0, metavar="SECONDS")
    ap.add_argument("--plot", metavar="DIR")
    ap.add_argument("--moves", type=int, default=None, help="only the first N moves (quick runs)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--substeps", type=int, default=None, help="override plant.substeps")
    ap.add_argument("--rt-norm", choices=("current", "running_max", "window"), default=None)
    ap.add_argument("--xi", type=float, nargs=4, default=None, help="override the tuned Xi")
    args = ap.parse_args(argv)

    cfg = load_config(args.config)
    model = load_model(cfg)
    cc = cfg.control
    if args.rt_norm:
        cc = replace(cc, l1=replace(cc.l1, rt_norm=args.rt_norm))
    if args.xi:
        cc = replace(cc, xi=np.array(args.xi))
    pc = cfg.plant
    if args.substeps:
        pc = replace(pc, substeps=args.substeps)
    if args.payload > 0:
        pc = replace(pc, payload_kg=args.payload, payload_at_s=args.at)
    start, moves, rests = reference_trajectory(args.moves)
    t0 = time.perf_counter()
    traj = plan_moves(model, start, moves, DT, **rests)
    t_traj = time.perf_counter() - t0
    _CTX.update(model=model, traj=traj)
    no_proj = replace(cc, projection=False)
    specs = [
        ("extended_l1", "extended_l1", cc, pc, True),
        ("extended_l1_friction", "extended_l1_friction", cc, pc, True),
        ("table2", "extended_l1", replace(cc, xi=TABLE2_XI), pc, True),
        ("l1", "l1", cc, pc, False),
        ("pd", "pd", cc, pc, False),
        ("l1_noproj", "l1", no_proj, pc, False),
        ("extended_l1_noproj", "extended_l1", no_proj, pc, False),
    ]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with mp.get_context("fork").Pool(args.jobs) as pool:
            res = dict(pool.map(_job, specs, chunksize=1))
    else:
        res = dict(map(_job, specs))
    t_runs = time.perf_counter() - t0

    rows = {k: tracking_rms_paper_units(model, traj.X, traj.q, r["Q"]) for k, r in res.items()}
    imp = {m: improvement_pct(rows["l1"][f"{m}_{u}"], rows["extended_l1"][f"{m}_{u}"])
           for m, u in (("rms_j", "mm"), ("rms_t", "mm"), ("rms_r", "deg"))}
    imp2 = {m: improvement_pct(rows["l1"][f"{m}_{u}"], rows["table2"][f"{m}_{u}"])
            for m, u in (("rms_j", "mm"), ("rms_t", "mm"), ("rms_r", "deg"))}
    theta_true = model.theta_true.copy()
    if args.payload > 0:
        theta_true[2] += args.payload
    imp_f = {m: improvement_pct(rows["l1"][f"{m}_{u}"], rows["extended_l1_friction"][f"{m}_{u}"])
             for m, u in (("rms_j", "mm"), ("rms_t", "mm"), ("rms_r", "deg"))}
    th = res["extended_l1"]["estimates"]["Theta_hat"]
    th2 = res["table2"]["estimates"]["Theta_hat"]
    thf = res["extended_l1_friction"]["estimates"]["Theta_hat"]
    # the plant's friction, as the model's friction columns read it (one coefficient for every rail)
    pc_true = pc
    friction_true = np.array([pc_true.viscous_n_s_per_m if pc_true.viscous_enabled else 0.0,
                              pc_true.coulomb_force_n if pc_true.coulomb_enabled else 0.0])
    theta_true_f = np.concatenate([theta_true, friction_true])
    internal = {k: internal_rms_n(traj.R, res[k]["F"]) for k in res}
    internal_pre = {k: internal_rms_n(traj.R, res[k]["G"]) for k in res}
    sim_s = traj.duration_s
    step_us = float(np.median([r["step_us"] for r in res.values()]))
    ctrl_us = {k: res[k]["ctrl_us"] for k in ("pd", "l1", "extended_l1", "extended_l1_friction")}
    sim_per_wall = sim_s / float(np.median([r["wall_s"] for r in res.values()]))

    xi = cc.xi
    print(f"Reference trajectory: {len(moves)} moves, {sim_s:.2f} s at {1 / DT:.0f} Hz "
          f"({len(traj)} samples, planned in {t_traj:.2f} s); output unit {cc.output_unit_n:g} N; "
          f"||r_t||: {cc.l1.rt_norm}; velocity filter {cc.velocity_cutoff_hz:g} Hz"
          + (f"; payload {args.payload:g} kg at {args.at:g} s" if args.payload > 0 else ""))
    print()
    print(f"{'':34s} {'RMS_J (mm)':>11s} {'RMS_T (mm)':>11s} {'RMS_R (deg)':>12s}")
    labels = [("pd", "PD (A_m r of Table 2)"), ("l1", "L1 adaptive control"),
              ("extended_l1", f"extended L1, Xi = {np.array2string(xi, separator=', ')}"),
              ("table2", "extended L1, Table 2 Xi"),
              ("extended_l1_friction", "extended L1 + friction columns")]
    for k, lab in labels:
        r = rows[k]
        print(f"{lab:34s} {r['rms_j_mm']:11.4f} {r['rms_t_mm']:11.4f} {r['rms_r_deg']:12.2e}")
    print(f"{'improvement (tuned Xi)':34s} {imp['rms_j']:10.1f}% {imp['rms_t']:10.1f}% {imp['rms_r']:11.1f}%")
    print(f"{'improvement (Table 2 Xi)':34s} {imp2['rms_j']:10.1f}% {imp2['rms_t']:10.1f}% {imp2['rms_r']:11.1f}%")
    print(f"{'improvement (+ friction)':34s} {imp_f['rms_j']:10.1f}% {imp_f['rms_t']:10.1f}% {imp_f['rms_r']:11.1f}%")
    for k in ("l1", "extended_l1"):
        pj, pt, pr = PAPER[k]
        print(f"{'paper: ' + k:34s} {pj:11.4f} {pt:11.4f} {pr:12.2e}")
    print(f"{'paper: improvement':34s} {79.43:10.1f}% {78.59:10.1f}% {74.1:11.1f}%")
    print()
    print(f"{'Theta':8s} {'true':>8s} {'tuned Xi':>10s} {'ratio':>7s} {'Table 2 Xi':>11s} {'ratio':>7s}")
    for j, nm in enumerate(THETA_NAMES):
        print(f"{nm:8s} {theta_true[j]:8.4f} {th[j]:10.4f} {th[j] / theta_true[j]:7.3f} "
              f"{th2[j]:11.4f} {th2[j] / theta_true[j]:7.3f}")
    print()
    xif = cc.friction.xi
    print(f"extended L1 + friction, Xi = {np.array2string(xif, separator=', ')}, Coulomb smoothing "
          f"{cc.friction.smoothing_m_s * 1e3:g} mm/s:")
    print(f"{'Theta':18s} {'true':>8s} {'estimate':>10s} {'ratio':>7s}")
    for j, nm in enumerate(THETA_NAMES + FRICTION_NAMES):
        print(f"{nm:18s} {theta_true_f[j]:8.4f} {thf[j]:10.4f} {thf[j] / theta_true_f[j]:7.3f}")
    print()
    print("internal forces RMS ||(I - R) Gamma|| (N): command sent / before the projection")
    for k, lab in (("l1", "L1, projection on"), ("l1_noproj", "L1, projection off"),
                   ("extended_l1", "extended L1, projection on"),
                   ("extended_l1_noproj", "extended L1, projection off")):
        print(f"  {lab:30s} {internal[k]:9.4f} / {internal_pre[k]:9.4f}")
    print("RMS_J without the projection (mm): "
          f"L1 {rows['l1_noproj']['rms_j_mm']:.4f}, extended L1 {rows['extended_l1_noproj']['rms_j_mm']:.4f}")
    pay = None
    if args.payload > 0:
        pay = {k: payload_report(traj, res[k]["Q"], args.at) for k in ("pd", "l1", "extended_l1")}
        print()
        print(f"payload {args.payload:g} kg at {args.at:g} s: RMS_J (mm) in the second before / after the step,"
              " time until the 20 ms RMS is back under twice the pre-step level")
        for k, p in pay.items():
            print(f"  {k:12s} {p['rms_j_before_mm']:.4f} / {p['rms_j_after_mm']:.4f}   peak {p['peak_windowed_mm']:.4f}"
                  f" ({p['peak_over_pre']:.2f} x pre)   recovery {p['recovery_s'] * 1e3:.1f} ms")
    print()
    print(f"cost of one plant step + controller step: {step_us:.1f} us (controller alone: "
          + ", ".join(f"{k} {v:.1f} us" for k, v in ctrl_us.items()) + ")")
    print(f"simulated seconds per wall second (one run, one core): {sim_per_wall:.3f}; "
          f"{len(specs)} runs in {t_runs:.1f} s on {args.jobs} worker(s)")

    files = []
    if args.plot:
        try:
            files = plots(Path(args.plot), traj, res, theta_true)
            print("plots: " + ", ".join(files))
        except ImportError:
            print("plots: matplotlib is not installed (pip install arrowd[plot])")
    if args.json:
        data = {
            "controllers": {k: rows[k] for k in ("pd", "l1", "extended_l1", "extended_l1_friction")},
            "improvement_pct": imp,
            "improvement_pct_friction": imp_f,
            "theta_hat_friction": dict(zip(THETA_NAMES + FRICTION_NAMES, map(float, thf))),
            "theta_true_friction": dict(zip(THETA_NAMES + FRICTION_NAMES, map(float, theta_true_f))),
            "xi_friction": list(map(float, xif)),
            "theta_hat": dict(zip(THETA_NAMES, map(float, th))),
            "theta_true": dict(zip(THETA_NAMES, map(float, theta_true))),
            "sim_seconds_per_wall_second": sim_per_wall,
            "table2": {**rows["table2"], "xi": TABLE2_XI.tolist(), "improvement_pct": imp2,
                       "theta_hat": dict(zip(THETA_NAMES, map(float, th2)))},
            "xi": list(map(float, xi)),
            "internal_force_rms_n": {k: internal[k] for k in internal},
            "step_cost_us": step_us,
            "controller_step_us": ctrl_us,
            "rt_norm": cc.l1.rt_norm,
        }
        if pay is not None:
            data["payload"] = {"mass_kg": args.payload, "at_s": args.at, **pay}
        Path(args.json).write_text(json.dumps(data, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
