"""The live publisher (arrowd.live.publisher) without a daemon, its channel sets in MCAP
contexts: a recording gets every channel at every live instant; the live server's set gets
``/arrow/state`` only on a change of the state and every ``STATE_EVERY_S``, ``/arrow/estimates``
every ``ESTIMATES_EVERY_S``, the other channels at every instant."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("foxglove")

from arrowd.config import load_config, load_model
from arrowd.live.channels import ESTIMATES_EVERY_S, STATE_EVERY_S, LiveChannels
from arrowd.live.publisher import LivePublisher
from arrowd.telemetry import DEFAULT_LAYOUT as L
from arrowd.telemetry.mcap import McapRun

from conftest import CONFIG


def read(path, topic):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [(m.log_time, m.data) for _, _, m in make_reader(fh).iter_messages(topics=[topic])]


def test_the_live_server_s_state_goes_on_a_change_and_its_estimates_at_a_lower_rate(tmp_path):
    cfg = load_config(CONFIG)
    state = {"state": "running", "controller": "extended_l1", "homed": True, "fault": None}
    pub = LivePublisher(load_model(cfg), cfg.robot, L, 2e-4, 250.0, lambda: dict(state))
    recording = McapRun(tmp_path / "rec.mcap", L, {})
    served = McapRun(tmp_path / "served.mcap", L, {})
    pub.follow_recording(recording)
    server_set = LiveChannels(served.context, every_instant=False)
    pub.attach(server_set)
    rows = np.zeros((4000, L.width))
    rows[:, L.column("t")] = np.arange(4000) * 2e-4
    rows[:, L["xd"]] = [0.0, 0.0, -0.30, 0.0]
    pub.on_rows(rows[:1900], 0)                  # 95 live instants running ...
    state["state"] = "ready"
    pub.on_rows(rows[1900:], 1900)               # ... and 105 ready
    pub.follow_recording(None)
    server_set.close()
    for run in (recording, served):
        run.finish(0, 0, {"method": "test"})
    every = round(250.0 * STATE_EVERY_S)
    assert every == 25
    recorded = [json.loads(d) for _, d in read(tmp_path / "rec.mcap", "/arrow/state")]
    sent = [json.loads(d) for _, d in read(tmp_path / "served.mcap", "/arrow/state")]
    assert len(recorded) == 200 and [s["state"] for s in recorded] == ["running"] * 95 + ["ready"] * 105
    # every 25th instant, and the change at instant 95 (the row 1900)
    assert [round(s["t"] / 4e-3) for s in sent] == [0, 25, 50, 75, 95, 100, 125, 150, 175]
    assert [s["state"] for s in sent] == ["running"] * 4 + ["ready"] * 5
    assert sent[4]["t"] == rows[1900, L.column("t")]
    assert all(s in recorded for s in sent)                   # the same texts
    # /arrow/estimates: every 5th instant (50 Hz), the recording's texts
    assert round(250.0 * ESTIMATES_EVERY_S) == 5
    recorded_estimates = read(tmp_path / "rec.mcap", "/arrow/estimates")
    assert len(recorded_estimates) == 200
    assert read(tmp_path / "served.mcap", "/arrow/estimates") == recorded_estimates[::5]
    for topic in ("/joint_states", "/tf", "/arrow/tracking", "/arrow/scene"):
        assert read(tmp_path / "served.mcap", topic) == read(tmp_path / "rec.mcap", topic), topic
