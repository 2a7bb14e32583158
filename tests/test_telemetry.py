"""Telemetry: layout, ring buffer wrap-around and loss counting, run files and the recorder."""

from __future__ import annotations

import io
import json
import multiprocessing as mp
import os

import numpy as np
import pytest

from arrowd.telemetry import (
    DEFAULT_LAYOUT,
    TelemetryLayout,
    TelemetryRing,
    TelemetryWriter,
    formats,
    load_run,
    save_run,
)


def test_layout_slices_and_header():
    L = DEFAULT_LAYOUT
    assert L.header.startswith("t,q1,q2,q3,q4,q5,q6,qd1,qd2,qd3,qd4,qd5,qd6,f1,f2,f3,f4,f5,f6,"
                               "ff1,ff2,ff3,ff4,ff5,ff6,ad1,")
    assert L.header.endswith(",compute_us,latency_us,cycle")
    assert (L["t"], L["q"], L["qd"], L["f"]) == (slice(0, 1), slice(1, 7), slice(7, 13), slice(13, 19))
    assert L.columns[L["xd"]] == ("xd", "yd", "zd", "thetad")
    assert L.columns[L["est"]] == ("est_m_as", "est_m_ap", "est_m_p", "est_I_p", "est_viscous",
                                   "est_coulomb")
    assert L.width == 62 and L.column("cycle") == 61
    extra = TelemetryLayout(extra=[("r", ["r1", "r2"])])
    assert extra.columns[extra["r"]] == ("r1", "r2") and extra.width == 64
    assert TelemetryLayout.from_columns(extra.columns, extra.groups_json()).groups == extra.groups
    assert TelemetryLayout.from_columns(L.columns).groups == L.groups     # found from the names
    row = np.arange(L.width, dtype=float)
    d = L.row_dict(row)
    assert d["t"] == 0.0 and d["q"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] and d["cycle"] == 61.0
    with pytest.raises(ValueError, match="defined twice"):
        TelemetryLayout(extra=[("q", ["a"])])


def _row(i, width=3):
    return np.full(width, float(i))


def test_ring_wraps_around_in_order():
    with TelemetryRing.create(3, capacity=8) as ring:
        got = []
        for i in range(50):
            ring.write(_row(i))
            if i % 5 == 4:
                rows, first, lost = ring.read()
                assert lost == 0 and first == i - 4
                got.append(rows)
        rows = np.concatenate(got)
        np.testing.assert_array_equal(rows[:, 0], np.arange(50))
        np.testing.assert_array_equal(rows, np.repeat(np.arange(50.0)[:, None], 3, axis=1))
        assert ring.write_count == 50 and ring.read_count == 50 and ring.lost == 0


def test_ring_slot_fill_by_slices_then_commit():
    L = DEFAULT_LAYOUT
    with TelemetryRing.create(L, capacity=4) as ring:
        s = ring.slot()
        s[L["t"]] = 0.5
        s[L["q"]] = np.arange(6)
        s[L["cycle"]] = 7
        ring.commit()
        rows, first, lost = ring.read()
        assert rows.shape == (1, 62) and rows[0, 0] == 0.5 and rows[0, 61] == 7
        np.testing.assert_array_equal(rows[0, 1:7], np.arange(6))


def test_ring_lends_its_shared_arrays_to_a_producer_that_keeps_its_protocol():
    """kernel_arrays() are the ring's own views of the shared block (a kernel writing through them
    writes the ring), and a row written by the documented protocol is read back; one whose second
    sequence mark is missing is left for the next read."""
    with TelemetryRing.create(3, capacity=4) as ring:
        hdr, seq, data = ring.kernel_arrays()
        assert hdr.shape == (8,) and hdr.dtype == np.uint64 and seq.shape == (4,)
        assert seq.dtype == np.uint64 and data.shape == (4, 3) and data.dtype == np.float64

        def produce(value, complete=True):
            w = int(hdr[0])
            k = w % seq.shape[0]
            seq[k] = 2 * w + 1
            data[k] = value
            if complete:
                seq[k] = 2 * w + 2
            hdr[0] = w + 1

        for i in range(6):                           # wraps: the first two rows are overwritten
            produce(float(i))
        rows, first, lost = ring.read()
        assert (first, lost) == (2, 2) and ring.write_count == 6
        np.testing.assert_array_equal(rows[:, 0], [2.0, 3.0, 4.0, 5.0])
        produce(6.0, complete=False)
        rows, first, _ = ring.read()
        assert rows.shape == (0, 3) and ring.read_count == 6
        ring.write(_row(7.0))                        # the ring's own producer sees the same counts
        assert ring.write_count == 8


