"""Telemetry: a lock-free ring buffer of float64 rows in shared memory, and the run recorder.

The cycle process (single producer) writes one row per cycle into a preallocated ring in
``multiprocessing.shared_memory``; a writer thread in the supervising process (single consumer)
drains it and records runs to CSV, NPZ or MATLAB ``.mat`` by the file's extension.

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
      | compute_us, latency_us (cycle timing) | cycle (cycle counter)
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

log = logging.getLogger("arrowd.telemetry")

RING_MAGIC = 0x41525257_54454C31   # "ARRWTEL1"
HEADER_BYTES = 64
RUN_FORMAT = "arrowd-run"
RUN_FORMAT_VERSION = 1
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

    def producer_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(header words, per-row sequence words, rows): the arrays the cycle's compiled row
        writer (``arrowd.loop.steady``) writes as :meth:`slot` and :meth:`commit` do."""
        return self._hdr, self.seq, self.data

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

    def __enter__(self) -> "TelemetryRing":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------ files
class RunData(dict):
    """A recorded run: column name -> (N,) array, group name -> (N, k) array; ``meta`` dict."""

    meta: dict
    columns: tuple
    data: np.ndarray


def _meta(layout: TelemetryLayout, rows: int, meta: dict | None) -> dict:
    out = {"format": RUN_FORMAT, "version": RUN_FORMAT_VERSION, "rows": rows}
    out.update(meta or {})
    out["groups"] = layout.groups_json()
    out.setdefault("dropped_rows", 0)
    out.setdefault("fault", None)
    return out


def _jsonable(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)


def load_run(path: str | Path) -> RunData:
    """Read a run written by :func:`save_run` (any of the three formats).

    :raises ValueError: the file is not a run file (names the file and what is wrong).
    """
    path = Path(path)
    ext = path.suffix.lower()
    meta: dict = {}
    if ext == ".csv":
        lines = path.read_text().splitlines()
        i = 0
        while i < len(lines) and (lines[i].startswith("#") or not lines[i].strip()):
            if lines[i].startswith("# ") and ": " in lines[i]:
                k, v = lines[i][2:].split(": ", 1)
                try:
                    meta[k] = json.loads(v)
                except ValueError:
                    meta[k] = v
            i += 1
        if i >= len(lines):
            raise ValueError(f"{path}: no header line")
        columns = tuple(c.strip() for c in lines[i].split(","))
        body = [ln for ln in lines[i + 1:] if ln.strip()]
        try:
            data = np.loadtxt(body, delimiter=",", ndmin=2) if body else np.empty((0, len(columns)))
        except ValueError as exc:
            raise ValueError(f"{path}: not a run file: {exc}") from exc
    elif ext == ".npz":
        with np.load(path, allow_pickle=False) as z:
            data = z["data"]
            columns = tuple(str(c) for c in z["columns"])
            meta = json.loads(str(z["meta_json"]))
    elif ext == ".mat":
        from scipy.io import loadmat

        m = loadmat(path)
        data = np.asarray(m["data"], dtype=float)
        columns = tuple(str(np.atleast_1d(m["columns"])[0]).split(","))
        meta = json.loads(str(np.atleast_1d(m["meta_json"])[0]))
    else:
        raise ValueError(f"{path}: unknown run file type {ext or '(none)'!r} (expected .csv, .npz or .mat)")
    data = np.asarray(data, dtype=float)
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ValueError(f"{path}: {data.shape[-1] if data.ndim else 0} values per row but "
                         f"{len(columns)} columns")
    layout = TelemetryLayout.from_columns(columns, meta.get("groups"))
    run = RunData()
    for c, i in layout.index.items():
        run[c] = data[:, i]
    for g, s in layout.groups.items():
        if s.stop - s.start > 1:
            run[g] = data[:, s]
    run.meta = meta
    run.columns = columns
    run.data = data
    return run


