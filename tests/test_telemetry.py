"""Telemetry: layout, ring buffer wrap-around and loss counting, run files and the recorder."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from arrowd.telemetry import (DEFAULT_LAYOUT, TelemetryLayout, TelemetryRing, TelemetryWriter,
                              load_run, save_run)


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


def test_ring_overrun_drops_oldest_and_counts_them():
    with TelemetryRing.create(3, capacity=8) as ring:
        for i in range(20):
            ring.write(_row(i))
        rows, first, lost = ring.read()
        # the oldest surviving slot might be under rewrite, so it is counted as lost too
        assert (first, lost) == (13, 13)
        np.testing.assert_array_equal(rows[:, 0], np.arange(13, 20))
        assert len(rows) + lost == 20 and ring.lost == 13
        ring.write(_row(20))
        rows, first, lost = ring.read()
        assert (first, lost, rows[:, 0].tolist()) == (20, 0, [20.0])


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


def test_csv_run_file_starts_with_metadata_then_header(tmp_path):
    path = save_run(tmp_path / "r.csv", np.zeros((2, DEFAULT_LAYOUT.width)), meta={"fault": {"kind": "x"}})
    lines = path.read_text().splitlines()
    assert lines[0] == '# format: "arrowd-run"'
    header = [ln for ln in lines if not ln.startswith("#")][0]
    assert header.startswith("t,q1,q2,q3,q4,q5,q6,qd1,") and header == DEFAULT_LAYOUT.header
    assert load_run(path).meta["fault"] == {"kind": "x"}


def test_unknown_extension_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown run file type '.txt'"):
        save_run(tmp_path / "r.txt", np.zeros((1, DEFAULT_LAYOUT.width)))
    with pytest.raises(ValueError, match="unknown run file type"):
        load_run(tmp_path / "r.txt")


def test_writer_records_every_row_and_reports_drops(tmp_path):
    L = DEFAULT_LAYOUT
    with TelemetryRing.create(L, capacity=64) as ring:
        w = TelemetryWriter(ring, L)
        for i in range(10):            # before the recording: not kept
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
        assert res.rows + res.dropped_rows == 200 and res.dropped_rows == 137
        run = load_run(res.path)
        assert run.meta["dropped_rows"] == 137 and run.meta["rows"] == 63
        np.testing.assert_array_equal(run["cycle"], np.arange(137, 200))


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
