"""Telemetry: a lock-free ring buffer of float64 rows in shared memory, and the run recorder.

The cycle process (single producer) writes one row per cycle into a preallocated ring in
``multiprocessing.shared_memory``; a writer thread in the supervising process (single consumer)
drains it and records runs to CSV, NPZ or MATLAB ``.mat`` by the file's extension.

Shared block: a 64-byte header of uint64 counters, then ``capacity`` rows of ``width`` float64::

    hdr[0] write count   rows committed by the producer since creation (only the producer writes it)
    hdr[1] read count    rows consumed (only the consumer writes it; the producer may read it)
    hdr[2] capacity      rows in the ring
    hdr[3] width         float64 per row
    hdr[4] magic         RING_MAGIC

Row ``i`` lives in slot ``i % capacity``.  The producer fills the slot, then publishes it by storing
``i + 1`` in the write count; it never waits for the consumer and never allocates (it fills
preallocated slot views).  The consumer copies rows ``[read, write)``, then reads the write count
again: rows the producer may have overwritten meanwhile (index < write' - capacity + 1) are thrown
away and **counted** as lost, never returned torn.  (The ordering of the slot stores before the
counter store relies on x86's store order and CPython's plain stores; a weakly ordered CPU would
need a barrier there.)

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
        self.data = np.ndarray((self.capacity, self.width), dtype=np.float64, buffer=shm.buf,
                               offset=HEADER_BYTES)
        self._w = int(self._hdr[0])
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
        size = HEADER_BYTES + capacity * width * 8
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
        """The row to fill for the next commit (a preallocated view; fill it by slices)."""
        return self._slots[self._w % self.capacity]

    def commit(self) -> None:
        """Publish the row filled through :meth:`slot`."""
        self._w += 1
        self._hdr[0] = self._w

    def write(self, row: np.ndarray) -> None:
        """Copy a whole row in and publish it."""
        np.copyto(self._slots[self._w % self.capacity], row)
        self._w += 1
        self._hdr[0] = self._w

    # ---------------------------------------------------------------- consumer
    def read(self, max_rows: int | None = None) -> tuple[np.ndarray, int, int]:
        """Copy out the rows not read yet: ``(rows (k, width), first row index, rows lost)``.

        Rows the producer overwrote before they could be copied are skipped and counted
        (``lost``, also accumulated in ``self.lost``).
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
        out = np.empty((n, self.width))
        if n:
            a = r % cap
            first = min(n, cap - a)
            out[:first] = self.data[a:a + first]
            if first < n:
                out[first:] = self.data[:n - first]
        w2 = int(self._hdr[0])
        unsafe = w2 - cap + 1 - r           # rows whose slot the producer may be rewriting
        if unsafe > 0:
            k = min(unsafe, n)
            out = out[k:]
            lost += k
            r += k
        self._r = r + out.shape[0]
        self._hdr[1] = self._r
        self.lost += lost
        return out, r, lost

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


def save_run(path: str | Path, data: np.ndarray, layout: TelemetryLayout = DEFAULT_LAYOUT,
             meta: dict | None = None) -> Path:
    """Write rows (N, width) to ``.csv``, ``.npz`` or ``.mat`` by the extension.

    CSV: ``# key: json`` metadata lines, then the header line, then rows (``%.17g``, exact).
    NPZ: ``data``, ``columns``, ``meta_json``.  MAT: the same plus one variable per group (``q`` N x 6).
    :raises ValueError: an unknown extension or a width that does not match the layout.
    """
    path = Path(path)
    data = np.asarray(data, dtype=float).reshape(-1, layout.width)
    md = _meta(layout, data.shape[0], meta)
    ext = path.suffix.lower()
    if ext not in (".csv", ".npz", ".mat"):
        raise ValueError(f"{path}: unknown run file type {ext or '(none)'!r} (expected .csv, .npz or .mat)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part" + ext)
    if ext == ".csv":
        with open(tmp, "w") as fh:
            for k, v in md.items():
                fh.write(f"# {k}: {json.dumps(v, default=_jsonable)}\n")
            fh.write(layout.header + "\n")
            np.savetxt(fh, data, fmt="%.17g", delimiter=",")
    elif ext == ".npz":
        with open(tmp, "wb") as fh:
            np.savez(fh, data=data, columns=np.array(layout.columns),
                     meta_json=np.array(json.dumps(md, default=_jsonable)))
    else:
        from scipy.io import savemat

        mat = {"data": data, "columns": ",".join(layout.columns),
               "meta_json": json.dumps(md, default=_jsonable)}
        for g, s in layout.groups.items():
            if g not in mat:
                mat[g] = data[:, s]
        savemat(tmp, mat, do_compression=False, oned_as="column")
    tmp.replace(path)
    return path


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
    """What a finished recording wrote."""

    path: str
    rows: int
    dropped_rows: int
    fault: Any = None
    first_index: int | None = None
    meta: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"path": self.path, "rows": self.rows, "dropped_rows": self.dropped_rows,
                "fault": self.fault, "first_index": self.first_index}


