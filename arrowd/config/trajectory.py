"""The ``trajectory`` section: how a trajectory is prepared and handed to the cycle in blocks."""

from __future__ import annotations

from dataclasses import dataclass

from arrowd.config.reader import Section


@dataclass(frozen=True)
class TrajectoryConfig:
    block_s: float           #: motion per block of the ring (longer than any controlled stop; by
    #: default the longest stop's path rounded up to 0.1 s: :func:`arrowd.config._resolve_block_length`)
    slots: int               #: blocks in the ring: the preparation runs up to slots - 1 blocks ahead
    start_budget_s: float    #: checking before the start goes on this long at most, then ahead of the motion
    ahead_margin: float      #: ... only when a check this many times slower would still stay ahead
    max_file_bytes: int      #: a trajectory file larger than this is refused before it is read

    def block_samples(self, dt: float) -> int:
        return max(2, int(round(self.block_s / dt)))


def parse_trajectory(sec: Section) -> TrajectoryConfig:
    cfg = TrajectoryConfig(
        block_s=sec.float("block_s", None, above=0.0, maxval=60.0),     # None: from the stop (above)
        slots=sec.int("slots", 4, minval=2, maxval=64),
        start_budget_s=sec.float("start_budget_s", 0.25, above=0.0),
        ahead_margin=sec.float("ahead_margin", 4.0, minval=1.0),
        max_file_bytes=int(sec.float("max_file_mb", 256.0, above=0.0) * 2 ** 20),
    )
    sec.check_unused()
    return cfg
