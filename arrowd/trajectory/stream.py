"""Streamed trajectory preparation (supervisor side): check every sample, keep only a ring of
blocks.

A run is a :class:`arrowd.trajectory.plan.CartesianPlan` (small whatever its length).  The
:class:`TrajectoryStreamer` prepares it in blocks (:func:`arrowd.trajectory.plan.joint_block`: IK,
Jacobians, Y_d, R, the workspace limits) and checks each with the run's limit check; the blocks the
cycle will follow go into an :class:`arrowd.trajectory.ring.TrajectoryRing`, the others are dropped
once checked, so memory is a few blocks for any length.

**Start** (:meth:`TrajectoryStreamer.prepare`): blocks are checked from sample 0 until the whole
trajectory is checked or ``start_budget_s`` has passed (the first ``slots`` blocks go into the ring
on the way), or earlier once the outcome is certain: after a fifth of the budget, when the rest
could not be checked within the budget even at twice the rate so far and the check gains on the
robot as below (a long file's start does not wait out a budget that only lengthens the part
checked before the start).  If the rest is left, the rate of that check decides: the rest is checked *ahead of the
motion* only when the check, even ``ahead_margin`` times slower than measured, gains on the robot
(it covers more samples per second than the cycle takes, and the part already checked is longer
than the ring); otherwise the whole trajectory is checked before the start, and the report says how
long that took.

**While running** (:meth:`TrajectoryStreamer.run`, a thread): the next block of the ring is written
as soon as the cycle has left the slot's previous block; in between, the ahead-check goes on to the
end.  A sample found out of limits stops the producer (no block past it ever reaches the ring) and
is reported by ``on_refused``: the supervisor turns it into a controlled stop.  A block that does
not reach the ring in time is the cycle's ``reference_underrun`` fault, a stop along the checked
path, never a stale or unchecked sample.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.trajectory.plan import CartesianPlan, block_ranges, joint_block
from arrowd.trajectory.ring import TrajectoryRing, block_arrays

log = logging.getLogger(__name__)

#: the share of ``start_budget_s`` after which the start check may end early, its outcome certain
#: (:meth:`TrajectoryStreamer._ahead_is_certain`): the rate over that long is the measure
DECIDE_AFTER = 0.2


@dataclass
class StartReport:
    """What :meth:`TrajectoryStreamer.prepare` did before the start."""

    samples: int                 #: samples of the whole trajectory
    checked: int                 #: samples checked before the start
    check_s: float               #: wall time of that check
    ahead: bool                  #: the rest is checked ahead of the motion
    rate_x_real_time: float      #: seconds of motion checked per wall second

    def to_json(self) -> dict:
        return {"samples": self.samples, "checked_before_start": self.checked,
                "check_s": round(self.check_s, 4), "checked_ahead": self.ahead,
                "check_rate_x_real_time": round(self.rate_x_real_time, 1)}


class TrajectoryStreamer:
    """Prepare ``plan`` for the cycle in blocks.

    :param check: ``check(block, first_sample, hold_before, hold_after)``: the run's limit check
        of one block (:func:`arrowd.trajectory.check.check_limits` bound to the model and config);
        raises :class:`TrajectoryError`
    :param block_samples, slots: the ring's shape
        (:class:`arrowd.config.trajectory.TrajectoryConfig`)
    :param shm_name: the ring's shared-memory block (None: a random name)
    """

    def __init__(self, model, plan: CartesianPlan, check: Callable, *, block_samples: int,
                 slots: int, start_budget_s: float = 0.5, ahead_margin: float = 4.0,
                 clock=time.monotonic, shm_name: str | None = None):
        self.model = model
        self.plan = plan
        self.check = check
        self.B = int(block_samples)
        self.start_budget_s = start_budget_s
        self.ahead_margin = ahead_margin
        self.clock = clock
        self.blocks = list(block_ranges(plan.n_samples, self.B))
        self.ring = TrajectoryRing.create(plan.n_samples, model.n_joints, plan.dt, plan.final_pose,
                                          self.B, slots, name=shm_name)
        self.next_ring_block = 0         #: the next block to write into the ring
        self.checked_blocks = 0          #: blocks [0, checked_blocks) checked
        self.report: StartReport | None = None
        self.error: TrajectoryError | None = None
        self.done = threading.Event()
        self._scratch: dict | None = None     #: the arrays of the blocks checked outside the ring

    def _block(self, b: int, slot: dict | None = None):
        """Block b, prepared and checked; ``slot``: in place, in a ring slot's arrays
        (:meth:`TrajectoryRing.begin`: its row 1 is the block's first sample).  After block 0 the
        block is prepared from one sample earlier (the slot's lead row), so the check of the
        reference as the cycle samples it (differences with both neighbours) covers the sample the
        block shares with its predecessor; that extra row is not part of the block.  Without
        ``slot``: in one scratch slot reused block after block (a long run's ahead-check allocates
        no block's terms)."""
        _, k0, k1 = self.blocks[b]
        if slot is None:
            if self._scratch is None:
                self._scratch = block_arrays(self.model.n_joints, self.B)
            slot = self._scratch
        last = k1 >= self.plan.n_samples
        if b == 0:
            out = {name: a[1:] for name, a in slot.items()}
            blk = joint_block(self.model, self.plan, k0, k1, out=out)
            self.check(blk, k0, True, last)
            return blk
        ext = joint_block(self.model, self.plan, k0 - 1, k1, out=slot)
        self.check(ext, k0 - 1, False, last)
        return ext.rows(1, len(ext))

    def _ring_block(self, b: int) -> None:
        """Block b prepared in its ring slot and checked, then handed to the cycle."""
        self._block(b, self.ring.begin(b))
        self.ring.publish(b)

    def _ahead_is_certain(self, spent: float) -> bool:
        """After ``spent`` s of the start check: the rest would not be checked within the budget
        even at twice the rate so far, and the check gains on the robot by the margin (the
        outcome at the budget's end is an ahead-check already: the start need not wait it out)."""
        nb, S = len(self.blocks), self.ring.S
        checked = self.blocks[self.checked_blocks - 1][2]
        rate = checked / max(spent, 1e-9)
        rest_s = (self.plan.n_samples - checked) / rate
        return (self.checked_blocks < nb and rest_s > 2.0 * (self.start_budget_s - spent)
                and rate / self.ahead_margin > 1.0 / self.plan.dt and checked > S * self.B)

    def prepare(self) -> StartReport:
        """Check before the start (see the module), fill the ring's first slots.

        :raises TrajectoryError: a sample checked here is refused (nothing moved)."""
        t0 = self.clock()
        nb, S = len(self.blocks), self.ring.S
        while self.checked_blocks < nb:
            b = self.checked_blocks
            if b < S:
                self._ring_block(b)
                self.next_ring_block = b + 1
            else:
                self._block(b)
            self.checked_blocks = b + 1
            if self.checked_blocks >= S:
                spent = self.clock() - t0
                if spent >= self.start_budget_s or (spent >= DECIDE_AFTER * self.start_budget_s
                                                    and self._ahead_is_certain(spent)):
                    break
        elapsed = max(self.clock() - t0, 1e-9)
        checked = self.blocks[self.checked_blocks - 1][2]
        rate = checked / elapsed
        ahead = False
        if self.checked_blocks < nb:
            # the check must gain on the robot even ahead_margin times slower, and the checked part
            # must be longer than the ring (the robot never waits for a block it may reach)
            ahead = rate / self.ahead_margin > 1.0 / self.plan.dt and checked > S * self.B
            if not ahead:
                log.info("checking the whole trajectory before the start (%.1f times real time, "
                         "margin %.1f)", rate * self.plan.dt, self.ahead_margin)
                while self.checked_blocks < nb:
                    self._block(self.checked_blocks)
                    self.checked_blocks += 1
                elapsed = self.clock() - t0
                checked = self.plan.n_samples
        self.report = StartReport(self.plan.n_samples, checked, elapsed, ahead,
                                  checked * self.plan.dt / max(elapsed, 1e-9))
        return self.report

    def step(self) -> bool | None:
        """One unit of work: the next ring block if its slot is free, else one block of the
        ahead-check.  True: did something; False: waiting for the cycle; None: all done.
        :raises TrajectoryError: a block is refused (it is not written)."""
        nb = len(self.blocks)
        b = self.next_ring_block
        if b < nb and self.ring.free(b):
            self._ring_block(b)
            self.next_ring_block = b + 1
            self.checked_blocks = max(self.checked_blocks, b + 1)
            return True
        if self.checked_blocks < nb:
            self._block(self.checked_blocks)
            self.checked_blocks += 1
            return True
        return None if b >= nb else False

    def run(self, stop: threading.Event, on_refused: Callable[[TrajectoryError], None],
            poll_s: float = 0.005) -> None:
        """Thread body: :meth:`step` until every block is in the ring and checked, ``stop`` is set,
        or a block is refused (``on_refused`` is told)."""
        try:
            while not stop.is_set():
                did = self.step()
                if did is None:
                    return
                if not did:
                    stop.wait(poll_s)
        except TrajectoryError as exc:
            self.error = exc
            log.error("trajectory refused while running: %s", exc)
            on_refused(exc)
        finally:
            self.done.set()

    def close(self) -> None:
        self.ring.close(unlink=True)


def warm_up(model) -> float:
    """Compile (or load from numba's cache) the model's trajectory kernel and run it once, so that
    no run request waits for a compilation; seconds taken.  Both of its signatures: all the terms
    (a block being prepared; one pose checked) and only the regressor kept
    (``arrowd.trajectory.check.check_limits``, a batch of poses checked: the other terms in
    scratch rows of stride 0).  A layout without a kernel just runs its numpy terms."""
    t0 = time.perf_counter()
    X = np.tile(np.asarray(model.home_pose, dtype=float), (2, 1))
    model.trajectory_terms(X, np.zeros_like(X), np.zeros_like(X))
    model.trajectory_terms(X, np.zeros_like(X), np.zeros_like(X), check_condition=False,
                           regressor_only=True)
    return time.perf_counter() - t0
