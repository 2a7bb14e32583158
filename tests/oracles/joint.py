"""Oracle: the cycle's joint state in numpy, a missing TPDO bridged (``kernels.joint_state`` is
held to it)."""

from __future__ import annotations

import numpy as np


def joint_state(pos, offsets, fresh, bridge: bool, active: bool, dt: float, periods: int, q, was_bridged,
                along_qdot, along_qddot, velocity) -> np.ndarray:
    """q (raw + offsets; a drive without its TPDO moved along the reference, or held without one;
    a drive back re-entering ``velocity``, an ``oracles.filters.VelocityOracle``, without a step),
    then the velocity estimate over the ``periods`` that passed.  Updates ``q`` and
    ``was_bridged`` in place; returns the velocity."""
    if not bridge:
        np.add(pos, offsets, out=q)
        return velocity.update(q, periods)
    stale = np.logical_not(fresh)
    h = dt * periods
    if active:
        bridged = np.multiply(along_qddot, 0.5 * h)
        bridged += along_qdot
        bridged *= h
        bridged += q
    else:
        bridged = q.copy()
    np.add(pos, offsets, out=q)
    np.copyto(q, bridged, where=stale)
    back = np.logical_and(was_bridged, fresh)
    if back.any():
        velocity.reenter(q, back, periods)
    np.copyto(was_bridged, stale)
    return velocity.update(q, periods)
