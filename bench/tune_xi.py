#!/usr/bin/env python3
"""A grid of adaptation gains Xi for extended L1 + friction over the reference trajectory.

Each point of the grid (every combination of the values given for the six gains, in output units:
m_as, m_ap, m_p, I_p, viscous, Coulomb) is one closed-loop run of ``bench/paper_table.py``'s
``simulate`` (the software plant without CAN, one cycle of transport delay), on a process pool of
``--jobs`` workers (default: every core).  Prints the best points by RMS_J with RMS_T, RMS_R and the
final estimates against the plant's values, and writes the whole grid as CSV.

    bench/tune_xi.py [--m-as V ...] [--m-ap V ...] [--m-p V ...] [--i-p V ...]
                     [--viscous V ...] [--coulomb V ...] [--csv FILE] [--top N] [--jobs N]
                     [--moves N] [--config FILE]

A gain not given keeps the value of ``control.extended_l1_friction.xi`` in the config.
"""

from __future__ import annotations

import argparse
import csv
import itertools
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
sys.path.insert(0, str(ROOT / "bench"))

import paper_table  # noqa: E402

from arrowd.config import load_config, load_model  # noqa: E402
from arrowd.metrics import tracking_rms_paper_units  # noqa: E402
from arrowd.model import FRICTION_NAMES, THETA_NAMES  # noqa: E402
from arrowd.trajectory import plan_moves, reference_trajectory  # noqa: E402

GAINS = ("m_as", "m_ap", "m_p", "I_p", "viscous", "coulomb")
NAMES = THETA_NAMES + FRICTION_NAMES
_CTX: dict = {}                # set before the pool forks


def _run(xi: tuple[float, ...]) -> dict:
    cc, pc, model, traj = _CTX["cc"], _CTX["pc"], _CTX["model"], _CTX["traj"]
    ccfg = replace(cc, friction=replace(cc.friction, xi=np.array(xi, dtype=float)))
    r = paper_table.simulate("extended_l1_friction", ccfg, pc, model, traj)
    row = tracking_rms_paper_units(model, traj.X, traj.q, r["Q"])
    est = r["estimates"]["Theta_hat"]
    return {**{f"xi_{g}": v for g, v in zip(GAINS, xi)}, **row,
            **{f"est_{n}": float(v) for n, v in zip(NAMES, est)},
            "worst_ratio_error_pct": float(np.max(np.abs(est / _CTX["truth"] - 1.0)) * 100.0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "arrow.yaml"))
    for g in GAINS:
        ap.add_argument(f"--{g.replace('_', '-').lower()}", type=float, nargs="+", metavar="V")
    ap.add_argument("--csv", default=str(ROOT / "runs" / "tune_xi.csv"), metavar="FILE")
    ap.add_argument("--top", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--moves", type=int, default=None, help="only the first N moves (quick runs)")
    args = ap.parse_args(argv)

    cfg = load_config(args.config)
    model = load_model(cfg)
    cc, pc = cfg.control, cfg.plant
    shipped = cc.friction.xi
    axes = [getattr(args, g.replace("-", "_").lower()) or [float(shipped[i])] for i, g in enumerate(GAINS)]
    grid = list(itertools.product(*axes))
    start, moves, rests = reference_trajectory(args.moves)
    traj = plan_moves(model, start, moves, paper_table.DT, **rests)
    truth = np.concatenate([model.theta_true,
                            [pc.viscous_n_s_per_m if pc.viscous_enabled else np.nan,
                             pc.coulomb_force_n if pc.coulomb_enabled else np.nan]])
    _CTX.update(cc=cc, pc=pc, model=model, traj=traj, truth=truth)
    print(f"{len(grid)} points ({' x '.join(str(len(a)) for a in axes)}) over {traj.duration_s:.2f} s "
          f"of the reference trajectory, {args.jobs} worker(s)", flush=True)
    t0 = time.perf_counter()
    if args.jobs > 1 and len(grid) > 1:
        with mp.get_context("fork").Pool(args.jobs) as pool:
            rows = pool.map(_run, grid, chunksize=1)
    else:
        rows = list(map(_run, grid))
    wall = time.perf_counter() - t0
    rows.sort(key=lambda r: r["rms_j_mm"])
    out = Path(args.csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"{'Xi (m_as, m_ap, m_p, I_p, viscous, Coulomb)':44s} {'RMS_J mm':>9s} {'RMS_T mm':>9s} "
          f"{'RMS_R deg':>10s}  estimates / true - 1 (%)")
    for r in rows[:args.top]:
        xi = ", ".join(f"{r[f'xi_{g}']:g}" for g in GAINS)
        errs = " ".join(f"{(r[f'est_{n}'] / t - 1) * 100:+5.1f}" for n, t in zip(NAMES, truth))
        print(f"{xi:44s} {r['rms_j_mm']:9.5f} {r['rms_t_mm']:9.5f} {r['rms_r_deg']:10.3e}  {errs}")
    print(f"grid of {len(rows)} runs in {wall:.0f} s -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
