"""The live view's per-instant messages as protobuf bytes, written straight from the rows' floats:
``/joint_states`` (``foxglove.JointStates``), ``/tf`` (``foxglove.FrameTransforms``) and what
moves on ``/arrow/scene`` (``foxglove.SceneUpdate``: the arms, the desired pose's ghost).

Building the SDK's message objects (dozens per instant, at ``live.rate_hz``) would be most of
what the live view costs the supervisor; these functions write the bytes the SDK writes for the
same messages instead: proto3 fields in the schema's order, a scalar at its default (0.0) left
out unless the schema makes it optional, a sub-message that is set written even when empty.  The
parts that never change (names, frames, colours, the line's type and thickness) are encoded
once, by the SDK, from its message objects.

The per-instant functions (:func:`joint_states`, :meth:`Wire.frame_transforms`,
:meth:`Wire.scene_update`) are the encoding; a live batch's instants are written by
:class:`Template`, from a template of the same function's bytes per layout (the timestamp's
length, which doubles are 0 and so left out) with the doubles written in by numpy.
``tests/test_live_wire.py`` holds both to the SDK's encoding of the same messages
(``tests/oracles/live_messages.py``), byte for byte.
"""

from __future__ import annotations

import functools
import struct
from typing import Callable

import numpy as np
from foxglove import messages as fm

from arrowd.live.geometry import RobotDrawing

_DOUBLE = struct.Struct("<d").pack

#: the keys of double fields 1..5 (wire type 1)
_D1, _D2, _D3, _D4, _D5 = (bytes([(n << 3) | 1]) for n in range(1, 6))


