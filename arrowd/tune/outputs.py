"""What a study leaves in its output directory: ``trials.csv``, ``best.yaml``, ``history.png`` or
``pareto.png``, and ``report.txt`` (the best trial against the config's own values, printed too).

``best.yaml`` is a configuration: it includes the configuration the study ran on (by its path
relative to the output directory) and sets the best trial's values over it, each vector whole, so
``arrowd --config DIR/best.yaml`` runs the tuned cell and a cell's file includes it with
``include:``.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import optuna
import yaml

from arrowd.config.reader import load_yaml
from arrowd.config.tune import apply_overrides, value_at
from arrowd.tune.study import StudySpec, finished

FIGURES = ("rms_j_mm", "rms_t_mm", "rms_r_deg", "peak_force_n")


def _run_labels(spec: StudySpec) -> list[tuple[str, str, int, int]]:
    """(column prefix, description, variation index, trajectory index) of every run."""
    out = []
    for vi, (label, _) in enumerate(spec.variations):
        for ti, path in enumerate(spec.trajectories):
            out.append((f"{Path(path).stem}/{label}", f"{Path(path).name}, {label}", vi, ti))
    return out


def write_trials_csv(spec: StudySpec, study: optuna.Study, path: Path) -> None:
    """Every trial told: its values, each run's figures and final estimates, its status."""
    names = [p.path for p in spec.tune.parameters]
    labels = _run_labels(spec)
    rows = []
    est_names: list[str] = []
    for t in finished(study):
        row = {"trial": t.number, "status": t.user_attrs.get("status", t.state.name.lower()),
               "reason": t.user_attrs.get("reason", "")}
        row.update({n: t.params.get(n) for n in names})
        for o, v in zip(spec.objectives, t.values or [None] * len(spec.objectives)):
            row[f"objective_{o}"] = v
        runs = t.user_attrs.get("runs") or []
        for prefix, _, vi, ti in labels:
            r = runs[vi][ti] if vi < len(runs) and ti < len(runs[vi]) else {}
            for f in FIGURES:
                row[f"{prefix}:{f}"] = r.get(f)
            row[f"{prefix}:status"] = r.get("status")
            for n, v in (r.get("estimates") or {}).items():
                row[f"{prefix}:est_{n}"] = v
                if n not in est_names:
                    est_names.append(n)
        rows.append(row)
    fields = (["trial", "status", "reason"] + names + [f"objective_{o}" for o in spec.objectives]
              + [f"{p}:{f}" for p, _, _, _ in labels for f in (*FIGURES, "status")]
              + [f"{p}:est_{n}" for p, _, _, _ in labels for n in est_names])
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def best_trial(spec: StudySpec, study: optuna.Study):
    """The trial of least mean RMS_J among those that survived every plant (None: none did)."""
    ok = [t for t in finished(study) if t.state == optuna.trial.TrialState.COMPLETE]
    if not ok:
        return None
    i = list(spec.objectives).index("rms_j")
    return min(ok, key=lambda t: t.values[i])


def best_overrides(spec: StudySpec, params: dict) -> dict:
    """The best trial's values as whole keys: an element of a vector becomes the whole vector."""
    data = apply_overrides(load_yaml(spec.config_path)._data, params)
    out = {}
    for p in spec.tune.parameters:
        key = p.path.split("[")[0]
        out[key] = value_at(data, key)
    return out


def write_best_yaml(spec: StudySpec, trial, path: Path) -> None:
    tree: dict = {}
    for key, value in best_overrides(spec, trial.params).items():
        node = tree
        parts = key.split(".")
        for k in parts[:-1]:
            node = node.setdefault(k, {})
        node[parts[-1]] = [float(v) for v in value] if isinstance(value, list) else float(value)
    include = os.path.relpath(Path(spec.config_path).absolute(), path.parent.absolute())
    head = (f"# arrow-tune: trial {trial.number} of study {spec.study_name!r}, controller "
            f"{spec.controller}, mean RMS_J "
            f"{trial.values[list(spec.objectives).index('rms_j')]:.5f} mm over "
            f"every trajectory and plant\n")
    path.write_text(head + yaml.safe_dump({"include": include}, sort_keys=False)
                    + yaml.safe_dump(tree, sort_keys=False, default_flow_style=None))


