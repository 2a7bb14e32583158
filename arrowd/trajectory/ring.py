"""The trajectory's way from the supervisor to the cycle process: a ring of blocks in shared memory.

The supervisor prepares a trajectory in blocks of ``B`` samples (IK, Jacobians, Y_d, R: the
expensive part, :func:`arrowd.trajectory.plan.joint_block`) and writes each into a slot of a ring of
``S`` slots; the cycle maps the ring once and reads sample k from the slot of block ``k // B``, so
the memory is ``S`` blocks whatever the trajectory's length, and nothing heavy runs in the cycle.
Both sides are here (:class:`TrajectoryRing` the producer's, :class:`RingTrajectory` the cycle's):
the layout is the trajectory's, the cycle only reads it.

Layout of the block: a header of int64 (``N``, ``B``, ``S``, the cycle's current block, then one tag
per slot: the block it holds, -1 while empty or being written), the final pose (4 float64), then per
slot the arrays of :class:`arrowd.trajectory.JointTrajectory` the cycle reads (``RING_NAMES``: not
``t``, ``Xdot``, ``Xddot`` or ``Jm``, which the producer writes into one private set of rows for the
block's check, and the cycle's views hold as NaN without memory) with ``B + 2`` rows: the block's
``B + 1`` samples (a block shares its last sample with the next one, so a sample and its successor
are always in one slot) after a lead row, the sample before the block, which the producer computes
to check the block's first sample against its predecessor (:meth:`TrajectoryRing.begin`: the block
is prepared in place, never copied).

Protocol: the producer writes a slot only when the cycle's current block is past the block the slot
held (``block - S < current``); it clears the tag, writes the arrays, then sets the tag.  The cycle
takes a sample only from a slot whose tag is its block, and checks the tag again after copying (a
torn copy is then a missing block, never a mixed sample).  A block missing when the cycle needs it
raises :class:`ReferenceUnderrun`; the next block missing when the cycle enters a block is reported
as late (the cycle stops along the path it has: a block is longer than any controlled stop).  Both
are the fault ``reference_underrun``.
"""

from __future__ import annotations

from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np

from arrowd.errors import ArrowdError
from arrowd.trajectory.joint import ARRAY_NAMES, JointTrajectory
from arrowd.trajectory.plan import n_blocks

_H_N, _H_B, _H_S, _H_CURRENT, _H_TAGS = 0, 1, 2, 3, 4


class ReferenceUnderrun(ArrowdError):
    """The block holding a sample the cycle needs is not in the ring (the preparation fell
    behind)."""

    def __init__(self, sample: int, block: int):
        super().__init__(f"trajectory block {block} (from sample {sample}) was not prepared in "
                         f"time")
        self.sample = sample
        self.block = block


def _row_shapes(n: int) -> dict:
    return {"t": (), "X": (4,), "Xdot": (4,), "Xddot": (4,), "q": (n,), "qdot": (n,), "qddot": (n,),
            "Y": (n, 4), "R": (n, n), "Jm": (n, 4), "Yg": (n, 4), "Ya": (n, 4)}


#: the arrays of a sample the cycle reads (the reference, its controlled stop, the steady path)
RING_NAMES = ("X", "q", "qdot", "qddot", "Y", "R", "Yg", "Ya")
#: those only the producer's check reads: kept outside the ring
PRIVATE_NAMES = tuple(name for name in ARRAY_NAMES if name not in RING_NAMES)


def _row_size(n: int) -> int:
    shapes = _row_shapes(n)
    return sum(int(np.prod(shapes[name])) for name in RING_NAMES)


def block_arrays(n_joints: int, block_samples: int, names: tuple = ARRAY_NAMES) -> dict:
    """A block's arrays ``names`` with its lead row (``B + 2`` rows) in private memory: the
    preparation's scratch for the blocks it checks without handing them to the cycle, written in
    place block after block (no allocation of a block's terms per block), and the producer's rows
    of the arrays the ring does not hold."""
    shapes = _row_shapes(n_joints)
    return {name: np.empty((block_samples + 2,) + shapes[name]) for name in names}


