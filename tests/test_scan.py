"""``arrowd scan`` on the soft plant (its simulated drives answer in this process): every node with
its identity and modes, matched against the configured drives; a differing identity named in one
row; ``--write-config`` a drives section that, with the configuration's other sections, passes
``--check``.  The vcan tier scans arrow-sim over SocketCAN (tests/vcan/test_scan_vcan.py)."""

from __future__ import annotations

import contextlib
import io

import pytest

from arrowd import daemon

from conftest import ROOT


@pytest.fixture(scope="module")
def scanned(tmp_path_factory):
    """(exit status, stdout, the written drives section) of one scan of config/sim.yaml."""
    out = tmp_path_factory.mktemp("scan") / "drives.yaml"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = daemon.main(["scan", "--config", str(ROOT / "config" / "sim.yaml"), "--write-config", str(out)])
    return rc, buf.getvalue(), out


def test_scan_lists_every_simulated_drive_matched_against_the_configuration(scanned):
    rc, out, _ = scanned
    assert rc == 0, out
    assert out.splitlines()[0] == "bus 'arrow0': 6 nodes answered"
    rows = [ln.split() for ln in out.splitlines() if ln[:1].isdigit()]
    assert [r[0] for r in rows] == ["1", "2", "3", "4", "5", "6"]
    for k, r in enumerate(rows, start=1):
        assert r[1] == "PRE-OPERATIONAL"                          # its boot-up heard
        assert r[4:10] == ["0x00020192", "0x00000A77", "0x00415257", "0x00010000", f"0x4152000{k}", "ARROW"]
        assert r[-3:] == ["hm,cst", f"q{k}:", "matches"]


def test_written_drives_section_with_the_other_sections_passes_check(scanned, tmp_path, capsys):
    _, _, written = scanned
    text = written.read_text()
    assert text.count("identity: {vendor_id: 0x00000A77, product_code: 0x00415257, revision: 0x00010000}") == 6
    cell = tmp_path / "cell.yaml"
    cell.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\n{text}")
    assert daemon.main(["--config", str(cell), "--check"]) == 0
    assert "configuration valid" in capsys.readouterr().out


def test_a_differing_identity_is_named_in_its_row_and_the_scan_fails(tmp_path, capsys):
    cell = tmp_path / "other.yaml"
    cell.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\ndrives:\n  axes:\n"
                    + "".join(f"    - {{name: q{k}, node_id: {k}, bus: arrow0"
                              + (", identity: {product_code: 0x00415258}" if k == 2 else "") + "}\n"
                              for k in range(1, 7)))
    assert daemon.main(["scan", "--config", str(cell)]) == 1
    out = capsys.readouterr().out
    row = [ln for ln in out.splitlines() if ln.startswith("2 ")][0]
    assert row.endswith("q2: Product code 0x00415257, configured 0x00415258 (identity.product_code)")