def report(spec: StudySpec, study: optuna.Study, base: list[list[dict]]) -> str:
    """The best trial against the config's own values on every trajectory and plant."""
    trial = best_trial(spec, study)
    told = finished(study)
    failed = [t for t in told if t.state != optuna.trial.TrialState.COMPLETE]
    lines = [f"study {spec.study_name!r}: {len(told)} trials told, {len(failed)} failed; "
             f"controller {spec.controller}"]
    if trial is None:
        lines.append("no trial survived every plant")
        return "\n".join(lines)
    data = load_yaml(spec.config_path)._data
    lines.append(f"best: trial {trial.number}")
    for p in spec.tune.parameters:
        lines.append(f"  {p.path:40s} {value_at(data, p.path)!s:>10} -> {trial.params[p.path]:.6g}")
    lines.append(f"  {'run (trajectory, plant)':30s} {'RMS_J mm (config -> best)':>28s} "
                 f"{'RMS_T mm':>19s} {'peak force N':>15s}")
    runs = trial.user_attrs["runs"]
    mean = [0.0, 0.0]
    labels = _run_labels(spec)
    for _, text, vi, ti in labels:
        b, r = base[vi][ti], runs[vi][ti]
        if b["status"] != "ok":
            lines.append(f"  {text:30s} the config's own values: {b['status']}: {b['reason']}")
            continue
        mean[0] += b["rms_j_mm"] / len(labels)
        mean[1] += r["rms_j_mm"] / len(labels)
        imp = 100.0 * (b["rms_j_mm"] - r["rms_j_mm"]) / b["rms_j_mm"]
        lines.append(f"  {text:30s} {b['rms_j_mm']:8.5f} -> {r['rms_j_mm']:8.5f} ({imp:+5.1f} %) "
                     f"{b['rms_t_mm']:8.5f} -> {r['rms_t_mm']:8.5f} "
                     f"{b['peak_force_n']:6.1f} -> {r['peak_force_n']:6.1f}")
    lines.append(f"  {'mean RMS_J':30s} {mean[0]:8.5f} -> {mean[1]:8.5f} "
                 f"({100.0 * (mean[0] - mean[1]) / mean[0]:+5.1f} %)")
    for label, var in spec.variations[1:]:
        lines.append(f"  plant {label}: " + ", ".join(f"{k} = {v}" for k, v in var.items()))
    return "\n".join(lines)


def write_plot(spec: StudySpec, study: optuna.Study, out: Path) -> Path | None:
    """history.png (one objective) or pareto.png (two); None without matplotlib."""
    try:                        # matplotlib is optional (the plot extra)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    ok = [t for t in finished(study) if t.state == optuna.trial.TrialState.COMPLETE]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if len(spec.objectives) == 1:
        xs = [t.number for t in ok]
        ys = [t.values[0] for t in ok]
        best, run = [], float("inf")
        for y in ys:
            run = min(run, y)
            best.append(run)
        ax.plot(xs, ys, "o", ms=4, label="trial")
        ax.step(xs, best, where="post", label="best so far")
        ax.set_xlabel("trial")
        ax.set_ylabel("mean RMS_J (mm)")
        path = out / "history.png"
    else:
        front = {t.number for t in study.best_trials}
        ax.plot([t.values[1] for t in ok], [t.values[0] for t in ok], "o", ms=4, label="trial")
        f = sorted((t for t in ok if t.number in front), key=lambda t: t.values[1])
        ax.plot([t.values[1] for t in f], [t.values[0] for t in f], "-o", ms=5,
                label="Pareto front")
        ax.set_xlabel("peak force (N)")
        ax.set_ylabel("mean RMS_J (mm)")
        path = out / "pareto.png"
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(f"study {spec.study_name!r}: {spec.controller}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_all(spec: StudySpec, study: optuna.Study, base) -> str:
    """Every output; the report's text."""
    write_trials_csv(spec, study, spec.out / "trials.csv")
    trial = best_trial(spec, study)
    if trial is not None:
        write_best_yaml(spec, trial, spec.out / "best.yaml")
    write_plot(spec, study, spec.out)
    text = report(spec, study, base)
    (spec.out / "report.txt").write_text(text + "\n")
    return text
