"""The latency test's figures: wake-up latencies kept as a histogram (a run of any length takes the
same memory), its percentiles, and the verdict against the cycle's budget, the period minus the
cycle's measured work.

The bins are 0.1 us wide up to 100 us, 1 us up to 10 ms and 100 us up to 1 s (a longer wake-up
falls in the last bin; the longest is kept exactly beside the histogram).  A percentile is the
lower edge of the bin it falls in.
"""

from __future__ import annotations

import glob
import json
import math
from pathlib import Path

#: (upper edge in us, bin width in us) of each range of bins
RANGES = ((100.0, 0.1), (10_000.0, 1.0), (1_000_000.0, 100.0))
_FIRST = []                       #: the first bin of each range
_n = 0
_lo = 0.0
for _hi, _w in RANGES:
    _FIRST.append(_n)
    _n += int(round((_hi - _lo) / _w))
    _lo = _hi
NBINS = _n

#: the cycle's work (p99, us) when no figure of bench/cycle_cost.py is given or found: the
#: reference cell's (six drives on one bus at 5 kHz, docs/performance.md)
DEFAULT_WORK_US = 174.0
#: where a checkout keeps dated benchmark results (absent in an installed wheel)
RESULTS_DIR = Path(__file__).resolve().parents[2] / "bench" / "results"


def bin_of(us: float) -> int:
    lo = 0.0
    for first, (hi, width) in zip(_FIRST, RANGES):
        if us < hi:
            return first + int((max(us, lo) - lo) / width)
        lo = hi
    return NBINS - 1


def lower_edge(b: int) -> float:
    lo = 0.0
    for k, (hi, width) in enumerate(RANGES):
        last = _FIRST[k + 1] if k + 1 < len(RANGES) else NBINS
        if b < last:
            return round(lo + (b - _FIRST[k]) * width, 1)
        lo = hi
    return lo


def percentiles(hist, largest_us: float) -> dict:
    """p50, p99, p999 and max in us of the wake-ups counted in ``hist`` (``largest_us``: the
    longest, exactly)."""
    total = sum(hist)
    out = {}
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        rank, seen = max(1, math.ceil(q * total)), 0
        for b, count in enumerate(hist):
            seen += count
            if seen >= rank:
                out[name] = min(lower_edge(b), round(largest_us, 1))
                break
        else:
            out[name] = 0.0
    out["max"] = round(largest_us, 1)
    return out


def _work_in(path: str) -> float | None:
    try:
        data = json.loads(Path(path).read_text())
        return float(data["total"]["p99"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def cycle_work(cycle_cost: str | None = None, work_us: float | None = None) -> tuple[float, str]:
    """The cycle's measured work (p99, us) and where it comes from: ``work_us`` as given, the
    ``total`` p99 of a ``bench/cycle_cost.py --json`` file (``cycle_cost``; else the newest such file
    in ``bench/results/`` of a checkout), or :data:`DEFAULT_WORK_US`."""
    if work_us is not None:
        return float(work_us), "--work-us"
    if cycle_cost is not None:
        found = _work_in(cycle_cost)
        if found is None:
            raise ValueError(f"{cycle_cost}: no total.p99 (expected bench/cycle_cost.py --json's output)")
        return found, cycle_cost
    for path in sorted(glob.glob(str(RESULTS_DIR / "*cycle_cost*.json")), reverse=True):
        found = _work_in(path)
        if found is not None:
            return found, str(Path(path).relative_to(RESULTS_DIR.parents[1]))
    return DEFAULT_WORK_US, "the reference cell's p99, docs/performance.md"


def verdict(latency_us: dict, overruns: int, period_us: float, work_us: float) -> dict:
    """How much of the budget (the period minus the cycle's work) the wake-ups leave."""
    budget = period_us - work_us
    margin = {k: round(budget - latency_us[k], 1) for k in ("p99", "p999", "max")}
    if margin["max"] >= 0 and overruns == 0:
        word = "ready"
        text = (f"ready: the latest wake-up ({latency_us['max']:.1f} us) leaves {margin['max']:.1f} us "
                f"of the {budget:.1f} us budget")
    elif margin["p999"] >= 0:
        word = "marginal"
        text = (f"marginal: p99.9 ({latency_us['p999']:.1f} us) leaves {margin['p999']:.1f} us of the "
                f"{budget:.1f} us budget, but the latest wake-up ({latency_us['max']:.1f} us) overran "
                f"it by {-margin['max']:.1f} us; {overruns} overruns")
    else:
        word = "not ready"
        text = (f"not ready: p99.9 ({latency_us['p999']:.1f} us) exceeds the {budget:.1f} us budget by "
                f"{-margin['p999']:.1f} us; {overruns} overruns")
    return {"budget_us": round(budget, 1), "margin_us": margin, "verdict": word, "verdict_text": text}
