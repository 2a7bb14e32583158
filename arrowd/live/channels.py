"""The live channels and their messages: one :class:`LiveChannels` per Foxglove context (the live
server's, an MCAP recording's), and the messages of one telemetry row built for them.

The channel names are the interface (docs/live.md): ``/joint_states`` (``foxglove.JointStates``),
``/tf`` (``foxglove.FrameTransforms``), ``/arrow/scene`` (``foxglove.SceneUpdate``),
``/arrow/log`` (``foxglove.Log``), and the JSON channels ``/arrow/tracking``, ``/arrow/estimates``
and ``/arrow/state`` with their JSON schemas (:data:`JSON_SCHEMAS`).  Every message's time is the
cycle's ``t`` of its row (the time of the recording's rows too), so that a live view and a
recording line up.
"""

from __future__ import annotations

import json

import foxglove
from foxglove import channels as fc, messages as fm

from arrowd.live.geometry import RobotDrawing, attachments, carriages, yaw_quaternion

TOPICS = ("/joint_states", "/tf", "/arrow/scene", "/arrow/tracking", "/arrow/estimates",
          "/arrow/state", "/arrow/log")

_NUM = {"type": "number"}
_NUMS = {"type": "array", "items": _NUM}
JSON_SCHEMAS = {
    "/arrow/tracking": {
        "title": "arrowd.Tracking", "type": "object",
        "description": "joint errors e_q = q_d - q (m), the Cartesian error at the desired pose "
                       "(eq. 25: m, rad) and RMS_J (eq. 26) of the run so far (m)",
        "properties": {"t": _NUM, "e_q_m": _NUMS, "e_x_m": _NUM, "e_y_m": _NUM, "e_z_m": _NUM,
                       "e_theta_rad": _NUM, "rms_j_m": _NUM, "rms_rows": {"type": "integer"}}},
    "/arrow/estimates": {
        "title": "arrowd.Estimates", "type": "object",
        "description": "Theta_hat of the extended controllers beside the model's values (kg, "
                       "kg m^2, N s/m, N), and L1's estimates (output units)",
        "properties": {"t": _NUM, "theta_hat": {"type": "object"}, "model": {"type": "object"},
                       "l1_theta_hat": _NUMS, "l1_sigma_hat": _NUMS}},
    "/arrow/state": {
        "title": "arrowd.State", "type": "object",
        "description": "the daemon's state, controller, homed, and the latched fault",
        "properties": {"t": _NUM, "state": {"type": "string"}, "controller": {"type": "string"},
                       "homed": {"type": "boolean"},
                       "fault": {"type": ["object", "null"],
                                 "properties": {"kind": {"type": ["string", "null"]},
                                                "drive": {"type": ["integer", "null"]},
                                                "message": {"type": ["string", "null"]}}}}},
}

