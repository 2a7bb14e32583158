"""The telemetry ring: a lock-free ring buffer of float64 rows in shared memory, and its rows'
column layout.

The cycle process (single producer) writes one row per cycle into a preallocated ring in
``multiprocessing.shared_memory``; the writer thread in the supervising process (single consumer,
:mod:`arrowd.telemetry.writer`) drains it.

Shared block: a 64-byte header of uint64 counters, ``capacity`` uint64 sequence words (one per
slot), then ``capacity`` rows of ``width`` float64::

    hdr[0] write count   rows committed by the producer since creation (only the producer writes it)
    hdr[1] read count    rows consumed (only the consumer writes it; the producer may read it)
    hdr[2] capacity      rows in the ring
    hdr[3] width         float64 per row
    hdr[4] magic         RING_MAGIC

Row ``i`` lives in slot ``i % capacity``.  The producer marks the slot's sequence word ``2 i + 1``
(being written), fills the slot, marks it ``2 i + 2`` (row i complete) and only then stores ``i + 1``
in the write count; it never waits for the consumer and never allocates (it fills preallocated slot
views).  The consumer copies rows ``[read, write)`` and takes a row only if its slot's sequence word
read **before and after** the copy is ``2 i + 2``: a row the producer overwrote meanwhile (a larger
word) is thrown away and **counted** as lost, a row not complete yet (a smaller word: its stores not
seen yet) is left for the next read; a torn row is never returned.  (The check does not depend on
the order in which another CPU sees the stores of the write count; it does assume that the
row's values become visible no later than its sequence word, which holds on x86.  On a weakly
ordered CPU (ARM) that is a store-store barrier Python cannot issue; the sequence word still
catches every overwrite and every row read before it was committed.)

Column layout (:class:`TelemetryLayout`), defined here once; the cycle fills rows by slice::

    t | q1..q6 (measured, m) | qd1..qd6 (desired, m) | f1..f6 (command, N)
      | ff1..ff6, ad1..ad6, fb1..fb6 (feedforward, adaptive, feedback parts before projection, N)
      | xd, yd, zd, thetad (desired pose, m, rad)
      | est_m_as, est_m_ap, est_m_p, est_I_p, est_viscous, est_coulomb (the extended controllers'
        Theta_hat: kg, kg m^2, N s/m, N; the friction pair is 0 for extended_l1)
      | theta_hat1..6, sigma_hat1..6 (L1 estimates, output units)
      | [drive_objects: <drive>_<object> per extra TPDO object, only when a drive maps one]
      | compute_us, latency_us (cycle timing) | cycle (cycle counter)

The ``drive_objects`` group (:func:`drive_object_groups`) holds the latest value of each object
a drive's TPDO maps that the cycle does not consume (0x6061, 0x603F, a vendor's temperature),
named after the drive and the object's EDS ParameterName (``q1_modes_of_operation_display``);
without such objects the row is exactly the columns above without it.
"""

from __future__ import annotations

import logging
from multiprocessing import shared_memory
from typing import Sequence

import numpy as np

from drivers.settings import extra_columns

log = logging.getLogger("arrowd.telemetry")

RING_MAGIC = 0x41525257_54454C31   # "ARRWTEL1"
HEADER_BYTES = 64
ESTIMATE_NAMES = ("m_as", "m_ap", "m_p", "I_p", "viscous", "coulomb")


