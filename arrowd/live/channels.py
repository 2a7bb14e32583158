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

import functools

import foxglove
from foxglove import channels as fc, messages as fm

from arrowd.live.geometry import RobotDrawing, yaw_quaternion

TOPICS = ("/joint_states", "/tf", "/arrow/scene", "/arrow/tracking", "/arrow/estimates",
          "/arrow/state", "/arrow/log")

_NUM = {"type": "number"}
_NUMS = {"type": "array", "items": _NUM}
JSON_SCHEMAS = {
    "/arrow/tracking": {
        "title": "arrow.Tracking", "type": "object",
        "description": "joint errors e_q = q_d - q (m), the Cartesian error at the desired pose "
                       "(eq. 25: m, rad) and RMS_J (eq. 26) of the run so far (m)",
        "properties": {"t": _NUM, "e_q_m": _NUMS, "e_x_m": _NUM, "e_y_m": _NUM, "e_z_m": _NUM,
                       "e_theta_rad": _NUM, "rms_j_m": _NUM, "rms_rows": {"type": "integer"}}},
    "/arrow/estimates": {
        "title": "arrow.Estimates", "type": "object",
        "description": "Theta_hat of the extended controllers beside the model's values (kg, "
                       "kg m^2, N s/m, N), and L1's estimates (output units)",
        "properties": {"t": _NUM, "theta_hat": {"type": "object"}, "model": {"type": "object"},
                       "l1_theta_hat": _NUMS, "l1_sigma_hat": _NUMS}},
    "/arrow/state": {
        "title": "arrow.State", "type": "object",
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
_PLATFORM = fm.Color(r=0.2, g=0.7, b=0.35, a=1.0)
_GHOST = fm.Color(r=0.7, g=0.7, b=0.9, a=0.35)
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _stamp(t: float) -> foxglove.messages.Timestamp:
    sec = int(t // 1.0)
    return fm.Timestamp(sec, int(round((t - sec) * 1e9)) % 1_000_000_000)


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

    def subscribed(self) -> bool:
        """Has any sink (a recording, a client of the server) subscribed to any of them?"""
        return any(ch.has_sinks() for ch in self._all())

    def _all(self):
        return (self.joint_states, self.tf, self.scene, self.log, *self.json.values())

    def close(self) -> None:
        for ch in self._all():
            ch.close()


class RowMessages:
    """The live messages of one instant, built once and logged to every channel set (None, or
    no scene: not built, nothing listens to that channel)."""

    def __init__(self, t: float, joints, tf, scenes: list, json_texts: dict):
        self.t = t
        self.log_time = int(round(t * 1e9))
        self.joints, self.tf, self.scenes = joints, tf, scenes
        self.json = {topic: text.encode() for topic, text in json_texts.items()}

    def log_to(self, ch: LiveChannels) -> None:
        if self.joints is not None:
            ch.joint_states.log(self.joints, log_time=self.log_time)
        if self.tf is not None:
            ch.tf.log(self.tf, log_time=self.log_time)
        for scene in self.scenes:
            ch.scene.log(scene, log_time=self.log_time)
        for topic, data in self.json.items():
            ch.json[topic].base.log(data, self.log_time)


def joint_states(t: float, q: list, qdot: list, force: list) -> fm.JointStates:
    """``/joint_states``: carriage positions (m), velocities (m/s), commanded forces (N)."""
    JS = fm.JointState
    return fm.JointStates(timestamp=_stamp(t), joints=[
        JS(name=_JOINT_NAMES[i], position=q[i], velocity=qdot[i], effort=force[i])
        for i in range(len(q))])


_JOINT_NAMES = tuple(f"q{i}" for i in range(1, 33))


def frame_transforms(t: float, drawing: RobotDrawing, q: list, pose: list) -> fm.FrameTransforms:
    """``/tf``: ``world`` -> ``platform`` (the measured pose), ``world`` -> ``carriage_i``."""
    ts = _stamp(t)
    FT, V = fm.FrameTransform, fm.Vector3
    qx, qy, qz, qw = yaw_quaternion(pose[3])
    out = [FT(timestamp=ts, parent_frame_id="world", child_frame_id="platform",
              translation=V(x=pose[0], y=pose[1], z=pose[2]),
              rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))]
    yz = _rail_yz(drawing)
    for i in range(len(q)):
        out.append(FT(timestamp=ts, parent_frame_id="world", child_frame_id=_CARRIAGE_FRAMES[i],
                      translation=V(x=q[i], y=yz[i][0], z=yz[i][1]), rotation=_IDENTITY))
    return fm.FrameTransforms(transforms=out)


_CARRIAGE_FRAMES = tuple(f"carriage_{i}" for i in range(1, 33))


def _arm_lines(a: list, b: list, colour: fm.Color) -> fm.LinePrimitive:
    """The arms from the carriages ``a`` (n lists x, y, z) to their attachments ``b``: one line
    list, a segment per arm."""
    P = fm.Point3
    points = []
    for i in range(len(a)):
        points.append(P(x=a[i][0], y=a[i][1], z=a[i][2]))
        points.append(P(x=b[i][0], y=b[i][1], z=b[i][2]))
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.01, points=points,
                            color=colour)


@functools.lru_cache(maxsize=8)
def _plate(drawing: RobotDrawing) -> fm.Vector3:
    """The platform's box (a drawing's, kept: it never changes)."""
    h = drawing.platform_half
    return fm.Vector3(x=2 * float(h[0]), y=2 * float(h[1]), z=max(2 * float(h[2]), 0.02))


@functools.lru_cache(maxsize=8)
def _rail_yz(drawing: RobotDrawing) -> list:
    return drawing.chain_rail_yz.tolist()


def scene_fixed(t: float, drawing: RobotDrawing) -> fm.SceneUpdate:
    """The scene's parts that do not change: the rails (in ``world``), each carriage's body in its
    frame ``carriage_i`` and the platform's in ``platform`` (frame-locked: they move with
    ``/tf``).  Sent once a second, for clients that join late."""
    ts = _stamp(t)
    lo, hi = drawing.rail_travel
    rails = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.015,
                              points=[fm.Point3(x=lo, y=float(y), z=float(z)),
                                      fm.Point3(x=hi, y=float(y), z=float(z))], color=_GREY)
             for y, z in drawing.rail_yz]
    origin = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
    size = fm.Vector3(x=drawing.carriage_length, y=0.06, z=0.04)
    entities = [fm.SceneEntity(timestamp=ts, frame_id="world", id="rails", lines=rails)]
    entities += [fm.SceneEntity(timestamp=ts, frame_id=_CARRIAGE_FRAMES[i], id=_CARRIAGE_FRAMES[i],
                                frame_locked=True,
                                cubes=[fm.CubePrimitive(pose=origin, size=size, color=_CARRIAGE)])
                 for i in range(drawing.n_joints)]
    entities.append(fm.SceneEntity(timestamp=ts, frame_id="platform", id="platform", frame_locked=True,
                                   cubes=[fm.CubePrimitive(pose=origin, size=_plate(drawing),
                                                           color=_PLATFORM)]))
    return fm.SceneUpdate(entities=entities)


