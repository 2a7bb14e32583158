"""Run files as MCAP: every telemetry row a message on ``/arrow/telemetry``, written as it is drained
through the Foxglove SDK (``foxglove-sdk``, the ``live`` extra), zstd-compressed, and read back with
the ``mcap`` package, also when the daemon was killed before the file was finished.

The row's schema is typed (``ros2msg``, CDR-encoded): one ``float64`` field per telemetry column,
in the layout's order (a field name is the column's name in lower case, as ROS 2 names must be;
the channel's metadata ``columns`` keeps the exact names, ``groups`` the layout's groups).  A CDR
message of float64 fields is its 4-byte encapsulation header and the row's bytes, so a row is
encoded and decoded without a per-field step.

:class:`McapRun` is the recording: its :meth:`~McapRun.write` takes the rows as the telemetry
writer drains them (``arrowd.telemetry.writer``) and keeps the newest ``holdback`` rows in memory
before they go out, so that a recording trimmed to its run's first and last rows (``keep_from``,
``until_index``) loses nothing it should keep and keeps nothing it should not; memory stays
bounded.  The metadata record ``arrowd-run`` (the run file's metadata, each value JSON) is written
when the recording ends, ``arrowd-run-start`` when it begins.  The live channels
(:mod:`arrowd.live`) log into the recording's :attr:`~McapRun.context` at ``live.rate_hz``.

:func:`read_rows` reads the rows whether or not the file has its summary: a file whose writer was
killed ends in a partial chunk, and the rows are read up to the last whole chunk
(:func:`summarize` rebuilds the summary of such a file from its records).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from arrowd.telemetry.ring import TelemetryLayout

TELEMETRY_TOPIC = "/arrow/telemetry"
SCHEMA_NAME = "arrowd_msgs/msg/TelemetryRow"
CDR_HEADER = bytes((0, 1, 0, 0))           #: CDR, little endian, no options
START_METADATA = "arrowd-run-start"
END_METADATA = "arrowd-run"
HOLDBACK_ROWS = 4096                       #: 0.8 s at 5 kHz: the run's trim happens within it
_EXCL = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def row_schema(layout: TelemetryLayout) -> bytes:
    """The ``ros2msg`` text of a telemetry row: one float64 field per column."""
    return "".join(f"float64 {c.lower()}\n" for c in layout.columns).encode()


def _json_strings(meta: dict) -> dict[str, str]:
    return {str(k): json.dumps(v, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
            for k, v in meta.items()}


class McapRun:
    """An MCAP recording being written to ``path`` (created new, never through a symlink).

    :param holdback: rows kept in memory before they are written (see the module's docstring).
    """

    def __init__(self, path: str | Path, layout: TelemetryLayout, meta: dict | None = None, *,
                 holdback: int = HOLDBACK_ROWS):
        # the SDK is the optional `live` extra: imported only when an MCAP file is written
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.path = Path(path)
        self.layout = layout
        self.holdback = int(holdback)
        self._fh = os.fdopen(os.open(self.path, _EXCL, 0o644), "w+b")
        self.context = foxglove.Context()
        try:
            # zstd at level 1 in the writer's thread (no compression threads beside the cycle)
            options = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_level=1,
                                       compression_threads=0, profile="arrowd")
            self._writer = foxglove.open_mcap(self._fh, context=self.context, writer_options=options)
            schema = foxglove.Schema(name=SCHEMA_NAME, encoding="ros2msg", data=row_schema(layout))
            channel = foxglove.Channel(TELEMETRY_TOPIC, schema=schema, message_encoding="cdr",
                                       context=self.context,
                                       metadata={"columns": ",".join(layout.columns),
                                                 "groups": json.dumps(layout.groups_json())})
            self._log = channel.base.log          # the SDK's own call, without its Python wrapper
            self._channel = channel
            self._writer.write_metadata(START_METADATA, _json_strings(meta or {}))
        except BaseException:
            self._fh.close()
            raise
        self._t = layout.index["t"]
        self._held: list[np.ndarray] = []
        self._held_rows = 0
        self.written = 0                        #: spool offsets below this left the holdback
        self.skip = 0                           #: spool offsets below this are left out (keep_from)
        self.rows_in = 0                        #: rows given to write()
        self._buf = np.empty((0, 4 + 8 * layout.width), dtype=np.uint8)

    # the file-like side the telemetry writer's spool uses ------------------------------------
    def write(self, data) -> int:
        """Rows (float64 bytes of whole rows, as the writer spools them); the oldest beyond
        ``holdback`` are written."""
        rows = np.frombuffer(data, dtype=np.float64).reshape(-1, self.layout.width)
        self._held.append(rows)
        self._held_rows += rows.shape[0]
        self.rows_in += rows.shape[0]
        if self._held_rows > self.holdback:
            try:
                self._emit_held(self._held_rows - self.holdback, self.rows_in, self.skip)
            except OSError:
                raise
            except Exception as exc:  # noqa: BLE001 - the SDK's error: the writer reports OSError
                raise OSError(f"MCAP writer: {exc}") from exc
        return len(data)

    def close(self) -> None:
        """Drop the recording without finishing it (the caller removes the file)."""
        if self._writer is not None:
            self._channel.close()
            self._writer.close()
            self._writer = None
        self._fh.close()

    def finish(self, skip: int, end: int, meta: dict) -> None:
        """Write the held rows of spool offsets ``[skip, end)``, the final metadata and the
        summary, and close the file.

        :raises OSError: the file could not be written (the SDK's errors too).
        """
        try:
            self._emit_held(self._held_rows, end, skip)
            self._writer.write_metadata(END_METADATA, _json_strings(meta))
            self._channel.close()
            self._writer.close()
            self._writer = None
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except OSError:
            raise
        except Exception as exc:  # noqa: BLE001 - the SDK's error, reported as the writer's
            raise OSError(f"MCAP writer: {exc}") from exc
        finally:
            self._fh.close()

    # -----------------------------------------------------------------------------------------
    def _emit_held(self, count: int, end: int, skip: int) -> None:
        """Write the oldest ``count`` held rows, those of spool offsets in ``[skip, end)``."""
        if count <= 0:
            return
        rows = np.concatenate(self._held) if len(self._held) > 1 else self._held[0]
        out, keep = rows[:count], rows[count:]
        self._held = [keep] if keep.shape[0] else []
        self._held_rows = keep.shape[0]
        first = self.written
        self.written += count
        lo, hi = max(skip - first, 0), min(end - first, count)
        if hi > lo:
            self.log_rows(out[lo:hi])

    def log_rows(self, rows: np.ndarray) -> None:
        """Each row a message on ``/arrow/telemetry`` at its own time (the cycle's ``t``)."""
        n = rows.shape[0]
        if self._buf.shape[0] < n:
            self._buf = np.empty((n, 4 + 8 * self.layout.width), dtype=np.uint8)
            self._buf[:, :4] = np.frombuffer(CDR_HEADER, dtype=np.uint8)
        buf = self._buf[:n]
        buf[:, 4:] = np.ascontiguousarray(rows, dtype="<f8").view(np.uint8).reshape(n, -1)
        times = np.rint(rows[:, self._t] * 1e9).astype(np.int64).tolist()
        log = self._log
        for i in range(n):
            log(buf[i].tobytes(), times[i])


def write_rows(path: str | Path, data: np.ndarray, layout: TelemetryLayout, meta: dict) -> None:
    """A whole run file at once (``arrowd.telemetry.formats.save_run`` of a ``.mcap``)."""
    run = McapRun(path, layout, meta, holdback=0)
    try:
        for a in range(0, data.shape[0], 4096):
            run.log_rows(np.asarray(data[a:a + 4096], dtype=float))
    except BaseException:
        run.close()
        raise
    run.written = run.rows_in = data.shape[0]
    run.finish(0, 0, meta)


# ------------------------------------------------------------------ reading
def _cut_errors() -> tuple[type[Exception], ...]:
    """What the ``mcap`` reader raises where a file ends early: the end inside a record, or the
    chunk being written when the writer died (its length still the writer's placeholder)."""
    try:   # the `mcap` reader is the live extra: without it, no MCAP file is read
        from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
    except ImportError:
        return ()
    return EndOfFile, RecordLengthLimitExceeded


def _records(path: Path):
    """(record, complete?) pairs of the file's records in order, the last with ``complete``
    False when the file ends inside a record (a writer killed before the end)."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        reader = StreamReader(fh, skip_magic=False)
        try:
            yield from reader.records
        except _cut_errors():
            yield None                      # cut short: what came before is whole


def summarize(path: str | Path) -> dict:
    """The summary of an MCAP file from its records (what the ``mcap`` readers rebuild when the
    footer is missing): complete or not, chunks, messages per topic, first and last log time."""
    from mcap.records import Channel, Chunk, Footer, Message

    channels: dict[int, str] = {}
    counts: dict[str, int] = {}
    out = {"complete": False, "chunks": 0, "messages": counts, "start_ns": None, "end_ns": None}
    from mcap.stream_reader import breakup_chunk

    for record in _chunked_records(Path(path)):
        if record is None:
            break
        if isinstance(record, Chunk):
            out["chunks"] += 1
            inner = breakup_chunk(record)
        else:
            inner = [record]
        for r in inner:
            if isinstance(r, Channel):
                channels[r.id] = r.topic
            elif isinstance(r, Message):
                topic = channels.get(r.channel_id, str(r.channel_id))
                counts[topic] = counts.get(topic, 0) + 1
                out["start_ns"] = r.log_time if out["start_ns"] is None else min(out["start_ns"], r.log_time)
                out["end_ns"] = r.log_time if out["end_ns"] is None else max(out["end_ns"], r.log_time)
            elif isinstance(r, Footer):
                out["complete"] = True
    return out


def _chunked_records(path: Path):
    """As :func:`_records`, chunks as whole records (to count them)."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        reader = StreamReader(fh, skip_magic=False, emit_chunks=True)
        try:
            yield from reader.records
        except _cut_errors():
            yield None


def read_rows(path: str | Path) -> tuple[np.ndarray, tuple[str, ...], dict]:
    """(rows (N, width), columns, metadata) of an MCAP run file, whole or cut short (then its
    metadata has ``truncated: true`` and is the one written at the start).

    :raises ValueError: not a run file (no ``/arrow/telemetry`` channel).
    """
    from mcap.records import Channel, Message, Metadata

    path = Path(path)
    channel_id = None
    columns: tuple[str, ...] = ()
    groups = None
    blocks: list[bytes] = []
    meta_start: dict | None = None
    meta_end: dict | None = None
    truncated = False
    for record in _records(path):
        if record is None:
            truncated = True
            break
        if isinstance(record, Channel) and record.topic == TELEMETRY_TOPIC:
            channel_id = record.id
            columns = tuple(record.metadata["columns"].split(","))
            groups = json.loads(record.metadata.get("groups", "null"))
        elif isinstance(record, Message) and record.channel_id == channel_id:
            blocks.append(record.data[4:])
        elif isinstance(record, Metadata) and record.name in (START_METADATA, END_METADATA):
            values = {k: json.loads(v) for k, v in record.metadata.items()}
            if record.name == START_METADATA:
                meta_start = values
            else:
                meta_end = values
    if channel_id is None:
        raise ValueError(f"{path}: not a run file (no {TELEMETRY_TOPIC} channel)")
    width = len(columns)
    data = np.frombuffer(b"".join(blocks), dtype="<f8").reshape(-1, width).astype(float)
    meta = dict(meta_end if meta_end is not None else (meta_start or {}))
    if meta_end is None:
        meta["truncated"] = True
        meta.setdefault("dropped_rows", 0)
        meta.setdefault("fault", None)
    meta["rows"] = data.shape[0]
    if groups:
        meta["groups"] = groups
    if truncated:
        meta["truncated"] = True
    return data, columns, meta


__all__ = ["McapRun", "write_rows", "read_rows", "summarize", "row_schema", "TELEMETRY_TOPIC",
           "SCHEMA_NAME"]
