"""docs/real-cell.md walked on the software plant: examples/real-cell.yaml passes ``arrowd --check``
as shipped and with the soft plant in place of the drives (the page's three changes), and then the
page's steps work: ``arrowd scan`` (every drive matched; the drives section it writes, with the
other sections, is the cell the rest runs), ``--dump-drives``, a start that ends ``disabled``, enable refused before homing,
the first homing, a move, disable and enable."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from arrowd.server import Client, RpcError

from conftest import ROOT
from waiting import wait_for

EXAMPLE = ROOT / "examples" / "real-cell.yaml"
PAGE = ROOT / "docs/real-cell.md"


def on_the_soft_plant(tmp_path: Path) -> Path:
    """The example with the page's three changes (lockstep, the in-process soft plant, virtual
    buses) and the daemon's files in ``tmp_path``; everything else as shipped."""
    for f in EXAMPLE.parent.glob("real-cell*"):
        shutil.copy(f, tmp_path / f.name)
    data = yaml.safe_load(EXAMPLE.read_text())
    data["loop"].update(pacing="lockstep", soft_plant="in_process", priority=0, lock_memory=False,
                        cpus=[])
    del data["loop"]["numba_cache_dir"]
    for bus in data["buses"]["channels"]:
        bus["interface"] = "virtual"
    data["daemon"].update(socket=str(tmp_path / "d.sock"), runs_dir=str(tmp_path / "runs"))
    for key in ("socket_group", "readonly_group"):
        del data["daemon"][key]
    cfg = tmp_path / "cell-sim.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    return cfg


def arrowd(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "arrowd", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))


def test_the_page_names_the_example_and_its_steps():
    text = PAGE.read_text()
    for step in ("examples/real-cell.yaml", "arrowd scan --bus can0", "--write-config", "--check",
                 "--dump-drives", "arrowctl home", "enable", "homing_method: null",
                 "loop.soft_plant: in_process", "interface: virtual", "loop.pacing: lockstep"):
        assert step in text, step
    data = yaml.safe_load(EXAMPLE.read_text())
    assert [b["channel"] for b in data["buses"]["channels"]] == [f"can{i}" for i in range(6)]
    drive = data["drives"]["defaults"]
    for key in ("identity", "counts_per_m", "rated_force_n", "max_force_n", "position_limits_m",
                "homing_method", "rpdos", "tpdos"):
        assert key in drive, key
    assert all("dcf" in a for a in data["drives"]["axes"])


def test_the_example_as_shipped_passes_check(tmp_path):
    r = arrowd("--config", str(EXAMPLE), "--check", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "configuration valid" in r.stdout and "socketcan:can5" in r.stdout


@pytest.mark.e2e
def test_the_page_walked_on_the_soft_plant(tmp_path):
    cfg = on_the_soft_plant(tmp_path)
    r = arrowd("--config", str(cfg), "--check", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "configuration valid" in r.stdout

    r = arrowd("scan", "--config", str(cfg), "--write-config", str(tmp_path / "drives.yaml"), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr                      # every drive answers, matched
    assert [ln.split()[-2:] for ln in r.stdout.splitlines() if ln[:1].isdigit()] == \
        [[f"q{i}:", "matches"] for i in range(1, 7)]
    # the drives section it wrote, beside the other sections: the cell the rest of the page runs
    written = (tmp_path / "drives.yaml").read_text()
    assert written.count("identity: {vendor_id: 0x00000A77, product_code: 0x00415257") == 6
    cfg = tmp_path / "cell-scanned.yaml"
    cfg.write_text(f"include: {tmp_path / 'cell-sim.yaml'}\n{written}")
    r = arrowd("--config", str(cfg), "--check", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr

    r = arrowd("--config", str(cfg), "--dump-drives", str(tmp_path / "drives"), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    dumps = sorted(p.name for p in (tmp_path / "drives").glob("*.dcf"))
    assert dumps == [f"q{i}-node{i}.dcf" for i in range(1, 7)]
    assert re.search(r"^Vendor-ID|0x00000A77|2679", (tmp_path / "drives" / "q3-node3.dcf").read_text(),
                     re.M | re.I)

    log = open(tmp_path / "arrowd.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "arrowd", "--config", str(cfg)], stdout=subprocess.DEVNULL,
                            stderr=log, cwd=tmp_path, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    log.close()
    try:
        sock = tmp_path / "d.sock"
        wait_for(sock.exists, "the socket", 300.0)
        c = Client(str(sock))
        st = wait_for(lambda: (s := c.call("status"))["state"] == "disabled" and s, "disabled", 300.0)
        assert not st["homed"]
        with pytest.raises(RpcError, match="homed"):      # the first enable is homing's own
            c.call("enable")
        c.call("home", {"wait": True}, timeout=300.0)
        st = c.call("status")
        assert st["state"] == "ready" and st["homed"], st
        c.call("move_to", {"pose": [0.05, 0.0, -0.30, 0.0], "duration": 0.5, "wait": True}, timeout=120.0)
        c.call("disable")
        wait_for(lambda: c.call("status")["state"] == "disabled", "disabled", 30.0)
        c.call("enable")
        wait_for(lambda: c.call("status")["state"] == "ready", "ready", 30.0)
        assert "0x6072:00 (Max torque)" in (tmp_path / "arrowd.log").read_text()
        c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0