class TelemetryLayout:
    """Names -> column slices of a telemetry row.

    ``layout["q"]`` is ``slice(1, 7)``; ``layout.columns`` the column names in order;
    ``layout.width`` their count.  Groups of one column have the column's name (``t``, ``cycle``).

    :param extra: further groups ``(group, column names)`` appended before the timing columns.
    """

    def __init__(self, n_joints: int = 6, extra: Sequence[tuple[str, Sequence[str]]] = ()):
        n = n_joints
        j = range(1, n + 1)
        groups: list[tuple[str, list[str]]] = [
            ("t", ["t"]),
            ("q", [f"q{i}" for i in j]),
            ("qd", [f"qd{i}" for i in j]),
            ("f", [f"f{i}" for i in j]),
            ("ff", [f"ff{i}" for i in j]),
            ("ad", [f"ad{i}" for i in j]),
            ("fb", [f"fb{i}" for i in j]),
            ("xd", ["xd", "yd", "zd", "thetad"]),
            ("est", [f"est_{name}" for name in ESTIMATE_NAMES]),
            ("theta_hat", [f"theta_hat{i}" for i in j]),
            ("sigma_hat", [f"sigma_hat{i}" for i in j]),
        ]
        groups += [(g, list(names)) for g, names in extra]
        groups += [("compute_us", ["compute_us"]), ("latency_us", ["latency_us"]), ("cycle", ["cycle"])]
        self.n_joints = n
        self.groups: dict[str, slice] = {}
        cols: list[str] = []
        for g, names in groups:
            if g in self.groups:
                raise ValueError(f"telemetry group {g!r} defined twice")
            self.groups[g] = slice(len(cols), len(cols) + len(names))
            cols += names
        if len(set(cols)) != len(cols):
            raise ValueError("telemetry column names must be unique")
        self.columns: tuple[str, ...] = tuple(cols)
        self.index: dict[str, int] = {c: i for i, c in enumerate(cols)}
        self.width = len(cols)

    def __getitem__(self, group: str) -> slice:
        return self.groups[group]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, TelemetryLayout) and other.columns == self.columns

    def row_dict(self, row: np.ndarray) -> dict:
        """A row as ``{group: value or list}`` (for telemetry notifications)."""
        out = {}
        for g, s in self.groups.items():
            v = row[s]
            out[g] = float(v[0]) if s.stop - s.start == 1 else v.tolist()
        return out

    @property
    def header(self) -> str:
        return ",".join(self.columns)

    def column(self, name: str) -> int:
        return self.index[name]

    def groups_json(self) -> dict:
        return {g: [s.start, s.stop] for g, s in self.groups.items()}

    @classmethod
    def from_columns(cls, columns: Sequence[str], groups: dict | None = None) -> "TelemetryLayout":
        """The layout that has exactly these columns (a file written by another layout).

        ``groups`` ({name: [start, stop]}, as a run file's metadata stores them) is used when given;
        otherwise the default groups whose columns appear together are found.
        """
        lay = cls.__new__(cls)
        lay.columns = tuple(columns)
        lay.index = {c: i for i, c in enumerate(lay.columns)}
        lay.width = len(lay.columns)
        lay.groups = {}
        if groups:
            lay.groups = {g: slice(int(a), int(b)) for g, (a, b) in groups.items()
                          if 0 <= int(a) < int(b) <= lay.width}
            lay.n_joints = lay.groups["q"].stop - lay.groups["q"].start if "q" in lay.groups else 0
            return lay
        default = cls(sum(1 for c in columns if c.startswith("q") and c[1:].isdigit()))
        for g, s in default.groups.items():
            names = default.columns[s]
            if all(n in lay.index for n in names):
                i = lay.index[names[0]]
                if lay.columns[i:i + len(names)] == names:
                    lay.groups[g] = slice(i, i + len(names))
        lay.n_joints = default.n_joints
        return lay


DEFAULT_LAYOUT = TelemetryLayout()
#: the group of the extra TPDO objects' columns
DRIVE_OBJECTS = "drive_objects"


def drive_object_groups(cfg) -> list[tuple[str, list[str]]]:
    """The extra groups of a configuration's rows: ``drive_objects`` with one column per extra
    TPDO object of its drives (:func:`drivers.settings.extra_columns`), or none."""
    drives = getattr(cfg, "drives", None)
    cols = [c[4] for c in extra_columns(drives.drives)] if drives is not None else []
    return [(DRIVE_OBJECTS, cols)] if cols else []