def test_ring_overrun_drops_oldest_and_counts_them():
    with TelemetryRing.create(3, capacity=8) as ring:
        for i in range(20):
            ring.write(_row(i))
        rows, first, lost = ring.read()
        # the last 8 rows are complete (their sequence words say so): only the 12 before are lost
        assert (first, lost) == (12, 12)
        np.testing.assert_array_equal(rows[:, 0], np.arange(12, 20))
        assert len(rows) + lost == 20 and ring.lost == 12
        ring.write(_row(20))
        rows, first, lost = ring.read()
        assert (first, lost, rows[:, 0].tolist()) == (20, 0, [20.0])


def test_ring_never_returns_a_row_being_written_or_overwritten():
    with TelemetryRing.create(3, capacity=8) as ring:
        for i in range(3):
            ring.write(_row(i))
        slot = ring.slot()                     # row 3 half written ...
        slot[0] = 3.0
        ring._hdr[0] = 4                       # ... while its write count is already visible
        rows, first, lost = ring.read()
        assert (first, lost, rows[:, 0].tolist()) == (0, 0, [0.0, 1.0, 2.0])   # row 3 not taken
        slot[1:] = 3.0
        ring._hdr[0] = 3                       # (the producer's count, as before the test touched it)
        ring.commit()                          # now complete: taken on the next read, whole
        rows, first, lost = ring.read()
        assert (first, lost, rows.tolist()) == (3, 0, [[3.0, 3.0, 3.0]])
        # the producer laps the reader while it copies: row 4's slot already holds row 12
        for i in range(4, 13):
            ring.write(_row(i))
        ring._hdr[0] = 12                      # the reader saw the count before row 12's commit
        rows, first, lost = ring.read()
        assert 4 not in rows[:, 0] and lost == 1 and first == 5
        np.testing.assert_array_equal(rows[:, 0], np.arange(5, 12))


def _produce(name, n):
    ring = TelemetryRing.attach(name, producer=True)
    for i in range(n):
        s = ring.slot()
        s[:] = i          # a torn row would hold two different indices
        ring.commit()
    ring.close()


def test_ring_across_processes_never_returns_torn_rows():
    n = 200_000
    with TelemetryRing.create(16, capacity=256) as ring:
        ctx = mp.get_context("fork")
        p = ctx.Process(target=_produce, args=(ring.name, n))
        p.start()
        seen = lost = 0
        last = -1
        while True:
            rows, first, k = ring.read()
            lost += k
            if rows.shape[0]:
                assert np.all(rows == rows[:, :1]), "torn row"
                idx = rows[:, 0].astype(int)
                assert idx[0] == first and np.all(np.diff(idx) == 1) and first > last
                last = idx[-1]
                seen += rows.shape[0]
            if not p.is_alive() and ring.write_count == ring.read_count + 0 and rows.shape[0] == 0:
                break
        p.join(10)
        assert seen + lost == n and last == n - 1


@pytest.mark.parametrize("ext", [".csv", ".npz", ".mat"])
def test_run_file_round_trip(tmp_path, ext):
    L = DEFAULT_LAYOUT
    rng = np.random.default_rng(1)
    data = rng.normal(size=(37, L.width))
    data[:, 0] = np.arange(37) * 2e-4
    path = save_run(tmp_path / f"run{ext}", data, L, {"controller": "l1", "config": "config/arrow.yaml",
                                                       "dropped_rows": 3})
    run = load_run(path)
    np.testing.assert_array_equal(run.data, data)
    np.testing.assert_array_equal(run["q"], data[:, 1:7])
    np.testing.assert_array_equal(run["q3"], data[:, 3])
    np.testing.assert_array_equal(run["t"], data[:, 0])
    assert run.columns == L.columns
    assert run.meta["controller"] == "l1" and run.meta["dropped_rows"] == 3
    assert run.meta["rows"] == 37 and run.meta["format"] == "arrowd-run"


def test_extra_groups_survive_a_file(tmp_path):
    L = TelemetryLayout(extra=[("r", ["r1", "r2"])])
    data = np.arange(3 * L.width, dtype=float).reshape(3, L.width)
    run = load_run(save_run(tmp_path / "x.npz", data, L))
    np.testing.assert_array_equal(run["r"], data[:, L["r"]])