# ------------------------------------------------------------------ the recorder
@dataclass
class RecordResult:
    """What a finished recording wrote (``error``: why nothing or not everything was written)."""

    path: str
    rows: int
    dropped_rows: int
    fault: Any = None
    first_index: int | None = None
    meta: dict = field(default_factory=dict)
    error: str | None = None

    def to_json(self) -> dict:
        return {"path": self.path, "rows": self.rows, "dropped_rows": self.dropped_rows,
                "fault": self.fault, "first_index": self.first_index, "error": self.error}


_EXCL = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def open_new(path: str | Path, binary: bool = True):
    """Open a file that must not exist yet (never follows a symlink, never truncates)."""
    fd = os.open(path, _EXCL, 0o644)
    return os.fdopen(fd, "wb" if binary else "w")


class _SmallWrites:
    """A binary file whose ``write`` issues at most ``chunk`` bytes per system call (the rest of
    the file's methods its own).  numpy writes an array into a ``.npz`` in 16 MB pieces and
    savemat in one: one such ``write`` copies into the page cache for milliseconds, and on a kernel
    without full preemption (``PREEMPT_NONE``, this VM's) a real-time thread woken on that CPU
    meanwhile waits until the call returns."""

    def __init__(self, fh, chunk: int = 256 * 1024):
        self._fh = fh
        self._chunk = chunk

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        for a in range(0, len(view), self._chunk):
            self._fh.write(view[a:a + self._chunk])
        return len(view)

    def __getattr__(self, name):
        return getattr(self._fh, name)


