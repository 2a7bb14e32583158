"""``arrowd scan --bus vcan4`` against arrow-sim as another process on a vcan, over SocketCAN
(canopen's scanner and SDO client): the six simulated drives, their identity and modes."""

from __future__ import annotations

import pytest

from vcanhelp import HERE_CONFIG, START_S, arrow_sim, vcan_interface

pytestmark = pytest.mark.vcan


def test_scan_lists_arrow_sims_six_drives_on_a_vcan(capsys, tmp_path):
    from arrowd import daemon

    with vcan_interface("vcan4", 16):
        sim = arrow_sim(HERE_CONFIG / "cell.yaml", "vcan4", wait=False)
        try:
            sim.wait_for("drives on socketcan", 3 * START_S)     # the guest runs the cell meanwhile
            rc = daemon.main(["scan", "--bus", "vcan4", "--wait", "3", "--write-config",
                              str(tmp_path / "drives.yaml")])
        finally:
            sim.stop()
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "bus 'vcan4': 6 nodes answered" in out
    rows = [ln.split() for ln in out.splitlines() if ln[:1].isdigit()]
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4, 5, 6]
    for r in rows:
        assert "0x00000A77" in r and "0x00415257" in r and "hm,cst" in r, r
    written = (tmp_path / "drives.yaml").read_text()
    assert written.count("bus: vcan4, identity: {vendor_id: 0x00000A77, product_code: 0x00415257") == 6
