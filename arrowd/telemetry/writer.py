"""The telemetry writer: the supervisor's consumer thread of the ring, which streams recordings to
disk and keeps the flight recorder (:class:`TelemetryWriter`, :class:`RecordResult`)."""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from arrowd.telemetry.formats import (
    check_extension,
    open_new,
    save_run,
    sidecar_path,
    write_new_run,
)
from arrowd.telemetry.mcap import McapRun
from arrowd.telemetry.recorder import FlightRecorder
from arrowd.telemetry.ring import DEFAULT_LAYOUT, TelemetryLayout, TelemetryRing

log = logging.getLogger("arrowd.telemetry")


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


def _remove_gradually(path: Path, step: int = 1 << 20) -> None:
    """Unlink ``path`` after shortening it ``step`` bytes per system call: freeing a file's tens
    of MB in one ``unlink`` holds the CPU as a long ``write`` does
    (:class:`arrowd.telemetry.formats._SmallWrites`)."""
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
    def stream(self):
        """The open recording's :class:`~arrowd.telemetry.mcap.McapRun` (None: none, or another
        format): the live channels log into its context."""
        rec = self._rec
        return rec["fh"] if rec is not None and isinstance(rec["fh"], McapRun) else None

    @property
    def error(self) -> str | None:
        """Why the open recording stopped keeping rows (None: it keeps them)."""
        rec = self._rec
        return None if rec is None else rec["error"]

    def start(self, path: str | Path, meta: dict | None = None, *, from_index: int | None = None) -> None:
        """Begin recording to ``path`` (``.csv``, ``.npz`` or ``.mat``), which must not exist (nor
        a CSV's sidecar, ``FILE.csv.json``).

        :param from_index: keep rows from this ring index on (default: rows published from now).
        :raises ValueError: an unknown extension, or a recording already open.
        :raises FileExistsError: ``path`` (or its spool) exists.
        :raises OSError: the spool cannot be created (a read-only or full disk, no directory).
        """
        path = Path(path)
        check_extension(path)
        with self._lock:
            if self._rec is not None:
                raise ValueError(f"already recording to {self._rec['path']}")
            for taken in (path, sidecar_path(path)) if path.suffix.lower() == ".csv" else (path,):
                if os.path.lexists(taken):
                    raise FileExistsError(f"{taken} exists (a recording never replaces a file)")
            streamed = path.suffix.lower() == ".mcap"     # written as drained (telemetry.mcap)
            spool = path if streamed else path.with_name(f".{path.name}.rows")
            fh = McapRun(path, self.layout, meta) if streamed else open_new(spool)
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
            if isinstance(rec["fh"], McapRun):         # written as drained: told what to leave out
                rec["fh"].skip = rec["skip"]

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
        streamed = isinstance(rec["fh"], McapRun)
        try:
            if not streamed:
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
            if streamed:
                rec["fh"].finish(skip, end, dict(meta, rows=int(rows)))
            elif rows:
                data = np.memmap(rec["spool"], dtype=np.float64, mode="r", shape=(n, width))[skip:end]
            else:
                data = np.empty((0, width))
            if not streamed:
                write_new_run(path, data, self.layout, meta, overwrite=False)
                del data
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


__all__ = ["TelemetryWriter", "RecordResult"]