# ------------------------------------------------------------------ ring buffer
class TelemetryRing:
    """Single-producer single-consumer ring of float64 rows in shared memory.

    Create it in the supervisor (``TelemetryRing.create``), pass ``ring.name`` to the cycle process,
    which attaches with ``TelemetryRing.attach(name, producer=True)``.  The creator unlinks the block
    in ``close()``.
    """

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool, producer: bool):
        self._shm = shm
        self._owner = owner
        self._hdr = np.ndarray((8,), dtype=np.uint64, buffer=shm.buf, offset=0)
        if int(self._hdr[4]) != RING_MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not a telemetry ring")
        self.capacity = int(self._hdr[2])
        self.width = int(self._hdr[3])
        #: per slot, 2 i + 1 while row i is written, 2 i + 2 once it is complete
        self.seq = np.ndarray((self.capacity,), dtype=np.uint64, buffer=shm.buf, offset=HEADER_BYTES)
        self.data = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=shm.buf,
                               offset=HEADER_BYTES + 8 * self.capacity)
        self._r = int(self._hdr[1])
        self.lost = 0
        #: preallocated slot views for the producer (no allocation per row)
        self._slots = [self.data[i] for i in range(self.capacity)] if producer else None

    @classmethod
    def create(cls, width: int | TelemetryLayout = DEFAULT_LAYOUT, capacity: int = 1 << 15,
               name: str | None = None) -> "TelemetryRing":
        if isinstance(width, TelemetryLayout):
            width = width.width
        if capacity < 2 or width < 1:
            raise ValueError("a telemetry ring needs capacity >= 2 and width >= 1")
        size = HEADER_BYTES + capacity * 8 + capacity * width * 8
        shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        hdr = np.ndarray((8,), dtype=np.uint64, buffer=shm.buf, offset=0)
        hdr[:] = 0
        hdr[2], hdr[3], hdr[4] = capacity, width, RING_MAGIC
        del hdr
        return cls(shm, owner=True, producer=True)

    @classmethod
    def attach(cls, name: str, *, producer: bool = False) -> "TelemetryRing":
        """Attach to a ring created by another process.

        Start that process with ``multiprocessing`` from the creator, so both share one resource
        tracker (Python < 3.13 registers attached blocks too; a separate tracker would unlink the
        block when the attaching process exits).
        """
        shm = shared_memory.SharedMemory(name=name, create=False)
        try:
            return cls(shm, owner=False, producer=producer)
        except Exception:
            shm.close()
            raise

    @property
    def name(self) -> str:
        return self._shm.name

    @property
    def write_count(self) -> int:
        return int(self._hdr[0])

    @property
    def read_count(self) -> int:
        return self._r

    # ---------------------------------------------------------------- producer
    def slot(self) -> np.ndarray:
        """The row to fill for the next commit (a preallocated view; fill it by slices).  Marks
        the slot as being written until :meth:`commit`."""
        w = int(self._hdr[0])
        k = w % self.capacity
        self.seq[k] = 2 * w + 1
        return self._slots[k]

    def commit(self) -> None:
        """Publish the row filled through :meth:`slot`.  The count of rows written is the
        header's word 0 alone (the cycle's steady path writes rows from compiled code too)."""
        w = int(self._hdr[0])
        self.seq[w % self.capacity] = 2 * w + 2
        self._hdr[0] = w + 1

    def write(self, row: np.ndarray) -> None:
        """Copy a whole row in and publish it."""
        np.copyto(self.slot(), row)
        self.commit()

    # ---------------------------------------------------------------- consumer
    def read(self, max_rows: int | None = None) -> tuple[np.ndarray, int, int]:
        """Copy out the rows not read yet: ``(rows (k, width), first row index, rows lost)``.

        Rows the producer overwrote before they could be copied are skipped and counted
        (``lost``, also accumulated in ``self.lost``); a row whose sequence word says it is not
        complete is left for the next call.
        """
        cap = self.capacity
        w = int(self._hdr[0])
        r = self._r
        lost = 0
        if w - r > cap:
            lost += w - r - cap
            r = w - cap
        if max_rows is not None and w - r > max_rows:
            w = r + max_rows
        n = w - r
        if n == 0:
            self._account(r, lost)
            return np.empty((0, self.width)), r, lost
        idx = np.arange(r, w, dtype=np.uint64)
        slots = (idx % np.uint64(cap)).astype(np.intp)
        expect = 2 * idx + np.uint64(2)
        before = self.seq[slots]
        out = self.data[slots]                       # a copy (fancy indexing)
        after = self.seq[slots]
        good = (before == expect) & (after == expect)
        if not good.all():
            over = (before > expect) | (after > expect)
            k = 0
            while k < n and over[k]:                 # overwritten before or while copied: lost
                k += 1
            end = k
            while end < n and good[end]:             # the complete rows after them
                end += 1
            lost += k
            out = out[k:end]
            r += k
        self._r = r + out.shape[0]
        self._hdr[1] = self._r
        self.lost += lost
        return out, r, lost

    def _account(self, r: int, lost: int) -> None:
        self._r = r
        self._hdr[1] = r
        self.lost += lost

    def skip(self) -> int:
        """Discard everything published so far; returns the new read index."""
        self._r = int(self._hdr[0])
        self._hdr[1] = self._r
        return self._r

    def close(self) -> None:
        """Detach (and unlink, for the creator).  Safe to call twice."""
        if self._shm is None:
            return
        self._slots = None
        self.data = None   # type: ignore[assignment]
        self.seq = None    # type: ignore[assignment]
        self._hdr = None   # type: ignore[assignment]
        shm, self._shm = self._shm, None
        try:
            shm.close()
        except BufferError:
            log.warning("telemetry ring %s still has views; detached without closing", shm.name)
        if self._owner:
            try:
                shm.unlink()
            except FileNotFoundError:
                pass

    def kernel_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The arrays this ring lends to compiled producers (the cycle's steady path writes rows
        from its kernels): ``(header (8,) uint64, seq (capacity,) uint64, data (capacity, width)
        float64)``, views of the shared block, valid until :meth:`close`.  A kernel that writes a
        row keeps the protocol of :meth:`slot` and :meth:`commit`: ``seq[k] = 2 w + 1``, the row,
        ``seq[k] = 2 w + 2``, then ``header[0] = w + 1`` (``w`` the write count, ``k = w %
        capacity``)."""
        return self._hdr, self.seq, self.data

    def __enter__(self) -> "TelemetryRing":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["TelemetryLayout", "DEFAULT_LAYOUT", "DRIVE_OBJECTS", "drive_object_groups", "TelemetryRing", "ESTIMATE_NAMES", "RING_MAGIC",
           "HEADER_BYTES"]