def stamp_parts(t: float) -> tuple[int, int]:
    """(sec, nsec) of a message's time ``t`` (s, the cycle's time of its row)."""
    sec = int(t // 1.0)
    return sec, int(round((t - sec) * 1e9)) % 1_000_000_000


def _varint(n: int) -> bytes:
    if n < 0x80:
        return bytes((n,))
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _field(key: bytes, body: bytes) -> bytes:
    """A length-delimited field (a sub-message, a string)."""
    n = len(body)
    return key + (bytes((n,)) if n < 0x80 else _varint(n)) + body


def _d(key: bytes, v: float) -> bytes:
    return key + _DOUBLE(v) if v != 0.0 else b""


def _xyz(x: float, y: float, z: float) -> bytes:
    """A ``Vector3`` or ``Point3``: x, y, z are its fields 1, 2, 3."""
    return _d(_D1, x) + _d(_D2, y) + _d(_D3, z)


def _yaw(theta_z: float, theta_w: float) -> bytes:
    """A ``Quaternion`` about z (x and y are 0, left out): z, w are its fields 3, 4."""
    return _d(_D3, theta_z) + _d(_D4, theta_w)


@functools.lru_cache(maxsize=4096)
def _seconds(sec: int) -> bytes:
    return b"\x08" + _varint(sec) if sec else b""


@functools.lru_cache(maxsize=4096)
def _nanoseconds(nsec: int) -> bytes:
    """(the live instants' nanoseconds repeat from one second to the next: kept)"""
    return b"\x10" + _varint(nsec) if nsec else b""


def timestamp_field(t: float) -> bytes:
    """Field 1, the ``Timestamp`` of every message here."""
    sec, nsec = stamp_parts(t)
    return _field(b"\x0a", _seconds(sec) + _nanoseconds(nsec))


_JOINT_NAMES = tuple(_field(b"\x0a", f"q{i}".encode()) for i in range(1, 33))


def joint_states(ts: bytes, q: list, qdot: list, force: list) -> bytes:
    """``/joint_states`` at ``ts`` (:func:`timestamp_field`): ``q1``... with the carriage
    position (m), velocity (m/s) and commanded force (N) as effort (fields 2, 3, 5: optional
    in the schema, so written even when 0)."""
    out = [ts]
    for i in range(len(q)):
        out.append(_field(b"\x12", _JOINT_NAMES[i] + _D2 + _DOUBLE(q[i]) + _D3 + _DOUBLE(qdot[i])
                          + _D5 + _DOUBLE(force[i])))
    return b"".join(out)


def _marker(i: int) -> float:
    """A double whose 8 bytes mark value ``i``'s place in a template (finite, not 0)."""
    return struct.unpack("<d", bytes([0x11, 0x22, 0x33, i & 0xFF, i >> 8, 0x5A, 0xE5, 0x3F]))[0]


class Template:
    """Instants of several messages written together from templates; ``parts``: per message
    ``(encode, k, omits_zeros)``, ``encode(ts, values)`` its bytes (``ts`` its
    :func:`timestamp_field`, ``values`` its k doubles), ``omits_zeros``: a value of 0 is left
    out (its layout differs), else every value is written whatever it is."""

    MAX_LAYOUTS = 256            #: templates kept (a layout per timestamp length and zero set)

    def __init__(self, parts: list[tuple[Callable[[bytes, list], bytes], int, bool]]):
        self._parts = parts
        self.k = sum(k for _, k, _ in parts)
        #: the values whose 0 changes the layout
        self._omitted = np.concatenate([np.full(k, omits) for _, k, omits in parts])
        self._layouts: dict = {}

    def _encode_all(self, ts: bytes, values: list) -> list[bytes]:
        pieces, v = [], 0
        for encode, k, _ in self._parts:
            pieces.append(encode(ts, values[v:v + k]))
            v += k
        return pieces

    def _layout(self, ts_len: int, nonzero: tuple) -> tuple | None:
        """(template bytes as uint8, indices of the written doubles' bytes, indices of the
        timestamps' bytes, the timestamps' count, the messages' ends) of a layout; ``nonzero``:
        which values are written.  None: a marker is not found once in the messages (its
        instants are then encoded one by one)."""
        markers = [_marker(i) if keep else 0.0 for i, keep in enumerate(nonzero)]
        ts = bytes(range(0xC0, 0xC0 + ts_len))
        pieces = self._encode_all(ts, markers)
        out = b"".join(pieces)
        places = []
        for i, keep in enumerate(nonzero):
            if keep:
                mark = struct.pack("<d", markers[i])
                at = out.find(mark)
                if at < 0 or out.find(mark, at + 1) >= 0:
                    return None
                places.append(np.arange(at, at + 8))
        ts_at, at = [], out.find(ts)
        while at >= 0:
            ts_at.append(np.arange(at, at + ts_len))
            at = out.find(ts, at + ts_len)
        # the timestamps' places hold another timestamp as the messages do (no constant that
        # happens to read as the marker)
        other = bytes(range(0x40, 0x40 + ts_len))
        check = bytearray(out)
        for at in ts_at:
            check[at[0]:at[0] + ts_len] = other
        if bytes(check) != b"".join(self._encode_all(other, markers)):
            return None
        empty = np.zeros(0, dtype=np.intp)
        ends = np.cumsum([len(p) for p in pieces]).tolist()
        return (np.frombuffer(out, dtype=np.uint8), np.concatenate(places) if places else empty,
                np.concatenate(ts_at) if ts_at else empty, len(ts_at), ends)

    def encode(self, ts: list[bytes], values: np.ndarray) -> list[list[bytes]]:
        """Per message, the bytes of instants with timestamps ``ts`` and doubles ``values``
        (n, k: the messages' values side by side)."""
        values = np.ascontiguousarray(values, dtype=float)
        n = values.shape[0]
        nonzero = (values != 0.0) | ~self._omitted
        lengths = [len(x) for x in ts]
        # instants of one layout together: mostly one or two (a timestamp a byte longer)
        groups: dict = {}
        for ts_len in sorted(set(lengths)):
            rows = [i for i in range(n) if lengths[i] == ts_len]
            if (nonzero[rows] == nonzero[rows[0]]).all():
                groups[(ts_len, nonzero[rows[0]].tobytes())] = rows
                continue
            for i in rows:
                groups.setdefault((ts_len, nonzero[i].tobytes()), []).append(i)
        out: list = [[None] * n for _ in self._parts]
        layouts = self._layouts
        for key, rows in groups.items():
            mask = nonzero[rows[0]]
            if key not in layouts:
                if len(layouts) >= self.MAX_LAYOUTS:
                    layouts.clear()
                layouts[key] = self._layout(key[0], tuple(mask.tolist()))
            layout = layouts[key]
            if layout is None:
                for i in rows:
                    for part, data in zip(out, self._encode_all(ts[i], values[i].tolist())):
                        part[i] = data
                continue
            template, at_values, at_ts, ts_times, ends = layout
            m, size = len(rows), template.shape[0]
            block = np.empty((m, size), dtype=np.uint8)
            block[:] = template
            picked = values[rows] if mask.all() else values[np.ix_(rows, np.flatnonzero(mask))]
            block[:, at_values] = np.ascontiguousarray(picked).view(np.uint8)
            if ts_times:
                stamps = np.frombuffer(b"".join([ts[i] for i in rows]), dtype=np.uint8)
                block[:, at_ts] = np.tile(stamps.reshape(m, -1), ts_times)
            data = block.tobytes()
            for part, (start, end) in zip(out, zip([0, *ends[:-1]], ends)):
                for j, i in enumerate(rows):
                    part[i] = data[j * size + start:j * size + end]
        return out


class Wire:
    """The constant parts of one robot drawing's messages, encoded once by the SDK."""

    def __init__(self, drawing: RobotDrawing, arm_colour: fm.Color, ghost_colour: fm.Color,
                 plate: fm.Vector3):
        self.drawing = drawing
        n = drawing.n_joints
        world = _field(b"\x12", b"world")                     # FrameTransform.parent_frame_id
        self._platform_frames = world + _field(b"\x1a", b"platform")
        rail = drawing.chain_rail_yz.tolist()
        self._carriage = [(world + _field(b"\x1a", f"carriage_{i + 1}".encode()),
                           _d(_D2, rail[i][0]) + _d(_D3, rail[i][1])) for i in range(n)]
        self._identity = _field(b"\x2a", fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0).encode())
        # SceneEntity: frame_id, id; LinePrimitive: type, thickness ... color; CubePrimitive:
        # size, color (the SDK's encodings of these parts alone, fields in order)
        self._arms_entity = fm.SceneEntity(frame_id="world", id="arms").encode()
        self._ghost_entity = fm.SceneEntity(frame_id="world", id="desired").encode()
        self._line_head = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.01).encode()
        self._line_tail = fm.LinePrimitive(color=arm_colour).encode()
        self._cube_tail = fm.CubePrimitive(size=plate, color=ghost_colour).encode()
        self._rail = rail
        #: a batch's instants of the three messages (:meth:`batch`)
        self._template = Template([
            (lambda ts, v: joint_states(ts, v[:n], v[n:2 * n], v[2 * n:]), 3 * n, False),
            (lambda ts, v: self.frame_transforms(ts, v[5:], v[:3], (0.0, 0.0, v[3], v[4])), 5 + n, True),
            (self._scene_of_values, 4 * n + 5, True)])

    def _scene_of_values(self, ts: bytes, v: list) -> bytes:
        """:meth:`scene_update` of the values q (n), B (n x 3), the desired x, y, z and yaw
        quaternion z, w; the carriages A_i = (q_i, y_i, z_i) of the rails."""
        n = self.drawing.n_joints
        a = [[v[i], *self._rail[i]] for i in range(n)]
        b = [v[n + 3 * i:n + 3 * i + 3] for i in range(n)]
        return self.scene_update(ts, a, b, v[4 * n:4 * n + 3], (0.0, 0.0, v[4 * n + 3], v[4 * n + 4]))

    def frame_transforms(self, ts: bytes, q: list, pose: list, quat: tuple) -> bytes:
        """``/tf`` at ``ts``: ``world`` -> ``platform`` at ``pose`` (x, y, z, theta; ``quat``
        its :func:`~arrowd.live.geometry.yaw_quaternion`), ``world`` -> ``carriage_i`` at
        (q_i, y_i, z_i)."""
        out = [_field(b"\x0a", ts + self._platform_frames + _field(b"\x22", _xyz(pose[0], pose[1], pose[2]))
                      + _field(b"\x2a", _yaw(quat[2], quat[3])))]
        identity = self._identity
        for i, (frames, yz) in enumerate(self._carriage):
            out.append(_field(b"\x0a", ts + frames + _field(b"\x22", _d(_D1, q[i]) + yz) + identity))
        return b"".join(out)

    def scene_update(self, ts: bytes, a: list, b: list, pose_d: list, quat_d: tuple) -> bytes:
        """``/arrow/scene``'s moving part at ``ts``: the arms from the carriages ``a`` to their
        attachments ``b`` (one line list, a segment per arm), and the platform's ghost at the
        desired pose ``pose_d`` (``quat_d`` its yaw quaternion)."""
        points = []
        for i in range(len(a)):
            points.append(_field(b"\x2a", _xyz(*a[i])))
            points.append(_field(b"\x2a", _xyz(*b[i])))
        line = _field(b"\x5a", self._line_head + b"".join(points) + self._line_tail)
        pose = _field(b"\x0a", _field(b"\x0a", _xyz(pose_d[0], pose_d[1], pose_d[2]))
                      + _field(b"\x12", _yaw(quat_d[2], quat_d[3])))
        cube = _field(b"\x42", pose + self._cube_tail)
        return (_field(b"\x12", ts + self._arms_entity + line)
                + _field(b"\x12", ts + self._ghost_entity + cube))


    def batch(self, ts: list[bytes], q, qdot, force, poses, quats, b, poses_d, quats_d) -> list[list[bytes]]:
        """``[joint_states, frame_transforms, scene_update]``, each a list of the instants'
        bytes (:func:`joint_states`, :meth:`frame_transforms`, :meth:`scene_update`): at
        ``ts``, the carriages at ``q`` (n, joints) moving at ``qdot`` with forces ``force``,
        the measured poses ``poses`` (n, 4) with yaw quaternions ``quats`` (n, 2: z, w), the
        attachments ``b`` (n, joints, 3), the desired poses ``poses_d`` with ``quats_d``."""
        return self._template.encode(ts, np.hstack([q, qdot, force, poses[:, :3], quats, q,
                                                    q, b.reshape(b.shape[0], -1), poses_d[:, :3], quats_d]))


__all__ = ["stamp_parts", "timestamp_field", "joint_states", "Template", "Wire"]