def ring_bytes(n_joints: int, block_samples: int, slots: int) -> int:
    """Size of the shared block of a ring."""
    return 8 * (_H_TAGS + slots + 4 + slots * (block_samples + 2) * _row_size(n_joints))


class _Ring:
    """The views shared by both sides."""

    def __init__(self, shm: shared_memory.SharedMemory, N: int, n: int, B: int, S: int, dt: float):
        self.shm = shm
        self.N, self.n, self.B, self.S, self.dt = N, n, B, S, dt
        self.n_blocks = n_blocks(N, B)     #: fixed: looked up in every cycle's locate
        self.header = np.ndarray((_H_TAGS + S,), dtype=np.int64, buffer=shm.buf)
        self.tags = self.header[_H_TAGS:]
        off = self.header.nbytes
        self.final_X = np.ndarray((4,), dtype=np.float64, buffer=shm.buf, offset=off)
        off += 32
        shapes = _row_shapes(n)
        self._full: list[dict] = []        #: per slot, its arrays with the lead row
        self.slots: list[dict] = []        #: per slot, its block's rows
        for _ in range(S):
            full = {}
            for name in RING_NAMES:
                shape = (B + 2,) + shapes[name]
                full[name] = np.ndarray(shape, dtype=np.float64, buffer=shm.buf, offset=off)
                off += 8 * int(np.prod(shape))
            self._full.append(full)
            self.slots.append({name: a[1:] for name, a in full.items()})

    def descriptor(self) -> dict:
        return {"shm": self.shm.name, "N": self.N, "n": self.n, "B": self.B, "S": self.S,
                "dt": self.dt}

    def block_range(self, b: int) -> tuple[int, int]:
        k0 = b * self.B
        return k0, min(k0 + self.B + 1, self.N)

    def ready(self, b: int) -> bool:
        """Does block b's slot hold block b (written completely)?"""
        return int(self.tags[b % self.S]) == b


class TrajectoryRing(_Ring):
    """Producer side (the supervisor): create, :meth:`free` tells whether block b's slot may be
    written, :meth:`begin` gives it to write in place, :meth:`publish` hands it to the cycle."""

    def __init__(self, *args):
        super().__init__(*args)
        #: the arrays of ``PRIVATE_NAMES`` with the lead row: the block being written's, for its
        #: check
        self._private = block_arrays(self.n, self.B, PRIVATE_NAMES)

    @classmethod
    def create(cls, n_samples: int, n_joints: int, dt: float, final_pose, block_samples: int,
               slots: int, name: str | None = None) -> "TrajectoryRing":
        """A new ring in a new shared-memory block ``name`` (None: a random one)."""
        if slots < 2:
            raise ValueError(f"a trajectory ring needs at least 2 slots, got {slots}")
        B = int(block_samples)
        S = min(int(slots), n_blocks(n_samples, B))     # no more slots than blocks
        shm = shared_memory.SharedMemory(name=name, create=True, size=ring_bytes(n_joints, B, S))
        ring = cls(shm, int(n_samples), int(n_joints), B, S, float(dt))
        ring.header[:] = -1
        ring.header[_H_N], ring.header[_H_B], ring.header[_H_S] = ring.N, B, S
        ring.header[_H_CURRENT] = 0
        ring.final_X[:] = final_pose
        return ring

    @property
    def current_block(self) -> int:
        """The block the cycle is in (0 until it starts)."""
        return int(self.header[_H_CURRENT])

    def free(self, b: int) -> bool:
        """May block b be written now: the block its slot held is behind the cycle."""
        return b - self.S < self.current_block

    def begin(self, b: int) -> dict:
        """Block b's slot to be written in place (its tag cleared: the cycle takes nothing from it
        until :meth:`publish`): every array of a block with the lead row, row 1 is sample ``b B``
        (``PRIVATE_NAMES`` in the producer's own rows, valid until the next :meth:`begin`).  Only a
        :meth:`free` slot."""
        slot = b % self.S
        self.tags[slot] = -1
        return {**self._full[slot], **self._private}

    def publish(self, b: int) -> None:
        """Block b is written completely (and checked): the cycle may take it."""
        self.tags[b % self.S] = b

    def close(self, unlink: bool = True) -> None:
        for name in ("header", "tags", "final_X", "slots", "_full", "_private"):
            self.__dict__.pop(name, None)
        self.shm.close()
        if unlink:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass


