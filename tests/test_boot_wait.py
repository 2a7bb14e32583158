"""A start-up that cannot go on (here a drive whose identity, 0x1018, is not the configured one:
found by SDO while the drives are brought up) exits 1 within a second of knowing it: the cycle
process names the cause, the supervisor ends the start, and nothing is left behind."""

from __future__ import annotations

import re
from datetime import datetime

from daemonhelp import Daemon, short_dir, write_config

STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ", re.M)


def stamp_of(log: str, text: str) -> datetime:
    """The time of the daemon's first log line that holds ``text``."""
    for line in log.splitlines():
        if text in line:
            m = STAMP.match(line)
            assert m, line
            return datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
    raise AssertionError(f"no line with {text!r} in:\n{log[-3000:]}")


def failed_start(tmp_path, extra: str) -> str:
    """The log of a daemon on the quick config plus ``extra`` that exits 1, nothing left behind."""
    directory = short_dir(tmp_path)
    d = Daemon(directory, write_config(directory, extra))
    try:
        assert d.wait_exit() == 1
        d.assert_nothing_left()
    finally:
        d.kill()
    return d.log()


def test_a_start_up_that_cannot_go_on_exits_within_a_second_of_knowing_it(tmp_path):
    log = failed_start(tmp_path, "drives:\n  defaults:\n    identity: {vendor_id: 5}\n")
    known = stamp_of(log, "expected 0x00000005 (identity.vendor_id of q1)")
    assert "start-up failed: the cycle process failed to start: node 1: 0x1018:01" in log
    # the daemon's own clock, both lines: from the cause known to the last line before exit
    assert (stamp_of(log, "stopped: the start-up cannot go on") - known).total_seconds() < 1.0
    assert "Traceback" not in log


def test_drives_still_silent_after_boot_wait_s_end_the_start_up_naming_them(tmp_path):
    # q3 and q5 never powered on (the soft plant's powered_off without a file): awaited, the socket
    # served meanwhile, until buses.boot_wait_s from the reset; then exit 1 naming both
    log = failed_start(tmp_path, "buses:\n  boot_timeout_ms: 500\n  boot_wait_s: 2\n"
                                 "plant:\n  faults:\n    - {at: 0, drive: 3, kind: powered_off}\n"
                                 "    - {at: 0, drive: 5, kind: powered_off}\n")
    cause = ("no boot-up within 2 s after NMT reset node from q3 (node 3), q5 (node 5) "
             "(buses.boot_wait_s)")
    assert "awaiting the boot-up of q3 (node 3 on bus arrow0), q5 (node 5 on bus arrow0)" in log
    assert "serving on" in log
    assert f"start-up failed: the cycle process failed to start: {cause}" in log
    assert (stamp_of(log, "stopped: the start-up cannot go on") - stamp_of(log, cause)).total_seconds() < 1.0
    assert "Traceback" not in log
