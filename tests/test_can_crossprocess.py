"""arrow-sim in its own process, the master in another, on python-can's udp_multicast inside a
private network namespace (``unshare -n``): never multicast in the host namespace."""

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
GROUP = "239.74.163.2"
#: the longest the master waits for one SYNC's TPDOs (a bound, never a figure: lockstep answers all)
TPDO_WAIT_S = 10.0


def _child() -> None:
    """Runs inside the namespace: start arrow-sim, drive it through the master, print JSON."""
    import numpy as np

    from arrowd.config import load_config
    from arrowd.config.bus import network_settings
    from drivers import Master, State

    sim = subprocess.Popen([sys.executable, "-m", "sim_plant.cli", "--config", "config/arrow.yaml",
                            "--interface", "udp_multicast", "--channel", GROUP, "--lockstep"],
                           cwd=ROOT, stderr=subprocess.PIPE, text=True)
    out: dict = {}
    try:
        line = sim.stderr.readline()
        out["sim"] = line.strip()
        net = network_settings(load_config(ROOT / "config" / "arrow.yaml"))
        net = replace(net, buses=tuple(replace(b, interface="udp_multicast", channel=GROUP) for b in net.buses))
        holder: list = []
        period = 1.0 / net.cycle_rate_hz
        master = Master(net, clock=lambda: holder[0].cycles * period)
        holder.append(master)
        try:
            master.start()
            master.enable()
            out["enabled"] = [str(s) for s in master.states()]
            n, fresh = 500, 0
            cw = np.full(6, 0x0F, dtype=np.uint16)
            t0 = time.monotonic()
            for _ in range(n):
                master.send_sync()
                # lockstep: the plant answers every SYNC; wait for it however loaded the machine
                # is (collect returns as soon as every TPDO is in)
                fb = master.collect_feedback(time.monotonic() + TPDO_WAIT_S)
                fresh += int(fb.fresh.sum())
                master.send_commands(cw, np.zeros(6))
            wall = time.monotonic() - t0
            out["fresh"] = fresh
            out["cycles"] = n
            out["sim_s_per_wall_s"] = n * period / wall
            out["events"] = [e.kind for e in master.poll_events()]
            master.disable()
            out["disabled"] = [str(s) for s in master.states()]
            out["position_m"] = master.feedback.position_m.tolist()
            assert all(s is State.SWITCH_ON_DISABLED for s in master.states())
        finally:
            master.close()
    finally:
        sim.terminate()
        sim.wait(5)
    print("RESULT " + json.dumps(out), flush=True)


def test_arrow_sim_in_its_own_process():
    from sim_plant import netns

    reason = netns.problem()
    if reason:
        pytest.skip(reason)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT / "tests"))
    r = subprocess.run(netns.command([sys.executable, str(Path(__file__).resolve()), "--child"]),
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"no result; rc={r.returncode}\nstdout:{r.stdout}\nstderr:{r.stderr[-3000:]}"
    out = json.loads(lines[0][7:])
    assert "6 drives on udp_multicast" in out["sim"]
    assert out["enabled"] == ["OPERATION ENABLED"] * 6
    assert out["fresh"] == 6 * out["cycles"]          # every TPDO of every cycle arrived in time
    assert out["disabled"] == ["SWITCH ON DISABLED"] * 6
    assert "heartbeat_lost" not in out["events"]
    print(f"cross-process lockstep: {out['sim_s_per_wall_s']:.3f} simulated s per wall s")


if __name__ == "__main__" and "--child" in sys.argv:
    sys.path.insert(0, str(ROOT))
    _child()
