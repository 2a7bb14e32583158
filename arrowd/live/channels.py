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
from arrowd.live.wire import Wire, stamp_parts

TOPICS = ("/joint_states", "/tf", "/arrow/scene", "/arrow/tracking", "/arrow/estimates",
          "/arrow/state", "/arrow/log")

#: the live server's ``/arrow/state`` while it does not change: an instant every this many seconds
STATE_EVERY_S = 0.1
#: the live server's ``/arrow/estimates`` (Theta_hat moves slowly): an instant every this many seconds
ESTIMATES_EVERY_S = 0.02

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
    return fm.Timestamp(*stamp_parts(t))


def _pose(x: float, y: float, z: float, theta: float) -> fm.Pose:
    qx, qy, qz, qw = yaw_quaternion(theta)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))


def _protobuf(topic: str, message, context: foxglove.Context | None) -> foxglove.Channel:
    return foxglove.Channel(topic, schema=message.get_schema(), message_encoding="protobuf",
                            context=context)


class LiveChannels:
    """The seven live channels in ``context`` (None: the SDK's default context).

    ``every_instant``: every channel at every instant (a recording: the channels at
    ``live.rate_hz``); else ``/arrow/state`` on a change and every :data:`STATE_EVERY_S`, and
    ``/arrow/estimates`` every :data:`ESTIMATES_EVERY_S` (the live server: what does not change,
    or changes slowly, is not resent at every instant)."""

    def __init__(self, context: foxglove.Context | None, every_instant: bool = True):
        self.context = context
        self.every_instant = every_instant
        # the per-instant messages are logged as bytes (arrowd.live.wire), with the schemas the
        # SDK's typed channels advertise
        self.joint_states = _protobuf("/joint_states", fm.JointStates, context)
        self.tf = _protobuf("/tf", fm.FrameTransforms, context)
        self.scene = _protobuf("/arrow/scene", fm.SceneUpdate, context)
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
    """The live messages of one instant, encoded once and logged to every channel set (None, or
    no scene: not encoded, nothing listens to that channel); ``sparse``: the JSON channels
    that the sets not taking every instant (the live server's) skip at this one."""

    __slots__ = ("log_time", "joints", "tf", "scenes", "json", "sparse")

    def __init__(self, log_time: int, joints: bytes | None, tf: bytes | None, scenes: list,
                 json_texts: dict, sparse: tuple = ()):
        self.log_time = log_time
        self.joints, self.tf, self.scenes = joints, tf, scenes
        self.json = json_texts
        self.sparse = sparse

    def log_to(self, ch: LiveChannels) -> None:
        log_time = self.log_time
        if self.joints is not None:
            ch.joint_states.base.log(self.joints, log_time)
        if self.tf is not None:
            ch.tf.base.log(self.tf, log_time)
        for scene in self.scenes:
            ch.scene.base.log(scene, log_time)
        skip = () if ch.every_instant else self.sparse
        for topic, data in self.json.items():
            if topic not in skip:
                ch.json[topic].base.log(data, log_time)


_CARRIAGE_FRAMES = tuple(f"carriage_{i}" for i in range(1, 33))


@functools.lru_cache(maxsize=8)
def _plate(drawing: RobotDrawing) -> fm.Vector3:
    """The platform's box (a drawing's, kept: it never changes)."""
    h = drawing.platform_half
    return fm.Vector3(x=2 * float(h[0]), y=2 * float(h[1]), z=max(2 * float(h[2]), 0.02))


def wire(drawing: RobotDrawing) -> Wire:
    """The per-instant messages' encoder of ``drawing``, in this module's colours."""
    return Wire(drawing, _ARM, _GHOST, _plate(drawing))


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


_LEVELS = {10: fm.LogLevel.Debug, 20: fm.LogLevel.Info, 30: fm.LogLevel.Warning,
           40: fm.LogLevel.Error, 50: fm.LogLevel.Fatal}


def log_message(t: float, level: int, message: str, name: str, file: str, line: int) -> fm.Log:
    """``/arrow/log``: a log line at the cycle's time ``t`` (a fault is logged at ERROR)."""
    return fm.Log(timestamp=_stamp(t), level=_LEVELS.get(level - level % 10, fm.LogLevel.Unknown),
                  message=message, name=name, file=file, line=line)


__all__ = ["TOPICS", "JSON_SCHEMAS", "STATE_EVERY_S", "ESTIMATES_EVERY_S", "LiveChannels", "RowMessages", "wire", "scene_fixed", "log_message"]
