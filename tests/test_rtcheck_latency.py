"""``arrowd latency-test``: a short run's figures are complete and consistent (never a time
threshold: the figures are the machine's), the live line on a terminal and off one, and the
budget and verdict arithmetic."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import pytest

from arrowd import shipped
from arrowd.config import load_config
from arrowd.rtcheck.figures import (
    DEFAULT_WORK_US,
    NBINS,
    bin_of,
    cycle_work,
    lower_edge,
    percentiles,
    verdict,
)

from conftest import ROOT

FIGURES = ("p50", "p99", "p999", "max")


def consistent(part: dict, rate_hz: float, seconds: float) -> None:
    expected = rate_hz * seconds
    assert part["expected_cycles"] == round(expected)
    # every deadline either woke a cycle or was skipped after an overrun (a cycle or two at the end)
    assert 0.5 * expected <= part["samples"] + part["skipped_deadlines"] <= expected + 2
    assert part["overruns"] <= part["skipped_deadlines"]
    lat = part["latency_us"]
    assert set(lat) == set(FIGURES)
    assert 0.0 <= lat["p50"] <= lat["p99"] <= lat["p999"] <= lat["max"]
    assert part["longest_stall"]["us"] == lat["max"]
    assert 0.0 <= part["longest_stall"]["at_s"] <= seconds + 0.01


def test_the_latency_test_writes_every_figure_consistently(tmp_path):
    out = tmp_path / "lt.json"
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "latency-test", "--config",
                        str(ROOT / "config" / "sim-rt.yaml"), "--seconds", "1.5", "--json", str(out)],
                       capture_output=True, text=True, timeout=120)
    res = json.loads(out.read_text())
    assert set(res) >= {"config", "rate_hz", "period_us", "seconds", "settings", "samples",
                        "expected_cycles", "overruns", "skipped_deadlines", "latency_us",
                        "longest_stall", "reference", "work_us", "work_from", "budget_us",
                        "margin_us", "verdict", "verdict_text"}
    assert res["rate_hz"] == 5000.0 and res["period_us"] == 200.0 and res["seconds"] == 1.5
    assert res["settings"] == {"priority": 80, "cpus": [1], "lock_memory": True, "spin_us": 60.0,
                               "idle_latency_us": 0, "warnings": res["settings"]["warnings"]}
    consistent(res, 5000.0, 1.5)
    consistent(res["reference"], 5000.0, 1.5)
    assert res["budget_us"] == pytest.approx(200.0 - res["work_us"])
    assert res["margin_us"] == {k: pytest.approx(res["budget_us"] - res["latency_us"][k]) for k in
                                ("p99", "p999", "max")}
    assert res["verdict"] in ("ready", "marginal", "not ready")
    assert r.returncode == (0 if res["verdict"] == "ready" else 1), r.stderr
    # the figures printed, and plain lines (no carriage return) off a terminal
    assert "\r" not in r.stdout
    assert f"cycles {res['samples']} of 7500; overruns {res['overruns']}" in r.stdout
    assert r.stdout.rstrip().endswith(res["verdict_text"])


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_on_a_terminal_the_live_line_is_rewritten_in_place():
    from arrowd.rtcheck.latency import run

    cfg = load_config(shipped.path("arrow.yaml"))     # no loop.cpus: this process stays where it is
    term = Terminal()
    res = run(cfg, 0.5, (DEFAULT_WORK_US, "default"), out=term)
    text = term.getvalue()
    assert text.startswith("\r") and text.endswith("\n") and text.count("\n") == 1
    last = text.rstrip("\n").split("\r")[-1]
    assert f"overruns {int(res['overruns'])}" in last and "latency" in last and "max" in last
    consistent(res, cfg.loop.rate_hz, 0.5)


def test_histogram_bins_percentiles_and_the_verdict():
    for us in (0.0, 0.05, 12.34, 99.99, 100.0, 512.7, 9999.9, 10000.0, 123456.0, 2e6):
        b = bin_of(us)
        assert 0 <= b < NBINS and lower_edge(b) <= us
        if us < 1e6:
            assert us - lower_edge(b) < (0.1 if us < 100 else 1.0 if us < 1e4 else 100.0) + 1e-9
    hist = [0] * NBINS
    for us, n in ((1.0, 990), (50.0, 9), (800.0, 1)):
        hist[bin_of(us)] += n
    assert percentiles(hist, 812.5) == {"p50": 1.0, "p99": 1.0, "p999": 50.0, "max": 812.5}
    assert verdict({"p99": 5.0, "p999": 10.0, "max": 20.0}, 0, 200.0, 150.0)["verdict"] == "ready"
    v = verdict({"p99": 5.0, "p999": 10.0, "max": 90.0}, 1, 200.0, 150.0)
    assert v["verdict"] == "marginal" and v["margin_us"] == {"p99": 45.0, "p999": 40.0, "max": -40.0}
    assert verdict({"p99": 5.0, "p999": 60.0, "max": 90.0}, 3, 200.0, 150.0)["verdict"] == "not ready"


def test_the_cycles_work_comes_from_the_bench_its_figure_or_the_stated_default(tmp_path):
    assert cycle_work(work_us=42.0) == (42.0, "--work-us")
    f = tmp_path / "cost.json"
    f.write_text(json.dumps({"total": {"p50": 70.0, "p99": 131.5, "max": 900.0}}))
    assert cycle_work(str(f)) == (131.5, str(f))
    f.write_text("{}")
    with pytest.raises(ValueError, match="total.p99"):
        cycle_work(str(f))
    work, source = cycle_work()
    assert work == DEFAULT_WORK_US or source.startswith("bench/results/")
