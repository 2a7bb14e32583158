"""The flight recorder: the last seconds of telemetry rows, always kept, so that a fault is written
with what led to it even when nothing was recording (the writer thread,
:class:`arrowd.telemetry.writer.TelemetryWriter`, feeds it every drained block and writes it out on
a fault)."""

from __future__ import annotations

import numpy as np


class FlightRecorder:
    """The last ``rows`` telemetry rows, always kept (preallocated; nothing allocated per row), so
    that a fault can be written with the seconds before it even when nothing was recording."""

    def __init__(self, rows: int, width: int):
        self.rows = int(rows)
        #: twice the length: the rows drained after a fault before it is handled push none out
        self.size = 2 * self.rows
        self.buf = np.zeros((max(self.size, 1), width))
        self.first = 0              #: ring index of the oldest row held
        self.end = 0                #: ring index after the newest row held

    def add(self, block: np.ndarray, first: int) -> None:
        """Rows ``block`` of ring indices ``first``... (a gap since the last block starts over)."""
        n = block.shape[0]
        if not self.rows or not n:
            return
        if first != self.end:
            self.first = first
        if n > self.size:
            block, first, n = block[-self.size:], first + n - self.size, self.size
        self.buf[np.arange(first, first + n) % self.size] = block
        self.end = first + n
        self.first = max(self.first, self.end - self.size)

    def last(self, until: int | None = None) -> tuple[np.ndarray, int]:
        """(the last ``rows`` rows in order, index of the first) up to ring index ``until``
        (exclusive; default: the newest)."""
        end = self.end if until is None else max(self.first, min(self.end, until))
        start = max(self.first, end - self.rows)
        idx = np.arange(start, end) % max(self.size, 1)
        return self.buf[idx], start


__all__ = ["FlightRecorder"]