def test_csv_run_file_starts_with_its_header_and_keeps_its_metadata_beside_it(tmp_path):
    """The header row is line 1 (no comment lines: docs/trajectories.md, tests/test_run_files.py
    reads it with numpy and pandas); the metadata is the JSON of FILE.csv.json."""
    path = save_run(tmp_path / "r.csv", np.zeros((2, DEFAULT_LAYOUT.width)), meta={"fault": {"kind": "x"}})
    lines = path.read_text().splitlines()
    assert lines[0].startswith("t,q1,q2,q3,q4,q5,q6,qd1,") and lines[0] == DEFAULT_LAYOUT.header
    assert len(lines) == 3 and not any(ln.startswith("#") for ln in lines)
    side = json.loads((tmp_path / "r.csv.json").read_text())
    assert side["format"] == "arrowd-run" and side["rows"] == 2 and side["fault"] == {"kind": "x"}
    assert load_run(path).meta == side


def test_unknown_extension_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown run file type '.txt'"):
        save_run(tmp_path / "r.txt", np.zeros((1, DEFAULT_LAYOUT.width)))
    with pytest.raises(ValueError, match="unknown run file type"):
        load_run(tmp_path / "r.txt")


def test_writer_records_every_row_and_reports_drops(tmp_path):
    L = DEFAULT_LAYOUT
    with TelemetryRing.create(L, capacity=64) as ring:
        w = TelemetryWriter(ring, L)
        for _ in range(10):            # before the recording: not kept
            ring.write(np.full(L.width, -1.0))
        w.start(tmp_path / "a.npz", {"controller": "pd"})
        row = np.zeros(L.width)
        for i in range(100):
            row[L["cycle"]] = i
            ring.write(row)
            if i % 20 == 19:
                w.drain()
        res = w.stop()
        assert (res.rows, res.dropped_rows) == (100, 0)
        run = load_run(res.path)
        np.testing.assert_array_equal(run["cycle"], np.arange(100))
        assert run.meta["dropped_rows"] == 0 and run.meta["controller"] == "pd"

        # the writer falls behind: 200 rows into a 64-row ring without draining
        w.start(tmp_path / "b.csv")
        for i in range(200):
            row[L["cycle"]] = i
            ring.write(row)
        res = w.stop()
        assert res.rows + res.dropped_rows == 200 and res.dropped_rows == 136
        run = load_run(res.path)
        assert run.meta["dropped_rows"] == 136 and run.meta["rows"] == 64
        np.testing.assert_array_equal(run["cycle"], np.arange(136, 200))


def test_fault_flushes_what_was_recorded(tmp_path):
    L = DEFAULT_LAYOUT
    with TelemetryRing.create(L, capacity=64) as ring:
        w = TelemetryWriter(ring, L)
        assert w.flush_fault({"kind": "following_error"}) is None
        w.start(tmp_path / "f.mat")
        for i in range(30):
            ring.write(np.full(L.width, float(i)))
        res = w.flush_fault({"kind": "following_error", "drive": 3, "message": "too far"})
        assert res.rows == 30 and res.fault["drive"] == 3
        run = load_run(tmp_path / "f.mat")
        assert run.meta["fault"]["kind"] == "following_error"
        np.testing.assert_array_equal(run["t"], np.arange(30.0))
        assert not w.recording
        with pytest.raises(ValueError, match="not recording"):
            w.stop()


def test_writer_thread_drains_and_publishes(tmp_path):
    L = DEFAULT_LAYOUT
    blocks = []
    with TelemetryRing.create(L, capacity=32) as ring:
        w = TelemetryWriter(ring, L, poll_s=0.002, on_rows=lambda rows, first: blocks.append((first, len(rows))))
        w.start_thread()
        w.start(tmp_path / "t.csv", from_index=0)
        for i in range(25):
            ring.write(np.full(L.width, float(i)))
        res = w.close()
        assert res is not None and res.rows == 25 and res.first_index == 0
        assert sum(n for _, n in blocks) == 25 and w.exception is None
        with pytest.raises(ValueError, match="unknown run file type"):
            w.start(tmp_path / "t.json")


def test_a_recording_streams_to_disk_while_it_runs(tmp_path):
    """The rows are on disk (the spool beside the run file) as they are drained, nothing kept in
    memory; the run file is assembled from the spool at the end, and the spool is gone."""
    L = DEFAULT_LAYOUT
    with TelemetryRing.create(L, capacity=256) as ring:
        w = TelemetryWriter(ring, L)
        w.start(tmp_path / "s.npz")
        spool = tmp_path / ".s.npz.rows"
        row = np.zeros(L.width)
        for block in range(10):
            for i in range(100):
                row[L["cycle"]] = block * 100 + i
                ring.write(row)
            w.drain()
            assert spool.stat().st_size == (block + 1) * 100 * L.width * 8
        assert "chunks" not in w._rec
        res = w.stop()
        assert (res.rows, res.dropped_rows, res.error) == (1000, 0, None)
        np.testing.assert_array_equal(load_run(tmp_path / "s.npz")["cycle"], np.arange(1000))
        assert not spool.exists()


