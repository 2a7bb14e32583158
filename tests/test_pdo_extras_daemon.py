"""Extra TPDO objects through the daemon on the soft plant: 0x6061 (modes of operation display) and
0x1001 (error register) mapped into TPDO 2, read back from ``status`` under their EDS names and
from recordings (NPZ, CSV with its sidecar, MAT, MCAP) as ``<drive>_<EDS name>`` columns.  One daemon
for the file."""

from __future__ import annotations

import numpy as np
import pytest

from arrowd.telemetry import DEFAULT_LAYOUT, load_run

import waiting
from daemonhelp import Daemon, short_dir, write_config

EXTRAS = ("drives:\n  defaults:\n    tpdos: [{number: 1, objects: [0x6041, 0x6064]}, "
          "{number: 2, objects: [0x60FD, 0x6061, 0x1001]}]\n")
NAMES = ("modes_of_operation_display", "error_register")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = short_dir(tmp_path_factory.mktemp("extras"))
    proc = Daemon(d, write_config(d, EXTRAS))
    try:
        proc.wait_state("disabled")
        yield proc
    finally:
        proc.term()
        try:
            proc.wait_exit()
        finally:
            proc.kill()


def test_status_shows_each_drives_extra_objects_under_their_eds_names(daemon):
    st = daemon.status()
    assert st["drive_objects"] == {f"q{k}": {"Modes of operation display": 10, "Error register": 0}
                                   for k in range(1, 7)}
    assert type(st["drive_objects"]["q1"]["Modes of operation display"]) is int


def _recorded(daemon, name: str):
    with daemon.client() as c:
        c.call("record", {"action": "start", "path": name})
        first = c.call("status")["cycle"]["cycles"]
        waiting.wait_for(lambda: c.call("status")["cycle"]["cycles"] > first + 200, "200 cycles recorded", 120)
        rec = c.call("record", {"action": "stop"})
    return load_run(rec["path"])


@pytest.mark.parametrize("name", ["extras.npz", "extras.csv", "extras.mat", "extras.mcap"])
def test_a_recording_has_the_extra_columns_with_their_values(daemon, name):
    run = _recorded(daemon, name)
    cols = [f"q{k}_{n}" for k in range(1, 7) for n in NAMES]
    base = DEFAULT_LAYOUT.columns
    assert run.columns == base[:-3] + tuple(cols) + base[-3:]
    assert len(run["t"]) > 200
    for k in range(1, 7):
        assert (run[f"q{k}_modes_of_operation_display"] == 10).all()
        assert (run[f"q{k}_error_register"] == 0).all()
    assert run["drive_objects"].shape == (len(run["t"]), 12)
    assert np.array_equal(np.diff(run["cycle"]), np.ones(len(run["t"]) - 1))
