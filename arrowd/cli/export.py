"""``arrowctl export RUN_FILE --ros2 DIR``: a recorded run as a ROS 2 bag, so that ``ros2 bag play
DIR`` replays it on a ROS 2 host: a rosbag2 directory (``metadata.yaml`` and one MCAP file, CDR
only) with ``/joint_states`` (``sensor_msgs/msg/JointState``: q1..q6 position, velocity,
commanded force as effort) and ``/tf`` (``tf2_msgs/msg/TFMessage``: ``world`` -> ``platform``,
``world`` -> ``carriage_i``, as the live view's ``/tf``) at ``--rate``.  Written with rosbags (the
``ros2`` extra) and its ROS 2 Humble message definitions; no daemon needed.

Stamps: the run's start (``started_unix`` of its metadata) plus the cycle's time since its first
row, so that a replay (``ros2 bag play --clock``) gives ROS 2 tools the instants of the run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arrowd.cli.calls import CommandFailed
from arrowd.cli.output import EXIT_OK, print_json
from arrowd.cli.report import run_and_config
from arrowd.config import load_config
from arrowd.errors import ArrowdError
from arrowd.live.geometry import carriages, measured_poses, robot_drawing, yaw_quaternion
from arrowd.model import model_from_robot_config

DEFAULT_CONFIG = "arrow.yaml"


def sample_rows(t: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the rows nearest to every 1 / ``rate_hz`` from the first row's time on."""
    if t.size == 0:
        return np.zeros(0, dtype=int)
    want = np.arange(t[0], t[-1] + 0.5 / rate_hz, 1.0 / rate_hz)
    idx = np.clip(np.searchsorted(t, want), 0, t.size - 1)
    before = np.clip(idx - 1, 0, t.size - 1)
    idx = np.where(np.abs(t[before] - want) < np.abs(t[idx] - want), before, idx)
    return np.unique(idx)


def cmd_export(args) -> int:
    try:  # rosbags is the optional ros2 extra
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise CommandFailed("export --ros2 needs rosbags: pip install 'arrowd[ros2]'") from None
    if args.rate <= 0:
        raise CommandFailed(f"--rate {args.rate:g}: must be above 0")
    run, config = run_and_config(args.run_file, args.config, ("t", "q", "qd", "xd", "f"))
    try:
        robot = load_config(config).robot
    except (ArrowdError, OSError) as exc:
        raise CommandFailed(str(exc)) from None
    out = Path(args.ros2)
    if out.exists():
        raise CommandFailed(f"--ros2 {out}: exists (a bag is written to a new directory)")
    model = model_from_robot_config(robot)
    drawing = robot_drawing(robot)
    t = np.asarray(run["t"], dtype=float)
    rows = sample_rows(t, args.rate)
    q, qd, xd, f = run["q"], run["qd"], run["xd"], run["f"]
    poses, _ = measured_poses(model, xd[rows], qd[rows], q[rows])
    start = float(run.meta.get("started_unix") or 0.0)
    stamps = np.rint((start + t[rows] - (t[0] if t.size else 0.0)) * 1e9).astype(np.int64)
    # velocity over the step between exported rows (the run has the measured positions only)
    prev = np.concatenate([rows[:1], rows[:-1]])
    span = t[rows] - t[prev]
    qdot = np.where(span[:, None] > 0, (q[rows] - q[prev]) / np.where(span > 0, span, 1.0)[:, None], 0.0)

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    JointState, TFMessage = T["sensor_msgs/msg/JointState"], T["tf2_msgs/msg/TFMessage"]
    TransformStamped, Transform = T["geometry_msgs/msg/TransformStamped"], T["geometry_msgs/msg/Transform"]
    Vector3, Quaternion = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    names = [f"q{i + 1}" for i in range(q.shape[1])]

    def header(ns: int, frame: str):
        return Header(stamp=Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000)),
                      frame_id=frame)

    def transform(ns, child, xyz, theta):
        qx, qy, qz, qw = yaw_quaternion(float(theta))
        return TransformStamped(header=header(ns, "world"), child_frame_id=child,
                                transform=Transform(
                                    translation=Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                                    rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))

    try:
        with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as bag:
            js = bag.add_connection("/joint_states", JointState.__msgtype__, typestore=ts)
            tf = bag.add_connection("/tf", TFMessage.__msgtype__, typestore=ts)
            for k, r in enumerate(rows):
                ns = int(stamps[k])
                msg = JointState(header=header(ns, ""), name=names,
                                 position=np.asarray(q[r], dtype=np.float64),
                                 velocity=np.asarray(qdot[k], dtype=np.float64),
                                 effort=np.asarray(f[r], dtype=np.float64))
                bag.write(js, ns, ts.serialize_cdr(msg, JointState.__msgtype__))
                frames = [transform(ns, "platform", poses[k, :3], poses[k, 3])]
                frames += [transform(ns, f"carriage_{i + 1}", a, 0.0)
                           for i, a in enumerate(carriages(drawing, q[r]))]
                bag.write(tf, ns, ts.serialize_cdr(TFMessage(transforms=frames), TFMessage.__msgtype__))
    except (OSError, ValueError) as exc:
        raise CommandFailed(f"--ros2 {out}: {exc}") from None
    result = {"bag": str(out), "messages": {"/joint_states": int(rows.size), "/tf": int(rows.size)},
              "rate_hz": args.rate, "rows": int(t.size), "config": config}
    if args.json:
        print_json(result)
    else:
        print(f"bag         {out}: {rows.size} messages each on /joint_states and /tf at "
              f"{args.rate:g} Hz, from {t.size} rows of {args.run_file}")
    return EXIT_OK
