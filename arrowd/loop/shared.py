"""The status block the cycle publishes for the supervisor, in shared memory.

One float64 array: a header of named scalars and vectors written under a sequence lock (odd while
writing), two rings of per-cycle timing (compute and wake-up latency, in us) written every cycle
without a lock (percentiles tolerate a torn sample), then the latest value of each extra TPDO
object (``extras`` of them: :func:`drivers.settings.extra_columns`), written with the header under
its lock.  No allocation on the writer side.
"""

from __future__ import annotations

from multiprocessing import shared_memory

import numpy as np

from arrowd.states import CONTROLLER_NAMES, DaemonState

#: the status block stores a state and a controller by their index in these
STATES = tuple(DaemonState)

#: header layout: name -> (offset, length)
_FIELDS = [
    ("seq", 1), ("state", 1), ("homed", 1), ("controller", 1), ("pose", 4), ("q", 6), ("force", 6),
    ("cycles", 1), ("overruns", 1), ("missed_feedback", 1), ("rate_hz", 1), ("t_s", 1),
    ("progress_done", 1), ("progress_total", 1), ("theta_hat", 6), ("sigma_hat", 6),
    ("Theta_hat", 6), ("timing_count", 1), ("heartbeat", 1), ("offsets", 6), ("fault_seq", 1),
]
LAYOUT: dict[str, tuple[int, int]] = {}
_o = 0
for _name, _len in _FIELDS:
    LAYOUT[_name] = (_o, _len)
    _o += _len
HEADER = 64
assert _o <= HEADER


class StatusBlock:
    """Writer (cycle) and reader (supervisor) of the shared status.

    :param name: attach to an existing block; None creates one (its ``name`` is passed on)
    :param create_as: the name of the block to create (the daemon's: ``arrowd.server.lock.shm_name``);
        None with ``name`` None: a name of multiprocessing's choosing
    :param extras: values of the drives' extra TPDO objects the block holds (creator and attacher
        alike, from the same configuration)
    """

    def __init__(self, name: str | None = None, ring: int = 8192, *, local: bool = False,
                 create_as: str | None = None, extras: int = 0):
        self.ring = ring
        self.n_extras = extras
        total = HEADER + 2 * ring + max(extras, 1)
        size = total * 8
        self._shm = None
        if local:
            buf = np.zeros(total)
        else:
            create = name is None
            self._shm = shared_memory.SharedMemory(name=create_as if create else name,
                                                   create=create, size=size)
            buf = np.ndarray((total,), dtype=np.float64, buffer=self._shm.buf)
            if create:
                buf[:] = 0.0
        self._buf = buf
        self.header = buf[:HEADER]
        self.compute_us = buf[HEADER:HEADER + ring]
        self.latency_us = buf[HEADER + ring:HEADER + 2 * ring]
        #: the extra TPDO objects' values (at least one element: the kernel's array; NaN: none yet)
        self.extras = buf[HEADER + 2 * ring:]
        if local or name is None:           # created here (an attacher keeps what is there)
            self.extras[:] = np.nan
        self.views = {k: self.header[o:o + n] for k, (o, n) in LAYOUT.items()}

    @property
    def name(self) -> str | None:
        return self._shm.name if self._shm is not None else None

    # ---------------------------------------------------------------- writer (the cycle)
    # the cycle's kernel (``arrowd.loop.steady.steady_publish``) writes the header under the
    # sequence lock (word 0: odd while writing) and the timing rings, the count of their samples
    # in the header's ``timing_count``

    # ---------------------------------------------------------------- reader (the supervisor)
    def snapshot(self) -> dict:
        for _ in range(1000):
            s1 = self.header[0]
            copy = self.header.copy()
            extras = self.extras[:self.n_extras].tolist()
            if s1 == self.header[0] and int(s1) % 2 == 0:
                break
        out = {}
        for k, (o, n) in LAYOUT.items():
            out[k] = float(copy[o]) if n == 1 else copy[o:o + n].tolist()
        count = int(copy[LAYOUT["timing_count"][0]])
        m = min(count, self.ring)
        out["compute_us"] = _percentiles(self.compute_us[:m] if count <= self.ring else self.compute_us)
        out["latency_us"] = _percentiles(self.latency_us[:m] if count <= self.ring else self.latency_us)
        out["extras"] = extras
        out["state_name"] = STATES[int(out["state"])]
        out["controller_name"] = CONTROLLER_NAMES[int(out["controller"])]
        return out

    def close(self, unlink: bool = False) -> None:
        if self._shm is not None:
            self.header = self.compute_us = self.latency_us = self.extras = self._buf = None
            self.views = {}
            self._shm.close()
            if unlink:
                try:
                    self._shm.unlink()
                except FileNotFoundError:
                    pass
            self._shm = None


def _percentiles(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "max": round(float(a.max()), 1)}