def scene_update(t: float, drawing: RobotDrawing, a: list, b: list, pose_d: list) -> fm.SceneUpdate:
    """``/arrow/scene`` in ``world``, what moves: the arms from the carriages ``a`` to their
    attachments ``b`` (:func:`arrowd.live.geometry.carriages`, :func:`~arrowd.live.geometry.
    attachments`), and the platform at the desired pose as a ghost (entity ``desired``)."""
    ts = _stamp(t)
    ghost = fm.CubePrimitive(pose=_pose(*pose_d), size=_plate(drawing), color=_GHOST)
    return fm.SceneUpdate(entities=[
        fm.SceneEntity(timestamp=ts, frame_id="world", id="arms", lines=[_arm_lines(a, b, _ARM)]),
        fm.SceneEntity(timestamp=ts, frame_id="world", id="desired", cubes=[ghost]),
    ])


_LEVELS = {10: fm.LogLevel.Debug, 20: fm.LogLevel.Info, 30: fm.LogLevel.Warning,
           40: fm.LogLevel.Error, 50: fm.LogLevel.Fatal}


def log_message(t: float, level: int, message: str, name: str, file: str, line: int) -> fm.Log:
    """``/arrow/log``: a log line at the cycle's time ``t`` (a fault is logged at ERROR)."""
    return fm.Log(timestamp=_stamp(t), level=_LEVELS.get(level - level % 10, fm.LogLevel.Unknown),
                  message=message, name=name, file=file, line=line)


__all__ = ["TOPICS", "JSON_SCHEMAS", "LiveChannels", "RowMessages", "joint_states",
           "frame_transforms", "scene_fixed", "scene_update", "log_message"]
