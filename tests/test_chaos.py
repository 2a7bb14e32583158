"""Chaos, measured, small: ``bench/chaos.py --kills 2`` (the soft plant in the bench's own process
on udp_can in a private network namespace, the daemon SIGKILLed beside it): one kill of the cycle
process during a move and one of the supervisor during homing (seed 5 draws them so), each
stopped within its bound in plant time, the move's recording readable to within 0.1 s of the
kill, and each restart clean (lock taken, no stale shared memory, the drives commissioned again).
The 100-kill figures are docs/performance.md's."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from sim_plant import netns

from conftest import ROOT


def test_two_kills_stop_the_robot_within_their_bounds_and_restart_clean(tmp_path):
    reason = netns.problem()
    if reason:
        pytest.skip(reason)
    out = tmp_path / "chaos.json"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "chaos.py"), "--kills", "2", "--seed", "5",
                        "--json", str(out)], capture_output=True, text=True, timeout=900, cwd=ROOT,
                       env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    res = json.loads(out.read_text())
    kills = res["kills"]
    assert [(k["target"], k["phase"]) for k in kills] == [("cycle", "motion"), ("supervisor", "homing")]
    for k in kills:
        assert k["stop_s"] is not None and 0.0 <= k["stop_s"] <= res["bounds_s"][k["target"]], k
        assert k["restart_clean"], k
        assert k["travel_m"] < 0.02, k
    # the killed cycle: the drives' own quick stop once the master's heartbeat stopped (0x1016:
    # 100 ms after the last one, which came up to one 20 ms period before the kill), so no sooner;
    # the supervisor stopped cleanly after it (exit 0)
    assert kills[0]["stop_s"] >= 0.08 and kills[0]["supervisor_exit_code"] == 0
    assert kills[0]["recording_lag_s"] is not None and kills[0]["recording_lag_s"] <= 0.1
    assert res["summary"]["all_targets_met"] is True