class TelemetryWriter:
    """The consumer thread: drains the ring every ``poll_s`` and keeps the rows of a recording.

    ``start(path)`` begins a recording, ``stop()`` writes the file and returns a
    :class:`RecordResult`; ``flush_fault(fault)`` does the same marking the fault (what was recorded
    is kept).  Rows are drained (and lost rows counted) also while nothing records.
    ``on_rows(rows, first_index)`` is called in the writer thread with each drained block (to
    publish telemetry notifications); an exception there or in the thread ends up in
    ``self.exception`` and is logged.
    """

    def __init__(self, ring: TelemetryRing, layout: TelemetryLayout = DEFAULT_LAYOUT, *,
                 poll_s: float = 0.01, on_rows: Callable[[np.ndarray, int], None] | None = None):
        if ring.width != layout.width:
            raise ValueError(f"ring rows have {ring.width} values, the layout {layout.width}")
        self.ring = ring
        self.layout = layout
        self.poll_s = poll_s
        self.on_rows = on_rows
        self.exception: BaseException | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._rec: dict | None = None
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- thread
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
            rec = self._rec
            if rec is not None:
                rec["lost"] += lost
                keep, kfirst = rows, first
                if rec["from"] is not None and first < rec["from"]:
                    keep = rows[max(0, rec["from"] - first):]
                    kfirst = max(first, rec["from"])
                if keep.shape[0]:
                    if rec["first"] is None:
                        rec["first"] = kfirst
                    rec["chunks"].append(keep)
                    rec["rows"] += keep.shape[0]
        if self.on_rows is not None and rows.shape[0]:
            self.on_rows(rows, first)
        return rows.shape[0]

    # ---------------------------------------------------------------- recordings
    @property
    def recording(self) -> bool:
        return self._rec is not None

    def start(self, path: str | Path, meta: dict | None = None, *, from_index: int | None = None) -> None:
        """Begin recording to ``path`` (``.csv``, ``.npz`` or ``.mat``).

        :param from_index: keep rows from this ring index on (default: rows published from now).
        :raises ValueError: an unknown extension, or a recording already open.
        """
        path = Path(path)
        if path.suffix.lower() not in (".csv", ".npz", ".mat"):
            raise ValueError(f"{path}: unknown run file type {path.suffix or '(none)'!r} "
                             f"(expected .csv, .npz or .mat)")
        with self._lock:
            if self._rec is not None:
                raise ValueError(f"already recording to {self._rec['path']}")
            if from_index is None:
                self.ring.skip()
            self._rec = {"path": path, "meta": dict(meta or {}), "chunks": [], "rows": 0, "lost": 0,
                         "first": None, "from": from_index, "started": time.time()}

    def keep_from(self, index: int) -> None:
        """Keep only rows from ring index ``index`` on in the open recording.

        For a recording armed (``start`` without ``from_index``) before the cycle was asked to start
        something, once its first row index is known: rows the writer drained before ``start`` was
        called would otherwise be gone uncounted.  Rows before ``index`` already kept are dropped;
        if ``index`` precedes the first kept row, the missing rows are counted as lost.
        """
        with self._lock:
            rec = self._rec
            if rec is None:
                return
            rec["from"] = int(index)
            if rec["first"] is None:
                return
            if index < rec["first"]:
                rec["lost"] += rec["first"] - int(index)
                return
            data = np.concatenate(rec["chunks"]) if rec["chunks"] else np.empty((0, self.layout.width))
            data = data[int(index) - rec["first"]:]
            rec["chunks"] = [data] if data.shape[0] else []
            rec["rows"] = int(data.shape[0])
            rec["first"] = int(index) if data.shape[0] else None

    def cancel(self) -> None:
        """Drop the open recording without writing a file (a run the cycle refused)."""
        with self._lock:
            self._rec = None

    def stop(self, *, fault: Any = None, until_index: int | None = None) -> RecordResult:
        """Drain, write the file, return what was written.

        :param until_index: keep rows before this ring index only (default: all published so far).
        :raises ValueError: nothing is being recorded.
        """
        self.drain()
        with self._lock:
            rec, self._rec = self._rec, None
        if rec is None:
            raise ValueError("not recording")
        data = np.concatenate(rec["chunks"]) if rec["chunks"] else np.empty((0, self.layout.width))
        if until_index is not None and rec["first"] is not None:
            data = data[:max(0, until_index - rec["first"])]
        meta = dict(rec["meta"])
        meta.update({"dropped_rows": rec["lost"], "fault": fault,
                     "started_unix": rec["started"], "first_index": rec["first"]})
        save_run(rec["path"], data, self.layout, meta)
        if rec["lost"]:
            log.warning("%s: %d telemetry rows were lost (the writer fell behind)", rec["path"], rec["lost"])
        return RecordResult(str(rec["path"]), int(data.shape[0]), int(rec["lost"]), fault, rec["first"], meta)

    def flush_fault(self, fault: Any) -> RecordResult | None:
        """On a fault: write what was recorded, marked with the fault; None when not recording."""
        if not self.recording:
            return None
        return self.stop(fault=fault)


__all__ = ["TelemetryLayout", "DEFAULT_LAYOUT", "TelemetryRing", "TelemetryWriter", "RecordResult",
           "RunData", "save_run", "load_run", "ESTIMATE_NAMES"]
