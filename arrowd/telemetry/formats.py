"""Run files: a recorded run's rows and metadata as CSV, NPZ or MATLAB ``.mat``, by the file's
extension (:func:`save_run`, :func:`load_run`).

A CSV run file is what a spreadsheet, ``pandas.read_csv`` or ``numpy.genfromtxt(names=True)``
reads as written: its first line is the header row, then one row per cycle; its metadata is the
JSON object in the sidecar ``FILE.csv.json`` (:func:`sidecar_path`).  NPZ and MAT keep theirs
inside.  :func:`load_run` also reads the CSV layout before the sidecar (``# key: json`` lines
above the header).

A run file is created new (``O_EXCL``, never through a symlink) under a temporary name and then
renamed or linked into place, so a reader never sees half a file and a recording never replaces
one.  Large arrays go out in writes of bounded size (:class:`_SmallWrites`), so that the writer
thread never holds a CPU for long inside one system call.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

import arrowd.telemetry.mcap as mcap
from arrowd.telemetry.ring import DEFAULT_LAYOUT, TelemetryLayout

#: run file formats another module writes and reads (its ``write_rows`` and ``read_rows``)
ELSEWHERE = {".mcap": mcap}
RUN_FORMAT = "arrowd-run"
RUN_FORMAT_VERSION = 1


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
        columns, data, meta = _load_csv(path)
    elif ext == ".npz":
        with np.load(path, allow_pickle=False) as z:
            data = z["data"]
            columns = tuple(str(c) for c in z["columns"])
            meta = json.loads(str(z["meta_json"]))
    elif ext == ".mat":
        from scipy.io import loadmat  # heavy to import; only a .mat file needs it

        m = loadmat(path)
        data = np.asarray(m["data"], dtype=float)
        columns = tuple(str(np.atleast_1d(m["columns"])[0]).split(","))
        meta = json.loads(str(np.atleast_1d(m["meta_json"])[0]))
    elif ext in ELSEWHERE:
        data, columns, meta = ELSEWHERE[ext].read_rows(path)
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


def sidecar_path(path: str | Path) -> Path:
    """The metadata file of the CSV run file ``path``: ``FILE.csv.json``."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def _load_csv(path: Path) -> tuple[tuple, np.ndarray, dict]:
    """(columns, rows, metadata) of a CSV run file: the header on its first line and the metadata
    in its sidecar (none without one), or the layout before the sidecar, ``# key: json`` lines
    above the header."""
    with open(path) as fh:
        first = fh.readline()
        if first.startswith("#") or not first.strip():
            return _load_csv_with_comments(path, [first.rstrip("\n")] + fh.read().splitlines())
        columns = tuple(c.strip() for c in first.split(","))
        body = fh.tell()
        if not fh.read(1):                                 # the header alone: no rows
            data = np.empty((0, len(columns)))
        else:
            fh.seek(body)
            try:
                data = np.loadtxt(fh, delimiter=",", ndmin=2)
            except ValueError as exc:
                raise ValueError(f"{path}: not a run file: {exc}") from exc
    meta: dict = {}
    sidecar = sidecar_path(path)
    if sidecar.exists():
        try:
            meta = json.loads(sidecar.read_text())
        except ValueError as exc:
            raise ValueError(f"{sidecar}: not the metadata of a run file: {exc}") from exc
        if not isinstance(meta, dict):
            raise ValueError(f"{sidecar}: not the metadata of a run file (not a JSON object)")
    return columns, data, meta


def _load_csv_with_comments(path: Path, lines: list[str]) -> tuple[tuple, np.ndarray, dict]:
    """A CSV run file as written before the sidecar: ``# key: json`` lines, then the header."""
    meta: dict = {}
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
    return columns, data, meta


_EXCL = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def open_new(path: str | Path, binary: bool = True):
    """Open a file that must not exist yet (never follows a symlink, never truncates)."""
    fd = os.open(path, _EXCL, 0o644)
    return os.fdopen(fd, "wb" if binary else "w")


