"""arrowd and arrow-sim as two lockstep processes on vcan0 (``config/vcan.yaml`` as
``tests/vcan/cell.yaml`` shortens its homing), over SocketCAN: homing, a short trajectory recorded
by the daemon, an error frame that becomes a ``bus_error`` fault, SIGTERM.

One cell for the module (each process takes a minute or more to start in the guest); the tier runs
these tests first, in file order, each on the state the last one left, and stops the cell after
them."""

from __future__ import annotations

import os
import subprocess
import time

import numpy as np
import pytest

pytestmark = pytest.mark.vcan

#: upper bounds for a motion (the guest runs a few dozen lockstep cycles a second)
MOTION_S = 600.0


@pytest.fixture(scope="module")
def cell(vcan_cell):
    """The cell (``vcan_cell`` in tests/vcan/conftest.py), up."""
    client = vcan_cell.wait_up()
    return {"client": client, "tmp": vcan_cell.tmp, "sim": vcan_cell.sim, "daemon": vcan_cell.daemon}


def wait_state(client, pred, timeout_s: float = MOTION_S) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        st = client.call("status")
        if pred(st) or time.monotonic() > deadline:
            return st
        time.sleep(0.2)


def test_cell_comes_up_disabled_with_the_cycle_on_the_raw_socketcan_path(cell):
    st = wait_state(cell["client"], lambda s: s["state"] != "configured")
    assert st["state"] == "disabled" and st["fault"] is None
    assert st["cycle"]["pacing"] == "lockstep"
    assert "drives on socketcan:vcan0, lockstep" in cell["sim"].output()


def test_homing_over_vcan0(cell):
    c = cell["client"]
    c.call("home")
    st = wait_state(c, lambda s: s["state"] != "homing")
    assert st["state"] == "ready" and st["homed"], st["fault"]
    np.testing.assert_allclose(st["pose"], [0.0, 0.0, -0.30, 0.0], atol=5e-5)
    assert st["cycle"]["missed_feedback"] == 0


def test_short_trajectory_recorded(cell):
    c = cell["client"]
    # a recording goes under the daemon's runs_dir (the cell's directory/runs): a bare name
    c.call("move_to", {"pose": [0.004, 0.002, -0.298, 0.01], "duration": 0.1, "record": "move.npz"})
    st = wait_state(c, lambda s: s["state"] != "running")
    assert st["state"] == "ready", st["fault"]
    np.testing.assert_allclose(st["pose"], [0.004, 0.002, -0.298, 0.01], atol=5e-5)
    rec = wait_state(c, lambda s: s["last_record"] is not None, 120)["last_record"]
    from arrowd.telemetry import load_run

    assert os.path.realpath(rec["path"]) == os.path.realpath(cell["tmp"] / "runs" / "move.npz")
    run = load_run(rec["path"])
    rows = len(run["t"])
    assert rec["rows"] == rows and rec["dropped_rows"] == 0
    assert rows > 500                                           # 0.1 s of moving at 5 kHz, then its rest
    assert np.all(np.diff(run["cycle"]) == 1)                   # every cycle, in order
    err = np.max(np.abs(run["qd"] - run["q"]))
    assert err < 5e-4, err                                      # tracked over the bus (0.28 mm in process)


def test_an_error_frame_on_vcan0_is_a_bus_error_fault_naming_the_bus(cell):
    c = cell["client"]
    # bus-off (class 0x040) with the identifier of drive 1's EMCY (0x081 = 0x040 | 0x001 | 0x080)
    r = subprocess.run(["cansend", "vcan0", "200000C1#0000000000000000"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    st = wait_state(c, lambda s: s["state"] == "fault")
    f = st["fault"]
    assert f["kind"] == "bus_error" and f["drive"] is None, f
    assert f["message"].startswith("bus 'arrow0' (vcan0): ") and "bus-off" in f["message"]
    c.call("reset")
    st = wait_state(c, lambda s: s["state"] == "disabled")
    assert st["state"] == "disabled" and st["fault"] is None


def test_sigterm_ends_the_daemon_with_exit_code_0(cell):
    assert cell["daemon"].stop(120) == 0, cell["daemon"].output()
    assert "Traceback" not in cell["daemon"].output()
    assert cell["sim"].stop(60) == 0, cell["sim"].output()
