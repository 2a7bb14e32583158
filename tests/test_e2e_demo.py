"""End to end: ``python -m arrowd.demo`` (what ``make demo`` runs) on a short moves file.

The demo starts its own arrowd, homes, runs the file with extended L1 and with L1, prints the table
and stops the daemon; here with two 0.25 s moves instead of the 9.6 s reference trajectory, so it
costs one homing (10-20 s of wall time here) and a few seconds of motion.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from arrowd.config import load_model
from arrowd.metrics import improvement_pct, tracking_rms_paper_units
from arrowd.telemetry import load_run

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")

MOVES = """moves:
  - {to: [0.03, 0.01, -0.29, 4], duration: 0.25}
  - {to: [0.00, 0.00, -0.30, 0], duration: 0.25, rest: 0.1}
"""


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    moves = d / "moves.yaml"
    moves.write_text(MOVES)
    out = d / "out"
    p = subprocess.run([sys.executable, "-m", "arrowd.demo", "--out", str(out), "--moves", str(moves)],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=400)
    return p, out


def test_demo_runs_both_controllers_and_stops_the_daemon(demo):
    p, out = demo
    assert p.returncode == 0, p.stdout + p.stderr
    text = p.stdout
    assert "starting arrowd" in text and "homing" in text
    assert re.search(r"homing\s+ready at x \+0\.0000 y \+0\.0000 z -0\.3000 m, theta \+0\.000 deg", text)
    assert re.search(r"stopping arrowd\s+exit code 0", text)
    assert re.search(r"live view ws://127\.0\.0\.1:\d+: open it in Foxglove", text)   # docs/live.md
    # 0.25 s move, 0.25 s rest, 0.25 s move, 0.1 s rest at 5 kHz: every cycle recorded, none dropped
    samples = round(0.85 / 2e-4) + 1
    for label in ("extended L1", "extended L1 \\+ friction", "L1"):
        assert re.search(rf"run, {label}\s+{samples} rows of {samples} samples, 0 dropped", text), text
    # the daemon is gone: its socket (and the temporary directory holding it) removed
    sock = re.search(r"socket (\S+), output", text).group(1)
    assert not os.path.exists(sock) and not os.path.exists(os.path.dirname(sock))
    log = (out / "arrowd.log").read_text()
    assert "Traceback" not in log and "arrowd: stopped" in log


def test_demo_table_is_arrowd_metrics_of_the_recorded_runs(demo):
    p, out = demo
    rms = {}
    for name in ("extended_l1", "extended_l1_friction", "l1"):
        run = load_run(out / f"{name}.npz")
        assert run.meta["controller"] == name and run.meta["dropped_rows"] == 0
        assert np.all(np.diff(run["cycle"]) == 1)
        rms[name] = tracking_rms_paper_units(load_model(run.meta["config"]), run["xd"], run["qd"], run["q"])
    rows = {m.group(1): m.groups()[1:] for m in
            re.finditer(r"^\s+(RMS_[JTR]) \(\d\d\) (?:mm|deg)\s+(\S+)\s+(\S+)\s+(-?[\d.]+) %"
                        r"\s+(\S+)\s+(-?[\d.]+) %$", p.stdout, re.M)}
    assert set(rows) == {"RMS_J", "RMS_T", "RMS_R"}, p.stdout
    for key, col, fmt in (("RMS_J", "rms_j_mm", "{:.4f}"), ("RMS_T", "rms_t_mm", "{:.4f}"),
                          ("RMS_R", "rms_r_deg", "{:.3e}")):
        l1, ext, imp, fri, imp_f = rows[key]
        assert l1 == fmt.format(rms["l1"][col]) and ext == fmt.format(rms["extended_l1"][col])
        assert imp == f"{improvement_pct(rms['l1'][col], rms['extended_l1'][col]):.1f}"
        assert fri == fmt.format(rms["extended_l1_friction"][col])
        assert imp_f == f"{improvement_pct(rms['l1'][col], rms['extended_l1_friction'][col]):.1f}"
        assert 0 < rms["l1"][col] and 0 < rms["extended_l1"][col] and 0 < rms["extended_l1_friction"][col]
    assert "extended L1 + friction's Theta_hat at the end: m_as" in p.stdout


def test_demo_plots(demo):
    pytest.importorskip("matplotlib")
    p, out = demo
    pngs = [out / "plots" / "comparison.png"] + [
        out / "plots" / n / f for n in ("extended_l1", "extended_l1_friction", "l1")
        for f in ("joint_errors.png", "cartesian_errors.png", "forces.png", "estimates.png")]
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    assert f"plots       {out / 'plots'}: comparison.png" in p.stdout
