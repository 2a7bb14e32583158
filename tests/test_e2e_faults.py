"""End to end: a real ``arrowd`` whose soft plant injects a fault from its configuration
(``plant.faults``): the fault at its plant time (the daemon's cycle count / rate), the recording in
progress flushed and ending at the fault's row, the flight recorder's file under runs_dir, the
config logged with its hash, ``reset`` bringing the daemon back, SIGTERM exiting 0."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from arrowd.server.client import Client
from arrowd.telemetry import load_run

from waiting import wait_status

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
ENV.pop("ARROWD_SOCKET", None)
TIMEOUT_S = 180.0
FAULT_AT_S = 8.0
RATE_HZ = 5000.0


def _wait(sock: str, pred, proc, log: Path, what: str) -> dict:
    return wait_status(sock, pred, proc, log, what, TIMEOUT_S)


def test_a_configured_plant_fault_is_latched_recorded_and_reset(tmp_path):
    from arrowd.supervisor import config_in_use

    cfg = tmp_path / "faulty.yaml"
    cfg.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\n"
                   "daemon:\n  runs_dir: runs\n  flight_recorder_s: 1.0\n"
                   "plant:\n  faults:\n"
                   f"    - {{at: {FAULT_AT_S}, drive: 2, kind: emcy, code: 0x4310}}\n")
    sock = str(tmp_path / "arrowd.sock")
    log = tmp_path / "arrowd.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(cfg), "--socket", sock],
                                cwd=tmp_path, env=ENV, stdout=fh, stderr=subprocess.STDOUT)
    try:
        _wait(sock, lambda st: st["state"] in ("disabled", "fault"), proc, log, "serving")
        with Client(sock, timeout=10) as c:
            rec = c.call("record", {"action": "start", "path": "before-fault.npz"})
        assert rec["path"] == str(tmp_path / "runs" / "before-fault.npz")
        st = _wait(sock, lambda st: st["state"] == "fault", proc, log, "the injected fault")
        f = st["fault"]
        assert (f["kind"], f["drive"]) == ("emcy", 2) and "0x4310" in f["message"], f
        # the recording ended at the fault's row, which is the SYNC of plant time 8 s
        last = st["last_record"]
        assert last["path"] == rec["path"] and last["error"] is None and last["dropped_rows"] == 0
        run = load_run(last["path"])
        assert run.meta["fault"]["kind"] == "emcy" and np.all(np.diff(run["cycle"]) == 1)
        fault_cycle = int(run["cycle"][-1])
        assert FAULT_AT_S * RATE_HZ <= fault_cycle <= FAULT_AT_S * RATE_HZ + 3, fault_cycle
        # the flight recorder: the second before it, though nothing asked for it
        assert set(f) == {"kind", "drive", "message"}
        flight = Path(st["last_flight_record"])
        assert flight.parent == tmp_path / "runs" / "flight"
        fl = load_run(flight)
        np.testing.assert_array_equal(fl["cycle"], np.arange(fault_cycle - RATE_HZ + 1, fault_cycle + 1))
        with Client(sock, timeout=10) as c:
            c.call("reset")
        st = _wait(sock, lambda st: st["state"] == "disabled", proc, log, "reset")
        assert st["fault"] is None
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
    text = log.read_text()
    assert rc == 0, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    # the config in use, with its hash, at the start of the log
    _, sha = config_in_use(cfg)
    m = re.search(r"config (\S+), sha256 ([0-9a-f]{64}):", text)
    assert m and m.group(1) == str(cfg) and m.group(2) == sha
    assert "flight_recorder_s: 1.0" in text and "master_node_id" in text      # both files logged
