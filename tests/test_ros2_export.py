"""``arrowctl export RUN --ros2 DIR``: a run file as a rosbag2 directory, read back with rosbags and
with mcap-ros2-support's decoder."""

from __future__ import annotations

import numpy as np

from arrowd.cli import main as arrowctl
from arrowd.config import load_model
from arrowd.telemetry import DEFAULT_LAYOUT, save_run

from conftest import CONFIG

DT = 2e-4


def a_run(path, n=2501):
    """A run of ``n`` rows: the platform moving along x, the joints where it puts them."""
    model = load_model(CONFIG)
    L = DEFAULT_LAYOUT
    t = np.arange(n) * DT
    poses = np.zeros((n, 4))
    poses[:, 0] = 0.02 * np.sin(2 * np.pi * t)
    poses[:, 2] = -0.30
    rows = np.zeros((n, L.width))
    rows[:, L["t"]] = t[:, None]
    rows[:, L["xd"]] = poses
    rows[:, L["qd"]] = np.array([model.inverse_kinematics(p) for p in poses])
    rows[:, L["q"]] = rows[:, L["qd"]]
    rows[:, L["f"]] = np.arange(6) + 0.5
    save_run(path, rows, L, {"config": str(CONFIG), "started_unix": 1_700_000_000.0})
    return rows


def test_export_writes_a_bag_rosbags_and_mcap_ros2_read_back(tmp_path, capsys):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    rows = a_run(tmp_path / "run.npz")
    bag = tmp_path / "bag"
    assert arrowctl(["export", str(tmp_path / "run.npz"), "--ros2", str(bag), "--rate", "50"]) == 0
    # 0.5 s at 50 Hz: the rows at 0, 0.02, ..., 0.5 s
    assert "26 messages each on /joint_states and /tf" in capsys.readouterr().out
    files = sorted(p.name for p in bag.iterdir())
    assert "metadata.yaml" in files and len([f for f in files if f.endswith(".mcap")]) == 1
    L = DEFAULT_LAYOUT
    with AnyReader([bag]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns["/joint_states"].msgtype == "sensor_msgs/msg/JointState"
        assert conns["/tf"].msgtype == "tf2_msgs/msg/TFMessage"
        joints = [reader.deserialize(raw, c.msgtype)
                  for c, _, raw in reader.messages(connections=[conns["/joint_states"]])]
        tfs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=[conns["/tf"]])]
    assert len(joints) == len(tfs) == 26
    for k, msg in enumerate(joints):
        r = rows[round(k * 100)]                               # 50 Hz of 5 kHz rows
        assert list(msg.name) == [f"q{i}" for i in range(1, 7)]
        assert np.array_equal(msg.position, r[L["q"]]) and np.array_equal(msg.effort, r[L["f"]])
        assert msg.header.stamp.sec == 1_700_000_000 + int(r[L["t"]][0])
    frames = {tr.child_frame_id: tr for tr in tfs[10].transforms}
    assert set(frames) == {"platform"} | {f"carriage_{i}" for i in range(1, 7)}
    assert abs(frames["platform"].transform.translation.x - rows[1000, L["xd"]][0]) < 1e-9
    assert frames["carriage_1"].transform.translation.x == rows[1000, L["q"]][0]
    mcap_file = next(bag.glob("*.mcap"))
    with open(mcap_file, "rb") as fh:
        decoded = [(ch.topic, m) for _, ch, _, m in
                   make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert sum(1 for topic, _ in decoded if topic == "/joint_states") == 26
    first = next(m for topic, m in decoded if topic == "/joint_states")
    assert list(first.position) == rows[0, L["q"]].tolist()


def test_export_refuses_an_existing_directory(tmp_path, capsys):
    a_run(tmp_path / "run.npz", n=100)
    (tmp_path / "bag").mkdir()
    assert arrowctl(["export", str(tmp_path / "run.npz"), "--ros2", str(tmp_path / "bag")]) == 1
    assert "exists" in capsys.readouterr().err
