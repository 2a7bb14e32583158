"""The live view's per-instant protobuf bytes (arrowd.live.wire) equal the SDK's encoding of the
same messages (tests/oracles/live_messages.py), byte for byte: ordinary values, exact zeros (left
out, as proto3 does), -0.0, the times' edge cases (0, a whole second, seconds beyond one varint
byte), another robot's drawing (a rail at z = 0, its zero left out); a batch written from the
templates, and a batch whose layouts have none."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("foxglove")

from arrowd.config import load_config
from arrowd.live import wire
from arrowd.live.channels import wire as wire_of
from arrowd.live.geometry import RobotDrawing, attachments, carriages, robot_drawing, yaw_quaternion

from conftest import CONFIG
from oracles import live_messages as oracle

TIMES = (0.0, 2e-4, 0.004, 0.9996, 1.0, 1.5, 127.996, 128.0, 300.123456789, 86400.5)


@pytest.fixture(scope="module")
def drawing() -> RobotDrawing:
    return robot_drawing(load_config(CONFIG).robot)


def instants(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for k in range(n):
        q, qdot, f = rng.normal(scale=0.1, size=(3, 6))
        pose = [*rng.normal(scale=0.02, size=3), rng.normal(scale=0.1)]
        if k % 3 == 1:            # exact zeros, and a signed one: left out as the SDK does
            q[0] = qdot[:] = f[2] = 0.0
            f[3] = -0.0
            pose[1] = pose[3] = 0.0
        yield TIMES[k % len(TIMES)], q.tolist(), qdot.tolist(), f.tolist(), pose


def test_joint_states_are_the_sdk_s_bytes():
    for t, q, qdot, f, _ in instants(30, 1):
        assert wire.joint_states(wire.timestamp_field(t), q, qdot, f) == \
            oracle.joint_states(t, q, qdot, f).encode(), t


def test_frame_transforms_and_the_scene_are_the_sdk_s_bytes(drawing):
    w = wire_of(drawing)
    for t, q, _, _, pose in instants(30, 2):
        ts = wire.timestamp_field(t)
        quat = yaw_quaternion(pose[3])
        assert w.frame_transforms(ts, q, pose, quat) == \
            oracle.frame_transforms(t, drawing, q, pose).encode(), t
        a = carriages(drawing, np.array(q)).tolist()
        b = attachments(drawing, np.array(pose)).tolist()
        assert w.scene_update(ts, a, b, pose, quat) == \
            oracle.scene_update(t, drawing, a, b, pose).encode(), t


def test_another_robot_s_drawing_is_encoded_as_the_sdk_does(drawing):
    other = RobotDrawing(rail_names=("a", "b"), rail_yz=np.array([[0.0, 0.0], [0.3, -0.1]]),
                         rail_travel=(-0.5, 0.5), chain_rail_yz=np.array([[0.0, 0.0], [0.3, -0.1], [0.3, -0.1]]),
                         attach=np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [-0.1, 0.0, 0.02]]),
                         parallelogram=np.array([False, True, False]), carriage_length=0.1,
                         platform_half=np.array([0.1, 0.1, 0.01]))
    w = wire_of(other)
    for t, q, _, _, pose in instants(9, 3):
        q = q[:3]
        ts = wire.timestamp_field(t)
        assert w.frame_transforms(ts, q, pose, yaw_quaternion(pose[3])) == \
            oracle.frame_transforms(t, other, q, pose).encode()


def test_a_batch_s_instants_from_templates_are_the_sdk_s_bytes(drawing):
    """Instants of every timestamp length and zero set in one batch, twice (the second time from
    the templates kept)."""
    w = wire_of(drawing)
    rows = list(instants(40, 4))
    t = [r[0] for r in rows]
    q, qdot, f = (np.array([r[k] for r in rows]) for k in (1, 2, 3))
    poses = np.array([r[4] for r in rows])
    quats = np.array([yaw_quaternion(p[3])[2:] for p in poses.tolist()])
    b = attachments(drawing, poses)
    ts = [wire.timestamp_field(x) for x in t]
    for _ in range(2):
        js, tf, scene = w.batch(ts, q, qdot, f, poses, quats, b, poses, quats)
        for k in range(len(rows)):
            assert js[k] == oracle.joint_states(t[k], *(x[k].tolist() for x in (q, qdot, f))).encode(), k
            assert tf[k] == oracle.frame_transforms(t[k], drawing, q[k].tolist(), poses[k].tolist()).encode(), k
            a = carriages(drawing, q[k]).tolist()
            assert scene[k] == oracle.scene_update(t[k], drawing, a, b[k].tolist(), poses[k].tolist()).encode(), k


def test_a_layout_without_a_template_is_encoded_instant_by_instant(drawing):
    """A layout whose markers cannot be placed (here: every template refused) still gives the
    SDK's bytes, from the per-instant functions."""
    w = wire_of(drawing)
    w._template._layout = lambda ts_len, nonzero: None
    rows = list(instants(6, 5))
    t = [r[0] for r in rows]
    q, qdot, f = (np.array([r[k] for r in rows]) for k in (1, 2, 3))
    poses = np.array([r[4] for r in rows])
    quats = np.array([yaw_quaternion(p[3])[2:] for p in poses.tolist()])
    b = attachments(drawing, poses)
    js, tf, scene = w.batch([wire.timestamp_field(x) for x in t], q, qdot, f, poses, quats, b, poses, quats)
    for k in range(len(rows)):
        assert js[k] == oracle.joint_states(t[k], *(x[k].tolist() for x in (q, qdot, f))).encode(), k
        assert tf[k] == oracle.frame_transforms(t[k], drawing, q[k].tolist(), poses[k].tolist()).encode(), k
        a = carriages(drawing, q[k]).tolist()
        assert scene[k] == oracle.scene_update(t[k], drawing, a, b[k].tolist(), poses[k].tolist()).encode(), k