_GREY = fm.Color(r=0.55, g=0.57, b=0.6, a=1.0)
_CARRIAGE = fm.Color(r=0.15, g=0.45, b=0.85, a=1.0)
_ARM = fm.Color(r=0.9, g=0.6, b=0.1, a=1.0)
_PARALLELOGRAM = fm.Color(r=0.85, g=0.35, b=0.1, a=1.0)
_PLATFORM = fm.Color(r=0.2, g=0.7, b=0.35, a=1.0)
_GHOST = fm.Color(r=0.7, g=0.7, b=0.9, a=0.35)
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _stamp(t: float) -> foxglove.messages.Timestamp:
    sec = int(t // 1.0)
    return fm.Timestamp(sec, int(round((t - sec) * 1e9)) % 1_000_000_000)


def _point(p) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(x: float, y: float, z: float, theta: float) -> fm.Pose:
    qx, qy, qz, qw = yaw_quaternion(theta)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


class LiveChannels:
    """The seven live channels in ``context`` (None: the SDK's default context)."""

    def __init__(self, context: foxglove.Context | None):
        self.context = context
        self.joint_states = fc.JointStatesChannel("/joint_states", context=context)
        self.tf = fc.FrameTransformsChannel("/tf", context=context)
        self.scene = fc.SceneUpdateChannel("/arrow/scene", context=context)
        self.log = fc.LogChannel("/arrow/log", context=context)
        self.json = {topic: foxglove.Channel(topic, schema=schema, context=context)
                     for topic, schema in JSON_SCHEMAS.items()}

    def close(self) -> None:
        for ch in (self.joint_states, self.tf, self.scene, self.log, *self.json.values()):
            ch.close()


class RowMessages:
    """The live messages of one instant, built once and logged to every channel set."""

    def __init__(self, t: float, joints, tf, scene, json_payloads: dict):
        self.t = t
        self.log_time = int(round(t * 1e9))
        self.joints, self.tf, self.scene = joints, tf, scene
        self.json = {topic: json.dumps(p).encode() for topic, p in json_payloads.items()}

    def log_to(self, ch: LiveChannels) -> None:
        ch.joint_states.log(self.joints, log_time=self.log_time)
        ch.tf.log(self.tf, log_time=self.log_time)
        ch.scene.log(self.scene, log_time=self.log_time)
        for topic, data in self.json.items():
            ch.json[topic].base.log(data, self.log_time)


def joint_states(t: float, q, qdot, force) -> fm.JointStates:
    """``/joint_states``: carriage positions (m), velocities (m/s), commanded forces (N)."""
    return fm.JointStates(timestamp=_stamp(t), joints=[
        fm.JointState(name=f"q{i + 1}", position=float(q[i]), velocity=float(qdot[i]),
                      effort=float(force[i])) for i in range(len(q))])


def frame_transforms(t: float, drawing: RobotDrawing, q, pose) -> fm.FrameTransforms:
    """``/tf``: ``world`` -> ``platform`` (the measured pose), ``world`` -> ``carriage_i``."""
    ts = _stamp(t)
    qx, qy, qz, qw = yaw_quaternion(float(pose[3]))
    out = [fm.FrameTransform(timestamp=ts, parent_frame_id="world", child_frame_id="platform",
                             translation=fm.Vector3(x=float(pose[0]), y=float(pose[1]), z=float(pose[2])),
                             rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))]
    for i, a in enumerate(carriages(drawing, q)):
        out.append(fm.FrameTransform(timestamp=ts, parent_frame_id="world",
                                     child_frame_id=f"carriage_{i + 1}",
                                     translation=fm.Vector3(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                                     rotation=_IDENTITY))
    return fm.FrameTransforms(transforms=out)


def _arms(drawing: RobotDrawing, q, pose, ghost: bool) -> list:
    a, b = carriages(drawing, q), attachments(drawing, pose)
    lines = []
    for i in range(drawing.n_joints):
        colour = _GHOST if ghost else (_PARALLELOGRAM if drawing.parallelogram[i] else _ARM)
        lines.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip,
                                      thickness=0.012 if drawing.parallelogram[i] else 0.008,
                                      points=[_point(a[i]), _point(b[i])], color=colour))
    return lines


def scene_update(t: float, drawing: RobotDrawing, q, pose, qd, pose_d) -> fm.SceneUpdate:
    """``/arrow/scene`` in ``world``: the rails, the six carriages, the arms from carriage to
    attachment, the platform; the desired pose's platform and arms as a ghost."""
    ts = _stamp(t)
    lo, hi = drawing.rail_travel
    rails = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.015,
                              points=[fm.Point3(x=lo, y=float(y), z=float(z)),
                                      fm.Point3(x=hi, y=float(y), z=float(z))], color=_GREY)
             for y, z in drawing.rail_yz]
    size = fm.Vector3(x=drawing.carriage_length, y=0.06, z=0.04)
    cubes = [fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                                           orientation=_IDENTITY), size=size, color=_CARRIAGE)
             for a in carriages(drawing, q)]
    h = drawing.platform_half
    plate = fm.Vector3(x=2 * float(h[0]), y=2 * float(h[1]), z=max(2 * float(h[2]), 0.02))
    entities = [
        fm.SceneEntity(timestamp=ts, frame_id="world", id="rails", lines=rails),
        fm.SceneEntity(timestamp=ts, frame_id="world", id="carriages", cubes=cubes),
        fm.SceneEntity(timestamp=ts, frame_id="world", id="arms", lines=_arms(drawing, q, pose, False)),
        fm.SceneEntity(timestamp=ts, frame_id="world", id="platform", cubes=[
            fm.CubePrimitive(pose=_pose(*map(float, pose)), size=plate, color=_PLATFORM)]),
        fm.SceneEntity(timestamp=ts, frame_id="world", id="desired",
                       lines=_arms(drawing, qd, pose_d, True),
                       cubes=[fm.CubePrimitive(pose=_pose(*map(float, pose_d)), size=plate, color=_GHOST)]),
    ]
    return fm.SceneUpdate(entities=entities)


_LEVELS = {10: fm.LogLevel.Debug, 20: fm.LogLevel.Info, 30: fm.LogLevel.Warning,
           40: fm.LogLevel.Error, 50: fm.LogLevel.Fatal}


def log_message(t: float, level: int, message: str, name: str, file: str, line: int) -> fm.Log:
    """``/arrow/log``: a log line at the cycle's time ``t`` (a fault is logged at ERROR)."""
    return fm.Log(timestamp=_stamp(t), level=_LEVELS.get(level - level % 10, fm.LogLevel.Unknown),
                  message=message, name=name, file=file, line=line)


__all__ = ["TOPICS", "JSON_SCHEMAS", "LiveChannels", "RowMessages", "joint_states",
           "frame_transforms", "scene_update", "log_message"]
