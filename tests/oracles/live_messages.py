"""Oracle: the live view's per-instant messages built as the SDK's message objects
(``foxglove.messages``), whose ``encode()`` ``arrowd.live.wire``'s bytes are held to, byte for
byte: ``/joint_states``, ``/tf`` and the moving part of ``/arrow/scene`` of one instant, with the
colours and sizes of ``arrowd.live.channels``.
"""

from __future__ import annotations

from foxglove import messages as fm

from arrowd.live.channels import _ARM, _GHOST, _IDENTITY, _plate, _pose, _stamp
from arrowd.live.geometry import RobotDrawing, yaw_quaternion

_JOINT_NAMES = tuple(f"q{i}" for i in range(1, 33))
_CARRIAGE_FRAMES = tuple(f"carriage_{i}" for i in range(1, 33))


def joint_states(t: float, q: list, qdot: list, force: list) -> fm.JointStates:
    """``/joint_states``: carriage positions (m), velocities (m/s), commanded forces (N)."""
    JS = fm.JointState
    return fm.JointStates(timestamp=_stamp(t), joints=[
        JS(name=_JOINT_NAMES[i], position=q[i], velocity=qdot[i], effort=force[i])
        for i in range(len(q))])


def frame_transforms(t: float, drawing: RobotDrawing, q: list, pose: list) -> fm.FrameTransforms:
    """``/tf``: ``world`` -> ``platform`` (the measured pose), ``world`` -> ``carriage_i``."""
    ts = _stamp(t)
    FT, V = fm.FrameTransform, fm.Vector3
    qx, qy, qz, qw = yaw_quaternion(pose[3])
    out = [FT(timestamp=ts, parent_frame_id="world", child_frame_id="platform",
              translation=V(x=pose[0], y=pose[1], z=pose[2]),
              rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))]
    yz = drawing.chain_rail_yz.tolist()
    for i in range(len(q)):
        out.append(FT(timestamp=ts, parent_frame_id="world", child_frame_id=_CARRIAGE_FRAMES[i],
                      translation=V(x=q[i], y=yz[i][0], z=yz[i][1]), rotation=_IDENTITY))
    return fm.FrameTransforms(transforms=out)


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


def scene_update(t: float, drawing: RobotDrawing, a: list, b: list, pose_d: list) -> fm.SceneUpdate:
    """``/arrow/scene`` in ``world``, what moves: the arms from the carriages ``a`` to their
    attachments ``b``, and the platform at the desired pose as a ghost (entity ``desired``)."""
    ts = _stamp(t)
    ghost = fm.CubePrimitive(pose=_pose(*pose_d), size=_plate(drawing), color=_GHOST)
    return fm.SceneUpdate(entities=[
        fm.SceneEntity(timestamp=ts, frame_id="world", id="arms", lines=[_arm_lines(a, b, _ARM)]),
        fm.SceneEntity(timestamp=ts, frame_id="world", id="desired", cubes=[ghost]),
    ])