class _SmallWrites:
    """A binary file whose ``write`` issues at most ``chunk`` bytes per system call (the rest of
    the file's methods its own).  numpy writes an array into a ``.npz`` in 16 MB pieces and
    savemat in one: one such ``write`` copies into the page cache for milliseconds, and on a kernel
    without full preemption (``PREEMPT_NONE``) a real-time thread woken on that CPU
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


def _write_run_file(path: Path, data: np.ndarray, layout: TelemetryLayout, md: dict) -> None:
    """``data`` (N, width; an array or a memory map) into the new file ``path`` by its extension."""
    ext = path.suffix.lower()
    if ext == ".csv":
        with open_new(path, binary=False) as fh:
            fh.write(layout.header + "\n")
            for a in range(0, data.shape[0], 4096):          # bounded memory for a long run
                np.savetxt(fh, np.asarray(data[a:a + 4096]), fmt="%.17g", delimiter=",")
    elif ext == ".npz":
        with open_new(path) as fh:
            np.savez(_SmallWrites(fh), data=data, columns=np.array(layout.columns),
                     meta_json=np.array(json.dumps(md, default=_jsonable)))
    elif ext in ELSEWHERE:
        ELSEWHERE[ext].write_rows(path, data, layout, md)
    else:
        from scipy.io import savemat  # heavy to import; only a .mat file needs it

        mat = {"data": np.asarray(data), "columns": ",".join(layout.columns),
               "meta_json": json.dumps(md, default=_jsonable)}
        for g, s in layout.groups.items():
            if g not in mat:
                mat[g] = mat["data"][:, s]
        with open_new(path) as fh:
            savemat(_SmallWrites(fh), mat, do_compression=False, oned_as="column")


def check_extension(path: Path) -> str:
    """The extension of a run file's ``path`` (lower case).

    :raises ValueError: not one of ``.csv``, ``.npz``, ``.mat``.
    """
    ext = path.suffix.lower()
    if ext not in (".csv", ".npz", ".mat", *ELSEWHERE):
        raise ValueError(f"{path}: unknown run file type {ext or '(none)'!r} (expected .csv, .npz or .mat)")
    return ext


def save_run(path: str | Path, data: np.ndarray, layout: TelemetryLayout = DEFAULT_LAYOUT,
             meta: dict | None = None, *, overwrite: bool = True) -> Path:
    """Write rows (N, width) to ``.csv``, ``.npz`` or ``.mat`` by the extension.

    CSV: the header line, then rows (``%.17g``, exact); the metadata in ``FILE.csv.json``.
    NPZ: ``data``, ``columns``, ``meta_json``.  MAT: the same plus one variable per group (``q`` N x 6).
    The file is written as ``NAME.part.EXT`` (created new, never through a symlink) and then renamed
    (``overwrite``) or linked (never replacing an existing file: FileExistsError); a CSV's sidecar
    likewise, before the CSV.
    :raises ValueError: an unknown extension or a width that does not match the layout.
    """
    path = Path(path)
    data = np.asarray(data, dtype=float).reshape(-1, layout.width)
    check_extension(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_new_run(path, data, layout, meta, overwrite=overwrite)
    return path


def write_new_run(path: Path, data: np.ndarray, layout: TelemetryLayout, meta: dict | None, *,
                  overwrite: bool) -> None:
    """Rows ``data`` (N, width; an array or a memory map) as the run file ``path``, whose
    extension is checked and whose directory exists: written as ``NAME.part.EXT`` (created new,
    never through a symlink), then renamed (``overwrite``) or linked (never replacing an existing
    file: FileExistsError).  :func:`save_run` and a recording's end both write through here.

    A CSV's metadata goes to its sidecar (:func:`sidecar_path`), written and published the same
    way just before the CSV, so that whoever finds the CSV finds its metadata; a CSV that cannot be
    published takes the sidecar it just published with it."""
    tmp = path.with_name(path.name + ".part" + path.suffix.lower())
    md = _meta(layout, data.shape[0], meta)
    _write_run_file(tmp, data, layout, md)
    if path.suffix.lower() != ".csv":
        _publish(tmp, path, overwrite)
        return
    side = sidecar_path(path)
    side_tmp = side.with_name(side.name + ".part.json")
    try:
        with open_new(side_tmp, binary=False) as fh:
            fh.write(json.dumps(md, default=_jsonable, indent=2) + "\n")
        _publish(side_tmp, side, overwrite)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        _publish(tmp, path, overwrite)
    except BaseException:
        if not overwrite:
            side.unlink(missing_ok=True)       # linked just now: a link never replaces a file
        raise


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


__all__ = ["RunData", "save_run", "load_run", "open_new", "write_new_run", "check_extension",
           "sidecar_path",
           "RUN_FORMAT", "RUN_FORMAT_VERSION"]