class RingArrays(NamedTuple):
    """What :class:`RingTrajectory` lends the cycle's steady path (``arrowd.loop.steady``) and its
    kernels: objects that live as long as the ring and are changed in place only."""

    views: list                  #: per slot, its block as a :class:`JointTrajectory` (rows 0..B)
    tags: np.ndarray             #: per slot, the block it holds (-1: none, or being written)
    #: the block :meth:`RingTrajectory.locate` last entered (-1: none), in a one-element list
    #: the ring updates in place (read by Python each steady cycle: a list's item is the cheapest)
    located: list


class RingTrajectory(_Ring):
    """Cycle side: a trajectory read from the ring, for :class:`arrowd.loop.reference.Reference`.

    ``len()`` is the whole trajectory's; :meth:`locate` gives the block view and row of a sample.
    """

    streamed = True

    @classmethod
    def attach(cls, desc: dict) -> "RingTrajectory":
        shm = shared_memory.SharedMemory(name=desc["shm"])
        ring = cls(shm, desc["N"], desc["n"], desc["B"], desc["S"], desc["dt"])
        shapes = _row_shapes(ring.n)
        unread = {name: np.broadcast_to(np.nan, (ring.B + 1,) + shapes[name])
                  for name in PRIVATE_NAMES}
        ring._views = [JointTrajectory(ring.dt, *(slot.get(name, unread.get(name))
                                                  for name in ARRAY_NAMES))
                       for slot in ring.slots]
        ring._located = [-1]
        return ring

    def kernel_arrays(self) -> RingArrays:
        """The views, tags and located block this ring lends the kernels (the cycle's steady path
        takes a sample itself only inside the block :meth:`locate` entered last)."""
        return RingArrays(self._views, self.tags, self._located)

    def __len__(self) -> int:
        return self.N

    @property
    def final_pose(self) -> np.ndarray:
        return self.final_X

    def locate(self, k: int) -> tuple[JointTrajectory, int, bool]:
        """(view of the slot holding sample k, its row, late): ``late`` when k entered a new block
        and the next block is not ready (a controlled stop needs the path ahead).  The block of k
        itself missing raises :class:`ReferenceUnderrun`."""
        b = min(k // self.B, self.n_blocks - 1)
        if not self.ready(b):
            raise ReferenceUnderrun(k, b)
        late = False
        located = self._located
        if b != located[0]:
            located[0] = b
            self.header[_H_CURRENT] = b
            late = b + 1 < self.n_blocks and not self.ready(b + 1)
        return self._views[b % self.S], k - b * self.B, late

    def check(self, k: int) -> None:
        """After copying sample k: its slot still holds its block (else the copy may be torn)."""
        b = min(k // self.B, self.n_blocks - 1)
        if not self.ready(b):
            raise ReferenceUnderrun(k, b)

    def available_end(self, k: int) -> int:
        """One past the last sample reachable from k through ready blocks (the stop's horizon)."""
        b = min(k // self.B, self.n_blocks - 1)
        while b + 1 < self.n_blocks and self.ready(b + 1):
            b += 1
        return self.block_range(b)[1]

    def close(self) -> None:
        self._views = []
        for name in ("header", "tags", "final_X", "slots", "_full"):
            self.__dict__.pop(name, None)
        self.shm.close()
