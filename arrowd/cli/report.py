"""``arrowctl report RUN_FILE``: the RMS tracking errors of a recorded run (eqs. 25-28), its final
estimates and, with ``--plot``, its figures; no daemon needed.  Imported only for ``report``: it
needs numpy and the robot model."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from arrowd.cli.calls import CommandFailed
from arrowd.cli.output import EXIT_OK, print_json
from arrowd.config import load_model
from arrowd.errors import ArrowdError
from arrowd.metrics import cartesian_errors, tracking_rms_paper_units
from arrowd.model import FRICTION_NAMES, THETA_NAMES
from arrowd.shipped import path as shipped_path
from arrowd.telemetry import load_run
from arrowd.telemetry.mcap import summarize as mcap_summary

DEFAULT_CONFIG = "arrow.yaml"        #: the shipped robot (config/arrow.yaml in the repository)


def run_and_config(run_file: str, config_arg: str | None, groups) -> tuple:
    """A run file and the configuration that describes its robot: ``--config``, else the one the
    run names, else the shipped robot.

    :raises CommandFailed: the run cannot be read or lacks a column group; ``--config`` is missing.
    """
    try:
        run = load_run(run_file)
    except (OSError, ValueError) as exc:
        raise CommandFailed(f"{run_file}: cannot read the run: {exc}") from None
    for group in groups:
        if group not in run:
            raise CommandFailed(f"{run_file}: the run has no {group} columns")
    config = config_arg or run.meta.get("config")
    if not config or not os.path.exists(config):
        if config_arg:
            raise CommandFailed(f"{config_arg}: no such configuration file")
        config = str(shipped_path(DEFAULT_CONFIG))
    return run, config


def cmd_report(args) -> int:
    """RMS_J, RMS_T, RMS_R of a run file (no daemon needed)."""
    run, config = run_and_config(args.run_file, args.config, ("q", "qd", "xd"))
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
    if args.run_file.lower().endswith(".mcap"):        # its summary, rebuilt when cut short
        out["mcap"] = mcap_summary(args.run_file)
    if args.plot:
        out["plots"] = plot_run(args.plot, run, model)
    if args.json:
        print_json(out)
        return EXIT_OK
    print(f"run         {args.run_file}: {n} rows, {out['duration_s']:.3f} s, "
          f"controller {out['controller'] or '?'}, dropped rows {out['dropped_rows']}")
    if out["fault"]:
        print(f"fault       {out['fault']}")
    if "mcap" in out:
        m = out["mcap"]
        print(f"mcap        {'complete' if m['complete'] else 'cut short: read up to its last whole chunk'}, "
              f"{m['chunks']} chunks, " + ", ".join(f"{k} {v}" for k, v in sorted(m["messages"].items())))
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
    est = run["est"]
    return THETA_NAMES + FRICTION_NAMES if est.shape[1] > 4 and np.any(est[:, 4:] != 0) else THETA_NAMES


def plot_run(directory: str, run, model) -> list[str]:
    """PNG figures of a run in ``directory`` (joint and Cartesian errors, forces, estimates);
    their paths."""
    try:   # matplotlib is optional (the [plot] extra): imported only for --plot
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
