"""The service: the unit file agrees with the daemon, and the daemon speaks sd_notify."""

import configparser
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from arrowd.config import load_config

from conftest import ROOT


def unit():
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read(ROOT / "systemd" / "arrowd.service")
    return cp


def test_unit_file_runs_the_daemon_in_the_foreground_with_notify():
    u = unit()
    svc = u["Service"]
    assert svc["Type"] == "notify"
    assert svc["ExecStart"].split()[0].endswith("/bin/arrowd")
    assert "--config" in svc["ExecStart"]
    # both steps before the start: the configuration checked, then every kernel compiled into
    # the cache (a first start would otherwise compile for a minute or more before READY=1)
    pre = read_unit("arrowd.service")["Service"]["ExecStartPre"]
    assert "--check" in pre and "--precompile" in pre
    assert svc["CacheDirectory"] == "arrowd"
    assert svc["TimeoutStartSec"] == "30min"
    assert svc["KillSignal"] == "SIGTERM"
    assert float(svc["WatchdogSec"].rstrip("s")) > 0
    assert svc["RuntimeDirectory"] == "arrowd"          # /run/arrowd for the default socket
    assert "CAP_SYS_NICE" in svc["AmbientCapabilities"] and svc["LimitMEMLOCK"] == "infinity"
    assert load_config(ROOT / "config" / "arrow.yaml").daemon.socket == "/run/arrowd/arrowd.sock"


def test_daemon_notifies_ready_watchdog_and_stopping(tmp_path):
    notify = tmp_path / "notify.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(notify))
    rx.settimeout(60)
    env = dict(os.environ, NOTIFY_SOCKET=str(notify), WATCHDOG_USEC="400000", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd.daemon", "--config",
                             str(ROOT / "config" / "sim.yaml"), "--socket", str(tmp_path / "d.sock")],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=str(tmp_path))
    got = []
    try:
        deadline = time.monotonic() + 60
        while not ("READY=1" in got and got.count("WATCHDOG=1") >= 2):
            assert time.monotonic() < deadline, got
            got += rx.recv(4096).decode().split("\n")
        proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in got:
            got += rx.recv(4096).decode().split("\n")
        assert proc.wait(60) == 0, proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
        rx.close()
    assert any(g.startswith("STATUS=") for g in got)
    # while the cycle process started (compiling or loading its kernels) systemd was told to wait
    assert any(g.startswith("EXTEND_TIMEOUT_USEC=") and int(g.split("=")[1]) >= 10_000_000
               for g in got), got


# ---------------------------------------------------------------------- arrowd --precompile
def test_precompile_compiles_every_kernel_the_configuration_needs():
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--precompile", "--config",
                        str(ROOT / "config" / "sim.yaml")], capture_output=True, text=True,
                       timeout=900, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr
    for name in ("arrowd.trajectory.stream", "arrowd.control.kernels", "arrowd.loop.cycle_kernels",
                 "drivers.batchio", "drivers.memorybus", "loop.soft_plant: in_process"):
        assert name in r.stdout, r.stdout
    assert "every kernel ready in" in r.stdout


def test_precompile_names_the_kernel_that_fails(monkeypatch, capsys):
    from arrowd import precompile
    from arrowd.config import load_config, load_model
    from arrowd.loop import cycle_kernels

    def broken():
        raise TypeError("No matching definition for argument type(s) float64")
    monkeypatch.setattr(cycle_kernels, "warm_up", broken)
    cfg = load_config(ROOT / "config" / "arrow.yaml")
    assert precompile.precompile(cfg, load_model(cfg)) == 1
    out, err = capsys.readouterr()
    assert err.strip() == ("arrowd: precompile: the cycle's kernels (arrowd.loop.cycle_kernels) "
                           "failed: TypeError: No matching definition for argument type(s) float64")
    assert "arrowd.control.kernels" in out and "every kernel ready" not in out


# ---------------------------------------------------------------------- the cell's units
UNITS = ("arrowd.service", "arrowd-vcan.service", "arrow-sim.service", "arrow-can@.service")


