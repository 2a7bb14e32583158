"""The rail-and-arm layout's workspace limits as codes: what :func:`arrowd.model.kernels.rail_arms_terms`
writes per sample, and the names the refusals give them.

The kernel writes one row of codes per sample, one slot per limit it checks (:func:`slot_count`),
0 where the limit holds and the limit's code where the pose breaks it:

- slots 0..3: the box, per axis x, y, z, theta (:data:`BOX_X` + axis);
- slots 4 .. 4+n-1: arm i cannot reach (:data:`REACH`; the pose's other limits are then not
  evaluated: they need q);
- slot 4+n: the condition of J_m (:data:`CONDITION`);
- slots 5+n .. 5+2n-1: carriage i outside its rail travel (:data:`RAIL_TRAVEL`);
- slots 5+2n ..: each pair of neighbouring carriages (``neighbour_pairs``): swapped
  (:data:`CARRIAGE_ORDER`) or closer than the minimum gap (:data:`CARRIAGE_GAP`).

The sentences are built from a row and the sample's values by
:meth:`arrowd.model.rail_arms.RailArmsModel.pose_violations`.  This module imports nothing heavy
(no numba): the model reads the codes at its import, the kernel imports them from here.
"""

from __future__ import annotations

#: 0: the limit holds; then a code per limit
OK, BOX_X, BOX_Y, BOX_Z, BOX_THETA, REACH, CONDITION, RAIL_TRAVEL, CARRIAGE_ORDER, CARRIAGE_GAP = range(10)

#: code -> the limit's name in a refusal (``WorkspaceError.limit``, the JSON-RPC error's data)
LIMIT_NAMES = {BOX_X: "box.x", BOX_Y: "box.y", BOX_Z: "box.z", BOX_THETA: "box.theta",
               REACH: "reach", CONDITION: "condition", RAIL_TRAVEL: "rail_travel",
               CARRIAGE_ORDER: "carriage_order", CARRIAGE_GAP: "carriage_gap"}


def slot_count(n_joints: int, n_pairs: int) -> int:
    """Slots of a sample's row of codes: 4 box axes, n arms' reach, the condition, n carriages'
    travel and the neighbouring pairs."""
    return 5 + 2 * n_joints + n_pairs


def first_code(row) -> int:
    """The code of the first limit a row of codes names (its slots' order), or :data:`OK`."""
    for code in row:
        if code:
            return int(code)
    return OK