def _remove_gradually(path: Path, step: int = 1 << 20) -> None:
    """Unlink ``path`` after shortening it ``step`` bytes per system call: freeing a file's tens
    of MB in one ``unlink`` holds the CPU as a long ``write`` does (:class:`_SmallWrites`)."""
    try:
        fd = os.open(path, os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return
    try:
        size = os.fstat(fd).st_size
        while size > step:
            size -= step
            os.ftruncate(fd, size)
    finally:
        os.close(fd)
    path.unlink(missing_ok=True)


def _write_run_file(path: Path, data: np.ndarray, layout: TelemetryLayout, md: dict) -> None:
    """``data`` (N, width; an array or a memory map) into the new file ``path`` by its extension."""
    ext = path.suffix.lower()
    if ext == ".csv":
        with open_new(path, binary=False) as fh:
            for k, v in md.items():
                fh.write(f"# {k}: {json.dumps(v, default=_jsonable)}\n")
            fh.write(layout.header + "\n")
            for a in range(0, data.shape[0], 4096):          # bounded memory for a long run
                np.savetxt(fh, np.asarray(data[a:a + 4096]), fmt="%.17g", delimiter=",")
    elif ext == ".npz":
        with open_new(path) as fh:
            np.savez(_SmallWrites(fh), data=data, columns=np.array(layout.columns),
                     meta_json=np.array(json.dumps(md, default=_jsonable)))
    else:
        from scipy.io import savemat

        mat = {"data": np.asarray(data), "columns": ",".join(layout.columns),
               "meta_json": json.dumps(md, default=_jsonable)}
        for g, s in layout.groups.items():
            if g not in mat:
                mat[g] = mat["data"][:, s]
        with open_new(path) as fh:
            savemat(_SmallWrites(fh), mat, do_compression=False, oned_as="column")


def _check_ext(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in (".csv", ".npz", ".mat"):
        raise ValueError(f"{path}: unknown run file type {ext or '(none)'!r} (expected .csv, .npz or .mat)")
    return ext


def save_run(path: str | Path, data: np.ndarray, layout: TelemetryLayout = DEFAULT_LAYOUT,
             meta: dict | None = None, *, overwrite: bool = True) -> Path:
    """Write rows (N, width) to ``.csv``, ``.npz`` or ``.mat`` by the extension.

    CSV: ``# key: json`` metadata lines, then the header line, then rows (``%.17g``, exact).
    NPZ: ``data``, ``columns``, ``meta_json``.  MAT: the same plus one variable per group (``q`` N x 6).
    The file is written as ``NAME.part.EXT`` (created new, never through a symlink) and then renamed
    (``overwrite``) or linked (never replacing an existing file: FileExistsError).
    :raises ValueError: an unknown extension or a width that does not match the layout.
    """
    path = Path(path)
    data = np.asarray(data, dtype=float).reshape(-1, layout.width)
    ext = _check_ext(path)
    md = _meta(layout, data.shape[0], meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part" + ext)
    _write_run_file(tmp, data, layout, md)
    _publish(tmp, path, overwrite)
    return path


def _publish(tmp: Path, path: Path, overwrite: bool) -> None:
    try:
        if overwrite:
            tmp.replace(path)
        else:
            os.link(tmp, path)                 # FileExistsError: an existing file is never replaced
            tmp.unlink()
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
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


class TelemetryWriter:
    """The consumer thread: drains the ring every ``poll_s`` and streams a recording to disk.

    ``start(path)`` begins a recording: the rows go, as they are drained, to a spool file beside
    the run file (``.NAME.EXT.rows``, raw float64 rows; memory stays bounded however long it runs);
    ``stop()`` writes the run file from the spool and returns a :class:`RecordResult`.  A spool that
    cannot be written (a full or read-only disk) is an ``error`` in the result and in
    :attr:`error`; rows from then on are counted as dropped, and the thread goes on draining.  Run
    files are created new, never through a symlink, and never replace an existing file.

    ``flight_rows`` rows are always kept (:class:`FlightRecorder`); :meth:`on_fault` ends a recording
    at the fault's row and writes those rows to ``flight_dir`` (``flight-TIME-KIND.npz``).
    ``on_rows(rows, first_index)`` is called in the writer thread with each drained block (to
    publish telemetry notifications); an exception there or in the thread ends up in
    ``self.exception`` and is logged.
    """

    def __init__(self, ring: TelemetryRing, layout: TelemetryLayout = DEFAULT_LAYOUT, *,
                 poll_s: float = 0.01, on_rows: Callable[[np.ndarray, int], None] | None = None,
                 flight_rows: int = 0, flight_dir: str | Path | None = None):
        if ring.width != layout.width:
            raise ValueError(f"ring rows have {ring.width} values, the layout {layout.width}")
        self.ring = ring
        self.layout = layout
        self.poll_s = poll_s
        self.on_rows = on_rows
        self.exception: BaseException | None = None
        self.flight = FlightRecorder(flight_rows, layout.width)
        self.flight_dir = Path(flight_dir) if flight_dir is not None else None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._rec: dict | None = None
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- thread
    @property
    def started(self) -> bool:
        return self._thread is not None

    def start_thread(self) -> "TelemetryWriter":
        self._thread = threading.Thread(target=self._run, name="arrowd-telemetry", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout: float = 2.0) -> RecordResult | None:
        """Stop the thread; a recording still open is written first (and returned)."""
        result = self.stop() if self.recording else None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        return result

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.poll_s):
                self.drain()
        except BaseException as exc:   # kept, never silent
            self.exception = exc
            log.exception("telemetry writer failed")

    def drain(self) -> int:
        """Consume what the ring holds now (also called by the thread); returns rows read."""
        with self._lock:
            rows, first, lost = self.ring.read()
            self.flight.add(rows, first)
            rec = self._rec
            if rec is not None:
                self._spool(rec, rows, first, lost)
        if self.on_rows is not None and rows.shape[0]:
            self.on_rows(rows, first)
        return rows.shape[0]

    def _spool(self, rec: dict, rows: np.ndarray, first: int, lost: int) -> None:
        rec["lost"] += lost
        keep, kfirst = rows, first
        if rec["from"] is not None and first < rec["from"]:
            keep = rows[max(0, rec["from"] - first):]
            kfirst = max(first, rec["from"])
        if not keep.shape[0]:
            return
        if rec["error"] is not None:
            rec["lost"] += keep.shape[0]
            return
        if rec["first"] is None:
            rec["first"] = kfirst
        if rec["kept"] is None:
            rec["kept"] = kfirst         # the ring index of the file's first row (spool row ``skip``)
        try:
            rec["fh"].write(np.ascontiguousarray(keep).tobytes())
        except OSError as exc:                     # ENOSPC, EROFS, EIO: reported, never fatal
            rec["error"] = f"cannot write {rec['spool']}: {exc.strerror or exc}"
            rec["lost"] += keep.shape[0]
            log.error("recording %s: %s; its rows are dropped from now on", rec["path"], rec["error"])
            return
        rec["rows"] += keep.shape[0]

    # ---------------------------------------------------------------- recordings
    @property
    def recording(self) -> bool:
        return self._rec is not None

    @property
    def error(self) -> str | None:
        """Why the open recording stopped keeping rows (None: it keeps them)."""
        rec = self._rec
        return None if rec is None else rec["error"]

    def start(self, path: str | Path, meta: dict | None = None, *, from_index: int | None = None) -> None:
        """Begin recording to ``path`` (``.csv``, ``.npz`` or ``.mat``), which must not exist.

        :param from_index: keep rows from this ring index on (default: rows published from now).
        :raises ValueError: an unknown extension, or a recording already open.
        :raises FileExistsError: ``path`` (or its spool) exists.
        :raises OSError: the spool cannot be created (a read-only or full disk, no directory).
        """
        path = Path(path)
        _check_ext(path)
        with self._lock:
            if self._rec is not None:
                raise ValueError(f"already recording to {self._rec['path']}")
            if os.path.lexists(path):
                raise FileExistsError(f"{path} exists (a recording never replaces a file)")
            spool = path.with_name(f".{path.name}.rows")
            fh = open_new(spool)
            if from_index is None:
                self.ring.skip()
            self._rec = {"path": path, "spool": spool, "fh": fh, "meta": dict(meta or {}), "rows": 0,
                         "lost": 0, "first": None, "from": from_index, "skip": 0, "kept": None,
                         "started": time.time(),
                         "error": None}

    def keep_from(self, index: int) -> None:
        """Keep only rows from ring index ``index`` on in the open recording.

        For a recording armed (``start`` without ``from_index``) before the cycle was asked to start
        something, once its first row index is known: rows the writer drained before ``start`` was
        called would otherwise be gone uncounted.  Rows before ``index`` already spooled are left out
        of the file; if ``index`` precedes the first kept row, the missing rows are counted as lost.
        """
        with self._lock:
            rec = self._rec
            if rec is None:
                return
            index = int(index)
            rec["from"] = index
            first, n = rec["first"], rec["rows"]
            if first is None:                          # nothing spooled yet
                return
            if index <= first:
                rec["lost"] += first - index           # rows before the first one drained
                rec["skip"], rec["kept"] = 0, first
            elif index < first + n:                    # inside what is spooled: skip up to it
                rec["skip"], rec["kept"] = index - first, index
            else:                                      # after it: the file starts with the next rows
                rec["skip"], rec["kept"] = n, None

    def cancel(self) -> None:
        """Drop the open recording without writing a file (a run the cycle refused)."""
        with self._lock:
            rec, self._rec = self._rec, None
        if rec is not None:
            rec["fh"].close()
            rec["spool"].unlink(missing_ok=True)

    def stop(self, *, fault: Any = None, until_index: int | None = None) -> RecordResult:
        """Drain, write the file from the spool, return what was written (its ``error`` says why
        the file or some of its rows are missing).

        :param until_index: keep rows before this ring index only (default: all published so far).
        :raises ValueError: nothing is being recorded.
        """
        self.drain()
        with self._lock:
            rec, self._rec = self._rec, None
        if rec is None:
            raise ValueError("not recording")
        error = rec["error"]
        try:
            rec["fh"].close()
        except OSError as exc:
            error = error or f"cannot write {rec['spool']}: {exc.strerror or exc}"
        n, skip, kept = rec["rows"], rec["skip"], rec["kept"]
        end = n if until_index is None or kept is None else max(skip, min(n, skip + until_index - kept))
        rows = max(0, end - skip)
        meta = dict(rec["meta"])
        meta.update({"dropped_rows": rec["lost"], "fault": fault, "started_unix": rec["started"],
                     "first_index": kept})
        if error is not None:
            meta["error"] = error
        path = rec["path"]
        try:
            width = self.layout.width
            if rows:
                data = np.memmap(rec["spool"], dtype=np.float64, mode="r", shape=(n, width))[skip:end]
            else:
                data = np.empty((0, width))
            tmp = path.with_name(path.name + ".part" + path.suffix.lower())
            _write_run_file(tmp, data, self.layout, _meta(self.layout, rows, meta))
            del data
            _publish(tmp, path, overwrite=False)
            _remove_gradually(rec["spool"])
        except OSError as exc:
            error = f"cannot write {path}: {exc.strerror or exc}" + (f" (after: {error})" if error else "")
            log.error("recording %s: %s; its rows stay in %s", path, error, rec["spool"])
        if rec["lost"]:
            log.warning("%s: %d telemetry rows were lost", path, rec["lost"])
        return RecordResult(str(path), int(rows), int(rec["lost"]), fault, meta["first_index"], meta, error)

    def flush_fault(self, fault: Any, row_index: int | None = None) -> RecordResult | None:
        """On a fault: write what was recorded up to the fault's row, marked with the fault; None
        when not recording."""
        if not self.recording:
            return None
        return self.stop(fault=fault, until_index=None if row_index is None else row_index + 1)

    def on_fault(self, fault: dict, row_index: int | None = None) -> tuple[RecordResult | None, Path | None]:
        """A fault latched at ring row ``row_index``: the recording ends there (written), and the
        flight recorder's rows up to it go to ``flight_dir``.  Returns (record, flight file)."""
        self.drain()
        result = self.flush_fault(fault, row_index)
        return result, self.write_flight(fault, row_index)

    def write_flight(self, fault: dict, row_index: int | None = None) -> Path | None:
        """The flight recorder's rows up to ``row_index`` (inclusive) as a run file; None when
        there is none to write (no directory, no rows) or it cannot be written (logged)."""
        if self.flight_dir is None or not self.flight.rows:
            return None
        with self._lock:
            data, first = self.flight.last(None if row_index is None else row_index + 1)
        if not data.shape[0]:
            return None
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        kind = "".join(c if c.isalnum() or c == "_" else "-" for c in str((fault or {}).get("kind", "fault")))
        try:
            self.flight_dir.mkdir(parents=True, exist_ok=True)
            for k in range(100):
                path = self.flight_dir / f"flight-{stamp}-{kind}{f'-{k}' if k else ''}.npz"
                if not os.path.lexists(path):
                    break
            meta = {"method": "flight_recorder", "fault": fault, "first_index": first,
                    "dropped_rows": 0}
            save_run(path, data, self.layout, meta, overwrite=False)
        except OSError as exc:
            log.error("flight recorder: cannot write %s: %s", self.flight_dir, exc.strerror or exc)
            return None
        log.info("flight recorder: %d rows before the fault in %s", data.shape[0], path)
        return path


__all__ = ["TelemetryLayout", "DEFAULT_LAYOUT", "TelemetryRing", "TelemetryWriter", "RecordResult", "FlightRecorder",
           "RunData", "save_run", "load_run", "ESTIMATE_NAMES"]
