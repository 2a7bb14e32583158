"""End to end: a real ``arrowd`` whose soft plant's drive q3 reboots (a power glitch, plant.faults
``kind: reboot``): the fault ``drive_rebooted`` naming the drive, ``status`` and ``reset`` answered
throughout, ``reset`` re-commissioning that drive, SIGTERM exiting 0."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from arrowd.server.client import Client

from waiting import wait_status

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
ENV.pop("ARROWD_SOCKET", None)
TIMEOUT_S = 180.0


def _wait(sock: str, pred, proc, log: Path, what: str) -> dict:
    return wait_status(sock, pred, proc, log, what, TIMEOUT_S)


def test_a_drive_that_reboots_is_named_and_reset_re_commissions_it(tmp_path):
    cfg = tmp_path / "reboot.yaml"
    cfg.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\n"
                   "plant:\n  faults:\n    - {at: 0.5, drive: 3, kind: reboot}\n")
    sock = str(tmp_path / "arrowd.sock")
    log = tmp_path / "arrowd.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config", str(cfg), "--socket", sock],
                                cwd=tmp_path, env=ENV, stdout=fh, stderr=subprocess.STDOUT)
    try:
        st = _wait(sock, lambda st: st["state"] == "fault", proc, log, "the reboot's fault")
        f = st["fault"]
        assert (f["kind"], f["drive"]) == ("drive_rebooted", 3), f
        assert f["message"].startswith("drive q3 (node 3) rebooted (boot-up message)"), f
        with Client(sock, timeout=10) as c:
            c.call("reset")
        st = _wait(sock, lambda st: st["state"] == "disabled", proc, log, "reset")
        assert st["fault"] is None
        assert "drive q3 (node 3) re-commissioned after its reboot" in log.read_text()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
    text = log.read_text()
    assert rc == 0, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