def read_unit(name):
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    text = (ROOT / "systemd" / name).read_text()
    # systemd allows a key more than once (lists): join them as configparser cannot
    joined: dict = {}
    section = None
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if s.startswith("["):
            section = s[1:-1]
            joined.setdefault(section, {})
            continue
        k, v = s.split("=", 1)
        joined[section][k] = (joined[section].get(k, "") + " " + v).strip()
    return joined


def test_every_unit_passes_systemd_analyze_verify(tmp_path):


    if not shutil.which("systemd-analyze"):
        pytest.skip("systemd-analyze is not installed")
    bindir = os.path.dirname(sys.executable)        # the venv's arrowd and arrow-sim stand in for /opt's
    for name in ("arrowd", "arrow-sim"):
        assert os.access(os.path.join(bindir, name), os.X_OK), f"{name} not installed in {bindir}"
    for name in UNITS:
        text = (ROOT / "systemd" / name).read_text().replace("/opt/arrowd/.venv/bin/", bindir + "/")
        (tmp_path / name).write_text(text)
    dropins = tmp_path / "arrowd.service.d"
    shutil.copytree(ROOT / "systemd" / "arrowd.service.d", dropins)
    paths = [str(tmp_path / n) for n in UNITS if "@" not in n] + [str(tmp_path / "arrow-can@can0.service")]
    (tmp_path / "arrow-can@can0.service").symlink_to(tmp_path / "arrow-can@.service")
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *paths], capture_output=True, text=True,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    # warnings (an unknown key is ignored, not refused) count too
    assert "Unknown" not in r.stderr and "ignoring" not in r.stderr, r.stderr


def test_the_vcan_cell_orders_the_daemon_after_its_interface_and_plant():
    sim, daemon = read_unit("arrow-sim.service"), read_unit("arrowd-vcan.service")
    dev = "sys-subsystem-net-devices-vcan0.device"
    assert dev in sim["Unit"]["BindsTo"].split() and dev in sim["Unit"]["After"].split()
    assert set(daemon["Unit"]["BindsTo"].split()) == {dev, "arrow-sim.service"}
    assert set(daemon["Unit"]["After"].split()) == {dev, "arrow-sim.service"}
    assert "--lockstep" in sim["Service"]["ExecStart"] and "vcan.yaml" in sim["Service"]["ExecStart"]
    assert daemon["Service"]["Type"] == "notify" and "vcan.yaml" in daemon["Service"]["ExecStart"]
    netdev, network = read_unit("80-vcan0.netdev"), read_unit("80-vcan0.network")
    assert netdev["NetDev"] == {"Name": "vcan0", "Kind": "vcan"}
    assert network["Match"]["Name"] == "vcan0" and network["Link"]["RequiredForOnline"] == "no"
    # the channel the cell's configuration names is that interface

    cfg = load_config(ROOT / "config" / "vcan.yaml")
    assert [(b.interface, b.channel) for b in cfg.buses.buses] == [("socketcan", "vcan0")]
    assert cfg.loop.pacing == "lockstep" and cfg.loop.soft_plant == "none"


def test_a_real_cells_interfaces_come_up_with_their_bit_rates_before_the_daemon():
    can = read_unit("arrow-can@.service")
    assert can["Unit"]["BindsTo"] == "sys-subsystem-net-devices-%i.device"
    assert can["Unit"]["After"] == "sys-subsystem-net-devices-%i.device"
    assert can["Service"]["Type"] == "oneshot" and can["Service"]["RemainAfterExit"] == "yes"
    start = can["Service"]["ExecStart"]
    assert "type can bitrate ${BITRATE} dbitrate ${DBITRATE} fd ${FD}" in start
    env = dict(kv.split("=") for kv in can["Service"]["Environment"].split())

    buses = load_config(ROOT / "config" / "cell-6bus-fd.yaml").buses.buses
    assert {(b.bitrate, b.data_bitrate, b.fd) for b in buses} == {(int(env["BITRATE"]), int(env["DBITRATE"]), True)}
    dropin = read_unit("arrowd.service.d/cell-6bus-fd.conf")["Unit"]
    wanted = {f"arrow-can@{b.channel}.service" for b in buses}
    assert set(dropin["BindsTo"].split()) == wanted and set(dropin["After"].split()) == wanted
