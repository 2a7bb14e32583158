"""Hand a precomputed trajectory from the supervisor to the cycle process through shared memory.

The supervisor plans and precomputes (IK, Jacobians, Y_d, R: the expensive part) and copies the
arrays into one shared block; the cycle maps it and indexes views, so nothing heavy runs in the cycle.
"""

from __future__ import annotations

from multiprocessing import shared_memory

import numpy as np

from arrowd.trajectory import JointTrajectory

_ARRAYS = ("t", "X", "Xdot", "Xddot", "q", "qdot", "qddot", "Y", "R", "Jm", "Yg", "Ya")


def _shapes(N: int, n: int) -> dict:
    return {"t": (N,), "X": (N, 4), "Xdot": (N, 4), "Xddot": (N, 4), "q": (N, n), "qdot": (N, n),
            "qddot": (N, n), "Y": (N, n, 4), "R": (N, n, n), "Jm": (N, n, 4), "Yg": (N, n, 4),
            "Ya": (N, n, 4)}


def share_trajectory(traj: JointTrajectory) -> tuple[shared_memory.SharedMemory, dict]:
    """Copy ``traj`` into a new shared block; returns (block, descriptor to send)."""
    N, n = traj.q.shape
    shapes = _shapes(N, n)
    size = sum(int(np.prod(s)) for s in shapes.values()) * 8
    shm = shared_memory.SharedMemory(create=True, size=size)
    off = 0
    for name in _ARRAYS:
        cnt = int(np.prod(shapes[name]))
        view = np.ndarray(shapes[name], dtype=np.float64, buffer=shm.buf, offset=off)
        view[...] = getattr(traj, name)
        off += cnt * 8
    return shm, {"shm": shm.name, "N": N, "n": n, "dt": traj.dt}


def attach_trajectory(desc: dict) -> tuple[shared_memory.SharedMemory, JointTrajectory]:
    """Map a shared trajectory (cycle side); the arrays are read-only views into the block."""
    shm = shared_memory.SharedMemory(name=desc["shm"])
    shapes = _shapes(desc["N"], desc["n"])
    off = 0
    arrays = []
    for name in _ARRAYS:
        view = np.ndarray(shapes[name], dtype=np.float64, buffer=shm.buf, offset=off)
        view.flags.writeable = False
        arrays.append(view)
        off += int(np.prod(shapes[name])) * 8
    return shm, JointTrajectory(desc["dt"], *arrays)
