"""tools/vcan_guest.py's boot watchdog, here (no guest booted): a QEMU whose guest never reaches its
run script is killed and started again; one that boots is left to run to its end."""

import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import vcan_guest  # noqa: E402

#: a stand-in for qemu-system-x86_64: the first start hangs before the guest's run script (no
#: booted_s), every later one "boots" (writes booted_s), prints and powers off with exit code 0
FAKE_QEMU = r"""#!{python}
import sys, time
from pathlib import Path
results = Path(next(a for a in sys.argv if a.startswith("local,path=") and "mount_tag=results" in a)
               .split(",")[1][len("path="):])
starts = Path({starts!r})
n = int(starts.read_text()) + 1 if starts.exists() else 1
starts.write_text(str(n))
if n == 1:
    print("[   40.761061] watchdog: BUG: soft lockup - CPU#1 stuck for 26s!", flush=True)
    time.sleep(600)
(results / "booted_s").write_text("6.5\n")
print("vcan-guest: up", flush=True)
(results / "exit_code").write_text("0\n")
(results / "ended_s").write_text("8.0\n")
"""


@pytest.fixture
def fake_qemu(tmp_path, monkeypatch):
    starts = tmp_path / "starts"
    exe = tmp_path / "qemu-system-x86_64"
    exe.write_text(FAKE_QEMU.format(python=sys.executable, starts=str(starts)))
    exe.chmod(0o755)
    monkeypatch.setattr(vcan_guest, "QEMU", str(exe))
    monkeypatch.setattr(vcan_guest, "problem", lambda: None)
    monkeypatch.setattr(vcan_guest, "kernel_version", lambda: "0-test")
    monkeypatch.setattr(vcan_guest, "build_initramfs", lambda workdir, *a, **k: workdir / "initramfs.cpio")
    return starts


def test_a_guest_that_does_not_boot_is_killed_and_booted_again(fake_qemu, tmp_path):
    t0 = time.monotonic()
    r = vcan_guest.run("true", tmp_path / "results", timeout_s=300.0, boot_timeout_s=2.0, boot_attempts=2)
    assert fake_qemu.read_text() == "2"
    assert r.exit_code == 0 and r.booted_s == 6.5 and r.ran_s == pytest.approx(1.5)
    assert "soft lockup" in r.console and "did not boot within 2 s (boot 1 of 2)" in r.console
    assert "vcan-guest: up" in r.console
    assert time.monotonic() - t0 < 300.0            # the hung QEMU did not run out its sleep


def test_the_last_boot_is_not_cut_short_and_the_whole_run_is_bounded(fake_qemu, tmp_path):
    r = vcan_guest.run("true", tmp_path / "results", timeout_s=4.0, boot_timeout_s=1.0, boot_attempts=1)
    assert fake_qemu.read_text() == "1"             # one boot: no retry, the run's own bound ends it
    assert r.exit_code is None and r.booted_s is None
    assert "killed after" in r.console and "did not boot" not in r.console


def test_the_guest_kernel_runs_no_crypto_self_tests():
    assert "cryptomgr.notests" in vcan_guest.KERNEL_ARGS.split()
