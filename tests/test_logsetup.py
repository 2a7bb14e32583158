"""Logging as journald reads it: syslog priority prefixes and no timestamp when stderr is the
journal stream named by $JOURNAL_STREAM, the usual timestamped lines otherwise."""

import logging
import os
import re
import subprocess
import sys

from arrowd.logsetup import configure_logging, stderr_is_journal


def _log_through(stream, monkeypatch, journal: str | None):
    if journal is None:
        monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    else:
        monkeypatch.setenv("JOURNAL_STREAM", journal)
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    arrowd_logger = logging.getLogger("arrowd")
    arrowd_level = arrowd_logger.level     # another test in this process may have set it (arrow-tune's
    arrowd_logger.setLevel(logging.NOTSET)  # task run inline quiets it): the test sets what it logs
    root.handlers[:] = []
    try:
        handler = configure_logging(logging.DEBUG, "arrowd", stream)
        log = logging.getLogger("arrowd.test")
        log.error("drive 3 lost")
        log.warning("bus at 85 percent")
        log.info("state disabled -> homing")
        log.debug("detail")
        try:
            raise ValueError("boom")
        except ValueError:
            log.exception("cycle process failed")
        handler.flush()
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
        arrowd_logger.setLevel(arrowd_level)


def test_journal_stream_lines_carry_priorities_and_no_timestamp(tmp_path, monkeypatch):
    path = tmp_path / "stderr"
    with open(path, "w") as stream:
        st = os.fstat(stream.fileno())
        assert stderr_is_journal(stream) is False
        _log_through(stream, monkeypatch, f"{st.st_dev}:{st.st_ino}")
    lines = path.read_text().splitlines()
    assert lines[:4] == ["<3>arrowd ERROR arrowd.test: drive 3 lost",
                         "<4>arrowd WARNING arrowd.test: bus at 85 percent",
                         "<6>arrowd INFO arrowd.test: state disabled -> homing",
                         "<7>arrowd DEBUG arrowd.test: detail"]
    # a traceback keeps the error priority on every line
    assert lines[4] == "<3>arrowd ERROR arrowd.test: cycle process failed"
    assert len(lines) > 6 and all(ln.startswith("<3>") for ln in lines[4:])
    assert lines[-1] == "<3>ValueError: boom"


def test_other_streams_keep_the_timestamped_lines(tmp_path, monkeypatch):
    for journal in (None, "1:2", "garbage"):      # unset, another stream (redirected child), not a pair
        path = tmp_path / f"stderr-{journal}"
        with open(path, "w") as stream:
            _log_through(stream, monkeypatch, journal)
        first = path.read_text().splitlines()[0]
        assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} arrowd ERROR arrowd.test: drive 3 lost", first)


def test_arrowd_under_a_journal_stream_prefixes_its_lines_and_its_cycle_processes(tmp_path):
    # the daemon on a cell whose drives never boot: both processes log the failure at ERROR
    err = tmp_path / "stderr"
    cfg = tmp_path / "cell.yaml"               # include: the shipped arrow.yaml (none next to it)
    cfg.write_text(f"include: arrow.yaml\ndaemon:\n  socket: {tmp_path / 'd.sock'}\n"
                   "buses:\n  boot_wait_s: 0\n")            # no wait beyond boot_timeout_ms
    with open(err, "w") as f:
        st = os.fstat(f.fileno())
        env = dict(os.environ, JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}", OPENBLAS_NUM_THREADS="1")
        p = subprocess.run([sys.executable, "-m", "arrowd", "--config", str(cfg)], stderr=f,
                           stdout=subprocess.DEVNULL, env=env, timeout=300)
    lines = err.read_text().splitlines()
    assert p.returncode == 1
    assert not any(re.match(r"(<\d>)?\d{4}-", ln) for ln in lines), lines
    assert any(re.fullmatch(r"<3>arrowd\[cycle\] ERROR arrowd.cycle: no boot-up within 2 s .*", ln) for ln in lines)
    assert any(re.fullmatch(r"<3>arrowd ERROR arrowd: start-up failed: .*", ln) for ln in lines)
    assert any(ln.startswith("<6>arrowd INFO ") for ln in lines)