def test_a_recording_never_replaces_a_file_nor_follows_a_symlink(tmp_path):
    L = DEFAULT_LAYOUT
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (tmp_path / "old.csv").write_text("old")
    with TelemetryRing.create(L, capacity=64) as ring:
        w = TelemetryWriter(ring, L)
        with pytest.raises(FileExistsError):
            w.start(tmp_path / "old.csv")
        (tmp_path / "link.csv").symlink_to(victim)
        with pytest.raises(FileExistsError):
            w.start(tmp_path / "link.csv")
        # a symlink planted where the file is assembled (NAME.part.EXT) is not followed
        (tmp_path / "r.csv.part.csv").symlink_to(victim)
        w.start(tmp_path / "r.csv")
        ring.write(np.zeros(L.width))
        res = w.stop()
        assert res.error and "File exists" in res.error and not (tmp_path / "r.csv").exists()
        assert (tmp_path / ".r.csv.rows").stat().st_size == L.width * 8     # the rows are kept
    assert victim.read_text() == "keep me" and (tmp_path / "old.csv").read_text() == "old"


_FULL_DISK = r"""
import os, sys, numpy as np
from arrowd.telemetry import DEFAULT_LAYOUT as L, TelemetryRing, TelemetryWriter, load_run
d = sys.argv[1]
with TelemetryRing.create(L, capacity=4096) as ring:
    w = TelemetryWriter(ring, L)
    w.start(d + "/full.npz")
    row = np.zeros(L.width)
    for i in range(3000):                      # 1.4 MB of rows into a 256 kB file system
        row[-1] = i
        ring.write(row)
        if i % 100 == 99:
            w.drain()
    assert w.error and "No space left on device" in w.error, w.error
    res = w.stop()
    print("full", res.rows, res.dropped_rows, res.error is not None)
    # the writer goes on: a new recording on a disk with room works at once
    w.start(sys.argv[2])
    ring.write(row)
    print("after", w.stop().rows)
    os.system("mount -o remount,ro " + d)
    try:
        w.start(d + "/ro.csv")
    except OSError as exc:
        print("readonly", exc.strerror)
"""


