"""MCAP run files (arrowd.telemetry.mcap) through the telemetry writer, without a daemon: the same
rows recorded as ``.npz`` and as ``.mcap`` read back equal, column for column, with the run's
trim (``keep_from``, ``until_index``); a file cut short read up to its last whole chunk; the live
channels logged into a recording's context."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arrowd.config import load_config, load_model
from arrowd.telemetry import DEFAULT_LAYOUT, TelemetryRing, TelemetryWriter, load_run, save_run
from arrowd.telemetry.mcap import TELEMETRY_TOPIC, McapRun, summarize

from conftest import CONFIG

ROWS = 12000


@pytest.fixture(scope="module")
def rows():
    rng = np.random.default_rng(7)
    data = rng.normal(size=(ROWS, DEFAULT_LAYOUT.width))
    data[:, DEFAULT_LAYOUT.column("t")] = np.arange(ROWS) * 2e-4
    data[:, DEFAULT_LAYOUT.column("cycle")] = np.arange(ROWS)
    return data


def record(rows, path, drains=12, keep_from=150, until=11000) -> dict:
    """``rows`` through a ring and a writer into ``path``, the run trimmed as a daemon's run is."""
    ring = TelemetryRing.create(DEFAULT_LAYOUT, capacity=1 << 14)
    try:
        writer = TelemetryWriter(ring, DEFAULT_LAYOUT)
        writer.start(path, {"method": "test", "dt": 2e-4})
        for k, block in enumerate(np.array_split(rows, drains)):
            for r in block:
                ring.write(r)
            writer.drain()
            if k == 0:
                writer.keep_from(keep_from)
        return writer.stop(until_index=until).to_json()
    finally:
        ring.close()


def test_a_recording_as_mcap_equals_the_npz_of_the_same_rows(rows, tmp_path):
    a = record(rows, tmp_path / "a.npz")
    b = record(rows, tmp_path / "b.mcap")
    assert a["rows"] == b["rows"] == 11000 - 150 and b["error"] is None
    npz, mcap = load_run(tmp_path / "a.npz"), load_run(tmp_path / "b.mcap")
    assert mcap.columns == npz.columns
    assert np.array_equal(mcap.data, npz.data)           # every column, bit for bit
    for group in ("q", "qd", "f", "est", "xd"):
        assert np.array_equal(mcap[group], npz[group])
    assert mcap.meta["first_index"] == npz.meta["first_index"] == 150
    assert mcap.meta["method"] == "test" and "truncated" not in mcap.meta
    s = summarize(tmp_path / "b.mcap")
    assert s["complete"] and s["messages"] == {TELEMETRY_TOPIC: a["rows"]}
    assert not list(tmp_path.glob(".*"))                 # no spool beside an MCAP recording


def test_save_run_writes_an_mcap_that_load_run_reads(rows, tmp_path):
    save_run(tmp_path / "r.mcap", rows[:5000], DEFAULT_LAYOUT, {"method": "x"})
    run = load_run(tmp_path / "r.mcap")
    assert np.array_equal(run.data, rows[:5000]) and run.meta["method"] == "x"


def test_a_file_cut_short_is_read_up_to_its_last_whole_chunk(rows, tmp_path):
    record(rows, tmp_path / "whole.mcap", keep_from=0, until=ROWS)
    data = (tmp_path / "whole.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    s = summarize(cut)
    assert not s["complete"] and s["chunks"] >= 2
    run = load_run(cut)
    n = run.data.shape[0]
    assert run.meta["truncated"] and n == s["messages"][TELEMETRY_TOPIC]
    assert 0 < n < ROWS and np.array_equal(run.data, rows[:n])


def test_the_live_channels_go_into_a_recording_s_context(rows, tmp_path):
    pytest.importorskip("foxglove")
    from mcap.reader import make_reader

    from arrowd.live.publisher import LivePublisher

    cfg = load_config(CONFIG)
    state = {"state": "running", "controller": "extended_l1", "homed": True, "fault": None}
    pub = LivePublisher(load_model(cfg), cfg.robot, DEFAULT_LAYOUT, 2e-4, 250.0, lambda: state)
    run = McapRun(tmp_path / "live.mcap", DEFAULT_LAYOUT, {})
    pub.follow_recording(run)
    block = rows[:2000].copy()
    block[:, DEFAULT_LAYOUT["q"]] = 0.0
    block[:, DEFAULT_LAYOUT["qd"]] = 0.0
    block[:, DEFAULT_LAYOUT["xd"]] = [0.0, 0.0, -0.30, 0.0]
    pub.on_rows(block, 0)
    pub.follow_recording(None)
    run.write(np.ascontiguousarray(block).tobytes())
    run.finish(0, 2000, {"method": "test"})
    with open(tmp_path / "live.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        texts = {topic: [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[topic])]
                 for topic in ("/arrow/state", "/arrow/tracking", "/arrow/estimates")}
    states = texts["/arrow/state"]
    # 2000 rows at 5 kHz, one live instant every 20 rows; the scene's fixed parts once a second
    assert counts["/joint_states"] == counts["/tf"] == counts["/arrow/tracking"] == 100
    assert counts["/arrow/scene"] == 100 + 1
    assert counts[TELEMETRY_TOPIC] == 2000
    assert states[0]["state"] == "running" and states[0]["t"] == 0.0
    # the JSON channels' texts are JSON, with the rows' values
    L = DEFAULT_LAYOUT
    tracking, estimates = texts["/arrow/tracking"][3], texts["/arrow/estimates"][3]
    assert tracking["t"] == block[60, L.column("t")] and tracking["e_q_m"] == [0.0] * 6
    assert estimates["theta_hat"]["m_p"] == block[60, L.column("est_m_p")]
    assert estimates["l1_sigma_hat"] == block[60, L["sigma_hat"]].tolist()
    assert estimates["model"]["m_as"] == pytest.approx(10.4)
