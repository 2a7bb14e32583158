"""Start-up failures are one clear sentence and exit 1, never a traceback."""

import socket
import subprocess
import sys

import pytest

from conftest import ROOT


def has_socketcan() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (OSError, AttributeError):
        return False


@pytest.mark.skipif(has_socketcan(), reason="this kernel has SocketCAN: the cell's buses would open")
def test_socketcan_cell_on_a_kernel_without_socketcan(tmp_path):
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--config", str(ROOT / "config" / "cell-6bus-fd.yaml"),
                        "--socket", str(tmp_path / "s.sock")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "this kernel has no SocketCAN" in r.stderr and "bus1" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_config_is_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\nloop:\n  rate_hz: fast\n")
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0, r.stderr
    assert "loop.rate_hz" in r.stderr and "bad.yaml:3" in r.stderr