def test_a_full_or_read_only_disk_is_a_reported_error_and_the_writer_goes_on(tmp_path):
    """On a 256 kB tmpfs (a private mount namespace): the rows that do not fit are counted as
    dropped and the error is reported, the writer keeps working; a read-only disk refuses the start."""
    import shutil
    import subprocess
    import sys

    if shutil.which("unshare") is None or subprocess.run(["unshare", "-m", "true"]).returncode:
        pytest.skip("needs unshare -m (a private mount namespace)")
    d = tmp_path / "small"
    d.mkdir()
    script = tmp_path / "full.py"
    script.write_text(_FULL_DISK)
    r = subprocess.run(["unshare", "-m", "sh", "-c",
                        f"mount -t tmpfs -o size=256k tmpfs {d} && exec {sys.executable} {script} {d} {tmp_path / 'ok.csv'}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = dict(ln.split(" ", 1) for ln in r.stdout.splitlines())
    rows, dropped, has_error = lines["full"].split()
    assert int(rows) + int(dropped) == 3000 and 0 < int(rows) < 600 and has_error == "True"
    assert lines["after"] == "1"
    assert lines["readonly"] == "Read-only file system"
    assert load_run(tmp_path / "ok.csv").data.shape == (1, DEFAULT_LAYOUT.width)


def test_the_flight_recorder_writes_the_rows_before_a_fault(tmp_path):
    L = DEFAULT_LAYOUT
    with TelemetryRing.create(L, capacity=256) as ring:
        w = TelemetryWriter(ring, L, flight_rows=100, flight_dir=tmp_path / "flight")
        row = np.zeros(L.width)
        for i in range(450):
            row[L["cycle"]] = i
            ring.write(row)
            if i % 50 == 0:
                w.drain()
        w.start(tmp_path / "rec.csv", from_index=410)
        record, flight = w.on_fault({"kind": "emcy", "drive": 2, "message": "x"}, row_index=420)
        assert record.rows == 11                                # rows 410..420, the fault's last
        np.testing.assert_array_equal(load_run(tmp_path / "rec.csv")["cycle"], np.arange(410, 421))
        run = load_run(flight)
        assert flight.parent == tmp_path / "flight" and "emcy" in flight.name
        np.testing.assert_array_equal(run["cycle"], np.arange(321, 421))
        assert run.meta["fault"]["kind"] == "emcy"
        _, flight2 = w.on_fault({"kind": "emcy"})                # a second one: a new file
        assert flight2 != flight and flight.exists()


def test_keep_from_after_idle_rows_were_spooled_keeps_every_row_from_there(tmp_path):
    """Armed before the run, the writer spools idle rows; the run's first row comes later (a gap):
    the file holds exactly the rows from it to the end, none lost."""
    L = DEFAULT_LAYOUT
    with TelemetryRing.create(L, capacity=256) as ring:
        w = TelemetryWriter(ring, L)
        w.start(tmp_path / "gap.csv")
        row = np.zeros(L.width)

        def publish(a, b):
            for i in range(a, b):
                row[L["cycle"]] = i
                ring.write(row)

        publish(0, 30)
        w.drain()                         # 30 idle rows spooled
        publish(30, 48)                   # 18 more, not drained yet
        w.keep_from(40)                   # the run starts at row 40: after what is spooled
        publish(48, 100)
        w.drain()
        res = w.stop(until_index=90)
        np.testing.assert_array_equal(load_run(tmp_path / "gap.csv")["cycle"], np.arange(40, 90))
        assert (res.rows, res.dropped_rows, res.first_index) == (50, 0, 40)
        # inside what is spooled
        w.start(tmp_path / "inside.csv", from_index=ring.write_count)
        publish(100, 130)
        w.drain()
        w.keep_from(110)
        res = w.stop()
        np.testing.assert_array_equal(load_run(tmp_path / "inside.csv")["cycle"], np.arange(110, 130))


class _CountingFile(io.FileIO):
    """A real file that notes the size of every ``write`` system call made on it."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.sizes: list[int] = []

    def write(self, b) -> int:
        self.sizes.append(len(memoryview(b).cast("B")))
        return super().write(b)


@pytest.mark.parametrize("ext", [".npz", ".mat"])
def test_a_run_file_is_written_in_small_system_calls(tmp_path, ext, monkeypatch):
    """numpy writes an array into a .npz in 16 MB pieces and savemat in one: a run file goes out
    in writes of at most 256 kB (each one short enough for a real-time thread on that CPU to run
    soon after), and reads back bit for bit."""
    from arrowd.telemetry.formats import _SmallWrites, _write_run_file

    L = DEFAULT_LAYOUT
    data = np.random.default_rng(2).normal(size=(5000, L.width))      # 2.5 MB
    path = tmp_path / f"big{ext}"
    fh = _CountingFile(path, "w")
    monkeypatch.setattr(formats, "open_new", lambda p, binary=True: fh)
    _write_run_file(path, data, L, {"rows": data.shape[0], "format": "arrowd-run"})
    monkeypatch.undo()
    assert sum(fh.sizes) >= data.nbytes and max(fh.sizes) <= 256 * 1024
    np.testing.assert_array_equal(load_run(path).data, data)
    plain = _CountingFile(tmp_path / "plain.bin", "w")       # without it: one piece of 2.5 MB
    _SmallWrites(plain, chunk=1 << 30).write(data.tobytes())
    assert plain.sizes == [data.nbytes]
    plain.close()


def test_a_recordings_spool_is_removed_a_megabyte_at_a_time(tmp_path, monkeypatch):
    """The recording's spool (tens of MB in a long run) is shortened 1 MB per call before it is
    unlinked once the run file is written; a spool already gone is nothing to remove."""
    from arrowd.telemetry.writer import _remove_gradually

    L = DEFAULT_LAYOUT
    sizes = []
    real = os.ftruncate
    with TelemetryRing.create(L, capacity=1024) as ring:
        w = TelemetryWriter(ring, L)
        w.start(tmp_path / "r.npz")
        spool = tmp_path / ".r.npz.rows"
        row = np.zeros(L.width)
        for k in range(7000):                  # 3.3 MB of rows
            row[L["cycle"]] = k
            ring.write(row)
            if k % 500 == 499:
                w.drain()
        monkeypatch.setattr(os, "ftruncate", lambda fd, n: (sizes.append(n), real(fd, n))[1])
        res = w.stop()
        monkeypatch.undo()
    n = 7000 * L.width * 8
    assert (res.rows, res.error) == (7000, None) and not spool.exists()
    assert sizes == [n - k * (1 << 20) for k in range(1, n // (1 << 20) + 1) if n - k * (1 << 20) > 0]
    np.testing.assert_array_equal(load_run(tmp_path / "r.npz")["cycle"], np.arange(7000))
    _remove_gradually(spool)                   # gone already: no error
